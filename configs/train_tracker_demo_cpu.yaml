# evvo train tracker --config configs/train_tracker_demo_cpu.yaml --out runs/train_tracker_demo_cpu
# Fine-tunes the committed cpu tracker (trained on 128x96 `tiny` sequences) on 13 simulated
# aligned-rig `demo`-preset sequences (320x180, 2 s each, seeds 150-162, motion speeds 1/2/0.5/4
# in turn; the last, speed 1 like the odometry sequences, is held out for validation). About 25 min
# on the project's 2-core CPU. Tried, not kept: better expected feature age at 320 px, worse fast
# motion at 128 px, no better odometry (docs/benchmarks.md, "The tracker network fine-tuned on
# `demo`-preset sequences"); frontend/weights/tracker_cpu.pt stays the default.
preset: cpu
init_checkpoint: frontend/weights/tracker_cpu.pt
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 159, 160, 161, 162]
  speeds: [1.0, 2.0, 0.5, 4.0]
step_us: 10000
iterations: 750
batch_tracks: 32
unroll_schedule: [[0, 8], [600, 12]]
lr: 0.0003
rotation_deg: 15.0
scale: 0.1
translation_px: 3.0
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
