"""Corn leaf rolling angles and grasp points: the corn seed's method (its section III;
docs/corn.md).

For one detected leaf, its depth points (camera optical frame, metres; the seed takes
every point that projects into the leaf's box) and the camera's pose in the robot frame:

1. **Range** -- points farther than the sensor's trusted range are dropped (the
   pipeline's ``depth_range_m``: the seed's distance threshold), then a voxel grid
   evens the density (``voxel_m``).
2. **Cluster** -- DBSCAN (``cluster_m``, ``cluster_min_points``); of the clusters, the
   one with the largest *points / distance* (its point count over its mean distance from
   the camera: the seed's factor, "proportional to quantity of points and inversely
   proportional to distance") is the leaf.
3. **Normals** -- each point's normal is the least-variance eigenvector of its
   neighbourhood's covariance (the seed's Eqs. 1-2; Open3D's ``estimate_normals``,
   ``normal_radius_m``, ``normal_max_nn``), turned to the robot frame and signed to point
   up (the upper face's normal: a maize blade's adaxial face looks up wherever it is
   twisted, since its midrib is near horizontal).
4. **Rolling angles** -- ``phi = arccos(n . r)`` per point, ``r`` the seed's reference
   vector ``[0, 1, 0]`` of the robot frame (``reference_axis``): 90 is a blade lying
   flat, above 90 its face turned towards ``-r``.
5. **How many** -- G-means on the angles: starting from one group, a group is split in
   two by 2-means while the Anderson-Darling statistic of its values says they are not
   one Gaussian (``gmeans_critical``; 1.8692 is the G-means paper's alpha = 0.0001), up
   to ``max_segments`` groups; a side with fewer than ``min_segment_points`` points is
   not split off.
6. **Mixture** -- a Gaussian mixture fitted by EM from the k-means groups (the seed:
   "k-means ... for the initialization"); its means are the leaf's rolling angles, each
   point is classified to its most likely component.
7. **Grasp points** -- per component, the largest DBSCAN cluster of its points (the
   seed's remedy for points of one angle found elsewhere on the leaf), and its mean.

Each component that keeps at least ``min_segment_points`` points is one segment: its
rolling angle (the mixture's mean; and ``sd_deg``, its standard deviation), its grasp
point, its points and their mean normal. The approach is onto the face the camera sees,
along the segment's normal.

Two methods (:data:`METHODS`, ``pipeline.corn.method``), each a setting of the same
steps:

* ``seed`` -- as above: the box's points, one cluster, the mixture's components as they
  come, each component's largest cluster, its rolling angle the component's mean.
* ``harvestd`` -- ours (docs/corn.md, "What we changed and why"): the mask's points
  (the segmenter says which are the leaf's), every cluster of them (a leaf seen in
  pieces behind another is still one leaf); a component wider than ``max_sd_deg`` is
  dropped (a twist between two segments, whose angles run from one to the other, or the
  tails of the normals' noise: neither is a part of one angle) and components closer
  than ``merge_deg`` are one (one segment's angles are not one Gaussian: G-means splits
  them); every cluster of a component's points of at least ``min_segment_points`` is a
  segment (two parts of the leaf at one angle, apart, are two places to grasp), and its
  rolling angle is the median of its own points' angles (a component's mean is pulled by
  the points of the others it overlaps).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import open3d as o3d
from scipy.special import log_ndtr

from pipeline.clean import to_o3d, voxel_down

#: fewer points than this and a leaf has no surface to take normals from
MIN_POINTS = 20
#: the G-means paper's critical value of the adjusted Anderson-Darling statistic, alpha = 1e-4
GMEANS_CRITICAL = 1.8692


@dataclass(frozen=True)
class CornParams:
    """The steps' settings (the module docstring; ``pipeline.corn`` in config).

    Attributes:
        voxel_m: the voxel grid the points are evened on first (0: off).
        cluster_m, cluster_min_points: DBSCAN's radius and core count, for the leaf's
            clusters and for each component's.
        normal_radius_m, normal_max_nn: a normal's neighbourhood (Open3D's hybrid search).
        max_segments: G-means stops at this many groups.
        min_segment_points: the fewest points of a split's side and of a segment.
        gmeans_critical: G-means' critical value of the adjusted Anderson-Darling statistic.
        one_cluster: keep only the chosen cluster (the seed) or every cluster.
        all_pieces: every large enough cluster of a component's points is a segment
            (else only its largest, the seed).
        piece_angle: a segment's angle: ``mixture`` (its component's mean, the seed) or
            ``median`` (of its own points' angles).
        max_sd_deg: components wider than this are not segments (None: all are).
        merge_deg: components whose means are closer than this are one (0: none).
        reference_axis: the seed's reference vector, robot frame.
        up: the robot frame's up (signs the normals: the upper face's).
    """

    voxel_m: float = 0.004
    cluster_m: float = 0.012
    cluster_min_points: int = 10
    normal_radius_m: float = 0.02
    normal_max_nn: int = 30
    max_segments: int = 6
    min_segment_points: int = 80
    gmeans_critical: float = GMEANS_CRITICAL
    one_cluster: bool = False
    all_pieces: bool = True
    piece_angle: Literal["mixture", "median"] = "median"
    max_sd_deg: float | None = 15.0
    merge_deg: float = 8.0
    reference_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)


#: the two methods' settings of the steps that differ (the module docstring); each also
#: reads the leaf's box (``seed``) or mask (``harvestd``): :data:`METHOD_POINTS`
METHODS: Mapping[str, Mapping[str, Any]] = {
    "seed": {
        "one_cluster": True,
        "all_pieces": False,
        "piece_angle": "mixture",
        "max_sd_deg": None,
        "merge_deg": 0.0,
    },
    "harvestd": {
        "one_cluster": False,
        "all_pieces": True,
        "piece_angle": "median",
    },
}
METHOD_POINTS: Mapping[str, str] = {"seed": "box", "harvestd": "mask"}


def method_params(method: str, base: CornParams | None = None) -> CornParams:
    """``base`` (default :class:`CornParams`) with ``method``'s settings."""
    if method not in METHODS:
        raise ValueError(f"corn method: expected one of {', '.join(METHODS)}, got {method!r}")
    return replace(base or CornParams(), **METHODS[method])


class CornLeafError(ValueError):
    """A leaf's points give no rolling angle (too few, not finite, no cluster)."""


@dataclass(frozen=True)
class CornSegment:
    """One part of a leaf of one rolling angle, camera optical frame (metres).

    Attributes:
        rolling_angle_deg: degrees (0-180): the mixture component's mean (``piece_angle:
            mixture``, the seed; of merged components, their weighted mean) or the
            median of the segment's own points' angles (``median``).
        sd_deg: the component's standard deviation (``mixture``) or that of the
            segment's own points' angles (``median``).
        weight: its component's share of the mixture (of merged ones, their sum).
        grasp_point: ``(3,)`` the mean of its points: the cluster of its component's
            points it is (the largest, or with ``all_pieces`` each large enough one).
        normal: ``(3,)`` unit normal of those points' best plane, towards the camera
            (the face it sees; the tool approaches along its opposite).
        axis: ``(3,)`` unit direction of the points' largest spread (along the blade for
            a piece longer than the blade is wide, across it for a shorter one).
        n_points: its points.
        residual_m: RMS distance of its points from their best plane.
    """

    rolling_angle_deg: float
    sd_deg: float
    weight: float
    grasp_point: np.ndarray
    normal: np.ndarray
    axis: np.ndarray
    n_points: int
    residual_m: float


@dataclass(frozen=True)
class CornLeafPose:
    """A leaf's segments (by rolling angle, ascending) and what they came from.

    Attributes:
        segments: one per mixture component that kept enough points (``all_pieces``: one
            per large enough cluster of each), by rolling angle, ascending.
        n_points: the leaf's points the steps after clustering read (the chosen
            cluster's, or with ``one_cluster`` off every cluster's; with a normal).
        n_clusters: the DBSCAN clusters the leaf's points fell into.
        k: the number of groups G-means chose.
        points: ``(N, 3)`` those points (camera frame).
        angles_deg: ``(N,)`` each point's rolling angle.
        labels: ``(N,)`` the segment each point is in (an index into ``segments``), -1
            for a point in none (a dropped component, a piece too small, DBSCAN's noise).
    """

    segments: tuple[CornSegment, ...]
    n_points: int
    n_clusters: int
    k: int
    points: np.ndarray
    angles_deg: np.ndarray
    labels: np.ndarray


# --------------------------------------------------------------------------- 1-D statistics


def anderson_darling(x: np.ndarray) -> float:
    """The Anderson-Darling statistic of ``x`` against a normal distribution of its own
    mean and standard deviation, adjusted for their being estimated (``A*^2 = A^2 (1 +
    4/n - 25/n^2)``, as G-means uses it); ``0.0`` for fewer than 8 values or none spread."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    sd = x.std(ddof=1) if n > 1 else 0.0
    if n < 8 or sd <= 0:
        return 0.0
    z = np.sort((x - x.mean()) / sd)
    i = np.arange(1, n + 1)
    # log F(z_i) + log(1 - F(z_{n+1-i})), both tails exact (1 - F(z) = F(-z))
    a2 = -n - np.mean((2 * i - 1) * (log_ndtr(z) + log_ndtr(-z[::-1])))
    return float(a2 * (1.0 + 4.0 / n - 25.0 / (n * n)))


def kmeans_1d(x: np.ndarray, centres: np.ndarray, iters: int = 100) -> tuple[np.ndarray, np.ndarray]:
    """Lloyd's k-means on values ``x`` from ``centres``: ``(centres (k,), labels (n,))``,
    centres ascending; a centre that loses every value is dropped. In one dimension a
    group is the run of sorted values between two midpoints of centres, so each step is
    a search and two prefix sums."""
    x = np.asarray(x, dtype=np.float64)
    xs = np.sort(x)
    cs = np.concatenate([[0.0], np.cumsum(xs)])
    c = np.sort(np.asarray(centres, dtype=np.float64))
    for _ in range(iters):
        cuts = np.concatenate([[0], np.searchsorted(xs, 0.5 * (c[1:] + c[:-1])), [len(xs)]])
        n = np.diff(cuts)
        new = (cs[cuts[1:]] - cs[cuts[:-1]])[n > 0] / n[n > 0]
        if len(new) == len(c) and np.allclose(new, c, atol=1e-9, rtol=0):
            break
        c = new
    if len(c) == 1:
        return c, np.zeros(len(x), dtype=np.int64)
    # a value on a midpoint goes to the upper group, as in the loop's cuts
    return c, np.searchsorted(0.5 * (c[1:] + c[:-1]), x, side="right").astype(np.int64)


def gmeans_1d(
    x: np.ndarray, max_k: int, min_points: int, critical: float = GMEANS_CRITICAL
) -> tuple[np.ndarray, np.ndarray]:
    """G-means (Hamerly and Elkan) on values ``x``: k grows from 1 while groups' values
    fail the Anderson-Darling test (``critical``), each such group split in two by
    2-means from ``mean +- sd sqrt(2 / pi)`` and k-means rerun on all the centres; a split
    that leaves a side with fewer than ``min_points`` values is not made, and at
    ``max_k`` the groups furthest from Gaussian are split first. Returns k-means'
    ``(centres (k,), labels (n,))`` for the final k (centres ascending)."""
    x = np.asarray(x, dtype=np.float64)
    centres = np.array([x.mean()])
    labels = np.zeros(len(x), dtype=np.int64)
    for _ in range(4 * max_k):  # k grows each round or the loop ends; bounded all the same
        if len(centres) >= max_k:
            break
        splits = []  # (A*^2, group, its two halves)
        for j, c in enumerate(centres):
            xj = x[labels == j]
            if len(xj) < 2 * min_points:
                continue
            a2 = anderson_darling(xj)
            if a2 <= critical:
                continue
            m = xj.std() * math.sqrt(2.0 / math.pi)
            halves, lab2 = kmeans_1d(xj, np.array([c - m, c + m]))
            if len(halves) == 2 and np.bincount(lab2, minlength=2).min() >= min_points:
                splits.append((a2, j, halves))
        if not splits:
            break
        splits = sorted(splits, key=lambda s: -s[0])[: max_k - len(centres)]
        split = {j for _, j, _ in splits}
        grown = [c for j, c in enumerate(centres) if j not in split] + [h for *_, hs in splits for h in hs]
        centres, labels = kmeans_1d(x, np.array(grown))
    return centres, labels


def gmm_1d(
    x: np.ndarray,
    labels: np.ndarray,
    k: int,
    min_var: float = 1.0,
    iters: int = 300,
    tol: float = 1e-8,
    bin_width: float = 0.05,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A Gaussian mixture of up to ``k`` components fitted to ``x`` by EM, started from
    the groups ``labels`` (0..k-1; an empty one starts none): ``(means, variances,
    weights, responsibilities (n, components))``, each variance at least ``min_var``.
    EM runs on the values binned ``bin_width`` wide (each bin its count's weight: a mean
    moves by well under ``bin_width / 2``); the responsibilities are each value's own."""
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    groups = [j for j in range(k) if np.any(labels == j)]  # an empty group starts no component
    mu = np.array([x[labels == j].mean() for j in groups])
    var = np.array([max(x[labels == j].var(), min_var) for j in groups])
    w = np.array([np.count_nonzero(labels == j) / n for j in groups])
    lo = math.floor(x.min() / bin_width)
    b = np.floor(x / bin_width).astype(np.int64) - lo
    cnt = np.bincount(b)
    ok = cnt > 0
    xb = (np.flatnonzero(ok) + lo + 0.5) * bin_width
    cb = cnt[ok].astype(np.float64)

    def log_joint(v: np.ndarray) -> np.ndarray:
        lp = -0.5 * (np.log(2 * np.pi * var)[None] + np.square(v[:, None] - mu[None]) / var[None])
        return lp + np.log(np.maximum(w, 1e-300))[None]

    prev = -np.inf
    for _ in range(iters):
        lp = log_joint(xb)
        top = lp.max(axis=1, keepdims=True)
        lse = top[:, 0] + np.log(np.exp(lp - top).sum(axis=1))
        r = np.exp(lp - lse[:, None]) * cb[:, None]
        ll = float(cb @ lse) / n
        nk = r.sum(axis=0) + 1e-12
        w = nk / n
        mu = (r * xb[:, None]).sum(axis=0) / nk
        var = np.maximum((r * np.square(xb[:, None] - mu[None])).sum(axis=0) / nk, min_var)
        if ll - prev < tol:
            break
        prev = ll
    lp = log_joint(x)
    top = lp.max(axis=1, keepdims=True)
    resp = np.exp(lp - top)
    return mu, var, w, resp / resp.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------- the leaf


def dbscan_labels(points: np.ndarray, eps_m: float, min_points: int) -> np.ndarray:
    """Open3D's DBSCAN labels of ``points`` (-1: noise)."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.asarray(to_o3d(points).cluster_dbscan(eps=eps_m, min_points=min_points), dtype=np.int64)


def choose_cluster(points: np.ndarray, labels: np.ndarray) -> int | None:
    """The seed's choice of a box's clusters: the label with the largest count over
    mean distance from the camera (the origin); None when every point is noise."""
    best, best_score = None, -np.inf
    for j in np.unique(labels[labels >= 0]):
        sel = points[labels == j]
        score = len(sel) / max(float(np.linalg.norm(sel, axis=1).mean()), 1e-6)
        if score > best_score:
            best, best_score = int(j), score
    return best


def upper_normals(
    points: np.ndarray, R_world_camera: np.ndarray, up_world: np.ndarray, radius_m: float, max_nn: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(N, 3)`` unit normals of ``points`` (camera frame) from their neighbourhoods'
    covariance (Open3D), in the camera frame, each signed so that its world direction
    has a non-negative component along ``up_world``; and ``(N,)`` bool, whether the
    point had a normal (Open3D gives a point with fewer than three neighbours within
    ``radius_m`` the normal ``(0, 0, 1)``, which is no normal of the surface)."""
    pc = to_o3d(points)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=radius_m, max_nn=max_nn))
    n = np.asarray(pc.normals)
    ok = ~((n[:, 0] == 0.0) & (n[:, 1] == 0.0) & (n[:, 2] == 1.0))
    up_cam = R_world_camera.T @ up_world
    return np.where((n @ up_cam < 0)[:, None], -n, n), ok


def estimate_corn_leaf(
    points: np.ndarray, R_world_camera: np.ndarray, params: CornParams | None = None
) -> CornLeafPose:
    """One leaf's rolling angles and grasp points (the module docstring), by the method
    ``params`` sets.

    Args:
        points: ``(N, 3)`` the leaf's depth points (its box's or its mask's), camera
            optical frame, metres, already within the trusted range.
        R_world_camera: ``(3, 3)`` the camera's orientation in the robot (world) frame,
            in which ``params.reference_axis`` and ``params.up`` are given.
        params: the steps' settings (default: :class:`CornParams`, the ``harvestd``
            method; :func:`method_params` for the seed's).

    Raises:
        CornLeafError: fewer than :data:`MIN_POINTS` points (before or after a step),
            a non-finite point, or no cluster.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CornLeafError(f"corn leaf: points must be (N, 3), got shape {pts.shape}")
    if not np.isfinite(pts).all():
        raise CornLeafError("corn leaf: non-finite points (NaN or inf depth got through)")
    R = np.asarray(R_world_camera, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise CornLeafError("corn leaf: R_world_camera must be a finite (3, 3) rotation")
    p = params or CornParams()
    ref = np.asarray(p.reference_axis, dtype=np.float64)
    up = np.asarray(p.up, dtype=np.float64)
    if ref.shape != (3,) or up.shape != (3,) or not (np.linalg.norm(ref) > 0 and np.linalg.norm(up) > 0):
        raise CornLeafError("corn leaf: reference_axis and up must be non-zero 3-vectors")
    ref = ref / np.linalg.norm(ref)
    pts = voxel_down(pts, p.voxel_m)
    if len(pts) < MIN_POINTS:
        raise CornLeafError(f"corn leaf: {len(pts)} points, at least {MIN_POINTS} needed")
    labels = dbscan_labels(pts, p.cluster_m, p.cluster_min_points)
    if not (labels >= 0).any():
        raise CornLeafError("corn leaf: DBSCAN found no cluster in the leaf's points")
    n_clusters = int(labels.max()) + 1
    leaf = pts[labels == choose_cluster(pts, labels)] if p.one_cluster else pts[labels >= 0]
    if len(leaf) < MIN_POINTS:
        raise CornLeafError(f"corn leaf: its cluster has {len(leaf)} points, at least {MIN_POINTS} needed")
    normals, has_normal = upper_normals(leaf, R, up, p.normal_radius_m, p.normal_max_nn)
    leaf, normals = leaf[has_normal], normals[has_normal]
    if len(leaf) < MIN_POINTS:
        raise CornLeafError(f"corn leaf: {len(leaf)} points have a normal, at least {MIN_POINTS} needed")
    ref_cam = R.T @ ref
    angles = np.degrees(np.arccos(np.clip(normals @ ref_cam, -1.0, 1.0)))
    centres, groups = gmeans_1d(angles, p.max_segments, p.min_segment_points, p.gmeans_critical)
    k = len(centres)
    mu, var, w, resp = gmm_1d(angles, groups, k)
    comp = np.argmax(resp, axis=1)
    sd = np.sqrt(var)
    # ours (off with p.max_sd_deg None and p.merge_deg 0): a wide component is a twist or
    # the normals' tails, not a part of one rolling angle; components closer than
    # p.merge_deg are one part
    kept = [j for j in np.argsort(mu) if p.max_sd_deg is None or sd[j] <= p.max_sd_deg]
    parts: list[list[int]] = []
    for j in kept:
        if parts and mu[j] - mu[parts[-1][-1]] < p.merge_deg:
            parts[-1].append(int(j))
        else:
            parts.append([int(j)])
    segments: list[CornSegment] = []
    out_labels = np.full(len(leaf), -1, dtype=np.int64)
    for part in parts:
        idx = np.flatnonzero(np.isin(comp, part))
        if len(idx) < p.min_segment_points:
            continue
        lab = dbscan_labels(leaf[idx], p.cluster_m, p.cluster_min_points)
        sizes = np.bincount(lab[lab >= 0]) if (lab >= 0).any() else np.zeros(0, dtype=np.int64)
        pieces = [int(j) for j in np.argsort(-sizes) if sizes[j] >= p.min_segment_points]
        if not p.all_pieces:
            pieces = pieces[:1]
        wp = w[part]
        m_part = float(wp @ mu[part] / wp.sum())
        sd_part = float(math.sqrt(max(wp @ (var[part] + np.square(mu[part])) / wp.sum() - m_part**2, 0.0)))
        for piece in pieces:
            sub = idx[lab == piece]
            sel = leaf[sub]
            c = sel.mean(axis=0)
            ev, evec = np.linalg.eigh(np.cov((sel - c).T))
            # the piece's own plane (not the mean of the up-signed normals, which cancel
            # on a blade near upright, where their signs flip), towards the camera
            nrm = evec[:, 0] if evec[:, 0] @ c < 0 else -evec[:, 0]
            out_labels[sub] = len(segments)
            own = angles[sub]
            segments.append(
                CornSegment(
                    rolling_angle_deg=float(np.median(own)) if p.piece_angle == "median" else m_part,
                    sd_deg=float(own.std()) if p.piece_angle == "median" else sd_part,
                    weight=float(wp.sum()),
                    grasp_point=c,
                    normal=nrm,
                    axis=evec[:, 2],
                    n_points=len(sub),
                    residual_m=float(math.sqrt(max(ev[0], 0.0))),
                )
            )
    order = sorted(range(len(segments)), key=lambda j: segments[j].rolling_angle_deg)
    remap = np.full(len(segments) + 1, -1, dtype=np.int64)  # the last entry maps -1 to -1
    remap[order] = np.arange(len(order))
    out_labels = remap[out_labels]
    return CornLeafPose(
        segments=tuple(segments[j] for j in order),
        n_points=len(leaf),
        n_clusters=n_clusters,
        k=k,
        points=leaf,
        angles_deg=angles,
        labels=out_labels,
    )
