# The corn profile on the simulator: `harvestd run --config deploy/examples/corn-sim.yaml`
# publishes a grasp target for every part of one rolling angle of every maize leaf the
# bundled model finds in a simulated row, by the corn seed's steps: the leaf's depth
# points, DBSCAN, per-point normals, their rolling angles arccos(n . [0, 1, 0]) in the
# robot frame, G-means and a Gaussian mixture, and a grasp point per part
# (docs/corn.md). One view; the rolling angle needs the camera's pose in the robot
# frame (the simulator reports it; on a robot: service.camera_pose fixed or arm).
# The bundled model finds corn leaves poorly (box mAP@50 0.20, mask 0.08 on simulated rows,
# docs/models.md): `harvestd eval corn` measures the method on the simulator's masks.
robot: robot1

camera:
  name: d405
  type: sim
  profile: corn           # maize rows, the camera in the lane (docs/simulator.md)
  seed: 0
  sensor: d405
  width: 848
  height: 480
  fps: 15.0
  # camera_height_m: 0.20 # the corn profile's default view: 0.20 m above the point it
  # tilt_deg: 60.0        #   looks at (0.40 m up in the row), 60 deg from vertical

pipeline:
  profile: corn
  segmenter:
    type: yolo            # the bundled model knows corn_leaf
    model: bundled
  depth_range_m: [0.07, 0.50] # the seed's distance threshold: the D405 is noisy beyond
  min_points: 30
  max_targets: 20
  corn:
    method: harvestd      # ours; seed: the seed's steps as it gives them (docs/corn.md)
    # points: mask        # the method's: harvestd the mask's points, seed the box's
    voxel_m: 0.004
    cluster_m: 0.012      # DBSCAN: 12 mm, 10 points
    cluster_min_points: 10
    normal_radius_m: 0.02 # a normal from its neighbours within 2 cm (30 at most)
    normal_max_nn: 30
    max_segments: 6       # G-means' most groups (segments and the twists between them)
    min_segment_points: 80 # about 13 cm^2 of leaf on the 4 mm grid
    max_sd_deg: 15.0      # harvestd: a wider component is a twist or noise
    merge_deg: 8.0        # harvestd: components closer than this are one segment
    reference_axis: [0.0, 1.0, 0.0] # the seed's: across the row, robot frame
    up: [0.0, 0.0, 1.0]

arm_client:
  # a frame of maize rows takes about 1 s on 2 CPU cores (1.0-1.2 s p50 in `harvestd
  # demo` with this file), more than the default 0.5 s a target may age before the arm
  # takes it; with a GPU for the model, set it back
  max_age_s: 3.0
