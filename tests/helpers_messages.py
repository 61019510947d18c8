"""Builders of valid bus messages for tests.

``targets_message`` makes a ``harvestd.targets/1`` document that passes the schema
(checked here, so a test that means to send a valid message really does); the
``target`` entries follow the pipeline's conventions: tool z along ``approach``,
tool x as close to the organ ``axis`` as possible. ``look_down`` is a camera pose in
``base`` looking straight down, so a point ``z`` metres in front of the camera sits
``z`` metres below it.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.target import tool_rotation
from service.messages import validate


def look_down(position: Sequence[float] = (0.0, 0.45, 0.40)) -> np.ndarray:
    """``T_base_camera`` (4x4) of a camera at ``position`` whose optical z points
    down (-z of base), x along base x, y along -y of base."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = position
    return T


def target(
    id: int = 0,
    action_point: Sequence[float] = (0.0, 0.0, 0.25),
    approach: Sequence[float] = (0.0, 0.0, 1.0),
    axis: Sequence[float] = (1.0, 0.0, 0.0),
    score: float = 0.9,
    class_name: str = "tea_Y",
    action: str = "pick",
) -> dict[str, Any]:
    """One target entry (camera frame, metres) as the pipeline writes it."""
    quat = Rotation.from_matrix(tool_rotation(np.asarray(approach), np.asarray(axis))).as_quat()
    a = np.asarray(approach, dtype=float)
    return {
        "id": id,
        "class": class_name,
        "score": score,
        "box_xyxy": [100.0, 100.0, 140.0, 160.0],
        "action": action,
        "action_point": [float(v) for v in action_point],
        "approach": [float(v) for v in a / np.linalg.norm(a)],
        "axis": [float(v) for v in axis],
        "axis_point": [float(v) for v in action_point],
        "tool_pose": {
            "position": [float(v) for v in action_point],
            "quaternion_xyzw": [float(v) for v in quat],
        },
        "quality": {"n_points": 500, "n_views": 1, "residual_mm": 0.5},
    }


def targets_message(
    robot: str = "robot1",
    camera: str = "d405",
    targets: Sequence[dict[str, Any]] | None = None,
    T_base_frame: np.ndarray | None = None,
    host_stamp_ns: int | None = None,
    seq: int = 0,
    frame_id: str = "d405_color_optical_frame",
    profile: str = "tea",
) -> dict[str, Any]:
    """A valid ``harvestd.targets/1`` message; ``host_stamp_ns`` defaults to now and
    ``targets`` to one target 0.25 m in front of the camera."""
    now = time.time_ns()
    stamp = now if host_stamp_ns is None else host_stamp_ns
    msg = {
        "schema": "harvestd.targets/1",
        "robot": robot,
        "camera": camera,
        "profile": profile,
        "seq": seq,
        "stamp_ns": 1_000_000 + seq,
        "host_stamp_ns": stamp,
        "publish_stamp_ns": max(now, stamp),
        "frame_id": frame_id,
        "T_base_frame": None
        if T_base_frame is None
        else [float(v) for v in np.asarray(T_base_frame).reshape(16)],
        "image": {"width": 848, "height": 480},
        "targets": [target()] if targets is None else list(targets),
        "timings_ms": {"total": 12.5},
    }
    return validate(msg, "harvestd.targets/1")


def arm_event_message(
    event: str, robot: str = "robot1", camera: str = "d405", seq: int = 1
) -> dict[str, Any]:
    """A valid ``harvestd.arm_event/1`` about target 0 of frame ``seq`` of ``camera``."""
    msg = {
        "schema": "harvestd.arm_event/1",
        "robot": robot,
        "stamp_ns": time.time_ns(),
        "event": event,
        "reason": None,
        "target": {"camera": camera, "seq": seq, "id": 0},
        "counters": {},
    }
    return validate(msg, "harvestd.arm_event/1")
