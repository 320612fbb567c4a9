# A part family as data (funcbin-family/1): the built-in bolt. docs/labels.md "A family is a file".
format: funcbin-family/1
name: bolt
functions: [grasping, action]
region_names: {grasping: head, action: shank, action_assist: assist, hole: hole}
counts:
  grasping: [1, null]
  action: [1, null]
adjacent: [[grasping, action]]
directions_agree: [[grasping, action, 15.0]]
