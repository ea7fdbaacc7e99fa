# evvo train disparity --config configs/train_disparity_demo_relative_short_cpu.yaml --out runs/train_disparity_demo_relative_short_cpu
# A short fine-tune of the demo network (frontend/weights/disparity_cpu_demo.pt) on the first 13
# sequences of train_disparity_demo_more_cpu.yaml (same seeds, speeds and positions; seed 163,
# last, held out), one thread, with the L1 relative to each sample's disparity
# (relative_floor_px: 1), so a far point's error weighs as its depth error does;
# train_disparity_demo_control_short_cpu.yaml is the same run without it.
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu_demo.pt
uncertainty: true
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 160, 161, 162, 163]
  speeds: [1.0, 2.0, 4.0]
  tracks_per_frame: 12
  corners_per_frame: 12
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true
shift_px: 8
relative_floor_px: 1.0
iterations: 800
batch_frames: 4
lr: 0.0002
seed: 0
threads: 1
checkpoint_every: 200
log_every: 25
