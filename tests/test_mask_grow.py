"""A model's mask grown into the shoot-coloured pixels round it: the thin stem the
coarse mask missed joins, within the steps allowed and through allowed pixels only;
another mask's pixels, other classes and ``px: 0`` are left alone; on a simulated frame
with the bundled model the shoots' masks hold more of their stems."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import ColorSegmenterConfig, MaskGrowConfig, YoloSegmenterConfig
from pipeline.instances import Instance
from pipeline.isolate import grow_into


def bud_without_its_stem():
    """A 40 x 30 frame: a bud mask (rows 0-19, columns 10-19) and below it a 2 px stem
    (columns 14-15, rows 20-39) that is shoot-coloured but not in the mask; a lone
    shoot-coloured blob (rows 30-34, columns 25-28) touches nothing."""
    allowed = np.zeros((40, 30), bool)
    allowed[20:, 14:16] = True
    allowed[30:35, 25:29] = True
    mask = np.zeros((20, 10), bool)
    mask[:, :] = True
    return allowed, Instance("tea_Y", 0.8, (10, 0, 20, 20), mask)


def test_the_stem_joins_as_far_as_the_steps_reach_and_no_further():
    allowed, bud = bud_without_its_stem()
    (out,) = grow_into([bud], allowed, 3)
    assert out.class_name == "tea_Y" and out.score == 0.8
    full = out.full_mask(40, 30)
    assert full[:20, 10:20].all()  # the mask as it was
    assert full[20:23, 14:16].all() and not full[23:, 14:16].any()  # three rows of stem
    assert not full[30:35, 25:29].any()  # allowed but not reached through allowed pixels
    assert full.sum() == bud.area + 3 * 2  # nothing outside the allowed pixels
    assert out.box == (10, 0, 20, 23)
    # more steps follow the stem further; the whole stem at 20
    assert grow_into([bud], allowed, 8)[0].full_mask(40, 30)[20:28, 14:16].all()
    assert grow_into([bud], allowed, 20)[0].full_mask(40, 30)[20:, 14:16].all()


def test_another_masks_pixels_other_classes_and_no_steps_are_left_alone():
    allowed, bud = bud_without_its_stem()
    # another shoot's mask holds rows 21-25 of the stem: the bud takes row 20 only
    other = Instance("tea_I", 0.6, (12, 21, 18, 26), np.ones((5, 6), bool))
    grown, kept = grow_into([bud, other], allowed, 5)
    assert grown.full_mask(40, 30)[20, 14:16].all() and not grown.full_mask(40, 30)[21:, :].any()
    # the other mask grows too, down the stem below it (rows 26-30) and up to the free
    # row 20 the bud also took (both reach it: the claims are the masks as they came in),
    # never into the bud
    k = kept.full_mask(40, 30)
    assert k[26:31, 14:16].all() and k[20, 14:16].all() and not k[:20].any()
    flower = Instance("flower_rose", 0.9, bud.box, bud.mask)
    assert grow_into([flower], allowed, 5, {"tea_Y"})[0] is flower
    assert grow_into([bud], allowed, 0)[0] is bud
    assert grow_into([bud], np.zeros_like(allowed), 5)[0] is bud  # nothing allowed: unchanged


def test_a_stem_in_front_of_the_canopy_joins_step_by_step_not_the_canopy_beside_it():
    """A 2 px stem 30 mm in front of the canopy: the pixel rule (``edges: pixel``: no
    pixel next to a jump, as ``depth_edges`` marks them, on one side of each) lets in
    one of its columns and the canopy beside it; the step rule (``edges: step``)
    follows the whole stem down, depth-continuous from the bud, and never steps onto
    the canopy, though that is shoot-coloured too."""
    from pipeline.segment import depth_edges

    allowed, bud = bud_without_its_stem()
    allowed[20:, 10:20] = True  # shoot-coloured canopy beside the stem as well
    depth = np.full((40, 30), 0.28, np.float32)  # the canopy
    depth[:20, 10:20] = 0.25  # the bud
    depth[20:, 14:16] = 0.25 + 0.0004 * np.arange(20, dtype=np.float32)[:, None]  # the stem, leaning back
    depth[37, 14] = np.nan  # a hole in the stem: no depth, no step
    jump = 0.006
    (pixel,) = grow_into([bud], allowed & ~depth_edges(depth, jump), 3)
    new = pixel.full_mask(40, 30) & ~bud.full_mask(40, 30)
    assert not new[20:23, 15].any() and (new & (depth > 0.27)).sum() > 6  # half the stem, and canopy
    (step,) = grow_into([bud], allowed, 3, depth_m=depth, jump_m=jump)
    full = step.full_mask(40, 30)
    expected = bud.full_mask(40, 30)
    expected[20:23, 14:16] = True  # three rows of stem, and not the canopy beside it
    assert np.array_equal(full, expected)
    (far,) = grow_into([bud], allowed, 30, depth_m=depth, jump_m=jump)
    full = far.full_mask(40, 30)
    assert full[20:37, 14:16].all() and full[37:, 15].all()  # round the hole in column 14
    assert not full[37, 14] and full.sum() == bud.area + 20 * 2 - 1
    # a step larger than the jump stops it: the stem 10 mm further back below row 25
    depth[26:, 14:16] += 0.010
    (cut,) = grow_into([bud], allowed, 30, depth_m=depth, jump_m=jump)
    assert cut.full_mask(40, 30)[20:26, 14:16].all() and not cut.full_mask(40, 30)[26:].any()
    with pytest.raises(ValueError, match="jump_m"):
        grow_into([bud], allowed, 3, depth_m=depth)


def test_a_box_at_the_frame_edge_grows_inside_the_frame():
    allowed = np.ones((10, 10), bool)
    inst = Instance("tea_V", 0.5, (0, 0, 2, 2), np.ones((2, 2), bool))
    (out,) = grow_into([inst], allowed, 3)
    assert out.box == (0, 0, 5, 5) and out.mask.all()


def test_the_grow_config():
    g = YoloSegmenterConfig().grow
    assert g.px == 3 and "tea_Y" in g.classes and "flower_rose" not in g.classes
    # the colour window is the colour segmenter's weak one (its hysteresis's, which
    # takes in stems), each step within 4 mm of depth
    c = ColorSegmenterConfig()
    assert (g.hue, g.min_saturation, g.min_value) == (c.hue, c.weak_min_saturation, c.weak_min_value)
    assert g.edges == "step" and g.depth_edge_m == 0.004
    with pytest.raises(ValueError):
        MaskGrowConfig(edges="edge")
    with pytest.raises(ValueError):
        MaskGrowConfig(px=-1)
    with pytest.raises(ValueError):
        YoloSegmenterConfig(grow={"px": 3, "nope": 1})


def test_the_bundled_models_masks_hold_more_of_their_stems_grown():
    from pipeline.segment import YoloSegmenter
    from service.eval_tea import Benchmark, camera_config, match_instances
    from sim_drivers.camera import SimCamera
    from sim_drivers.scene import Part

    grown_seg = YoloSegmenter(YoloSegmenterConfig())
    plain_seg = YoloSegmenter(YoloSegmenterConfig(grow={"px": 0}))
    # the rule before 25 December: no pixel next to a jump, the strong colour window
    old = {"edges": "pixel", "min_saturation": 50, "min_value": 80, "depth_edge_m": 0.006}
    pixel_seg = YoloSegmenter(YoloSegmenterConfig(grow=old))
    stem_in = {"plain": 0, "grown": 0, "pixel rule": 0}
    gained = {"own": 0, "other shoot": 0, "not a shoot": 0}
    n_stem = 0
    for seed in (31, 32):  # scenes the pose risk was not fitted on
        cam = SimCamera(**camera_config(Benchmark(seed=seed, scenes=1, views=1, masks="model"), seed))
        frame, truth = cam.frame_at(0), cam.ground_truth(0)
        depth = frame.depth_m()
        H, W = depth.shape
        plain = plain_seg.segment(frame.color, depth)
        grown = grown_seg.segment(frame.color, depth)
        by_pixel = pixel_seg.segment(frame.color, depth)
        # no mask grows further than the 3 steps past its box (the grown box is the
        # grown mask's own, which may be tighter than the model's)
        for p, g in zip(plain, grown, strict=True):
            a0, b0, a1, b1 = p.box
            c0, d0, c1, d1 = g.box
            assert c0 >= a0 - 3 and d0 >= b0 - 3 and c1 <= a1 + 3 and d1 <= b1 + 3
        assert sum(g.area > p.area for p, g in zip(plain, grown, strict=True)) > len(plain) // 2
        for p, g, q, k in zip(plain, grown, by_pixel, match_instances(plain, truth), strict=True):
            pm, gm = p.full_mask(H, W), g.full_mask(H, W)
            assert (gm >= pm).all()  # growth only adds
            if k is None:
                continue
            stem = (truth.instance_ids == k) & (truth.part_ids == Part.STEM)
            n_stem += int(stem.sum())
            stem_in["plain"] += int((pm & stem).sum())
            stem_in["grown"] += int((gm & stem).sum())
            stem_in["pixel rule"] += int((q.full_mask(H, W) & stem).sum())
            new = gm & ~pm
            gained["own"] += int((new & (truth.instance_ids == k)).sum())
            gained["other shoot"] += int((new & (truth.instance_ids > 0) & (truth.instance_ids != k)).sum())
            gained["not a shoot"] += int((new & (truth.instance_ids == 0)).sum())
    assert n_stem > 500
    assert stem_in["grown"] >= 1.1 * stem_in["plain"], (stem_in, n_stem)
    # step by step along depth the masks follow their stems further than the pixel rule
    # let them (1,825 against 1,413 of 2,259 on 25 December), and what they gain is
    # nearly all their own shoot's (1,531 of 1,605)
    assert stem_in["grown"] >= 1.2 * stem_in["pixel rule"], stem_in
    assert gained["own"] >= 0.9 * sum(gained.values()), gained
