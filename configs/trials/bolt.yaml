# The bolt (its head held, its shank's tip into a 15 mm socket), oracle or model masks.
# funcbin trials --config configs/trials/bolt.yaml --oracle --out DIR [--trials N]
seed: 0
trials_per_rod: 3
rods: [bolt]
methods: [fc_or, fc, or]   # the baseline detects holes in whole parts: a bolt has none
estimator: configs/estimator/bolt.yaml   # the bolt's grasp: pre-opened pads, below the head's equator, straight down
snapshots: 4
workers: 2
retries: 2               # after a failure the robot notices in the bin: back out, re-image, try the best untried candidate
second_look: false       # the second look measures holes; a shank is carried as estimated
pile:
  parts_min: 6
  parts_max: 10
  density_kg_m3: 7800.0  # a steel bolt (7 g in PLA: the 0.2 kg fingers' squeeze sank through its head)
camera:
  width: 640
  height: 480
  fx_px: 580.0
  height_m: 0.75
trial:
  part_density_kg_m3: 7800.0
  gripper:
    friction_anchor: true  # as the plate's: static friction where the pads grip
