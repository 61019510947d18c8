"""``pipeline.plan``: where one more view of a shoot goes, and which shoots want it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.plan import look_again_pose, wants_look_again

C = np.array([0.02, 0.45, 0.01])


def arc_eyes(azimuths_deg, elevation_deg=70.0, radius=0.32, target=C):
    el = math.radians(elevation_deg)
    return np.array(
        [
            target + radius * np.array([math.cos(el) * math.cos(a), math.cos(el) * math.sin(a), math.sin(el)])
            for a in np.radians(azimuths_deg)
        ]
    )


def assert_rigid_looking_at(T, target):
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(T[3], (0, 0, 0, 1))
    view = target - T[:3, 3]
    assert np.allclose(R[:, 2], view / np.linalg.norm(view), atol=1e-12)  # optical z at the target


def test_the_view_goes_opposite_the_views_at_their_distance_and_the_asked_elevation():
    eyes = arc_eyes([-130.0, -90.0, -50.0])  # the benchmark's arc, on the row's -y side
    T = look_again_pose(C, eyes, elevation_deg=45.0)
    assert_rigid_looking_at(T, C)
    rel = T[:3, 3] - C
    assert np.isclose(np.linalg.norm(rel), 0.32)
    assert np.isclose(math.degrees(math.asin(rel[2] / np.linalg.norm(rel))), 45.0)
    assert np.isclose(math.degrees(math.atan2(rel[1], rel[0])), 90.0)  # the +y side
    assert abs(T[2, 0]) < 1e-12  # image right is horizontal
    # an uneven set of views: opposite their resultant, not their middle one
    T2 = look_again_pose(C, arc_eyes([0.0, 90.0]), elevation_deg=30.0, radius_m=0.2)
    rel2 = T2[:3, 3] - C
    assert np.isclose(np.linalg.norm(rel2), 0.2)
    assert np.isclose(math.degrees(math.atan2(rel2[1], rel2[0])), -135.0)
    assert np.isclose(math.degrees(math.asin(rel2[2] / 0.2)), 30.0)


def test_views_that_cancel_or_stand_straight_above_still_give_a_view_at_the_target():
    for eyes in (arc_eyes([0.0, 180.0]), np.array([C + [0.0, 0.0, 0.3]])):
        T = look_again_pose(C, eyes, elevation_deg=45.0)
        assert_rigid_looking_at(T, C)
        rel = T[:3, 3] - C
        assert np.isclose(math.degrees(math.asin(rel[2] / np.linalg.norm(rel))), 45.0)
    # straight down is allowed: eye above, optical z along -up
    T = look_again_pose(C, arc_eyes([-90.0]), elevation_deg=90.0)
    assert_rigid_looking_at(T, C)
    assert np.allclose(T[:3, 2], (0, 0, -1))
    # another up: a frame where gravity is along +y (up = -y)
    T = look_again_pose(C, np.array([C + [0.3, -0.1, 0.0]]), up=(0.0, -1.0, 0.0), elevation_deg=60.0)
    rel = T[:3, 3] - C
    assert_rigid_looking_at(T, C)
    assert np.isclose(-rel[1] / np.linalg.norm(rel), math.sin(math.radians(60.0)))
    assert rel[0] < 0  # opposite the eye's +x offset


def test_bad_inputs_are_refused_by_name():
    with pytest.raises(ValueError, match="no eyes"):
        look_again_pose(C, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="finite"):
        look_again_pose(C * np.nan, arc_eyes([0.0]))
    with pytest.raises(ValueError, match="elevation_deg"):
        look_again_pose(C, arc_eyes([0.0]), elevation_deg=0.0)
    with pytest.raises(ValueError, match="elevation_deg"):
        look_again_pose(C, arc_eyes([0.0]), elevation_deg=95.0)
    with pytest.raises(ValueError, match="distance"):
        look_again_pose(C, arc_eyes([0.0]), radius_m=0.0)
    with pytest.raises(ValueError, match="up"):
        look_again_pose(C, arc_eyes([0.0]), up=(0.0, 0.0, 0.0))


def test_shoots_whose_stem_was_continued_hidden_or_is_not_trusted_want_a_look():
    seen = {"stem_length_m": 0.025, "stem_hidden": False}
    assert not wants_look_again(seen, True)
    assert wants_look_again(seen, False)  # quality.stem_seen false
    assert wants_look_again({**seen, "stem_continued_m": 0.006}, True)
    assert wants_look_again({**seen, "stem_hidden": True}, True)
