# A simulated tea crop for `harvestd eval tea --scene` (docs/tea-pose.md, "Set harvestd
# for your crop"): a long-stemmed cultivar. Keys: sim_drivers.tea.TeaSceneParams.
stem_length_mm: [30, 60]
bud_length_mm: [20, 30]
leaf_length_mm: [35, 55]
