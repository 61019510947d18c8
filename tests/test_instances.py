"""Instances: mask IoU of box-cropped masks, and the mask NMS that keeps one instance
of an object the detector's per-class box NMS let through twice (the yolo segmenter's
masks and the box-prompted ones')."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import YoloSegmenterConfig
from pipeline.instances import Instance, mask_iou, suppress_duplicates


def square(x0: int, y0: int, size: int = 10, score: float = 0.9, cls: str = "tea_Y") -> Instance:
    return Instance(cls, score, (x0, y0, x0 + size, y0 + size), np.ones((size, size), bool))


def test_mask_iou_of_box_cropped_masks_is_that_of_their_full_frame_masks():
    a, b = square(0, 0), square(5, 0)  # 50 px shared of 150
    assert mask_iou(a, b) == pytest.approx(50 / 150)
    assert mask_iou(b, a) == pytest.approx(50 / 150)
    # a mask that does not fill its box: the box overlap alone does not count
    ring = np.ones((10, 10), bool)
    ring[2:8, 2:8] = False
    c = Instance("tea_I", 0.5, (0, 0, 10, 10), ring)
    fa, fc = a.full_mask(20, 30), c.full_mask(20, 30)
    assert mask_iou(a, c) == pytest.approx((fa & fc).sum() / (fa | fc).sum()) == pytest.approx(64 / 100)
    assert mask_iou(a, square(10, 0)) == 0.0  # boxes that only touch
    assert mask_iou(a, a) == 1.0


def test_duplicates_across_classes_go_the_best_scored_stays_and_neighbours_are_kept():
    best = square(0, 0, score=0.8, cls="tea_I")
    dup = square(1, 0, score=0.6, cls="tea_Y")  # IoU 90 / 110 = 0.82
    same_class = square(0, 1, score=0.7, cls="tea_I")  # 0.82 with best
    neighbour = square(7, 0, score=0.95)  # IoU 30 / 170 with best: another shoot beside it
    kept, dropped = suppress_duplicates([dup, neighbour, best, same_class], 0.5)
    assert kept == [neighbour, best] and dropped == 2  # best score first
    # the threshold is on IoU: at 0.9 the 0.82 pairs both stay
    kept, dropped = suppress_duplicates([dup, neighbour, best, same_class], 0.9)
    assert len(kept) == 4 and dropped == 0
    assert suppress_duplicates([], 0.5) == ([], 0)


def check_one_mask_per_object(raw, nms, run) -> None:
    """``run(nms)`` (the mask NMS on) against ``run(raw)`` (off): duplicates there, none
    left, the count (cumulative, as the status counter reads it), and each mask dropped
    for a better-scored kept one that it overlaps; kept masks are the raw ones unchanged."""
    found_raw, found = run(raw), run(nms)
    over = [(a, b) for k, a in enumerate(found_raw) for b in found_raw[:k] if mask_iou(a, b) > 0.5]
    assert over, "the frame has no duplicate masks to suppress"
    assert all(mask_iou(a, b) <= 0.5 for k, a in enumerate(found) for b in found[:k])
    assert nms.duplicates_dropped == len(found_raw) - len(found) > 0
    run(nms)  # the same frame again: the count goes on from where it was
    assert nms.duplicates_dropped == 2 * (len(found_raw) - len(found))
    raw_by = {(i.box, i.score): i for i in found_raw}
    for inst in found:
        assert np.array_equal(raw_by[(inst.box, inst.score)].mask, inst.mask)
    kept = {(i.box, i.score) for i in found}
    for inst in found_raw:
        if (inst.box, inst.score) not in kept:
            assert any(mask_iou(inst, k) > 0.5 and k.score >= inst.score for k in found)


def test_the_bundled_model_s_masks_of_one_shoot_twice_come_out_once(sim_tea_frame):
    # the bundled model on a simulated tea row: its per-class box NMS lets one shoot out
    # under two classes or two boxes; with mask_nms_iou none is left above it
    from pipeline.segment import YoloSegmenter

    color, _ = sim_tea_frame
    raw = YoloSegmenter(YoloSegmenterConfig(mask_nms_iou=None), "tea")
    nms = YoloSegmenter(YoloSegmenterConfig(), "tea")
    assert nms.config.mask_nms_iou == 0.5  # on by default
    check_one_mask_per_object(raw, nms, lambda seg: seg.segment(color))


def test_grabcut_s_masks_of_one_shoot_twice_come_out_once(sim_tea_frame):
    # the box-prompted segmenters take the same detector's boxes, and GrabCut gives each
    # of a shoot's two boxes (two classes) nearly the same mask; mask_nms_iou keeps one
    from pipeline.config import GrabCutSegmenterConfig
    from pipeline.segment import BoxPromptSegmenter

    color, depth = sim_tea_frame
    unrefined = {"trim_behind_px": 0, "grow": {"px": 0}}  # the NMS alone: masks as GrabCut made them
    raw = BoxPromptSegmenter(GrabCutSegmenterConfig(mask_nms_iou=None, **unrefined), "tea")
    nms = BoxPromptSegmenter(GrabCutSegmenterConfig(**unrefined), "tea")
    assert GrabCutSegmenterConfig().mask_nms_iou == 0.5
    check_one_mask_per_object(raw, nms, lambda seg: seg.segment(color, depth))


def test_box_prompted_masks_are_refined_as_a_model_s(sim_tea_frame):
    # GrabCut's masks go through the yolo segmenter's NMS, depth trim and growth into
    # shoot-coloured pixels (pipeline.segment.refine_masks), with the same defaults
    from pydantic import ValidationError

    from pipeline.config import GrabCutSegmenterConfig, MaskRefineConfig, PipelineConfig
    from pipeline.segment import BoxPromptSegmenter, refine_masks

    color, depth = sim_tea_frame
    # every model-based segmenter's section takes the refinement's keys, and only those
    keys = {"mask_nms_iou": None, "trim_behind_px": 0, "grow": {"px": 0}}
    for head in ({"type": "yolo"}, {"type": "grabcut"}, {"type": "sam", "encoder": "e", "decoder": "d"}):
        seg = PipelineConfig.model_validate({"segmenter": {**head, **keys}}).segmenter
        assert isinstance(seg, MaskRefineConfig) and seg.trim_behind_px == 0 and seg.grow.px == 0
        with pytest.raises(ValidationError, match=r"\.trim_behind\n"):
            PipelineConfig.model_validate({"segmenter": {**head, "trim_behind": 0}})
    bare = BoxPromptSegmenter(
        GrabCutSegmenterConfig(mask_nms_iou=None, trim_behind_px=0, grow={"px": 0}), "tea"
    ).segment(color, depth)
    refined = BoxPromptSegmenter(GrabCutSegmenterConfig(), "tea").segment(color, depth)
    expected, _ = refine_masks(bare, color, depth, GrabCutSegmenterConfig())
    assert [(i.box, i.score) for i in refined] == [(i.box, i.score) for i in expected]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(refined, expected, strict=True))
    # and the refinement did something: masks trimmed or grown
    by = {i.score: i for i in bare}
    changed = sum(
        not np.array_equal(i.full_mask(*depth.shape), by[i.score].full_mask(*depth.shape)) for i in refined
    )
    assert changed >= 3
    # without depth there is nothing to trim or grow by: only the NMS
    flat, _ = refine_masks(bare, color, None, GrabCutSegmenterConfig())
    assert all(np.array_equal(i.mask, by[i.score].mask) for i in flat)


@pytest.fixture(scope="module")
def sim_tea_frame():
    """One view of a simulated tea row (eval tea's scene 31): colour and depth."""
    from service.eval_tea import Benchmark, camera_config
    from sim_drivers.camera import SimCamera

    frame = SimCamera(**camera_config(Benchmark(), 31)).frame_at(0)
    return frame.color, frame.depth_m()
