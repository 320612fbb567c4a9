# `make trials-paper`: the paper's Tables 1 and 2 (section 5.3) — 50 piles per rod per
# method, judged at the first attempt (one estimate, one grasp: the tables' headline);
# the robot's extras (up to 2 retries, the second look, the force-controlled spiral) stay
# on and are counted in columns of their own. Run it on model masks (--model,
# --objects-model) and on oracle masks (--oracle): the gap is the perception budget.
seed: 0
trials_per_rod: 50
rods: [rod_A, rod_B, rod_C, rod_D]
methods: [baseline, fc_or, fc, or]
estimator: null
snapshots: 4
workers: 2
retries: 2
second_look: true
pile:
  parts_min: 6
  parts_max: 10
camera:
  width: 640
  height: 480
  fx_px: 580.0
  height_m: 0.75
sensor:
  enabled: false         # as make dataset's default; the depth still comes in whole millimetres
