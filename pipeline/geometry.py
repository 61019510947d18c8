"""Small geometric estimators on point clouds: principal axis, point-to-line residual,
nearest neighbours."""

from __future__ import annotations

import numpy as np
import open3d.core as o3c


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
    return float(np.sqrt(line_distances2(points, point, d / np.linalg.norm(d)).mean()))


def line_distances2(points: np.ndarray, point: np.ndarray, unit_direction: np.ndarray) -> np.ndarray:
    """``(N,)`` squared perpendicular distances of ``points`` ``(N, 3)`` (or one ``(3,)``
    point: ``(1,)``) to the line ``point + t * unit_direction`` (``unit_direction`` of
    length 1). By Pythagoras, with no ``(N, 3)`` perpendicular array."""
    r = np.asarray(points, dtype=np.float64).reshape(-1, 3) - point
    t = r @ unit_direction
    return np.maximum(np.einsum("ij,ij->i", r, r) - t * t, 0.0)


def perpendicular_part(v: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """``v`` with its component along unit ``axis`` removed (not normalised)."""
    return v - np.dot(v, axis) * axis


def knn(points: np.ndarray, k: int, queries: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The ``k`` nearest of ``points`` ``(N, 3)`` to each of ``queries`` ``(Q, 3)``
    (default: the points themselves, each its own first neighbour), nearest first:
    ``(distances (Q, k) metres, indices (Q, k))``, as ``scipy.spatial.cKDTree.query``
    gives them for ``k <= N`` (the order of equal distances may differ).

    Open3D's k-d tree (nanoflann): on the ~1,000-point shoot clouds of the tea pose,
    tree and query take 1.4-1.5 ms against scipy's 2.1 (2-core VM, k = 9).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or not 1 <= k <= len(pts):
        raise ValueError(f"knn: need an (N>=k, 3) array and k >= 1, got {pts.shape} and k={k}")
    ref = o3c.Tensor(pts)
    nns = o3c.nns.NearestNeighborSearch(ref)
    nns.knn_index()
    if queries is None:
        qs = ref
    else:
        qs = o3c.Tensor(np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3))
    idx, d2 = nns.knn_search(qs, k)
    return np.sqrt(d2.numpy()), idx.numpy()
