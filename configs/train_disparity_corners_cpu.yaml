# evvo train disparity --config configs/train_disparity_corners_cpu.yaml --out runs/train_disparity_corners_cpu
# Fine-tunes the GT-track weights (frontend/weights/disparity_cpu_tracks.pt, made by
# configs/train_disparity_cpu.yaml) with Harris corners as well: the pipeline's features, two
# thirds of which lie on depth edges in the demo scenes, where the GT-track model's disparity
# is 0.9 px too large on average. Same 20 sequences (seed 159 held out); per frame up to 12 GT
# tracks and up to 12 corners (GT disparity from the depth maps at the corner's pixel).
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu_tracks.pt
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 160, 161, 162, 163, 164, 165, 166, 167, 168, 169, 159]
  speeds: [1.0, 2.0, 4.0]
  tracks_per_frame: 12
  corners_per_frame: 12
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 2500
batch_frames: 4
lr: 0.0003
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
