# Training configuration of the shipped rock model (pointcrack3d/data/rock_model.safetensors,
# `--model rock`; the default model until 2026-12-18). Re-create it with:
#   bash scripts/train_rock_model.sh
# Deviations from the paper's settings, for training on a 2-core CPU in minutes, not days:
# 1024 points per 0.5 m tile (paper 2048), a quarter-width network, 10 epochs with the learning
# rate halved every 5 (paper 101 / 10), 4 translated copies (paper 10), and all of the surface
# kept (train.negatives = 1; paper: crack-centred set only), so that training tiles hold the
# same surroundings as the tiles of a whole scan at detection (a third of those blocks go to
# validation). Beyond the paper: the "local" shape descriptors computed at full resolution
# (pointcrack3d/descriptors.py) join colour and intensity as input features, and each point of
# a crack with fewer labelled points than the median weighs (n_median / n)^0.5 in the loss
# (train.crack_balance = 0.5; paper: every point alike).
# The detection parameters are then chosen by `pointcrack3d calibrate` on 24 whole scans of
# their own, at 2048 points per tile (the script's second step). The shipped network is that one
# trained on for one more epoch (the script's third step: this configuration with train.lr 0.0025,
# train.lr_step 10, seed 1, on the twelve scans and six simulated at 1.6 times the preset's point
# spacing) and calibrated the same way.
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
  scan_scaling: none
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
  threads: 2
