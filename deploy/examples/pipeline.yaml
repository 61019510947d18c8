# The pipeline section. Unknown keys are refused with a one-line error.
pipeline:
  profile: tea             # tea | flower (its own section, deploy/examples/flower-sim.yaml)
  segmenter:
    # The embedded default is the bundled model (type: yolo, model: bundled); with it,
    # mask_nms_iou: 0.5 keeps the best-scored of masks that overlap by more (any class:
    # the model gives an unsure shoot twice, and each would be a target; null: off).
    type: color            # weight-free: young-tissue colour + valid depth + components
    hue: [30, 50]          # OpenCV HSV hue window of young shoots (0-179)
    min_saturation: 50     # strong (seed) pixels ...
    min_value: 80
    value_knee_hue: 44     # mature leaves are bluer and darker: above this hue the
    value_slope: 15.0      #   brightness needed rises by value_slope per hue step
    weak_min_saturation: 40  # weak pixels (stems, shaded buds) join a seeded instance
    weak_min_value: 50       #   when connected to it without crossing a depth edge
    depth_edge_m: 0.006    # a depth jump this large separates two touching shoots
    min_area_px: 80        # at 848x480; scaled with the image area
    morph_kernel_px: 3
  depth_range_m: [0.07, 0.50]   # D405's useful range; other depths are ignored
  voxel_m: 0.001           # voxel down-sampling before outlier removal (0 = off)
  sor:                     # statistical outlier removal (tea seed, Eq. 7)
    neighbors: 20
    std_ratio: 2.0
  min_points: 30           # fewer cleaned points than this: no target
  max_targets: 20          # per frame, best score first
  estimator: harvestd      # tea pose line: pca | lsq | pso-wls (the seed) | harvestd
  pick_offset_m: 0.005     # picking point: this far up the stem from its lowest point
  min_stem_length_m: 0.010 # harvestd: less stem seen than this -> quality.stem_seen false
  min_c_to_b_m: 0.022      # harvestd: C nearer the bud's apex than this -> stem_seen false too
                           #   (docs/tea-pose.md, 'Set harvestd for your crop': set these from it)
  pose_risk: null          # harvestd, one view: the score of quality.pose_risk (bundled, the
                           #   default, a path from tools/fit_pose_risk.py, or null: off). The
                           #   bundled scores were fitted on the bundled model's masks, not on
                           #   this colour segmenter's: with them the pipeline warns of that
  pose_risk_fused: null    # harvestd, a fused target's: the same figures fitted on fused poses
                           #   (bundled, a path from tools/fit_pose_risk.py --views 3, or null)
  look_again_elevation_deg: 45 # harvestd: a target whose stem was continued or is not trusted
                           #   carries look_again, a camera pose opposite the views, this far
                           #   above C, looking at it (docs/messages.md; null: none)
  harvestd:                # the tea estimator's priors (docs/tea-pose.md, step 9)
    bud_stem_m: 0.018      #   a stem seen shorter than this is continued down the bud's axis
                           #   to this length: set it to the cultivar's stem (0: off)
    bud_max_tilt_deg: 55   #   a branch leaning further from vertical is not the bud
    trace_bud_max_deg: 35  #   a stem traced round the shoot that turns further from the
                           #   bud's axis is refused (0: no check)
  see_through:             # harvestd: a hidden stem (continued, or under a hanging leaf)
    tol_m: 0.003           #   that a view saw past -- its depth this far behind -- turns into
    radius_px: 1           #   the space no view saw into (every pixel with depth this near
    max_turn_deg: 40       #   must lie behind), by at most this; tol_m 0: off. Raise tol_m
                           #   for a noisier depth camera than the D405
  fuse:                    # multi-view: each shoot from its points of the last N frames
    views: 1               #   (1: single view, the default; needs each frame's pose, camera.yaml)
    # same_view_m: 0.01    # a frame within 1 cm and same_view_deg of a window view replaces
    # same_view_deg: 3.0   #   it (a camera standing still keeps its other places); unset: off
    icp:                   # register the views when the reported poses are off by more
      enabled: false       #   than about 0.5 mm / 0.1 deg (arm kinematics x hand-eye)
      scope: view          # view: one registration per view, before association (default);
                           #   patch: each shoot's local patch to its track, after it
      max_correction_m: 0.03    # refuse a correction larger than this (a wrong ICP minimum)
      max_correction_deg: 5.0
    mask_vote:             # drop a fused point that more of the shoot's other views see
      enabled: auto        #   outside their mask than inside (canopy a mask took past the
                           #   shoot's edge; auto: on, off with type color: true / false
                           #   force it); a point the other views "see": their depth
      depth_tol_m: 0.002   #   there within this of the point's
      dilate_px: 3         # their masks grown by this first
      piece_drop_share: 0.10   # a view's piece of a shoot the vote takes more than this of
      piece_drop_min_pieces: 2 #   is dropped whole, on shoots with this many pieces (0: off)
    view_spread_min_points: 250   # each view's piece of a fused shoot with this many points
                                  #   is posed on its own too (quality.view_spread_deg; 0: off)
    view_consensus_min_deg: 7.0   # where those poses agree within view_consensus_agree_deg and
    view_consensus_agree_deg: 3.0 #   the fused one is this far from them, their axis is taken
                                  #   (0: never)
