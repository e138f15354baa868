# Training configuration of the shipped default model (pointcrack3d/data/default_model.safetensors).
# Re-create it with:  bash scripts/train_default_model.sh
# Deviations from the paper's settings, for training on a 2-core CPU in minutes, not days:
# 1024 points per 0.5 m tile (paper 2048), a quarter-width network, 10 epochs with the learning
# rate halved every 5 (paper 101 / 10), 2 translated copies of each of 24 scans (paper 10), and
# all of the surface kept (train.negatives = 1; paper: crack-centred set only), so that training
# tiles hold the same surroundings as the tiles of a whole scan at detection (a third of those
# blocks go to validation). Beyond the paper: the "local" shape descriptors computed at full
# resolution (pointcrack3d/descriptors.py) join colour and intensity as input features; colour
# and intensity are scaled per scan by their median and MAD (model.scan_scaling = robust), so a
# scanner's own units give the same features; and each point of a crack with fewer labelled
# points than the median weighs (n_median / n)^0.5 in the loss (train.crack_balance = 0.5;
# paper: every point alike). The detection values are then chosen by `pointcrack3d calibrate`
# on 14 whole scans of their own, at 2048 points per tile (the script's second step).
tile:
  size: 0.5
  n_points: 1024
  stride: 0.5
  sampling: voxel
  min_points: 256
model:
  features: [rgb, intensity, local]
  width: 0.25
  n_centroids: [1024, 256, 64, 16]
  k_encoder: 32
  k_decoder: 16
  radii: [0.1, 0.2, 0.4, 0.8]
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
  augment_copies: 2
  jitter_sigma: 0.001
  jitter_clip: 0.005
  edge_distance: 0.15
  negatives: 1.0
  val_fraction: 0.3333333333333333
  crack_balance: 0.5
  point_f1_slack: 0.05
  seed: 0
  device: auto
  threads: 2
