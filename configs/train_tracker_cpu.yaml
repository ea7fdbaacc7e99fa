# evvo train tracker --config configs/train_tracker_cpu.yaml --out runs/train_tracker_cpu
# The cpu preset of the tracker network, trained on 15 simulated aligned-rig sequences
# (tiny preset, 128x96, 2 s each, seeds 100-114, motion speeds 1/2/4/8/12 in turn, slow motion
# included so the network does not overshoot; the last sequence is held out for validation).
# About an hour on the project's 2-core CPU.
preset: cpu
data:
  preset: tiny
  duration_s: 2.0
  seeds: [100, 101, 102, 103, 104, 105, 106, 107, 108, 109, 110, 111, 112, 113, 114]
  speeds: [1.0, 2.0, 4.0, 8.0, 12.0]
step_us: 10000
iterations: 4000
batch_tracks: 32
unroll_schedule: [[0, 4], [1500, 8], [2800, 12]]
lr: 0.001
rotation_deg: 15.0
scale: 0.1
translation_px: 3.0
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
