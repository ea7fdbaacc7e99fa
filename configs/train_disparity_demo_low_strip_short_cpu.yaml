# evvo train disparity --config configs/train_disparity_demo_low_strip_short_cpu.yaml --out runs/train_disparity_demo_low_strip_short_cpu
# A short fine-tune of the demo network (frontend/weights/disparity_cpu_demo.pt) with its strip
# starting 4 px below zero disparity (d_min -4; the checkpoint records it and the pipeline's strip
# starts there), so a far point's 2-5 px disparity lies inside the strip rather than at its lower
# edge. Otherwise train_disparity_demo_control_short_cpu.yaml: the same 13 sequences (seed 163,
# last, held out), schedule and seed, one thread.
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
d_min: -4.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 800
batch_frames: 4
lr: 0.0002
seed: 0
threads: 1
checkpoint_every: 200
log_every: 25
