# Hand-eye calibration of a fixed camera (eye-to-hand) on the simulator:
#   .venv/bin/harvestd calibrate hand-eye --mode eye_to_hand \
#       --config deploy/examples/calibrate-sim-fixed.yaml --out /tmp/fixed.yaml
# A simulated D405 stands on a bracket above the bench looking down at the arm, which
# holds a ChArUco board (7x5 squares of 30 mm, 22.5 mm DICT_4X4_50 markers) 5 cm below
# its flange. The command turns the board in front of the camera and finds where the
# camera is in the arm's base frame (arm_client.T_base_camera, for
# service.camera_pose: fixed); the simulator knows where it truly is
# (camera.path.T_base_camera). The renderer's scenes stand still, so the simulator
# renders the camera from where it stands relative to the board (sim_drivers/paths.py,
# BoardOnArmPath): the board's image is as if the arm carried it.
robot: robot1

camera:
  name: d405
  type: sim
  profile: board
  seed: 0
  sensor: d405
  width: 848
  height: 480
  fps: 15.0
  realtime: false
  scene:
    yaw_deg: 15.0
  path:
    type: board_on_arm
    # where the camera truly is in base: 0.76 m up, 0.14 m back from the board, looking at it
    T_base_camera: [0.9996887, 0.0, -0.0249489, 0.012,
                    0.0072642, -0.9566739, 0.2910710, 0.31,
                    -0.0238680, -0.2911616, -0.9563761, 0.76,
                    0.0, 0.0, 0.0, 1.0]
    # where the board truly is on the tool: face up below the flange, centre on the tool's axis
    T_tool_board: [0.9996193, -0.0228505, -0.0154648, -0.1043,
                   0.0226845, 0.9996841, -0.0108254, -0.0762,
                   0.0157073, 0.0104705, 0.9998218, 0.0513,
                   0.0, 0.0, 0.0, 1.0]

arm:
  name: arm
  type: mock
  time_scale: 0.2

service:
  camera_pose: fixed

arm_client:
  workspace: {min: [-0.40, 0.15, -0.10], max: [0.40, 0.75, 0.45]}
  speed_mps: 0.25
  accel_mps2: 0.5
  # the bracket's drawing: what the config had before calibrating
  T_base_camera: [1.0, 0.0, 0.0, 0.0,
                  0.0, -0.9566739, 0.2911616, 0.31,
                  0.0, -0.2911616, -0.9566739, 0.76,
                  0.0, 0.0, 0.0, 1.0]
