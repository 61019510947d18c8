# A simulated tea crop for `harvestd eval tea --scene` (docs/tea-pose.md, "Set harvestd
# for your crop"): small shoots, seen from the usual 0.30 m (the `far` scenario's are
# smaller still and seen from 0.40 m). Keys: sim_drivers.tea.TeaSceneParams.
stem_length_mm: [10, 25]
stem_diameter_mm: [1.5, 2.2]
bud_length_mm: [10, 16]
bud_diameter_mm: [3.0, 4.5]
leaf_length_mm: [18, 30]
leaf_width_mm: [9, 15]
