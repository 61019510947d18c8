"""The tea estimator: from one shoot's cleaned cloud to its pose line and picking point.

This first estimator is the principal-axis one: the pose line is taken along the
cloud's direction of largest spread, oriented down the plant (towards the stem),
and the picking point sits ``pick_offset_m`` up the line from the cloud's lowest
extent. It is a baseline — the seed's D->C line is not the principal axis when the
leaf splays away from the bud — and the methods of the tea pose issue will sit
beside it, selectable by config.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import line_residual_rms, perpendicular_part, principal_axis


@dataclass
class TeaPose:
    """A shoot's pose in the camera optical frame (metres).

    ``axis`` is the unit pose-line direction pointing down the shoot (D->C sense);
    ``axis_point`` a point on it (the cloud centroid); ``stem_point`` the estimated
    lowest stem point C; ``pick_point`` where the cutter closes; ``approach`` the
    unit direction the cutter travels as it reaches ``pick_point``.
    """

    axis: np.ndarray
    axis_point: np.ndarray
    stem_point: np.ndarray
    pick_point: np.ndarray
    approach: np.ndarray
    residual_m: float


def estimate_pca(points: np.ndarray, down_camera: np.ndarray, pick_offset_m: float) -> TeaPose:
    """Principal-axis pose of a shoot cloud.

    Args:
        points: ``(N, 3)`` cleaned cloud, camera optical frame, metres (N >= 3).
        down_camera: unit vector of gravity ("down" in the world) in the camera frame;
            it fixes the sign of the axis, since a shoot grows up from its stem.
        pick_offset_m: picking point distance from the lowest stem point along the line.
    """
    c, axes, _ = principal_axis(points)
    axis = axes[:, 0]
    if np.dot(axis, down_camera) < 0:
        axis = -axis
    t = (points - c) @ axis
    # the 98th percentile, not the max: one surviving outlier must not move C
    stem = c + np.percentile(t, 98.0) * axis
    pick = stem - pick_offset_m * axis
    # The cutter comes from the camera's side, across the stem: the viewing ray to
    # the picking point with its component along the stem removed.
    ray = pick / np.linalg.norm(pick)
    approach = perpendicular_part(ray, axis)
    n = np.linalg.norm(approach)
    approach = ray if n < 1e-6 else approach / n
    return TeaPose(axis, c, stem, pick, approach, line_residual_rms(points, c, axis))
