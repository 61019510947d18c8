"""Specification of service.planning: frames, planned poses, workspace checks and
the choice of target. Pure math, no bus, no arm."""

from __future__ import annotations

import math

import numpy as np
import pytest
from helpers_messages import look_down, target, targets_message
from scipy.spatial.transform import Rotation

from drivers.types import Pose
from service import planning
from service.planning import Box, PlanningError

BOX = Box(np.array([-0.40, 0.15, -0.10]), np.array([0.40, 0.75, 0.45]))
HOME = np.array([0.0, 0.45, 0.35])


def _T(position, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    return Pose(np.array(position, float), Rotation.from_rotvec(rotvec).as_matrix()).matrix


# -- which transform puts the message's frame in base ----------------------------------


def test_message_transform_wins_over_config():
    T_msg = look_down((0.1, 0.4, 0.4))
    msg = targets_message(T_base_frame=T_msg)
    T, source = planning.frame_in_base(msg, T_base_camera=_T((9, 9, 9)), T_tool_camera=np.eye(4))
    assert source == planning.SOURCE_MESSAGE
    np.testing.assert_allclose(T, T_msg)


def test_fixed_camera_uses_config_T_base_camera_when_the_message_has_none():
    T_cfg = look_down((0.0, 0.5, 0.4))
    T, source = planning.frame_in_base(targets_message(), T_base_camera=T_cfg)
    assert source == planning.SOURCE_FIXED_CAMERA
    np.testing.assert_allclose(T, T_cfg)


def test_eye_in_hand_composes_tool_pose_at_capture_with_hand_eye():
    T_base_tool = Pose.from_ur([0.1, 0.4, 0.3, math.pi, 0.0, 0.0])
    T_tool_camera = _T((0.0, 0.05, 0.02), (0.0, 0.0, math.pi / 2))
    T, source = planning.frame_in_base(
        targets_message(), T_tool_camera=T_tool_camera, T_base_tool_at_capture=T_base_tool
    )
    assert source == planning.SOURCE_EYE_IN_HAND
    np.testing.assert_allclose(T, T_base_tool.matrix @ T_tool_camera)


def test_eye_in_hand_without_a_pose_at_capture_is_no_transform():
    with pytest.raises(PlanningError) as e:
        planning.frame_in_base(targets_message(), T_tool_camera=np.eye(4))
    assert e.value.reason == planning.NO_TRANSFORM


def test_no_transform_anywhere_is_rejected():
    with pytest.raises(PlanningError) as e:
        planning.frame_in_base(targets_message())
    assert e.value.reason == planning.NO_TRANSFORM


def test_targets_already_in_base_need_no_transform():
    T, source = planning.frame_in_base(targets_message(frame_id="base"))
    assert source == planning.SOURCE_BASE
    np.testing.assert_allclose(T, np.eye(4))


@pytest.mark.parametrize(
    "values",
    [
        np.diag([2.0, 1.0, 1.0, 1.0]),  # scaled
        np.diag([1.0, 1.0, -1.0, 1.0]),  # reflection
        np.vstack([np.eye(4)[:3], [0.0, 0.0, 1.0, 1.0]]),  # projective last row
        np.full((4, 4), np.nan),
    ],
)
def test_a_non_rigid_message_transform_is_malformed(values):
    msg = targets_message()
    msg["T_base_frame"] = [float(v) for v in values.reshape(16)]
    with pytest.raises(PlanningError) as e:
        planning.frame_in_base(msg)
    assert e.value.reason == "malformed"


# -- planned poses ---------------------------------------------------------------------


def test_plan_backs_off_along_the_approach_with_the_tool_orientation_in_base():
    T = look_down((0.0, 0.45, 0.40))
    # Non-unit approach: only its direction matters.
    t = target(action_point=(0.02, -0.01, 0.25), approach=(0.0, 0.0, 2.0), axis=(1.0, 1.0, 0.0))
    plan = planning.plan_target(t, T, pre_approach_m=0.06, retreat_m=0.08)

    point = np.array([0.02, 0.46, 0.15])  # camera (0.02, -0.01, 0.25) looking down
    np.testing.assert_allclose(plan.pose("approach").position, point, atol=1e-12)
    np.testing.assert_allclose(plan.pose("pre_approach").position, point + [0, 0, 0.06], atol=1e-12)
    np.testing.assert_allclose(plan.pose("retreat").position, point + [0, 0, 0.08], atol=1e-12)
    assert [n for n, _ in plan.poses] == list(planning.POSE_NAMES)
    R_expected = T[:3, :3] @ Rotation.from_quat(t["tool_pose"]["quaternion_xyzw"]).as_matrix()
    for _, pose in plan.poses:
        np.testing.assert_allclose(pose.rotation, R_expected, atol=1e-12)
        # tool z along the approach, which points down into the plant
        np.testing.assert_allclose(pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-12)


@pytest.mark.parametrize(
    "field, value",
    [
        ("approach", [0.0, 0.0, 0.0]),
        ("approach", [math.nan, 0.0, 1.0]),
        ("action_point", [0.0, math.inf, 0.2]),
        ("quaternion", [0.0, 0.0, 0.0, 0.0]),
    ],
)
def test_broken_target_geometry_is_an_invalid_target(field, value):
    t = target()
    if field == "quaternion":
        t["tool_pose"]["quaternion_xyzw"] = value
    else:
        t[field] = value
    with pytest.raises(PlanningError) as e:
        planning.plan_target(t, look_down(), 0.06, 0.08)
    assert e.value.reason == planning.INVALID_TARGET


# -- workspace and limits --------------------------------------------------------------


def test_box_contains_its_faces_and_nothing_non_finite():
    assert BOX.contains([0.40, 0.75, 0.45])
    assert not BOX.contains([0.40, 0.75, 0.4501])
    assert not BOX.contains([math.nan, 0.4, 0.2])
    assert not BOX.contains([0.0, math.inf, 0.2])


def test_segment_is_inside_exactly_when_both_ends_are():
    assert BOX.contains_segment([-0.39, 0.16, -0.09], [0.39, 0.74, 0.44])  # the diagonal
    assert not BOX.contains_segment(HOME, [0.0, 0.45, 0.50])


def _plan_at(action_point_base, approach_base=(0.0, 0.0, -1.0), score=0.9, id=0):
    t = target(id=id, action_point=action_point_base, approach=approach_base, score=score)
    return planning.plan_target(t, np.eye(4), 0.06, 0.08)


def test_check_plan_accepts_a_plan_fully_inside():
    assert planning.check_plan(_plan_at([0.0, 0.45, 0.15]), HOME, BOX) is None


def test_check_plan_catches_a_retreat_that_leaves_the_box():
    # The action point is inside, but backing out 8 cm upwards crosses z = 0.45.
    assert planning.check_plan(_plan_at([0.0, 0.45, 0.40]), HOME, BOX) == planning.OUT_OF_WORKSPACE


def test_check_plan_catches_an_action_point_outside():
    assert planning.check_plan(_plan_at([0.0, 0.90, 0.15]), HOME, BOX) == planning.OUT_OF_WORKSPACE


def test_check_plan_refuses_to_start_from_outside_the_box():
    tcp_outside = np.array([0.0, 0.45, 0.60])
    plan = _plan_at([0.0, 0.45, 0.15])
    assert planning.check_plan(plan, tcp_outside, BOX) == planning.ARM_OUTSIDE_WORKSPACE


def test_limits():
    assert planning.check_limits(0.25, 0.5, 0.5, 1.5) is None
    assert planning.check_limits(0.6, 0.5, 0.5, 1.5) == planning.LIMITS
    assert planning.check_limits(0.25, 2.0, 0.5, 1.5) == planning.LIMITS
    assert planning.check_limits(0.0, 0.5, 0.5, 1.5) == planning.LIMITS


def test_random_targets_never_yield_a_pose_outside_the_box():
    rng = np.random.default_rng(7)
    for _ in range(300):
        targets = [
            target(
                id=i,
                action_point=rng.uniform(-1.0, 1.0, 3),
                approach=rng.normal(size=3),
                axis=rng.normal(size=3),
                score=float(rng.uniform()),
            )
            for i in range(3)
        ]
        T = _T(rng.uniform(-0.5, 0.5, 3), rng.normal(size=3))
        plan, refused = planning.plan_message(
            {"targets": targets}, T, HOME, BOX, pre_approach_m=0.06, retreat_m=0.08
        )
        assert len(refused) + (plan is not None) <= 3
        if plan is not None:
            points = [HOME] + [p.position for _, p in plan.poses]
            assert all(BOX.contains(p) for p in points)


# -- choice of target ------------------------------------------------------------------


def test_choose_takes_the_highest_score():
    a = _plan_at([0.0, 0.45, 0.15], score=0.6, id=0)
    b = _plan_at([0.3, 0.70, 0.00], score=0.8, id=1)
    assert planning.choose([a, b], HOME).target_id == 1


def test_choose_breaks_a_tie_by_distance_to_the_tcp():
    far = _plan_at([0.3, 0.70, 0.00], score=0.8, id=0)
    near = _plan_at([0.0, 0.45, 0.20], score=0.8, id=1)
    assert planning.choose([far, near], HOME).target_id == 1
    assert planning.choose([near, far], HOME).target_id == 1


def test_choose_of_nothing_is_none():
    assert planning.choose([], HOME) is None


def test_plan_message_skips_infeasible_targets_even_with_a_higher_score():
    broken = target(id=2, action_point=[0.0, 0.4, 0.15], approach=[0, 0, -1], score=0.95)
    broken["approach"] = [0.0, 0.0, 0.0]
    msg = {
        "targets": [
            target(id=0, action_point=[0.0, 0.9, 0.15], approach=[0, 0, -1], score=0.99),
            target(id=1, action_point=[0.0, 0.4, 0.15], approach=[0, 0, -1], score=0.5),
            broken,
        ]
    }
    plan, refused = planning.plan_message(msg, np.eye(4), HOME, BOX, 0.06, 0.08)
    assert plan.target_id == 1
    assert refused == {0: planning.OUT_OF_WORKSPACE, 2: planning.INVALID_TARGET}


def test_summarise_refusals_ranks_the_arm_then_the_workspace_then_geometry():
    ws, inv, arm = planning.OUT_OF_WORKSPACE, planning.INVALID_TARGET, planning.ARM_OUTSIDE_WORKSPACE
    assert planning.summarise_refusals({0: inv, 1: ws}) == ws
    assert planning.summarise_refusals({0: inv}) == inv
    assert planning.summarise_refusals({0: ws, 1: arm}) == arm
    stem, masks = planning.STEM_UNSEEN, planning.MASKS_DISAGREE
    assert planning.summarise_refusals({0: masks, 1: inv}) == masks  # untrusted outranks broken
    assert planning.summarise_refusals({0: masks, 1: stem}) == stem
    assert planning.summarise_refusals({0: masks, 1: ws}) == ws
    continued = planning.STEM_CONTINUED  # between the unseen stem and the masks
    assert planning.summarise_refusals({0: masks, 1: continued}) == continued
    assert planning.summarise_refusals({0: continued, 1: stem}) == stem
    risk, views = planning.POSE_RISK, planning.VIEWS_DISAGREE  # the pose's own doubt: last of the untrusted
    assert planning.summarise_refusals({0: risk, 1: inv}) == risk
    assert planning.summarise_refusals({0: risk, 1: views}) == views
    assert planning.summarise_refusals({0: risk, 1: masks}) == masks
    picked = planning.JUST_PICKED  # after the workspace, before any doubt about the pose
    assert planning.summarise_refusals({0: picked, 1: stem}) == picked
    assert planning.summarise_refusals({0: picked, 1: ws}) == ws
    low = planning.LOW_SCORE  # a faint detection: after every doubt about the pose
    assert planning.summarise_refusals({0: low, 1: inv}) == low
    assert planning.summarise_refusals({0: low, 1: risk}) == risk


# -- arm pose at capture time ----------------------------------------------------------


def test_interpolate_pose_between_samples_and_refuses_to_guess():
    p0 = Pose.from_ur([0.0, 0.4, 0.3, math.pi, 0.0, 0.0])
    p1 = Pose.from_ur([0.1, 0.4, 0.3, math.pi, 0.0, 0.0])
    samples = [(1_000, p0), (2_000, p1)]
    mid = planning.interpolate_pose(samples, 1_500, max_gap_ns=5_000)
    np.testing.assert_allclose(mid.position, [0.05, 0.4, 0.3])
    np.testing.assert_allclose(mid.rotation, p0.rotation, atol=1e-12)
    assert planning.interpolate_pose(samples, 2_400, max_gap_ns=500).position[0] == 0.1
    assert planning.interpolate_pose(samples, 9_000, max_gap_ns=500) is None  # too new
    assert planning.interpolate_pose(samples, 100, max_gap_ns=500) is None  # too old
    assert planning.interpolate_pose(samples, 1_500, max_gap_ns=500) is None  # gap too wide
    assert planning.interpolate_pose([], 1_500, max_gap_ns=500) is None
