# The plate's dataset (plate_A alone, 6-10 a pile as in configs/trials/plate.yaml): 100 piles x 4 views x
# 2 picking states = 800 frames. funcbin dataset --config configs/datasets/plate.yaml --out data/plate --workers 2 --resume
# about a minute on 2 cores. Every key not given here keeps its default (docs/datagen.md).
parts: [plate_A]
parts_per_scene: [6, 10]
scenes: 100
seed: 0
views_per_pile: 4
picking_steps: 1
splits: {train: 0.8, val: 0.1, test: 0.1}
min_visible_px: 100
torchvision_compatible: false
bin:
  inner_size_m: [0.40, 0.30]
  wall_height_m: 0.12
  wall_thickness_m: 0.05
  floor_thickness_m: 0.05
drop:
  orientation: flat
  max_tilt_deg: 45.0
  margin_m: 0.005
  gap_m: 0.002
  waves: 1
camera:
  width: 640
  height: 480
  fx: 615.0
  fy: 615.0
  height_m: 0.70
  jitter_m: 0.05
  target_jitter_m: 0.03
encoding:
  p_min_m: 0.45
  p_max_m: 0.80
sensor:
  enabled: false
