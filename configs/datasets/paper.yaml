# The paper's training set (section 5.1): 4,000 synthetic 640x480 depth images of 10-15
# identical rods in a bin, rods A-D one type per scene.
# 500 piles x 4 views x 2 picking states = 4,000 frames.
# `funcbin dataset --config configs/datasets/paper.yaml --out data/paper --workers 2 --resume`
parts: [rod_A, rod_B, rod_C, rod_D]
parts_per_scene: [10, 15]
scenes: 500
seed: 2021
views_per_pile: 4
picking_steps: 1
splits: {train: 0.8, val: 0.1, test: 0.1}
min_visible_px: 100
camera:
  width: 640
  height: 480
  fx: 615.0
  fy: 615.0
  height_m: 0.70
sensor:
  enabled: false
