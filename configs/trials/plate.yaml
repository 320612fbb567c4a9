# The plate (plate_A: a lug held on its face, its hole onto a 15 mm peg), oracle or model masks.
# funcbin trials --config configs/trials/plate.yaml --oracle --out DIR [--trials N]
seed: 0
trials_per_rod: 3
rods: [plate_A]
methods: [baseline, fc_or, fc, or]
estimator: null          # estimator YAML; null = its defaults (paper weights)
snapshots: 4
workers: 2
retries: 2               # after a failure the robot notices in the bin: back out, re-image, try the best untried candidate
second_look: true        # the camera images the lifted part in the grip; A (and its axis) measured again
pile:
  parts_min: 6
  parts_max: 10
camera:
  width: 640
  height: 480
  fx_px: 580.0
  height_m: 0.75
trial:
  gripper:
    friction_anchor: true  # a plate touched by each pad at one point pivots out without it
