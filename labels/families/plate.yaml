# A part family as data (funcbin-family/1): the built-in plate (plate_A), a flat lug held
# on its face whose one hole goes onto a peg. docs/labels.md "A family is a file".
format: funcbin-family/1
name: plate
functions: [grasping, action, action_assist]
region_names: {grasping: face, action_assist: ring, hole: hole}
counts:
  grasping: [1, null]
  action: [1, null]
  action_assist: [1, null]
holes: [action]
adjacent: [[grasping, action_assist]]
directions_agree: [[grasping, action, 15.0], [action_assist, action, 15.0]]
required_meta: [shaft_diameter_m, clearance_m]
