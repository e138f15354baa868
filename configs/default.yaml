# PointCrack3D configuration: one mapping per stage; every key is optional and defaults
# to the value shown. Use with --config FILE; override single values with
# --set stage.key=value. Generated from pointcrack3d/config.py by
# `python scripts/default_config.py`: do not edit by hand.
tile:
  size: 0.5
  n_points: 1024
  stride: 0.5
  sampling: voxel
  min_points: 256
  descriptor_spacing: null
model:
  features:
  - rgb
  - intensity
  - local
  - rgb_contrast
  - intensity_contrast
  width: 0.25
  n_centroids:
  - 1024
  - 256
  - 64
  - 16
  k_encoder: 32
  k_decoder: 16
  radii:
  - 0.1
  - 0.2
  - 0.4
  - 0.8
  dropout: 0.5
  scan_scaling: robust
train:
  epochs: 10
  batch_size: 5
  lr: 0.01
  lr_step: 5
  lr_gamma: 0.5
  gamma: 4.0
  alpha: 0.75
  loss: focal
  augment_copies: 4
  jitter_sigma: 0.001
  jitter_clip: 0.005
  edge_distance: 0.15
  negatives: 1.0
  val_fraction: 0.3333333333333333
  crack_balance: 0.5
  point_f1_slack: 0.05
  seed: 0
  device: auto
  threads: 0
detect:
  threshold: null
  radius: null
  min_points: null
  min_mean_prob: null
  seed_threshold: null
  split_angle: null
  join_gap: null
  join_angle: null
  stride: null
  n_points: null
  descriptor_spacing: null
  batch_size: null
  device: auto
synth:
  preset: tiny
  seed: 0
  kind: null
  size: []
  n_cracks: null
  spacing: null
  n_scans: null
  survey_offset: []
  orientation: []
  width_range: []
  material: null
  intensity_units: null
  n_veins: null
  range_noise: null
  panels: 1
