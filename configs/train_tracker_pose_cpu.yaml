# Pose-supervised fine-tuning (the paper's second stage): no GT tracks, only GT camera poses.
# evvo train tracker --config configs/train_tracker_pose_cpu.yaml --out runs/train_tracker_pose_cpu
# Starts from the committed supervised weights; lr 1e-6 and 700 steps as in the paper.
preset: cpu
supervision: pose
init_checkpoint: frontend/weights/tracker_cpu.pt
data:
  preset: tiny
  duration_s: 2.0
  seeds: [120, 121, 122, 123, 124, 125]
  speeds: [2.0, 4.0, 8.0]
step_us: 10000
iterations: 700
batch_tracks: 32
unroll_schedule: [[0, 12]]
lr: 0.000001
rotation_deg: 15.0
scale: 0.1
translation_px: 3.0
seed: 0
threads: 2
checkpoint_every: 100
log_every: 25
