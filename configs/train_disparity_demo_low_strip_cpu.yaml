# evvo train disparity --config configs/train_disparity_demo_low_strip_cpu.yaml --out runs/train_disparity_demo_low_strip_cpu
# The demo network (frontend/weights/disparity_cpu_demo.pt, uncertainty head included) fine-tuned
# on its own 41 sequences with its strip starting 4 px below zero disparity (d_min -4; the
# checkpoint records it and the pipeline's strip starts there), so a far point's 2-5 px disparity
# lies inside the strip rather than at its lower edge, where the committed network answers too
# large (docs/benchmarks.md, "The learned disparity's strip offset"). Data as
# train_disparity_demo_more_cpu.yaml (seed 159, last, held out); a shorter schedule at a lower lr.
# Run once (2026-12-25, 21.3 min): held-out MAE 1.394 px; at the corners of the 12 demo tuning
# seeds the bias at GT < 5 px went only from +1.00 to +0.86 px, and the odometry on the 13 unseen
# demo seeds got worse (hybrid + learned 2.10 -> 2.68 %): not kept (docs/benchmarks.md, "Training
# with the strip lower").
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu_demo.pt
uncertainty: true
data:
  preset: demo
  duration_s: 2.0
  seeds: [150, 151, 152, 153, 154, 155, 156, 157, 158, 160, 161, 162, 163, 164, 165, 166, 167, 168, 169,
          210, 211, 212, 213, 214, 215, 216, 217, 218, 219, 220, 221, 222, 223, 224, 225, 226, 227, 228, 229, 230, 159]
  speeds: [1.0, 2.0, 4.0]
  tracks_per_frame: 12
  corners_per_frame: 12
window_us: 20000
d_min: -4.0
num_bins: 5
peak_prior: true
shift_px: 8
iterations: 1500
batch_frames: 4
lr: 0.0002
seed: 0
threads: 2
checkpoint_every: 250
log_every: 25
