# The camera section: `type` picks the model from the registry; every other key is
# that model's own parameter. Models: `sim` (the simulator, below), `realsense`,
# `zed`, `oak` (docs/drivers/; deploy/examples/robot.yaml has a real robot's config);
# `harvestd devices` lists them. Third parties add models with the entry-point group
# `harvestd.cameras`. `harvestd run --config` accepts this file
# (every section it leaves out keeps its default).
camera:
  name: d405              # used in bus keys: harvestd/<robot>/<name>/targets
  type: sim
  profile: tea            # the simulated scene
  seed: 0                 # same seed -> byte-identical frames
  sensor: d405            # sensor model: intrinsics, depth noise, holes, flying pixels
  width: 848              # 848x480 or 1280x720 for the D405
  height: 480
  fps: 15.0
  realtime: true          # pace reads to fps (false: as fast as it renders)
  camera_height_m: 0.30   # above the canopy top
  # camera_height_m: 0.30 # above the scene's look-at point (default: the profile's view)
  # tilt_deg: 20.0        # from straight down
  scene: {}               # the profile's scene parameters (docs/simulator.md)
  path:                   # where the camera is, and the pose it reports
    type: static          # static | arc | sweep | arm
    pose_noise_m: 0.0     # error of the *reported* pose (arm kinematics x hand-eye)
    pose_noise_deg: 0.0
    # arc:   radius_m, n_views, span_deg, elevation_deg, azimuth_deg, frames_per_view, pingpong
    # sweep: height_m, tilt_deg, length_m, speed_mps, direction_deg, pingpong
    # arm:   T_tool_camera (required), T_world_base -- the camera rides on the mock arm of
    #        `harvestd demo --config` (eye-in-hand; sim-eye-in-hand.yaml)
  faults: {}              # all off; e.g. to rehearse a bad day in the field:
  #   drop:       {prob: 0.02}                   # frames lost (seq gaps)
  #   stall:      {prob: 0.01, duration_s: 0.5}  # longer than the read timeout
  #   disconnect: {at: [120], down_s: 0.5}       # gone, back after down_s
  #   zero_depth: {prob: 0.05}                   # patches with no measurement
  #   nan_depth:  {prob: 0.02}                   # corrupt float depth, converted or rejected
  #   exposure:   {prob: 0.02}                   # auto-exposure jumps
# A recording (service.record, below) played back instead of a camera: every frame the
# pipeline was given, bit for bit, with the pose it had (README, "Record and replay").
# camera:
#   name: d405
#   type: replay
#   path: /var/lib/harvestd/recordings/20261225-101500-d405   # one session folder
#   realtime: false         # false: every frame, each as soon as the pipeline is ready;
#                           #   true: at the recorded pace, skipping what is not read in time
#   loop: false             # true: again from the start after the last frame
#   start: 0                # the first frame played, and how many (null: to the end)
#   n_frames: null
# Where a frame's pose comes from (multi-view fusion needs one; pipeline.fuse.views > 1).
# The simulator reports its own; a real camera on the arm gets it from the arm state.
service:
  camera_pose: driver       # driver | fixed (arm_client.T_base_camera) | arm (eye-in-hand:
                            #   the arm state at capture x arm_client.T_tool_camera)
  camera_pose_max_gap_s: 0.3
  forget_views_on_pick: false  # true: on the arm client's `executed` event the fusion window
                            #   forgets its views (a pick took a shoot the older views still show)
  record:                   # keep the frames the pipeline is given (posed), to replay them
    dir: null               #   a folder: each start of the service writes <YYYYmmdd-HHMMSS>-<camera>/
                            #   there (systemd: /var/lib/harvestd/recordings, the unit's StateDirectory)
    every_s: 1.0            #   at most one frame in this many seconds (0: every frame processed)
    max_frames: 5000        #   the session stops recording at this many frames or megabytes;
    max_mb: 2000.0          #   the service runs on (848x480: about 1 MB a frame)
    min_free_mb: 1000.0     #   ... or when the disk has less than this left for the rest
