# A simulated tea crop for `harvestd eval tea --scene` (docs/tea-pose.md, "Set harvestd
# for your crop"): stems leaning up to 55 deg from vertical (the profile's: 35).
max_growth_tilt_deg: 55
