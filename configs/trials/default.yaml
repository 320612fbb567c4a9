# `make trials`: a small run that finishes in a few minutes on 2 cores.
# The paper runs 50 trials per rod per method; set trials_per_rod: 50 for that.
seed: 0
trials_per_rod: 3
rods: [rod_A, rod_B, rod_C, rod_D]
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
