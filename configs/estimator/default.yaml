# Estimator (paper 4.2): every key with its default. Lengths in metres, angles in radians.
method: function          # function (the paper's method) | baseline ("without function", 5.1)
action_classes: null      # region classes of the action regions to assemble; [] = every class; null = the family's assembly_class (a rod: big_end)
action_point: circle_fit  # hole centre: circle_fit (ring's inner circle) | centroid (of the hole's rays)
weights:                  # eq. 2: SC = w1 normals + w2 (1 - nearest distance in m) + w3 object_recog
  w1: 1.0
  w2: 5.0
  w3: 0.0                 # 1.0 needs object masks (--objects-model or --oracle)
gripper:                  # Robotiq 2F-85
  opening_m: 0.085
  finger_width_m: 0.022
  finger_thickness_m: 0.010
  insertion_depth_m: 0.020
  min_insertion_m: 0.004
  tip_clearance_m: 0.002  # G's insertion_m keeps the tips this far above what lies under the fingers
  finger_length_m: 0.040  # palm underside above the tips
  palm_width_m: 0.12      # palm footprint along the closing direction (0 = no palm check)
  palm_depth_m: 0.06      # palm footprint across it
  palm_height_m: 0.08     # palm along the approach (the 3D path check samples its top)
graspability:             # Domae et al. 2014
  orientations: 8         # jaw angles over [0, pi)
  sigma_m: 0.008          # Gaussian smoothing on the surface
  opening_px: 40.0        # the map is computed where the opening spans this many pixels (0 = full res)
  median_px: 3            # median filter against depth speckle (1 = off)
  min_contact_fraction: 0.1
  across_long_axis: true  # jaws across the region's long axis (top-face PCA); the orientations only as fallback
  min_elongation: 2.0     # in-plane variance ratio below which a region has no long axis
  toward_action: true     # a region with no long axis of its own (a lug's face, a bolt's head) takes the line to its action point
  border: blocked         # outside the image: blocked (no finger reaches out of the picture) | free
depth_u8:                 # eq. 1 range for depth given as 8-bit images
  p_min_m: 0.5
  p_max_m: 1.5
mask_threshold: null      # model mask probability -> mask; null: the model's own (its model.json)
min_score: 0.8            # model detections below this score are dropped (0.8: chosen on the val split, docs/experiments/2026-12-18-joint-8-epochs.md)
min_region_px: 30         # smaller regions (and holes) are ignored
plane_inlier_m: 0.003     # ring top-face inliers for the hole's plane and circle fit
approach_inlier_m: 0.002  # top-face inliers of the RANSAC plane giving G's approach and long axis
approach: face           # G's approach: face (the grasped face's normal) or view (the camera's optical axis: round heads)
same_object_fraction: 0.5 # object_recog: share of a region inside one object mask
max_pair_gap_m: 0.002     # no pair where the grasping region is farther (3D, beyond 1.5 px) from the hole's ring: a bar lying over a neighbour's ring; null = eq. 2 alone
grasp_split_step_m: null  # a grasping mask is cut where depth steps more than this between neighbours (a model's mask over two crossing bars); null = masks whole
max_tilt_deg: 60.0        # action regions seen more obliquely (normal vs view ray) are left out
action_from_masks: false  # true: hole masks where no ring encloses a hole (a model filling it in) become action regions
open_ring_fallback: true  # without action_from_masks: such holes (a ring occluded across) still give candidates, after every closed-ring one
max_covered_fraction: 0.02  # grasps on a part with more of its outline under a nearer surface (a neighbour on it) come after the others; 1 = off
cover_dz_m: 0.008         # ... nearer by at least this
cover_band_m: 0.005       # ... looked for this far outside the part's outline
prefer_approach_tilt_deg: 25.0  # grasps leaning more from the view ray are chosen last (Graspability checks along the view); 90 = off
prefer_max_turn_deg: 25.0  # grasps whose pads must turn the bar more than this to square it (oblique fallback jaw) are chosen after the others; 90 = off
max_turn_deg: 90.0        # ... and more than this are no candidate (a bolt's round head rolls instead of squaring); 90 = keep all
path_check: true        # 3D check of the open gripper's path (pre-grasp -> grasp) against the depth image and bin; blocked grasps last
path_margin_m: 0.004    # a gripper point this far behind the observed surface is inside matter
pre_grasp_m: 0.06       # the approach starts this far back from the grasp pose
path_retries: 0         # a blocked grasp: this many more Graspability peaks on the rest of its region (measured: no gain, see docs)
reorient_deg: [10.0, 20.0, 30.0]  # a blocked grasp: its approach tilted about the jaw axis by these angles (each way, smallest first); [] = off
bin_inner_box_m: null   # the bin's inner volume, world frame [[x0, y0, z0], [x1, y1, z1]] (cell geometry); null = no bin check
