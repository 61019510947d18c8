# The arm and arm_client sections (`harvestd arm --config`).
robot: robot1
arm:
  name: arm
  type: mock                 # mock UR arm that records every command; a real one:
                             #   type: ur, host: <controller IP> (docs/drivers/ur.md)
  time_scale: 1.0            # 0 = moves complete instantly
arm_client:
  cameras: ["*"]             # consume targets of every camera of this robot
  max_age_s: 0.5             # older targets (host clock) are rejected as stale
  workspace:                 # base frame, metres: no commanded pose leaves this box
    min: [-0.40, 0.15, -0.10]
    max: [0.40, 0.75, 0.45]
  speed_mps: 0.25            # commanded tool speed and acceleration ...
  accel_mps2: 0.5
  max_speed_mps: 0.5         # ... never above these limits (checked at start-up)
  max_accel_mps2: 1.5
  pre_approach_m: 0.06       # stop this far before the action point, along the approach
  retreat_m: 0.08            # back out this far after acting
  require_stem_seen: true    # refuse tea targets marked quality.stem_seen: false (stem foot
                             #   hidden: the cut would land on the bud); picked from a later view
  min_mask_agreement: 0.95   # refuse targets whose fused views disagreed on more than 5 % of
                             #   their points (quality.mask_agreement; multi-view only); 0: off
  max_view_spread_deg: 30     # refuse targets whose fused pose is this far (median, degrees) from
                             #   each view's own pose of the shoot (quality.view_spread_deg;
                             #   multi-view only); null: off
  max_pose_risk: 0.5         # refuse tea targets whose own figures give them more than this
                             #   chance of being over 7.5 deg off (quality.pose_risk, one view
                             #   or fused); null: off
  min_score: 0.0             # refuse targets whose detection score is below this (the
                             #   segmenter keeps from 0.25; things that are not shoots score
                             #   there: the eye-in-hand example uses 0.5); 0: off
  max_tries_per_place: 1     # refuse a target within 10 mm of this many executed picks: a
                             #   shoot still there, posed again where it was, is the same
                             #   pose and misses again; null: no limit
  # max_stem_continued_mm: 3   # refuse tea targets whose picking point was continued down the
                             #   bud's axis past the stem seen by more than this
                             #   (quality.stem_continued_mm); unset: no limit
  # T_base_camera: fixed camera pose in base (16 numbers, row-major), used when a
  #   targets message carries no T_base_frame.
  # T_tool_camera: hand-eye extrinsic for an eye-in-hand camera (also what perception
  #   poses its frames with under service.camera_pose: arm; see camera.yaml).
  # look_again: true         # eye-in-hand (needs T_tool_camera): when every target is refused
                             #   for its stem, move the camera to the best one's look_again
                             #   pose and hold it look_again_dwell_s (once per place)
  # look_again_dwell_s: 1.0
  # observe_pose: [0.0, 0.45, 0.35, 3.14159265, 0.0, 0.0]  # where the arm waits for targets
                             #   (UR pose in base): back there after observe_idle_s without a move
  # observe_idle_s: 1.5
  input_timeout_s: 2.0       # no bus input this long while moving: stop the arm
  state_period_s: 0.1        # arm state publish period
