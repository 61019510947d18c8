# The camera section: `type` picks the model from the registry; every other key is
# that model's own parameter. Models: `sim` (built in). Third parties add models with
# the entry-point group `harvestd.cameras`. `harvestd run --config` accepts this file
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
