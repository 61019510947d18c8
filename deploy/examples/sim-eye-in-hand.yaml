# The simulated eye-in-hand loop: `harvestd demo --config deploy/examples/sim-eye-in-hand.yaml`.
# The simulated D405 rides on the mock arm (camera.path type arm): every frame is
# rendered from where the arm is, the service poses it from the arm's state
# (service.camera_pose: arm), and the arm client looks again at a shoot whose stem no
# view saw (arm_client.look_again) before it picks it. The arm starts at its home,
# from where the camera has the embedded default's static view of the tea row.
robot: robot1

camera:
  name: d405
  type: sim
  profile: tea
  seed: 0
  sensor: d405
  width: 848
  height: 480
  fps: 15.0
  path:
    type: arm
    # where the camera truly is on the tool (row-major 4x4): 10.9 cm along the tool's y,
    # 5 cm along its z, tilted 20 degrees about its x. At the mock arm's home (0, 0.45,
    # 0.35) pointing down, that is the default's view: 0.30 m above the row, 20 degrees.
    T_tool_camera: [1.0, 0.0, 0.0, 0.0,
                    0.0, 0.9396926, -0.3420201, 0.1091910,
                    0.0, 0.3420201, 0.9396926, 0.05,
                    0.0, 0.0, 0.0, 1.0]
    # pose_noise_m: 0.002        # the arm's reported pose off by this (1 sigma), as a real
    # pose_noise_deg: 0.5        #   arm's kinematics and hand-eye calibration are

pipeline:
  profile: tea
  segmenter:
    type: yolo
    model: bundled
  depth_range_m: [0.07, 0.50]
  voxel_m: 0.001
  sor: {neighbors: 20, std_ratio: 2.0}
  min_points: 30
  max_targets: 10       # fusing three views costs some 25 ms a target on a 2-core CPU
  estimator: harvestd
  min_stem_length_m: 0.010
  min_c_to_b_m: 0.022
  # three places at most; a frame from where a view was already taken (1 cm, 3 degrees)
  # replaces that view, so the arm standing still does not push its other places out
  fuse: {views: 3, same_view_m: 0.01, same_view_deg: 3.0}

service:
  max_frame_age_s: 0.5
  camera_pose: arm            # a frame's pose: the arm's state at its stamp x T_tool_camera
  forget_views_on_pick: false # true: forget the fusion views after each pick (measured: no
                              #   fewer misses, README "The eye-in-hand loop")

zenoh:
  mode: peer
  listen: ["tcp/127.0.0.1:7447"]
  connect: []
  multicast: false

arm:
  name: arm
  type: mock

arm_client:
  cameras: ["*"]
  max_age_s: 1.0        # the frames are posed from the arm's state at capture: an older
                        # frame's targets are still where they were (the plants stand still)
  workspace: {min: [-0.40, 0.15, -0.10], max: [0.40, 0.75, 0.45]}
  speed_mps: 0.25
  accel_mps2: 0.5
  pre_approach_m: 0.06
  retreat_m: 0.08
  require_stem_seen: true
  min_score: 0.5        # two detections the arm cut at far from any shoot scored 0.25-0.26
  # the calibrated hand-eye extrinsic (here: exact; the camera path's is the truth)
  T_tool_camera: [1.0, 0.0, 0.0, 0.0,
                  0.0, 0.9396926, -0.3420201, 0.1091910,
                  0.0, 0.3420201, 0.9396926, 0.05,
                  0.0, 0.0, 0.0, 1.0]
  look_again: true
  look_again_dwell_s: 1.0
  # after a pick (or a look that found nothing to pick) and 1.5 s without a move, back to
  # the home pose, from where the camera surveys the row again
  observe_pose: [0.0, 0.45, 0.35, 3.14159265, 0.0, 0.0]
  observe_idle_s: 1.5
