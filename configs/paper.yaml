# The paper's training settings (Azhari et al., §III-IV): 2048 points per 0.5 m tile, the full
# PointConv width, colour and intensity only, 101 epochs with the learning rate halved every 10,
# 10 translated copies, the crack-centred training set only, every point alike in the loss.
# On a 2-core CPU this takes days on a few scans; the defaults (configs/default.yaml) are the
# CPU-sized recipe.
#   pointcrack3d train SCANS... -o RUN --config configs/paper.yaml
tile:
  n_points: 2048
  min_points: 2048
model:
  features: [rgb, intensity]
  width: 1.0
  n_centroids: [2048, 512, 128, 32]
  scan_scaling: none
train:
  epochs: 101
  lr_step: 10
  augment_copies: 10
  negatives: 0.0
  crack_balance: 0.0
