# harvestd embedded default: a simulated D405 over a tea row, the tea pipeline on
# the bundled YOLO-seg model (pipeline/models, docs/models.md), an in-process
# Zenoh peer on loopback and a mock UR arm.
# `harvestd demo`, and `harvestd run` / `harvestd arm` without --config, use exactly
# this file. deploy/harvestd.yaml is the same file; deploy/examples/ explains each part.
robot: robot1

camera:
  name: d405
  type: sim             # sim | (realsense, zed, oak: real drivers)
  profile: tea
  seed: 0
  sensor: d405
  width: 848
  height: 480
  fps: 15.0

pipeline:
  profile: tea
  segmenter:
    type: yolo            # color: the weight-free fallback (no model)
    model: bundled
  depth_range_m: [0.07, 0.50]
  voxel_m: 0.001
  sor: {neighbors: 20, std_ratio: 2.0}
  min_points: 30
  max_targets: 20
  estimator: harvestd
  min_stem_length_m: 0.010  # shorter stem (C up to where bud and leaf part): quality.stem_seen false
  min_c_to_b_m: 0.022  # C nearer the bud's apex than this: quality.stem_seen false (set from the crop)
  fuse: {views: 1}

service:
  read_timeout_s: 1.0
  status_period_s: 1.0
  max_frame_age_s: 0.5
  camera_pose: driver         # a frame's pose: driver | fixed (arm_client.T_base_camera) |
                              # arm (arm state at capture x arm_client.T_tool_camera; eye-in-hand)
  camera_pose_max_gap_s: 0.3  # camera_pose arm: no arm state this close around a frame -> unposed
  capture: auto               # continuous | on_demand (one read per frame the pipeline takes) |
                              # auto (on_demand for the simulator in real time, else continuous)
  record:                     # keep the frames the pipeline is given, to replay them later
    dir: null                 #   (camera type replay): a folder, one session folder per start
    every_s: 1.0              #   at most one frame in this many seconds (0: every frame)
    max_frames: 5000          #   a session stops recording here (the service runs on)
    max_mb: 2000.0            #   or here (848x480: about 1 MB a frame)
    min_free_mb: 1000.0       #   or when its disk has less than this left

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
  max_age_s: 0.5
  workspace: {min: [-0.40, 0.15, -0.10], max: [0.40, 0.75, 0.45]}
  speed_mps: 0.25
  accel_mps2: 0.5
  max_speed_mps: 0.5
  max_accel_mps2: 1.5
  pre_approach_m: 0.06
  retreat_m: 0.08
  require_stem_seen: true   # refuse tea targets whose stem's foot was not seen
  input_timeout_s: 2.0
