"""Point-cloud cleaning with Open3D: voxel down-sampling, then statistical outlier
removal (tea seed, Eq. 7). Voxel first: SOR on 5k raw points costs ~8 ms, after a
2 mm voxel grid well under 1 ms (../shared/NOTES.md). :func:`largest_cluster` (DBSCAN)
keeps an object's main piece (the flower profile: a streak of flying pixels off a
head's rim is dense enough to pass SOR, but lies apart from the head)."""

from __future__ import annotations

import numpy as np
import open3d as o3d


def to_o3d(points: np.ndarray) -> o3d.geometry.PointCloud:
    """``(N, 3)`` float array to a legacy Open3D cloud (float64 copy)."""
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    return pc


def voxel_down(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Centroid of the points in each ``voxel_m`` cube; ``voxel_m = 0`` is a no-op."""
    if voxel_m <= 0 or len(points) == 0:
        return points
    return np.asarray(to_o3d(points).voxel_down_sample(voxel_m).points)


def statistical_outliers(points: np.ndarray, neighbors: int, std_ratio: float) -> np.ndarray:
    """Keep points whose mean distance to their ``neighbors`` nearest is within
    ``std_ratio`` standard deviations of the global mean (Eq. 7). Returns a bool mask."""
    keep = np.zeros(len(points), dtype=bool)
    if len(points) <= neighbors:
        keep[:] = True
        return keep
    _, idx = to_o3d(points).remove_statistical_outlier(nb_neighbors=neighbors, std_ratio=std_ratio)
    keep[np.asarray(idx, dtype=np.int64)] = True
    return keep


def clean(points: np.ndarray, voxel_m: float, neighbors: int, std_ratio: float) -> np.ndarray:
    """Voxel down-sampling followed by statistical outlier removal; ``(M, 3)`` float64."""
    pts = voxel_down(np.asarray(points, dtype=np.float64), voxel_m)
    return pts[statistical_outliers(pts, neighbors, std_ratio)]


def largest_cluster(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """The points of the largest DBSCAN cluster (Open3D's ``cluster_dbscan``: a point
    with ``min_points`` points within ``eps_m``, itself included, is a core point; core
    points within ``eps_m`` of each other chain into a cluster, with the points within
    ``eps_m`` of them); ``eps_m = 0``, or no cluster at all, returns ``points``
    unchanged."""
    pts = np.asarray(points, dtype=np.float64)
    if eps_m <= 0 or len(pts) < max(min_points, 1):
        return pts
    labels = np.asarray(to_o3d(pts).cluster_dbscan(eps=eps_m, min_points=min_points))
    if not len(labels) or labels.max() < 0:
        return pts
    return pts[labels == np.bincount(labels[labels >= 0]).argmax()]
