# The estimator for a bolt (labels/parts/bolt.ply: a 19 mm round head held, its 12 mm
# shank's tip the action point), over configs/estimator/default.yaml's defaults. Used by
# configs/trials/bolt.yaml and `funcbin estimate-eval --config configs/estimator/bolt.yaml`.
# Why each key: docs/experiments/2026-12-18-plate-and-bolt.md.
gripper:
  # the pads pre-open to 4 cm for the 19 mm head: at the full 8.5 cm the fingers find a
  # neighbour under them almost everywhere on a pile (no graspable position on any head)
  opening_m: 0.04
  # past the round head's equator (9.5 mm below its top): pads that touch it above the
  # equator push it down and it turns about the jaw in the lift (slip 3 of 6 at 4 mm)
  min_insertion_m: 0.011
# pads closing on the head obliquely roll it rather than square it: no such grasp
max_turn_deg: 10.0
# a round head has no face: straight down the optical axis (its fitted patch leant
# 10-20 deg and a pad with it: fingers on the floor in 5 of 25 piles)
approach: view
