"""Picks carried out on the simulated tea row: ``SimCamera.cut`` takes the shoot whose
stem passes the cutter, ``sim_drivers.harvest`` grades each pick against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from sim_drivers.camera import SimCamera
from sim_drivers.harvest import Harvest, distance_to_stem, picking_point

SEED = 32


def _seen_shoot(cam: SimCamera):
    """The shoot with the most visible pixels in frame 0, and that frame's truth."""
    truth = cam.ground_truth(0)
    best = max(truth.targets, key=lambda t: t.n_visible_px)
    return next(g for g in cam.scene.targets if g.instance_id == best.instance_id), truth


def test_a_cut_shoot_is_gone_from_the_frames_and_the_truth_and_nothing_else_moves():
    cam = SimCamera(seed=SEED, realtime=False)
    g, before = _seen_shoot(cam)
    n = len(cam.scene.targets)
    depth0 = cam.frame_at(0).depth
    # 2 cm from every stem: nothing is cut, nothing changes
    far = np.array([0.0, 0.0, 0.5])
    assert cam.cut(far) is None and cam.cuts == []
    np.testing.assert_array_equal(cam.frame_at(0).depth, depth0)

    stem = np.asarray(g.stem_axis)
    at = stem[len(stem) // 2] + np.array([0.004, 0.0, 0.0])  # 4 mm beside the stem's middle
    assert cam.cut(at) == g.instance_id and cam.cuts == [g.instance_id]
    after = cam.ground_truth(0)
    assert len(cam.scene.targets) == n - 1 == len(after.targets)
    assert g.instance_id not in {t.instance_id for t in after.targets}
    was = before.instance_ids == g.instance_id
    assert was.sum() > 100 and not np.any(after.instance_ids == g.instance_id)
    # the other shoots' pixels: the same, or more where the cut one hid them
    for t in before.targets:
        if t.instance_id != g.instance_id:
            mine = before.instance_ids == t.instance_id
            assert np.all(after.instance_ids[mine] == t.instance_id)
    assert not np.array_equal(cam.frame_at(0).depth, depth0)
    assert cam.cut(at) is None  # that stem is gone


@pytest.mark.parametrize("point, radius", [((np.nan, 0.0, 0.0), 0.01), ((0.0, 0.45, 0.0), 0.0)])
def test_cut_wants_a_finite_point_and_a_radius(point, radius):
    with pytest.raises(ValueError, match="finite"):
        SimCamera(seed=SEED, realtime=False).cut(point, radius)


def test_only_a_profile_with_stems_is_cut():
    cam = SimCamera(profile="corn", seed=SEED, realtime=False)
    with pytest.raises(ValueError, match="no stems"):
        cam.cut((0.0, 0.45, 0.0))
    # a Harvest of corn grades grasps and cuts nothing (the test below)
    h = Harvest(cam, 0.005, cut=True)
    assert h.cut is False
    h.close()


def test_a_flower_plucked_at_its_plucking_point_loses_its_head_and_keeps_its_stem():
    from sim_drivers.flower import Part

    cam = SimCamera(profile="flower", seed=SEED, realtime=False)
    g, before = _seen_shoot(cam)
    pp = np.asarray(g.points.plucking_point)
    assert distance_to_stem(g.stem_axis, pp) == pytest.approx(0.0, abs=1e-9)  # on its stem
    stem_px = (before.part_ids == Part.STEM).sum()
    h = Harvest(cam, 0.005)
    h.pick(pp)
    h.pick(pp + 0.03 * np.asarray(g.points.axis))  # 30 mm further down the same stem: gone
    h.close()
    first, second = h.picks
    assert first.nearest == g.instance_id and first.off_mm == pytest.approx(0.0, abs=1e-9)
    assert first.cut == g.instance_id and second.nearest != g.instance_id
    assert second.cut is None  # the plucked flower's stem is no target now: nothing more to cut
    after = cam.ground_truth(0)
    assert not np.any(after.instance_ids == g.instance_id)  # the head is gone ...
    assert (after.part_ids == Part.STEM).sum() >= 0.9 * stem_px  # ... the stems stay
    s = h.summary()
    assert s["kind"] == "flower" and s["picks"] == 2 and s["cut"] == 1 and s["missed"] == 1


def test_the_picking_point_walks_up_the_stem():
    axis = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.002], [0.0, 0.003, 0.002]])
    np.testing.assert_allclose(picking_point(axis, 0.001), [0.0, 0.0, 0.001])
    np.testing.assert_allclose(picking_point(axis, 0.0035), [0.0, 0.0015, 0.002])
    np.testing.assert_allclose(picking_point(axis, 0.01), axis[-1])  # past the top: the top
    np.testing.assert_allclose(picking_point(axis[:1], 0.004), axis[0])


def test_the_distance_to_a_stem_is_to_its_nearest_segment():
    axis = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.002], [0.0, 0.003, 0.002]])
    assert distance_to_stem(axis, [0.004, 0.0, 0.001]) == pytest.approx(0.004)  # beside the first
    assert distance_to_stem(axis, [0.0, 0.0015, 0.006]) == pytest.approx(0.004)  # above the second
    assert distance_to_stem(axis, [0.0, 0.0, -0.003]) == pytest.approx(0.003)  # below C: to C
    assert distance_to_stem(axis, [0.0, 0.007, 0.002]) == pytest.approx(0.004)  # past the top
    assert distance_to_stem(axis[:1], [0.0, 0.0, 0.005]) == pytest.approx(0.005)  # one point


def test_a_harvest_grades_each_pick_then_cuts_and_a_second_pick_there_cuts_nothing():
    cam = SimCamera(seed=SEED, realtime=False)
    g, _ = _seen_shoot(cam)
    at = picking_point(g.stem_axis, 0.005)
    h = Harvest(cam, 0.005)
    h.pick(at)
    h.pick(at + np.array([0.0, 0.0, 0.002]))
    h.close()
    first, second = h.picks
    assert first.nearest == g.instance_id and first.off_mm == pytest.approx(0.0, abs=1e-9)
    assert first.cut == g.instance_id
    assert second.nearest != g.instance_id and second.off_mm > 2.0  # the next shoot's
    assert second.cut is None
    s = h.summary()
    assert s["picks"] == 2 and s["shoots"] == 2 and s["cut"] == 1 and s["missed"] == 1
    assert s["off_mm"]["median"] == pytest.approx(second.off_mm / 2)
    # a base elsewhere in the scene: picks come in the base frame
    cam2 = SimCamera(seed=SEED, realtime=False)
    keep = Harvest(cam2, 0.005, cut=False)
    keep.T_world_base = np.eye(4)
    keep.T_world_base[:3, 3] = (0.0, 0.1, 0.0)
    keep.pick(at - np.array([0.0, 0.1, 0.0]))
    keep.close()
    (p,) = keep.picks
    assert p.nearest == g.instance_id and p.off_mm < 1e-9 and p.cut is None and cam2.cuts == []
    assert keep.summary()["cut"] is None


def test_a_corn_grasp_is_graded_against_the_nearest_leaf_surface_and_takes_nothing():
    cam = SimCamera(profile="corn", seed=SEED, realtime=False)
    leaves = [g for g in cam.scene.targets if len(g.segments) >= 2]
    leaf = leaves[0]
    seg = leaf.segments[1]
    h = Harvest(cam, 0.005)
    assert h.kind == "leaf" and h.cut is False  # a grasp cuts no leaf
    h.pick(seg.grasp_world)  # on the segment's surface
    h.pick(seg.grasp_world + 0.004 * seg.normal_world)  # 4 mm off it, along its normal
    h.pick(np.array([0.0, -5.0, 0.5]))  # far from every leaf
    h.close()
    on, off4, far = h.picks
    assert (on.nearest, on.segment) == (leaf.instance_id, 1) and on.off_mm < 0.5
    assert off4.nearest == leaf.instance_id and 3.5 < off4.off_mm < 4.5
    assert far.off_mm > 1000.0 and far.cut is None
    s = h.summary()
    assert (s["picks"], s["on_leaf"], s["on_segment"], s["cut"], s["missed"]) == (3, 2, 2, None, None)
    assert s["kind"] == "leaf" and cam.cuts == []


def test_the_demo_report_names_leaves_and_their_surfaces():
    from service.cli import _harvest_lines

    h = {"picks": 8, "shoots": 5, "off_mm": {"median": 0.8, "max": 6.4}, "cut": None, "missed": None}
    lines = _harvest_lines({**h, "cut_radius_mm": 10.0, "kind": "leaf", "on_leaf": 8, "on_segment": 6})
    assert lines == [
        "  grasps:   8 executed on 5 leaf(s); the gripper's approach point was 0.8 mm (median), 6.4 mm "
        "(max) from the nearest leaf's surface (simulator truth)",
        "  on leaf:  8 within 10 mm of a leaf's surface, 6 of them on a segment of one rolling angle "
        "(not a twist)",
    ]
