# evvo train disparity --config configs/train_disparity_cpu.yaml --out runs/train_disparity_cpu
# The cpu preset of the disparity network, trained on 20 simulated side-by-side sequences
# (demo preset, 320x180 events / 320x200 frames, M3ED-like rig with the frame camera 7 cm above,
# 2 s each, seeds 150-169, motion speeds 1/2/4 in turn; the last one, seed 159, is held out for
# validation). Up to 12 GT tracks per frame, events of the 20 ms before each frame.
preset: cpu
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 160, 161, 162, 163, 164, 165, 166, 167, 168, 169, 159]
  speeds: [1.0, 2.0, 4.0]
  tracks_per_frame: 12
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true  # the head refines the correlation's soft-argmax (frontend/nets/disparity_net.py)
shift_px: 8
iterations: 8000
batch_frames: 4
lr: 0.001
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
