"""Small geometric estimators on point clouds: principal axis, point-to-line residual."""

from __future__ import annotations

import numpy as np


def principal_axis(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid and principal directions of an ``(N, 3)`` cloud (N >= 2).

    Returns ``(centroid (3,), axes (3, 3), variances (3,))``; ``axes[:, 0]`` is the
    direction of largest spread (unit, sign arbitrary), variances descending.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2:
        raise ValueError(f"principal_axis: need an (N>=2, 3) array, got {pts.shape}")
    c = pts.mean(axis=0)
    cov = np.cov((pts - c).T)
    w, v = np.linalg.eigh(cov)
    order = np.argsort(w)[::-1]
    return c, v[:, order], np.maximum(w[order], 0.0)


def line_residual_rms(points: np.ndarray, point: np.ndarray, direction: np.ndarray) -> float:
    """RMS perpendicular distance (metres) of ``points`` to the line ``point + t*direction``."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    r = np.asarray(points, dtype=np.float64) - point
    perp = r - np.outer(r @ d, d)
    return float(np.sqrt(np.mean(np.sum(perp * perp, axis=1))))


def perpendicular_part(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``v`` with its component along unit ``axis`` removed (not normalised)."""
    return v - np.dot(v, axis) * axis
