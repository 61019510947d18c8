# The flower profile on the simulator: `harvestd run --config deploy/examples/flower-sim.yaml`
# publishes a plucking target for every ripe flower the bundled model finds on a
# simulated greenhouse bench (marigold, snapdragon, pansy), by the flower seed's method:
# the PCA pose of the flower's points, its diameter d from their convex hull, and the
# plucking point h = a * d + b below its top centre (docs/flower.md). One view.
# `harvestd demo --config deploy/examples/flower-sim.yaml` runs it with the mock arm too
# and grades each pick against the simulator's truth (the flower plucked where the
# cutter meets its stem; docs/flower.md, "The loop, in the simulator").
robot: robot1

camera:
  name: d405
  type: sim
  profile: flower         # the greenhouse bench (docs/simulator.md)
  seed: 0
  sensor: d405
  width: 848
  height: 480
  fps: 15.0
  # camera_height_m: 0.30 # the flower profile's default view: 0.30 m up, 20 deg tilt
  # tilt_deg: 20.0

pipeline:
  profile: flower
  segmenter:
    type: yolo            # the bundled model knows marigold, snapdragon and pansy; grabcut
    model: bundled        #   (boxes from it, a mask per box) is the seed's box-prompted path
  depth_range_m: [0.07, 0.60]
  voxel_m: 0.001
  sor: {neighbors: 20, std_ratio: 2.0}
  min_points: 30
  max_targets: 20
  flower:
    # h = a * d + b_mm per class (d, h in mm): the seed's Table 4, the upper bound of the
    # 85 % interval it cuts with (the cut stays below the calyx). The seed's regression
    # lines (the flowers' measured heights on average) are b_mm 26.33 / 5.33 / 7.10:
    # measure your own flowers and fit your own (docs/flower.md, "Set it for your crop").
    heights:
      pansy: {a: 0.36, b_mm: 43.20}
      snapdragon: {a: 0.38, b_mm: 34.57}
      marigold: {a: 0.66, b_mm: 37.91}
    top_radius_frac: 0.1  # the top centre: the points within 10 % of d of the axis ...
    top_radius_min_m: 0.002 # ... or 2 mm, whichever is more
