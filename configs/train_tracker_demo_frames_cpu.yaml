# evvo train tracker --config configs/train_tracker_demo_frames_cpu.yaml --out runs/train_tracker_demo_frames_cpu
# The second stage after configs/train_tracker_demo_cpu.yaml (run that first): the same
# sequences, with frames in the unroll as the hybrid tracker meets them (25 Hz: every 4 steps of
# 10 ms the estimate moves to the GT plus 0.3 px of noise, KLT's answer, and the next patch is
# cut there), so the network learns the step after a frame's correction. About 40 min here.
# Tried, not kept (docs/benchmarks.md, "The tracker network fine-tuned on `demo`-preset sequences").
preset: cpu
init_checkpoint: runs/train_tracker_demo_cpu/tracker.pt
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 159, 160, 161, 162]
  speeds: [1.0, 2.0, 0.5, 4.0]
step_us: 10000
iterations: 750
batch_tracks: 32
unroll_schedule: [[0, 12]]
lr: 0.0003
rotation_deg: 15.0
scale: 0.1
translation_px: 3.0
frame_every_steps: 4
frame_noise_px: 0.3
seed: 1
threads: 2
checkpoint_every: 250
log_every: 25
