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
# part meta a bolt must carry (assembly trials: its shank goes into a socket this wide)
required_meta: [socket_diameter_m]
