# The bolt (its head held, its shank's tip into a 15 mm socket), oracle or model masks.
# funcbin trials --config configs/trials/bolt.yaml --oracle --out DIR [--trials N]
seed: 0
trials_per_rod: 3
rods: [bolt]
methods: [fc_or, fc, or]   # the baseline detects holes in whole parts: a bolt has none
estimator: null          # estimator YAML; null = its defaults (paper weights)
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
estimator_overrides:
  # the pads pre-open to 4 cm for a 19 mm head: at the full 8.5 cm the fingers find a
  # neighbour under them almost everywhere on a pile (no graspable position on any head)
  gripper:
    opening_m: 0.04
    # past the round head's equator (9.5 mm below its top): pads that touch it above the
    # equator push it down and it turns about the jaw in the lift (slip 3 of 6 at 4 mm)
    min_insertion_m: 0.011
  # pads closing on the head obliquely roll it rather than square it: no such grasp
  max_turn_deg: 10.0
  # a round head has no face: straight down the optical axis (its fitted patch leant
  # 10-20 deg and a pad with it: fingers on the floor in 5 of 25 piles)
  approach: view
