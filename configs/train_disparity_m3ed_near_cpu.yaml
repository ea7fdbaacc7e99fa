# evvo train disparity --config configs/train_disparity_m3ed_near_cpu.yaml --out runs/train_disparity_m3ed_near_cpu
# Fine-tunes the M3ED-resolution network (frontend/weights/disparity_cpu_m3ed.pt) on scenes with
# near objects: m3ed-preset sequences (1280x720 events, 1280x800 frames, 1 s each, seeds
# 400-411 at speed 1 (one at speed 2 took 2-4x as long to simulate here); the last one,
# seed 411, held out), each with two small objects centred 1-2.2 m ahead (near_objects: 33-72
# px of disparity at full resolution, which the scenes of configs/train_disparity_m3ed_cpu.yaml
# seldom hold) besides the usual ones; 1,000 iterations at lr 1.5e-4 from those weights.
# Otherwise as that config: the pair downsampled 3x, up to 12 GT tracks and 12 Harris corners
# per frame detected as the pipeline does at 1280 px.
# About 14 min of training here, after about 40 min of simulation (two processes). Tried, not
# kept: the pipeline's disparity at near points no better, at far ones worse (docs/benchmarks.md,
# "Near objects in the disparity network's training data").
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu_m3ed.pt
uncertainty: true
downsample: 3
data:
  preset: m3ed
  duration_s: 1.0
  seeds: [400, 401, 402, 403, 404, 405, 406, 407, 408, 409, 410, 411]
  speeds: [1.0]
  near_objects: 2
  tracks_per_frame: 12
  corners_per_frame: 12
  corner_quality_level: null
window_us: 20000
d_min: 0.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 1000
batch_frames: 4
lr: 0.00015
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
