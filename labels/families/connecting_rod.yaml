# A part family as data (funcbin-family/1). funcbin reads this file for the built-in
# connecting rods; a new family is a file like it, named <name>.family.yaml beside the part.
# docs/labels.md "A family is a file".
format: funcbin-family/1
name: connecting_rod
# the functions its parts have (taxonomy order: grasping, action, action_assist)
functions: [grasping, action, action_assist]
# region classes that refine a function into categories of their own; rings (and the
# holes they make) take them in this order by hole diameter, largest first
classes:
  action: [big_end, small_end]
  action_assist: [big_end, small_end]
# region names ("{cls}": the region class); "hole": the hole regions fitted in rings
region_names: {grasping: bar, action: "{cls}_action", action_assist: "{cls}_ring", hole: "{cls}_hole"}
# semantic consistency: regions a part has per category, [min, max] (null: no maximum)
counts:
  grasping: [1, null]
  action_big_end: [1, 1]
  action_small_end: [1, 1]
  action_assist_big_end: [1, 1]
  action_assist_small_end: [1, 1]
# categories that are holes (vertex-less action regions inside their ring)
holes: [action_big_end, action_small_end]
# geometric consistency: functions whose regions touch; directions that agree (degrees)
adjacent: [[grasping, action_assist]]
directions_agree: [[grasping, action, 15.0], [action_assist, action, 15.0]]
# part meta a part of this family must carry (assembly trials)
required_meta: [shaft_diameter_m, clearance_m]
# the region class that goes into assembly (the estimator's action_classes default)
assembly_class: big_end
