# evvo train disparity --config configs/train_disparity_m3ed_cpu.yaml --out runs/train_disparity_m3ed_cpu
# Fine-tunes the committed network (frontend/weights/disparity_cpu.pt, demo preset, uncertainty
# head included) for M3ED's resolution: m3ed-preset sequences (1280x720 events, 1280x800
# frames, 1 s each, seeds 180-199, speeds 1/2 in turn; the last one, seed 199, held out), the
# rectified pair downsampled 3x as the pipeline does at that resolution
# (disparity.learned_downsample, by default 3 there). Up to 12 GT tracks and 12 Harris corners
# per frame, the corners detected as the pipeline does at 1280 px (corner_quality_level null:
# features.quality_level 1e-4 there, which finds corners in blurred regions too).
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu.pt
uncertainty: true
downsample: 3
data:
  preset: m3ed
  duration_s: 1.0
  seeds: [180, 181, 182, 183, 184, 185, 186, 187, 188, 189, 190, 191, 192, 193, 194, 195, 196, 197, 198, 199]
  speeds: [1.0, 2.0]
  tracks_per_frame: 12
  corners_per_frame: 12
  corner_quality_level: null
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 1500
batch_frames: 4
lr: 0.0003
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
