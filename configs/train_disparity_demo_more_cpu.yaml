# evvo train disparity --config configs/train_disparity_demo_more_cpu.yaml --out runs/train_disparity_demo_more_cpu
# The committed demo network (frontend/weights/disparity_cpu.pt, uncertainty head included)
# fine-tuned on twice its data: the 20 sequences of stages 1-2 (seeds 150-169, 2 s, speeds
# 1/2/4 in turn) plus 21 new ones (seeds 210-230, which no benchmark or other training uses);
# seed 159 held out, last in the list and at speed 2, as in stages 1-2, so the validation is
# comparable.
# Up to 12 GT tracks and 12 Harris corners per frame; the whole network and its head train
# (L1 plus the head's Laplace NLL).
preset: cpu
init_checkpoint: frontend/weights/disparity_cpu.pt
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
