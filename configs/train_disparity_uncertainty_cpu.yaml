# evvo train disparity --config configs/train_disparity_uncertainty_cpu.yaml --out runs/train_disparity_uncertainty_cpu
# Stage 3: the error-scale head (uncertainty) on the frozen stage-2 weights
# (runs/train_disparity_corners_cpu/disparity.pt, made by configs/train_disparity_corners_cpu.yaml).
# Trained on 10 sequences the disparity never saw (seeds 170-179; 179 held out for validation),
# so that the errors it learns to predict are those of unseen data; GT tracks and Harris corners.
preset: cpu
init_checkpoint: runs/train_disparity_corners_cpu/disparity.pt
uncertainty: true
train_only_uncertainty: true
data:
  preset: demo
  duration_s: 2.0
  seeds: [170, 171, 172, 173, 174, 175, 176, 177, 178, 179]
  speeds: [1.0, 2.0, 4.0]
  tracks_per_frame: 12
  corners_per_frame: 24
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 3000
batch_frames: 8
lr: 0.001
seed: 0
threads: 2
checkpoint_every: 500
log_every: 50
