"""Motion planning for the arm client: pure math, no I/O, no threads.

A ``harvestd.targets/1`` message carries every target in the camera's optical frame
(``frame_id``). This module finds the pose of that frame in the robot ``base`` frame
(:func:`frame_in_base`), turns each target into three tool poses in ``base``
(pre-approach, approach, retreat; :func:`plan_target`), checks every pose and every
straight segment between consecutive poses, starting at the current TCP, against the
workspace box (:func:`check_plan`), and picks the target to execute
(:func:`choose`). Speeds and accelerations are checked against their limits
(:func:`check_limits`). Every function takes and returns plain numbers, arrays and
:class:`drivers.types.Pose`; the arm client owns the state and the threads.

Reasons returned here are the ``reason`` strings of ``harvestd.arm_event/1``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from drivers.types import Pose

#: reasons a target or a message cannot be executed (``harvestd.arm_event/1`` reasons)
NO_TRANSFORM = "no_transform"
OUT_OF_WORKSPACE = "out_of_workspace"
INVALID_TARGET = "invalid_target"
ARM_OUTSIDE_WORKSPACE = "arm_outside_workspace"
LIMITS = "limits"
#: a tea target whose stem the perception did not see (``quality.stem_seen: false``)
STEM_UNSEEN = "stem_unseen"
#: a target whose fused views disagreed on its mask (``quality.mask_agreement`` low)
MASKS_DISAGREE = "masks_disagree"
#: a fused target whose views' own poses leave its pose by more than the arm client allows
#: (``quality.view_spread_deg``)
VIEWS_DISAGREE = "views_disagree"
#: a tea target whose own figures say it is likely wrong (``quality.pose_risk`` above the
#: arm client's limit)
POSE_RISK = "pose_risk"
LOW_SCORE = "low_score"
#: a target where the arm picked after the target's frame was taken: the frame cannot
#: say whether the shoot is still there (a later frame that shows it again can)
JUST_PICKED = "just_picked"
#: how near a target's action point must be to such a pick's to be taken for that pick's
#: shoot (posed again from another frame it moves by a centimetre or more; a neighbour
#: refused here is picked from the next frame, taken after the pick)
PICKED_RADIUS_M = 0.025
#: a target where the arm has already picked as often as the arm client allows
#: (``max_tries_per_place``): picked again from the same pose, it cuts nothing again
TRIED_HERE = "tried_here"
#: how near a target's action point must be to an earlier pick's to count as another try
#: at the same place (a shoot posed again from the same view moves by a few mm; a
#: neighbouring shoot's picking point is rarely this near)
TRIED_RADIUS_M = 0.010
#: a tea target whose C (and picking point) was continued past the stem seen by more
#: than the arm client allows (``quality.stem_continued_mm``)
STEM_CONTINUED = "stem_continued"

#: names of the planned poses, in execution order
POSE_NAMES = ("pre_approach", "approach", "retreat")

#: where the transform of a message's frame came from
SOURCE_MESSAGE = "message"
SOURCE_BASE = "base"
SOURCE_FIXED_CAMERA = "T_base_camera"
SOURCE_EYE_IN_HAND = "eye_in_hand"


class PlanningError(ValueError):
    """A value cannot be planned with; ``reason`` is the event reason to report."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}")


def rigid_transform(values: Any, what: str = "transform") -> np.ndarray:
    """A 4x4 float64 rigid transform from 16 row-major numbers or a 4x4 array.

    Raises :class:`PlanningError` (reason ``malformed``) when the numbers are not
    finite, the rotation is not orthonormal with determinant +1, or the last row is
    not ``0 0 0 1``: a message's transform is taken literally, never repaired.
    """
    try:
        T = np.asarray(values, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise PlanningError("malformed", f"{what}: expected 16 numbers (row-major 4x4)") from None
    if not np.all(np.isfinite(T)):
        raise PlanningError("malformed", f"{what}: not finite")
    R = T[:3, :3]
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise PlanningError("malformed", f"{what}: last row must be 0 0 0 1")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or np.linalg.det(R) < 0:
        raise PlanningError("malformed", f"{what}: rotation is not orthonormal right-handed")
    return T


def frame_in_base(
    msg: dict[str, Any],
    T_base_camera: np.ndarray | None = None,
    T_tool_camera: np.ndarray | None = None,
    T_base_tool_at_capture: Pose | None = None,
) -> tuple[np.ndarray, str]:
    """``T_base_frame`` (4x4) of the message's ``frame_id``, and where it came from.

    In order of preference: the message's own ``T_base_frame`` (the camera pose the
    perception node knew at capture); identity when ``frame_id`` is ``"base"``; the
    configured fixed-mount ``T_base_camera``; eye-in-hand ``T_base_tool`` at capture
    time (from the arm's state history) composed with the hand-eye ``T_tool_camera``.
    Raises :class:`PlanningError` ``no_transform`` when none applies, and
    ``malformed`` when the message's transform is not rigid.
    """
    if msg.get("T_base_frame") is not None:
        return rigid_transform(msg["T_base_frame"], "T_base_frame"), SOURCE_MESSAGE
    if msg.get("frame_id") == "base":
        return np.eye(4), SOURCE_BASE
    if T_base_camera is not None:
        return np.asarray(T_base_camera, dtype=np.float64).reshape(4, 4), SOURCE_FIXED_CAMERA
    if T_tool_camera is not None:
        if T_base_tool_at_capture is None:
            raise PlanningError(NO_TRANSFORM, "eye-in-hand, but no arm pose at the capture time")
        T_tc = np.asarray(T_tool_camera, dtype=np.float64).reshape(4, 4)
        return T_base_tool_at_capture.matrix @ T_tc, SOURCE_EYE_IN_HAND
    raise PlanningError(
        NO_TRANSFORM,
        f"frame {msg.get('frame_id')!r}: the message has no T_base_frame and the config "
        "has neither arm_client.T_base_camera nor arm_client.T_tool_camera",
    )


def rotation_from_quaternion(q_xyzw: Any, what: str = "quaternion") -> np.ndarray:
    """The 3x3 rotation of a quaternion ``(x, y, z, w)`` of any non-zero length;
    :class:`PlanningError` ``invalid_target`` for a zero or non-finite one."""
    q = np.asarray(q_xyzw, dtype=np.float64).reshape(4)
    qn = float(np.linalg.norm(q))
    if not np.isfinite(qn) or qn < 1e-9:
        raise PlanningError(INVALID_TARGET, f"{what} is zero or not finite")
    return Rotation.from_quat(q / qn).as_matrix()


def interpolate_pose(samples: Sequence[tuple[int, Pose]], t_ns: int, max_gap_ns: int) -> Pose | None:
    """The pose at ``t_ns`` from time-ordered ``(stamp_ns, pose)`` samples.

    Linear in position and spherical-linear in rotation between the two samples that
    bracket ``t_ns``. ``None`` when ``t_ns`` is outside the samples by more than
    ``max_gap_ns``, or the bracketing samples are more than ``max_gap_ns`` apart: an
    old guess of where the camera was is worse than no target.
    """
    if not samples:
        return None
    stamps = np.fromiter((s for s, _ in samples), dtype=np.int64, count=len(samples))
    i = int(np.searchsorted(stamps, t_ns))
    if i == 0:
        return samples[0][1] if stamps[0] - t_ns <= max_gap_ns else None
    if i == len(samples):
        return samples[-1][1] if t_ns - stamps[-1] <= max_gap_ns else None
    (t0, p0), (t1, p1) = samples[i - 1], samples[i]
    if t1 - t0 > max_gap_ns:
        return None
    w = 0.0 if t1 == t0 else (t_ns - t0) / (t1 - t0)
    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([p0.rotation, p1.rotation])))([w])
    return Pose((1.0 - w) * p0.position + w * p1.position, rot.as_matrix()[0])


@dataclass(frozen=True)
class Box:
    """An axis-aligned box in the ``base`` frame, metres: ``lo <= p <= hi``."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.asarray(self.lo, dtype=np.float64).reshape(3)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
            raise ValueError(f"Box: need finite lo < hi on every axis, got {lo} {hi}")
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    def contains(self, p: np.ndarray) -> bool:
        """True when ``p`` (3,) is finite and inside the box, faces included."""
        p = np.asarray(p, dtype=np.float64).reshape(3)
        return bool(np.all(np.isfinite(p)) and np.all(p >= self.lo) and np.all(p <= self.hi))

    def contains_segment(self, a: np.ndarray, b: np.ndarray) -> bool:
        """True when the straight segment ``a``-``b`` lies inside the box.

        A box is convex, so the segment is inside exactly when both ends are; a linear
        move of the tool centre point follows that segment.
        """
        return self.contains(a) and self.contains(b)


@dataclass(frozen=True)
class Plan:
    """The tool poses (``T_base_tool``) planned for one target, in execution order."""

    target_id: int
    score: float
    action_point: np.ndarray
    approach: np.ndarray
    poses: tuple[tuple[str, Pose], ...]

    def pose(self, name: str) -> Pose:
        for n, p in self.poses:
            if n == name:
                return p
        raise KeyError(name)


def _unit(v: Any, what: str) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(v))
    if not np.isfinite(n) or n < 1e-9:
        raise PlanningError(INVALID_TARGET, f"{what} is zero or not finite")
    return v / n


def plan_target(
    target: dict[str, Any], T_base_frame: np.ndarray, pre_approach_m: float, retreat_m: float
) -> Plan:
    """Pre-approach, approach and retreat tool poses in ``base`` for one target dict.

    The approach pose puts the tool at ``action_point``; pre-approach stands off
    ``pre_approach_m`` back along ``approach``; retreat backs out ``retreat_m`` along
    the same line. All three keep the target's suggested ``tool_pose`` orientation,
    rotated into ``base``. Raises :class:`PlanningError` ``invalid_target`` for a
    non-finite point, a zero approach or a zero quaternion.
    """
    R_bf = T_base_frame[:3, :3]
    point_f = np.asarray(target["action_point"], dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(point_f)):
        raise PlanningError(INVALID_TARGET, "action_point is not finite")
    point = R_bf @ point_f + T_base_frame[:3, 3]
    approach = R_bf @ _unit(target["approach"], "approach")
    R_tool = R_bf @ rotation_from_quaternion(target["tool_pose"]["quaternion_xyzw"], "tool_pose quaternion")
    if not np.all(np.isfinite(point)):  # finite input can still overflow in the product
        raise PlanningError(INVALID_TARGET, "action_point in base is not finite")
    poses = (
        ("pre_approach", Pose(point - approach * pre_approach_m, R_tool)),
        ("approach", Pose(point, R_tool)),
        ("retreat", Pose(point - approach * retreat_m, R_tool)),
    )
    return Plan(int(target["id"]), float(target["score"]), point, approach, poses)


def check_plan(plan: Plan, start: np.ndarray, box: Box) -> str | None:
    """``None`` when every pose of ``plan`` and every segment from ``start`` (the
    current TCP position) through them is inside ``box``; else the reason."""
    points = [np.asarray(start, dtype=np.float64)] + [p.position for _, p in plan.poses]
    if not box.contains(points[0]):
        return ARM_OUTSIDE_WORKSPACE
    for a, b in zip(points[:-1], points[1:], strict=True):
        if not box.contains_segment(a, b):
            return OUT_OF_WORKSPACE
    return None


def check_limits(
    speed_mps: float, accel_mps2: float, max_speed_mps: float, max_accel_mps2: float
) -> str | None:
    """``None`` when speed and acceleration are positive and within their limits."""
    ok = 0 < speed_mps <= max_speed_mps and 0 < accel_mps2 <= max_accel_mps2
    return None if ok else LIMITS


def choose(plans: Iterable[Plan], tcp_position: np.ndarray) -> Plan | None:
    """The feasible plan to execute: highest score; on a tie, the nearest action point
    to the current TCP (less travel, less time outside the perceived scene)."""
    tcp = np.asarray(tcp_position, dtype=np.float64).reshape(3)
    best: Plan | None = None
    best_key: tuple[float, float] | None = None
    for plan in plans:
        # Rounding makes scores that differ only by float noise a tie.
        key = (-round(plan.score, 9), float(np.linalg.norm(plan.action_point - tcp)))
        if best_key is None or key < best_key:
            best, best_key = plan, key
    return best


def plan_message(
    msg: dict[str, Any],
    T_base_frame: np.ndarray,
    tcp_position: np.ndarray,
    box: Box,
    pre_approach_m: float,
    retreat_m: float,
    require_stem_seen: bool = False,
    min_mask_agreement: float = 0.0,
    max_stem_continued_mm: float | None = None,
    max_view_spread_deg: float | None = None,
    max_pose_risk: float | None = None,
    min_score: float = 0.0,
    picked_since: Sequence[np.ndarray] = (),
    picked: Sequence[np.ndarray] = (),
    max_tries: int | None = None,
) -> tuple[Plan | None, dict[int, str]]:
    """Plan every target of ``msg`` and choose one.

    With ``require_stem_seen``, a target marked ``quality.stem_seen: false`` is refused
    (``stem_unseen``); a target without the mark (not a tea ``harvestd`` pose) is not.
    A target whose ``quality.mask_agreement`` (multi-view fusion's mask vote) is below
    ``min_mask_agreement`` is refused (``masks_disagree``); one without it is not.
    With ``max_stem_continued_mm``, a target whose ``quality.stem_continued_mm`` (how
    far its C was continued down the bud's axis past the stem seen) exceeds it is
    refused (``stem_continued``); None: no limit. With ``max_view_spread_deg``, a target
    whose ``quality.view_spread_deg`` (the median angle between its pose and each view's
    own) exceeds it is refused (``views_disagree``); one without it, or None, is
    not. With ``max_pose_risk``, a target whose ``quality.pose_risk`` (a pose's chance of
    being more than 7.5 deg off, from its own figures) exceeds it is refused
    (``pose_risk``); one without it, or None, is not. A target whose detection ``score``
    is below ``min_score`` is refused (``low_score``); one whose action point (base) is
    within :data:`PICKED_RADIUS_M` of a point in ``picked_since`` (the action points the
    arm executed after the message's frame was taken) is refused (``just_picked``). With
    ``max_tries``, one within :data:`TRIED_RADIUS_M` of that many points of ``picked``
    (the action points the arm executed, whenever) is refused (``tried_here``).
    Returns the chosen plan (``None`` when no target is feasible) and the reason each
    infeasible target was refused, by target id.
    """
    feasible: list[Plan] = []
    refused: dict[int, str] = {}
    for target in msg["targets"]:
        if target["score"] < min_score:
            refused[int(target["id"])] = LOW_SCORE
            continue
        if require_stem_seen and target.get("quality", {}).get("stem_seen") is False:
            refused[int(target["id"])] = STEM_UNSEEN
            continue
        agreement = target.get("quality", {}).get("mask_agreement")
        if agreement is not None and agreement < min_mask_agreement:
            refused[int(target["id"])] = MASKS_DISAGREE
            continue
        spread = target.get("quality", {}).get("view_spread_deg")
        if max_view_spread_deg is not None and spread is not None and spread > max_view_spread_deg:
            refused[int(target["id"])] = VIEWS_DISAGREE
            continue
        risk = target.get("quality", {}).get("pose_risk")
        if max_pose_risk is not None and risk is not None and risk > max_pose_risk:
            refused[int(target["id"])] = POSE_RISK
            continue
        continued = target.get("quality", {}).get("stem_continued_mm")
        if max_stem_continued_mm is not None and continued is not None and continued > max_stem_continued_mm:
            refused[int(target["id"])] = STEM_CONTINUED
            continue
        try:
            plan = plan_target(target, T_base_frame, pre_approach_m, retreat_m)
        except PlanningError as e:
            refused[int(target["id"])] = e.reason
            continue
        if any(np.linalg.norm(plan.action_point - p) < PICKED_RADIUS_M for p in picked_since):
            refused[plan.target_id] = JUST_PICKED
            continue
        if max_tries is not None and (
            sum(np.linalg.norm(plan.action_point - p) < TRIED_RADIUS_M for p in picked) >= max_tries
        ):
            refused[plan.target_id] = TRIED_HERE
            continue
        reason = check_plan(plan, tcp_position, box)
        if reason is None:
            feasible.append(plan)
        else:
            refused[plan.target_id] = reason
    return choose(feasible, tcp_position), refused


def summarise_refusals(refused: dict[int, str]) -> str:
    """One message-level reason for a message whose targets were all refused.

    The arm being outside its workspace outranks everything (no target can be
    reached from there); then the workspace (a real target in the wrong place), then
    a pose the perception does not trust, then broken target geometry.
    """
    reasons = set(refused.values())
    priority = (
        ARM_OUTSIDE_WORKSPACE,
        OUT_OF_WORKSPACE,
        JUST_PICKED,
        TRIED_HERE,
        STEM_UNSEEN,
        STEM_CONTINUED,
        MASKS_DISAGREE,
        VIEWS_DISAGREE,
        POSE_RISK,
        LOW_SCORE,
        INVALID_TARGET,
    )
    return next((r for r in priority if r in reasons), INVALID_TARGET)


def pose_dict(name: str, pose: Pose) -> dict[str, Any]:
    """A planned pose as in ``harvestd.arm_event/1`` ``poses``."""
    return {
        "name": name,
        "position": [float(v) for v in pose.position],
        "quaternion_xyzw": [float(v) for v in pose.quaternion_xyzw()],
    }
