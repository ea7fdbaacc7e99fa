# evvo default configuration: every tunable of every stage, with the model defaults.
# Regenerate with: evvo config > configs/default.yaml (tests/test_config.py checks it matches).
# Units are in the key names (_us, _s, _px, _m); see evvo/config.py for descriptions.
data:
  event_camera: prophesee/left
  frame_camera: ovc/left
  window_us: 10000
  t0_s: null
  t1_s: null
  max_events_per_window: 20000000
  fast_io: true
  rectify_alpha: 0.0
features:
  max_features: null
  min_distance_px: 12.0
  quality_level: null
  harris_k: 0.04
  grid_cols: 4
  grid_rows: 3
  border_px: 16
tracker:
  mode: klt
  preset: cpu
  checkpoint: null
  patch_size_px: 31
  num_bins: 5
  klt_levels: 3
  klt_window_px: 21
  klt_fb_threshold_px: 1.0
  max_step_px: 15.0
  max_patch_shift_px: null
  event_pixel_sigma_px: 1.5
  min_patch_events: 100
  max_step_motion_px: null
  max_window_us: 40000
  device: cpu
  num_threads: null
  precision: float32
disparity:
  method: classical
  preset: cpu
  checkpoint: null
  min_disparity_px: 0.0
  max_disparity_px: 90.0
  min_track_frames: 2
  max_track_std_px: 2.0
  mirror_first_window: true
  first_frame_max_rel_sigma: null
  gt_relative_sigma: 0.01
  gt_fill_px: 6
  gt_noise_px: 0.0
  learned_sigma_px: 1.5
  learned_sigma_scale: 2.0
  max_sigma_px: null
  learned_downsample: null
  learned_strip_offset_px: 0.0
  learned_refine: true
  refine_checkpoint: null
  classical_sigma_px: 0.5
  classical_patch_px: 21
  event_window_us: null
  min_strip_events: 0
  max_event_window_us: 80000
  classical_min_score: 0.3
  near_check_min_px: 45.0
  near_check_min_score: 0.5
  near_check_search_px: 150.0
  near_check_max_diff_px: 15.0
  near_check_min_margin: 0.2
backend:
  smoother: incremental
  factorization: qr
  smoother_iterations: 1
  lag_s: 1.0
  pixel_sigma_px: 1.0
  huber_k: 1.345
  pnp_reprojection_px: 2.0
  pnp_min_inliers: 6
  pnp_iterations: 100
  max_reprojection_px: 4.0
  keyframe_min_parallax_px: 8.0
  keyframe_min_tracked_fraction: 0.6
  keyframe_max_interval_s: 0.5
  keyframe_new_track_fraction: null
  range_every_keyframe: false
  range_huber_k: 1.345
  range_model: inverse_range
  max_range_sigma_fraction: null
  triangulate_max_rel_sigma: null
  triangulate_when_better: false
  keyframes_at_frames_only: null
  new_landmark_check_px: null
  between_frames_event_weight: 0.0
  motion_prior_fraction: 0.6
  anchor_first_map: true
  min_landmarks: 12
  max_jump_m: 1.0
  max_jump_deg: 30.0
output:
  write_landmarks: true
  write_keyframes: true
  rerun_path: null
  progress: true
batch:
  cpus_per_task: 1.0
  gpus_per_task: 0.0
