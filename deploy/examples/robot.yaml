# A real robot: a RealSense D405 on the wrist of a Universal Robots arm (eye-in-hand), a
# Hokuyo UTM-30LX beside them, the tea profile. Check the devices first, then start:
#   harvestd devices --config deploy/examples/robot.yaml     # opens, reads, never moves
#   harvestd run --config deploy/examples/robot.yaml          # perception service
#   harvestd arm --config deploy/examples/robot.yaml          # arm client
# The drivers' own docs (docs/drivers/*.md) list every key; what is left out keeps its
# default. Replace the serial, the addresses and the hand-eye calibration with yours.
robot: robot1

camera:
  name: d405                # used in bus keys: harvestd/<robot>/<name>/targets
  type: realsense           # or: zed (docs/drivers/zed.md), oak (docs/drivers/oak.md)
  serial: null              # null: the only RealSense attached; else its serial as a string
  width: 848
  height: 480
  fps: 30
  frame_id: d405_color_optical_frame
  # playback: rows.db3      # play a recording instead (harvestd sim record writes one)

lidar:                      # checked by `harvestd devices`; no pipeline stage reads it yet
  type: hokuyo
  port: /dev/ttyACM0        # or socket://192.168.0.10:10940 for the Ethernet models
  intensities: false

pipeline:
  profile: tea
  segmenter: {type: yolo, model: bundled}
  fuse: {views: 3, same_view_m: 0.01, same_view_deg: 3.0}

service:
  camera_pose: arm          # pose each frame from the arm's state x arm_client.T_tool_camera
  camera_pose_max_gap_s: 0.3

zenoh:
  mode: peer
  listen: ["tcp/0.0.0.0:7447"]   # the robot network; deploy/zenoh/ has TLS and router configs
  multicast: false

arm:
  name: arm
  type: ur                  # docs/drivers/ur.md; the robot in Remote Control
  host: 192.168.1.10
  # frequency_hz: 500       # unset: the controller's own rate (500 Hz e-Series, 125 Hz CB3)
  max_speed_mps: 0.5        # the driver's own caps, under the arm client's limits
  max_accel_mps2: 1.5

arm_client:
  workspace:                # base frame, metres: measure yours; nothing leaves this box
    min: [-0.40, 0.15, -0.10]
    max: [0.40, 0.75, 0.45]
  speed_mps: 0.25
  accel_mps2: 0.5
  # the hand-eye calibration: the camera's pose in the tool frame (row-major 4x4); here
  # the bracket's drawing. Measure it: `harvestd calibrate hand-eye --config robot.yaml
  # --out hand-eye.yaml` (docs/calibration.md) and put its lines here
  T_tool_camera: [1.0, 0.0, 0.0, 0.0,
                  0.0, 0.9396926, -0.3420201, 0.1091910,
                  0.0, 0.3420201, 0.9396926, 0.05,
                  0.0, 0.0, 0.0, 1.0]
