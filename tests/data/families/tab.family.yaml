# A family that exists only as this file: a tab held on its face, whose one hole goes
# onto a peg. No code names it (tests/test_labels_cad.py).
format: funcbin-family/1
name: tab
functions: [grasping, action, action_assist]
region_names: {grasping: face, action_assist: ring, hole: hole}
counts:
  grasping: [1, null]
  action: [1, 1]
  action_assist: [1, 1]
holes: [action]
adjacent: [[grasping, action_assist]]
directions_agree: [[grasping, action, 15.0], [action_assist, action, 15.0]]
