# harvestd set for a crop: a long-stemmed cultivar (stems 30-60 mm from the canopy to
# where bud and leaf part, buds 20-30 mm, young leaves 35-55 mm). Measure 20-30 shoots
# of your own with calipers and set the priors below from them
# (docs/tea-pose.md, "Set harvestd for your crop", says how and what each one is worth).
#
# The camera section is the same crop simulated, for rehearsal and for the benchmark:
#   harvestd run --config deploy/examples/tea-crop.yaml           # the service on this crop
#   harvestd eval tea --scene deploy/examples/tea-crop.yaml \
#                     --config deploy/examples/tea-crop.yaml      # the error tables on it
# On the robot, replace the camera section with the real camera's (camera.yaml).
camera:
  name: d405
  type: sim
  profile: tea
  scene:
    stem_length_mm: [30, 60]
    bud_length_mm: [20, 30]
    leaf_length_mm: [35, 55]
pipeline:
  min_stem_length_m: 0.015   # about half the shortest stem (10 mm for stems of 15-40 mm)
  min_c_to_b_m: 0.027        # the shortest bud + 7 mm (22 mm for buds of 15-25 mm)
  harvestd:
    bud_stem_m: 0.033        # the short end of the stems: shortest + a tenth of the range
                             #   (18 mm for 15-40 mm)
    link_max_m: 0.045        # a piece of the cloud joined up to 0.030 x the longest stem / 40 mm
    link_foot_max_m: 0.060   #   and, wholly below the rest (the stem foot), 0.040 x it / 40 mm
    bud_max_tilt_deg: 55     # the stems' largest lean from vertical + 20 deg (35 + 20)
