"""GrabCut box-prompt fallback: a synthetic flower on a textured bench, and simulated
flowers against the simulator's ground truth (boxes from the ground-truth masks)."""

from __future__ import annotations

import numpy as np

from pipeline.grabcut import GrabCutSegmenter, grabcut_box


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_a_disc_in_front_of_a_textured_background_is_cut_out_with_depth_and_without():
    rng = np.random.default_rng(0)
    H, W = 120, 160
    yy, xx = np.mgrid[:H, :W]
    disc = (xx - 80) ** 2 + (yy - 60) ** 2 < 30**2
    color = rng.integers(20, 110, (H, W, 3)).astype(np.uint8)  # dark green-brown clutter
    color[..., 1] = np.clip(color[..., 1].astype(int) + 40, 0, 255)
    color[disc] = (230, 160, 30) + rng.integers(-15, 15, (disc.sum(), 3))
    depth = np.where(disc, 0.25, 0.32).astype(np.float32)
    depth[rng.random((H, W)) < 0.05] = np.nan  # holes
    box = (47.0, 27.0, 113.0, 93.0)
    for d in (depth, None):
        (x0, y0, x1, y1), m = grabcut_box(color, d, box)
        full = np.zeros((H, W), bool)
        full[y0:y1, x0:x1] = m
        assert iou(full, disc) > 0.9


def test_a_thin_shoot_across_its_box_is_cut_out_at_its_own_depth_not_the_canopy_s():
    # a bar 6 px wide from corner to corner of its box fills about a third of the box's
    # central part: the median depth there is the canopy's, the lower quartile the bar's
    from pipeline.grabcut import GrabCutParams

    rng = np.random.default_rng(1)
    H, W = 120, 160
    yy, xx = np.mgrid[:H, :W]
    bar = (np.abs((xx - 50) - (yy - 30)) <= 4) & (xx >= 50) & (xx < 110) & (yy >= 30) & (yy < 90)
    color = rng.integers(40, 120, (H, W, 3)).astype(np.uint8)
    color[..., 1] = np.clip(color[..., 1].astype(int) + 50, 0, 255)  # canopy: greens
    color[bar] = (150, 200, 90) + rng.integers(-20, 20, (bar.sum(), 3))  # a paler green
    depth = np.where(bar, 0.30, 0.34).astype(np.float32) + rng.normal(0, 0.001, (H, W)).astype(np.float32)
    box = (48.0, 28.0, 112.0, 92.0)
    got = {}
    for q in (0.5, 0.25):
        (x0, y0, x1, y1), m = grabcut_box(color, depth, box, GrabCutParams(depth_quantile=q))
        full = np.zeros((H, W), bool)
        full[y0:y1, x0:x1] = m
        got[q] = iou(full, bar)
    assert GrabCutParams().depth_quantile == 0.25
    assert got[0.25] > 0.8 and got[0.5] < 0.5, got


def test_instances_are_cropped_to_their_own_mask_and_empty_ones_dropped():
    color = np.zeros((60, 60, 3), np.uint8)
    color[20:40, 20:40] = 255
    seg = GrabCutSegmenter()
    inst = seg.segment_boxes(
        color, None, np.array([[15.0, 15, 45, 45], [1, 1, 2, 2]]), ["a", "b"], np.ones(2)
    )
    assert [i.class_name for i in inst] == ["a"]
    x0, y0, x1, y1 = inst[0].box
    assert abs(x0 - 20) <= 1 and abs(x1 - 40) <= 1 and abs(y0 - 20) <= 1 and abs(y1 - 40) <= 1


def test_a_box_s_mask_does_not_depend_on_what_ran_before():
    # GrabCut's colour models start from k-means on OpenCV's random generator; unseeded,
    # a box's mask on a simulated tea row changed from one call to the next (5 of 19)
    import cv2

    from pipeline.config import GrabCutSegmenterConfig
    from pipeline.segment import BoxPromptSegmenter
    from service.eval_tea import Benchmark, camera_config
    from sim_drivers.camera import SimCamera

    frame = SimCamera(**camera_config(Benchmark(), 31)).frame_at(0)
    seg = BoxPromptSegmenter(GrabCutSegmenterConfig(mask_nms_iou=None), "tea")
    first = seg.segment(frame.color, frame.depth_m())
    cv2.randu(np.zeros((100, 100), np.float32), 0, 1)  # moves OpenCV's generator on
    again = seg.segment(frame.color, frame.depth_m())
    assert len(first) == len(again) > 10
    for a, b in zip(first, again, strict=True):
        assert a.box == b.box and np.array_equal(a.mask, b.mask)


def test_simulated_flowers_are_segmented_with_mean_iou_above_0_8():
    from sim_drivers.camera import SimCamera

    ious = []
    for seed in (0, 1):
        cam = SimCamera(name="grabcut-test", profile="flower", seed=seed, realtime=False)
        frame, truth = cam.frame_at(0), cam.ground_truth(0)
        depth = frame.depth_m()
        for t in truth.labelled():
            mask = truth.instance_ids == t.instance_id
            if mask.sum() < 150:
                continue
            vs, us = np.nonzero(mask)
            box = (us.min() - 2.0, vs.min() - 2.0, us.max() + 3.0, vs.max() + 3.0)  # a detector's box
            (x0, y0, x1, y1), m = grabcut_box(frame.color, depth, box)
            full = np.zeros(mask.shape, bool)
            full[y0:y1, x0:x1] = m
            ious.append(iou(full, mask))
    print(f"grabcut on {len(ious)} simulated flowers: mean IoU {np.mean(ious):.3f}, min {np.min(ious):.3f}")
    assert len(ious) >= 5
    assert np.mean(ious) >= 0.8
