# Hand-eye calibration on the simulator:
#   .venv/bin/harvestd calibrate hand-eye --config deploy/examples/calibrate-sim.yaml --out /tmp/hand-eye.yaml
# A simulated D405 rides on the mock arm (camera.path type arm) over a ChArUco board
# (camera.profile board, 7x5 squares of 30 mm, 22.5 mm DICT_4X4_50 markers) lying on
# the table where the camera looks from the arm's home. The command moves the arm
# round the board and finds where the camera is on the tool; the simulator knows
# where it truly is (camera.path.T_tool_camera), so the answer can be checked.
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
    squares_x: 7
    squares_y: 5
    square_mm: 30.0
    marker_mm: 22.5
    dictionary: DICT_4X4_50
    center_xy: [0.0, 0.45]   # where the camera's axis meets the table from the arm's home
    yaw_deg: 15.0            # rows not along the image's: the renderer has no anti-aliasing
  path:
    type: arm
    # where the camera truly is on the tool (row-major 4x4): the drawing's mount
    # (deploy/examples/sim-eye-in-hand.yaml) 2.1 / -1.4 / 3.2 mm and 0.8 / -0.5 / 1.1 deg off,
    # as a real bracket is
    T_tool_camera: [0.9997776, -0.0193174, -0.0084560, 0.0021000,
                    0.0150544, 0.9346505, -0.3552489, 0.1067810,
                    0.0147659, 0.3550426, 0.9347335, 0.0525282,
                    0.0, 0.0, 0.0, 1.0]

arm:
  name: arm
  type: mock
  time_scale: 0.2          # moves at five times the speed, so the run takes seconds

arm_client:
  workspace: {min: [-0.40, 0.15, -0.10], max: [0.40, 0.75, 0.45]}
  speed_mps: 0.25
  accel_mps2: 0.5
  # the drawing's mount: what the config had before calibrating
  T_tool_camera: [1.0, 0.0, 0.0, 0.0,
                  0.0, 0.9396926, -0.3420201, 0.1091910,
                  0.0, 0.3420201, 0.9396926, 0.05,
                  0.0, 0.0, 0.0, 1.0]
