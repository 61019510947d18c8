"""The tea estimators: from one shoot's cleaned cloud to its pose line D->C.

The tea seed's pose of a one-bud-one-leaf shoot is the line from ``D``, the centroid
of the leaf apex ``A``, the bud apex ``B`` and the lowest stem point ``C``, to ``C``
(its Fig. 1). Three estimators of that line sit side by side here, each a pure function
of the cloud and the "up" direction, selectable by name through :data:`METHODS` and
:func:`estimate`:

- ``lsq``: the seed's baseline, the unweighted least-squares 3D line (orthogonal
  regression: the principal axis through the centroid);
- ``pso-wls``: the seed's method (Eqs. 8-13): layer centroids along the up axis,
  weighted least squares ``x(z), y(z)`` with weights ``exp(alpha z)``, ``alpha`` per
  shoot by particle swarm on the boundary-distance fitness;
- ``harvestd``: ours. It does not fit an axis at all: D->C is not the cloud's axis
  (the leaf apex pulls D sideways, by tens of degrees when the leaf splays), so it
  finds the three keypoints from the cloud's shape and computes D->C from them. The
  cloud is treated as a graph: sparse points (flying pixels, stray depth) are dropped
  by a density test, the rest joined to their neighbours; C is the lowest point, and
  the two apices are the two ends of the geodesic branches that grow from it (the
  farthest point, then the point that branches off farthest from the path to it). A
  stem foot seen only as a sparse trail below a hidden stretch (the density test
  drops it) is found again among the dropped points, and C moved to its bottom. An
  optional per-point part label (1 stem, 2 bud, 3 leaf) puts C on the stem, and lets
  it see that the stem is hidden and place C below the bud by a prior stem length
  instead of at the bud's foot.

Every function works in the frame of the points it is given (camera optical frame or
world, metres) and returns a :class:`PoseLine` in that frame, its direction pointing
D->C (down the shoot, towards the stem). The readings of the seed and the measured
accuracy are in docs/tea-pose.md. The principal-axis :func:`estimate_pca` and
:class:`TeaPose` of the first pipeline stay as they were; :func:`to_tea_pose` turns a
:class:`PoseLine` into a :class:`TeaPose`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import ConvexHull, QhullError, cKDTree

from pipeline import pso
from pipeline.geometry import knn, line_distances2, line_residual_rms, perpendicular_part, principal_axis

#: part labels of a shoot's points (the simulator's ``Part`` values for the shoot)
STEM, BUD, LEAF = 1, 2, 3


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
    return TeaPose(axis, c, stem, pick, _approach(pick, axis), line_residual_rms(points, c, axis))


def _approach(pick: np.ndarray, axis: np.ndarray) -> np.ndarray:
    # The cutter comes from the camera's side, across the stem: the viewing ray to
    # the picking point with its component along the stem removed.
    ray = pick / np.linalg.norm(pick)
    approach = perpendicular_part(ray, axis)
    n = np.linalg.norm(approach)
    return ray if n < 1e-6 else approach / n


# --------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PoseLine:
    """A pose line estimated from one shoot's cloud, in the frame of that cloud (metres).

    Attributes:
        method: the :data:`METHODS` name that made it.
        point: ``(3,)`` a point on the line: D for ``harvestd``, the centroid for
            ``lsq``, the fitted line at the layers' mean height for ``pso-wls``.
        direction: ``(3,)`` unit direction, D->C sense (down the shoot; its dot product
            with "up" is negative unless the shoot lies flat).
        stem_point: ``(3,)`` the estimated lowest stem point C.
        keypoints: ``(3, 3)`` rows A, B, C for keypoint methods (``harvestd``), None
            for line fits. Without part labels A and B are the two apices in no
            particular order (D, and so the line, does not depend on which is which).
        residual_m: RMS perpendicular distance of the cloud to the line.
        info: method details (``pso-wls``: ``alpha``, ``fitness_m``, ``n_layers``;
            ``harvestd``: ``n_used``, ``stem_hidden``, ...), JSON-ready scalars.
    """

    method: str
    point: np.ndarray
    direction: np.ndarray
    stem_point: np.ndarray
    keypoints: np.ndarray | None = None
    residual_m: float = 0.0
    info: dict = field(default_factory=dict)


def to_tea_pose(line: PoseLine, pick_offset_m: float) -> TeaPose:
    """The :class:`TeaPose` of a pose line estimated in the camera optical frame: the
    picking point ``pick_offset_m`` up the line from C, the approach across the line
    from the camera's side (as :func:`estimate_pca` does)."""
    pick = line.stem_point - pick_offset_m * line.direction
    return TeaPose(
        line.direction, line.point, line.stem_point, pick, _approach(pick, line.direction), line.residual_m
    )


def with_axis(pose: TeaPose, axis: np.ndarray, points: np.ndarray, pick_offset_m: float) -> TeaPose:
    """``pose`` turned onto another ``axis`` (D->C sense) through the same ``axis_point``
    D: C moved onto the new line (its projection), the picking point ``pick_offset_m``
    up the line from there, the approach across the new line, the residual that of
    ``points`` (the cleaned cloud, same frame) to it."""
    a = _unit(np.asarray(axis, dtype=np.float64))
    c = pose.axis_point + float(np.dot(pose.stem_point - pose.axis_point, a)) * a
    pick = c - pick_offset_m * a
    residual = line_residual_rms(points, pose.axis_point, a)
    return TeaPose(a, pose.axis_point, c, pick, _approach(pick, a), residual)


# --------------------------------------------------------------------------- helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / math.sqrt(v.dot(v))  # np.linalg.norm(v) of a 1-D vector, to the bit


def _mean0(x: np.ndarray) -> np.ndarray:
    """``x.mean(axis=0)`` of a non-empty ``(N, 3)`` array, to the bit, without the
    wrapper's overhead (it costs as much as the sum on a few points)."""
    return x.sum(axis=0) / len(x)


def _dists(points: np.ndarray, p: np.ndarray) -> np.ndarray:
    """``(N,)`` distances of ``points`` ``(N, 3)`` from ``p`` ``(3,)`` (as
    ``np.linalg.norm(points - p, axis=1)``, with less overhead)."""
    v = points - p
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def _mean_near(points: np.ndarray, p: np.ndarray, radius_m: float) -> np.ndarray:
    """The mean of ``points`` ``(N, 3)`` within ``radius_m`` of ``p`` (one of them: never
    empty; ``radius_m <= 0`` gives the points at ``p`` itself)."""
    return _mean0(points[_dists(points, p) <= max(radius_m, 1e-9)])


def _stem_length(g_c: np.ndarray, g_1: np.ndarray, t1: int, t2: int) -> float:
    """The stem's length along the graph: from C to where the paths to ``T1`` and ``T2``
    part, ``(g_C(T1) + g_C(T2) - g_1(T2)) / 2`` (at least 0)."""
    return float(max(g_c[t1] + g_c[t2] - g_1[t2], 0.0) / 2.0)


def _check(points: np.ndarray, up: np.ndarray, parts: np.ndarray | None, min_points: int):
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"tea pose: points must be (N, 3), got shape {pts.shape}")
    if len(pts) < min_points:
        raise ValueError(f"tea pose: need at least {min_points} points, got {len(pts)}")
    if not np.isfinite(pts).all():
        raise ValueError("tea pose: points contain NaN or inf (drop invalid depth before estimating)")
    u = np.asarray(up, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(u) if u.shape == (3,) else 0.0
    if not (np.isfinite(n) and n > 0):
        raise ValueError(f"tea pose: up must be a non-zero (3,) vector, got {up!r}")
    lab = None
    if parts is not None:
        lab = np.asarray(parts).reshape(-1)
        if lab.shape != (len(pts),):
            raise ValueError(f"tea pose: parts must be ({len(pts)},) labels, got shape {np.shape(parts)}")
        lab = lab.astype(np.int64, copy=False)
    return pts, u / n, lab


def up_frame(up: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation whose rows are a right-handed frame ``(x', y', up)``: points
    ``p`` have coordinates ``R @ p`` in it, the third being the height along ``up``."""
    z = _unit(np.asarray(up, dtype=np.float64))
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = _unit(ref - (ref @ z) * z)
    return np.stack([x, np.cross(z, x), z])


def carry_labels(ref_points: np.ndarray, ref_labels: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Labels of ``points`` ``(M, 3)`` taken from their nearest neighbour in
    ``ref_points`` ``(N, 3)`` with ``ref_labels`` ``(N,)``: the part labels of a cloud
    after voxel down-sampling, which averages points and so loses per-point labels."""
    _, j = cKDTree(np.asarray(ref_points, dtype=np.float64)).query(np.asarray(points, dtype=np.float64))
    return np.asarray(ref_labels)[j]


# --------------------------------------------------------------------------- lsq


def fit_lsq(points: np.ndarray, up: np.ndarray, parts: np.ndarray | None = None) -> PoseLine:
    """The seed's baseline: the unweighted least-squares 3D line of the cloud.

    Orthogonal regression, i.e. the principal axis through the centroid, oriented
    against ``up``. C is where the line leaves the cloud at its lower end (the 98th
    percentile of the points' projections, so one stray point does not move it).

    Args:
        points: ``(N, 3)`` cleaned shoot cloud, metres, any frame (N >= 3).
        up: ``(3,)`` the direction opposite gravity in that frame.
        parts: ignored (accepted so that every method has the same signature).
    """
    pts, u, _ = _check(points, up, parts, 3)
    c, axes, _ = principal_axis(pts)
    d = axes[:, 0]
    if d @ u > 0:
        d = -d
    stem = c + np.percentile((pts - c) @ d, 98.0) * d
    return PoseLine("lsq", c, d, stem, None, line_residual_rms(pts, c, d))


# --------------------------------------------------------------------------- pso-wls


def layer_centroids(height: np.ndarray, xy: np.ndarray, layer_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Centroids of the points in slabs ``layer_m`` thick along ``height`` (the seed's
    longitudinal layers). ``height`` ``(N,)``, ``xy`` ``(N, 2)``; returns the
    non-empty layers' ``(L,)`` mean heights and ``(L, 2)`` mean ``xy``, bottom first."""
    k = np.floor((height - height.min()) / layer_m).astype(np.int64)
    n = np.bincount(k)
    used = n > 0
    z = np.bincount(k, height)[used] / n[used]
    x = np.bincount(k, xy[:, 0])[used] / n[used]
    y = np.bincount(k, xy[:, 1])[used] / n[used]
    return z, np.stack([x, y], axis=1)


def wls_lines(z: np.ndarray, xy: np.ndarray, alpha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least squares of ``x(z) = a_x z + b_x`` and ``y(z) = a_y z + b_y``
    (Eqs. 8-11) with weights ``exp(alpha * zn)``, for a batch of ``alpha`` at once.

    ``z`` ``(L,)`` layer heights, ``xy`` ``(L, 2)`` layer centroids, ``alpha`` ``(P,)``;
    ``zn`` is ``z`` rescaled to 0..1 over the layers (see :func:`fit_pso_wls`). Returns
    slopes ``(P, 2)`` ``(a_x, a_y)`` and intercepts ``(P, 2)`` ``(b_x, b_y)`` in the
    coordinates of ``z`` and ``xy``.
    """
    span = z.max() - z.min()
    zn = (z - z.min()) / span if span > 0 else np.zeros_like(z)
    w = np.exp(np.clip(np.asarray(alpha, dtype=np.float64)[:, None] * zn[None, :], -50.0, 50.0))
    s0 = w.sum(axis=1)
    sz = w @ z
    szz = w @ (z * z)
    sxy = w @ xy  # (P, 2)
    szxy = w @ (z[:, None] * xy)
    # normal equations A^T W A M = A^T W X with A = [z 1] (Eq. 11), solved in closed form
    det = s0 * szz - sz * sz
    det = np.where(np.abs(det) > 1e-30, det, np.inf)
    slope = (s0[:, None] * szxy - sz[:, None] * sxy) / det[:, None]
    intercept = (szz[:, None] * sxy - sz[:, None] * szxy) / det[:, None]
    return slope, intercept


def boundary_points(points: np.ndarray) -> np.ndarray:
    """Indices of the cloud's convex-hull vertices, or of every point when the hull is
    degenerate (a flat or tiny cloud). A point-to-line distance is convex in the point,
    so its maximum over any boundary set that contains the hull's vertices (Eq. 12)
    is its maximum over those vertices."""
    try:
        return ConvexHull(points).vertices
    except (QhullError, ValueError):
        return np.arange(len(points))


def fit_pso_wls(
    points: np.ndarray,
    up: np.ndarray,
    parts: np.ndarray | None = None,
    *,
    layer_m: float = 0.002,
    axis: str = "up",
    alpha_bound: float = 10.0,
    n_particles: int = 16,
    iterations: int = 25,
    seed: int = 0,
    alpha: float | None = None,
) -> PoseLine:
    """The seed's dynamic-weight adaptive estimate (Eqs. 8-13).

    The cloud is cut into layers ``layer_m`` thick along the growth axis; the layers'
    centroids are fitted by weighted least squares ``x(z)``, ``y(z)`` with weights
    ``exp(alpha zn)`` (``zn`` the layer height rescaled to 0..1 over the shoot: the
    seed's ``exp(alpha z)`` up to a constant factor, which least squares ignores, and
    a rescaling of ``alpha`` that makes it unit-free); ``alpha`` in
    ``[-alpha_bound, alpha_bound]`` minimises the largest distance from the cloud's
    boundary points to the fitted line (Eq. 12), found by PSO (Eq. 13).

    Args:
        points: ``(N, 3)`` cleaned shoot cloud, metres, any frame (N >= 3).
        up: ``(3,)`` the direction opposite gravity in that frame.
        parts: ignored.
        layer_m: layer thickness, metres.
        axis: the growth axis the layers follow: ``"up"`` (the world vertical, default)
            or ``"pca"`` (the cloud's principal axis, oriented upwards).
        alpha_bound, n_particles, iterations, seed: the swarm's search box and size;
            the same ``seed`` always gives the same ``alpha``.
        alpha: a fixed weight exponent instead of the swarm's (``alpha = 0`` is plain
            least squares on the layer centroids).

    C is the line at the lowest layer; ``point`` the line at the layers' mean height.
    """
    pts, u, _ = _check(points, up, parts, 3)
    if axis not in ("up", "pca"):
        raise ValueError(f"pso-wls: axis must be 'up' or 'pca', got {axis!r}")
    if not layer_m > 0:
        raise ValueError(f"pso-wls: layer_m must be positive, got {layer_m}")
    zaxis = u
    if axis == "pca":
        zaxis = principal_axis(pts)[1][:, 0]
        zaxis = zaxis if zaxis @ u >= 0 else -zaxis
    R = up_frame(zaxis)
    c0 = pts.mean(axis=0)
    local = (pts - c0) @ R.T  # (x', y', height)
    z, xy = layer_centroids(local[:, 2], local[:, :2], layer_m)
    if len(z) < 2:  # a shoot thinner than one layer along the axis: nothing to regress on
        line = fit_lsq(pts, u)
        return PoseLine(
            "pso-wls",
            line.point,
            line.direction,
            line.stem_point,
            None,
            line.residual_m,
            {"fallback": "lsq", "n_layers": int(len(z))},
        )
    hull = local[boundary_points(local)]

    def fitness(alpha: np.ndarray) -> np.ndarray:
        slope, icpt = wls_lines(z, xy, alpha[:, 0])
        d = np.concatenate([slope, np.ones((len(slope), 1))], axis=1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        p0 = np.concatenate([icpt, np.zeros((len(icpt), 1))], axis=1)
        r = hull[None, :, :] - p0[:, None, :]  # (P, M, 3)
        along = np.einsum("pmk,pk->pm", r, d)
        dist2 = np.einsum("pmk,pmk->pm", r, r) - along * along
        return np.sqrt(np.maximum(dist2.max(axis=1), 0.0))

    if alpha is None:
        res = pso.minimize(fitness, -alpha_bound, alpha_bound, n_particles, iterations, seed=seed)
        best, cost = res.x, res.cost
    else:
        best = np.array([float(alpha)])
        cost = float(fitness(best[None, :])[0])
    slope, icpt = wls_lines(z, xy, best)
    d_local = _unit(np.array([slope[0, 0], slope[0, 1], 1.0]))
    direction = -(R.T @ d_local)  # the fit runs up the shoot; D->C runs down

    def at(h: float) -> np.ndarray:
        return c0 + R.T @ np.array([slope[0, 0] * h + icpt[0, 0], slope[0, 1] * h + icpt[0, 1], h])

    point, stem = at(float(z.mean())), at(float(z.min()))
    info = {"alpha": float(best[0]), "fitness_m": cost, "n_layers": int(len(z)), "axis": axis}
    return PoseLine("pso-wls", point, direction, stem, None, line_residual_rms(pts, point, direction), info)


# --------------------------------------------------------------------------- harvestd


def shoot_graph(
    points: np.ndarray,
    neighbors: int = 8,
    density_k: int = 4,
    density_factor: float = 2.0,
    edge_factor: float = 2.5,
    min_fragment: int = 6,
    link_max_m: float = 0.03,
    line_ratio: float = 0.0,
    line_radius_factor: float = 4.0,
    up: np.ndarray | None = None,
    link_foot_max_m: float = 0.0,
) -> tuple[np.ndarray, csr_matrix, float, np.ndarray]:
    """The neighbourhood graph of a shoot cloud, cleaned of sparse points and connected.

    One k-d tree query gives every point's ``neighbors`` nearest. The cloud's spacing
    ``s`` is the median distance to the ``density_k``-th neighbour; points farther than
    ``density_factor * s`` from theirs are sparse (flying pixels and stray depth are;
    a surface or a 2 mm stem sampled at the spacing is not) and dropped — unless, with
    ``line_ratio > 0``, the point lies on a line of points: its 2nd neighbour within
    ``density_factor * s``, and its neighbours within ``line_radius_factor * s``
    (at least 2) spread along one direction (second principal variance at most
    ``line_ratio`` times the first). A thin stem down-sampled on a voxel grid is
    such a line, and a line's 4th neighbour is twice as far as a surface's. Kept points
    are joined to kept neighbours within ``edge_factor * s``. A shoot seen past an
    occluder falls apart into pieces: the largest is kept, and every other piece of at
    least ``min_fragment`` points is joined to it by its shortest gap if that gap is at
    most ``link_max_m`` (smaller pieces are dropped: a few surviving stray points are
    the likeliest of them) — or, with ``up``, at most ``link_foot_max_m`` if the piece
    lies wholly below the largest (its highest node under the largest's lowest): a
    stem's foot seen past a hidden stretch of the stem. A farther piece, or one as far
    beside or above the shoot, is dropped: on a segmenter's masks, a neighbour's leaf
    or bud, or the canopy the mask spilled onto.

    Returns ``(used, graph, s, piece)``: indices ``(M,)`` into ``points`` of the
    nodes, the symmetric ``(M, M)`` sparse graph of edge lengths in metres (connected),
    ``s``, and ``(M,)`` the number of nodes of the piece each node came from.
    """
    n = len(points)
    k = min(neighbors, n - 1)
    dk = min(density_k, k)
    dist, nb = knn(points, k + 1)
    dist, nb = np.ascontiguousarray(dist[:, 1:]), np.ascontiguousarray(nb[:, 1:])
    spacing = _median(dist[:, dk - 1])
    if not spacing > 0:  # duplicated points: any positive scale will do
        spacing = float(dist[dist > 0].min()) if (dist > 0).any() else 1e-3
    dense = dist[:, dk - 1] <= density_factor * spacing
    if dense.sum() < max(10, n // 4):  # too sparse to judge: keep everything
        dense[:] = True
    elif line_ratio > 0:  # a thin stem is a line of points, sparse by a surface's measure
        # candidates: sparse, 2nd neighbour near, at least 2 neighbours within the line
        # radius (the distances are sorted: the 2nd within it, or the radius is smaller)
        ci = (~dense & (dist[:, 1] <= min(density_factor, line_radius_factor) * spacing)).nonzero()[0]
        if len(ci):
            within = dist[ci] <= line_radius_factor * spacing
            nbp = points[nb[ci]] - points[ci][:, None, :]  # (C, k, 3) offsets to neighbours
            nbw = nbp * within[:, :, None]  # only the neighbours within the radius
            nn = np.count_nonzero(within, axis=1) + 1.0
            mean = nbw.sum(axis=1) / nn[:, None]  # the point itself is the origin
            cov = np.einsum("ckj,ckl->cjl", nbw, nbp) / nn[:, None, None]
            cov -= np.einsum("cj,cl->cjl", mean, mean)
            ev = np.linalg.eigvalsh(cov)  # ascending
            lin = ev[:, 1] <= line_ratio * ev[:, 2]
            dense[ci[lin]] = True
    node = np.full(n, -1)
    kept = dense.nonzero()[0]
    node[kept] = np.arange(len(kept))
    ok = dense[:, None] & dense[nb] & (dist <= edge_factor * spacing)
    flat = ok.ravel().nonzero()[0]
    src = flat // k
    dst = nb.ravel()[flat]
    # the graph is symmetric: an edge i->j whose reverse is not among j's neighbours
    # is added the other way too (a mutual pair is in the list both ways already). i is
    # among j's neighbours if it is nearer than j's farthest; a tie is looked up.
    w = dist.ravel()[flat]
    far = dist[dst, k - 1]
    mutual = w < far
    tie = (w == far).nonzero()[0]
    if len(tie):
        mutual[tie] = np.any(nb[dst[tie]] == src[tie, None], axis=1)
    back = (~mutual).nonzero()[0]
    rows = node[np.concatenate([src, dst[back]])]
    cols = node[np.concatenate([dst, src[back]])]
    vals = np.concatenate([w, w[back]])
    m = len(kept)
    graph = _csr(rows, cols, vals, m)
    # the graph is symmetric, so its strong components are its pieces; scipy finds
    # them without the transpose that directed=False builds (2.4x faster here)
    n_comp, comp = connected_components(graph, directed=True, connection="strong")
    if n_comp == 1:
        return kept, graph, spacing, np.full(m, m)
    # numbered by each piece's first node, as a breadth-first search numbers them
    _, first = np.unique(comp, return_index=True)
    label = np.empty(n_comp, dtype=np.int64)
    label[np.argsort(first)] = np.arange(n_comp)
    comp = label[comp]
    sizes = np.bincount(comp)
    in_main = comp == int(sizes.argmax())
    frag = (~in_main & (sizes[comp] >= min_fragment)).nonzero()[0]
    keep = in_main.copy()
    linked = False
    if len(frag):
        main_idx = in_main.nonzero()[0]
        gap, j = _nearest(points[kept[main_idx]], points[kept[frag]])
        # the shortest gap of each fragment: sort by (fragment, gap), take each first
        order = np.lexsort((gap, comp[frag]))
        _, first = np.unique(comp[frag][order], return_index=True)
        best = order[first]
        ok = gap[best] <= link_max_m
        if up is not None and link_foot_max_m > link_max_m:
            h = points[kept] @ np.asarray(up, dtype=np.float64)
            top = np.full(n_comp, -np.inf)
            np.maximum.at(top, comp, h)
            ok |= (gap[best] <= link_foot_max_m) & (top[comp[frag[best]]] < h[in_main].min())
        link = best[ok]
        if len(link):
            linked = True
            keep |= np.isin(comp, comp[frag[link]])
            a, b = frag[link], main_idx[j[link]]
            rows = np.concatenate([rows, a, b])
            cols = np.concatenate([cols, b, a])
            vals = np.concatenate([vals, gap[link], gap[link]])
    # the kept pieces' graph, renumbered
    sel = keep.nonzero()[0]
    new = np.full(m, -1)
    new[sel] = np.arange(len(sel))
    if linked:  # built again with the links (cheaper than slicing a sparse matrix)
        on = keep[rows]  # an edge never joins two pieces (a link joins two kept ones): one end tells
        graph = _csr(new[rows[on]], new[cols[on]], vals[on], len(sel))
    else:  # the kept rows of the graph as they are: an edge's far end tells its piece
        on = keep[graph.indices]
        indptr = np.zeros(len(sel) + 1, dtype=np.int32)
        np.cumsum(np.diff(graph.indptr)[sel], out=indptr[1:])
        graph = csr_matrix(
            (graph.data[on], new[graph.indices[on]].astype(np.int32), indptr), shape=(len(sel), len(sel))
        )
    return kept[sel], graph, spacing, sizes[comp[sel]]


def _nearest(ref: np.ndarray, queries: np.ndarray, max_pairs: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
    """For each of ``queries`` ``(Q, 3)`` its nearest of ``ref`` ``(R, 3)``: ``(distance
    (Q,), index (Q,))``. A few fragment points against a shoot's main piece: one matrix
    product beats building a k-d tree (0.6 ms) when ``Q * R`` is small; the distances
    of the pairs found are then computed directly."""
    if len(queries) * len(ref) > max_pairs:
        d, j = knn(ref, 1, queries)
        return d[:, 0], j[:, 0]
    o = queries.mean(axis=0)  # centred: the expansion below loses nothing to large coordinates
    a, b = queries - o, ref - o
    d2 = np.einsum("ij,ij->i", b, b)[None, :] - 2.0 * (a @ b.T)  # + |a|^2, the same along a row
    j = np.argmin(d2, axis=1)
    diff = queries - ref[j]
    return np.sqrt((diff * diff).sum(axis=1)), j


def _median(x: np.ndarray) -> float:
    """``np.median`` of a 1-D array of finite values, the same to the bit, by partition
    alone (``np.median`` costs as much again in checks and copies on ~1,000 values)."""
    n = len(x)
    h = n // 2
    if n % 2:
        return float(np.partition(x, h)[h])
    p = np.partition(x, (h - 1, h))
    return float((p[h - 1] + p[h]) / 2.0)


def _csr(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray, m: int) -> csr_matrix:
    """An ``(m, m)`` CSR matrix from edge lists without duplicates (built directly:
    scipy's COO route sums duplicates and costs more than the search for them), the
    edges of a row in their order in the lists."""
    # the graph's edge list is a sorted k-NN list and a short tail of reverse edges:
    # numpy's stable sort of int64 (a timsort) is fastest on it (a radix sort of 16-bit
    # keys, or sorting the tail alone and merging, cost 1.3-1.8x more)
    order = np.argsort(rows, kind="stable")
    indptr = np.zeros(m + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=m), out=indptr[1:])
    return csr_matrix((vals[order], cols[order].astype(np.int32), indptr), shape=(m, m))


def _apices(
    graph: csr_matrix, s: int, q: np.ndarray, straightness: float = 0.5
) -> tuple[np.ndarray, int, np.ndarray, int, np.ndarray, np.ndarray]:
    """From node ``s`` (C): ``(g_C, T1, g_1, T2, branch, score)``, the geodesic
    distances ``(M,)`` from C and from the first apex ``T1``, the second apex ``T2``,
    the branch excess ``g_C + g_1 - g_C(T1)`` ``(M,)`` (see :func:`fit_harvestd`) and
    the score ``T2`` maximises ``(M,)``; unreachable nodes get -1.

    The apices are picked by reach, ``g**(1 - straightness) * e**straightness`` with
    ``e`` the straight-line distance (``q``: the nodes' positions): ``T1`` is the node
    of C's greatest reach, ``T2`` the node of the greatest reach excess
    ``r_C + r_1 - r_C(T1)``. A leaf seen past a gap (a piece joined by its shortest
    link) or with a hole makes its far edge geodesically farther than its tip; the
    tip stays the farthest in reach. ``straightness=0`` picks by ``g`` alone."""
    g_c = dijkstra(graph, indices=s, min_only=True)  # one source: min_only is the same, less overhead
    g_c[~np.isfinite(g_c)] = -1.0  # the graph is connected; this only guards argmax
    b = float(straightness)
    r_c = np.maximum(g_c, 0.0) ** (1.0 - b) * _dists(q, q[s]) ** b
    t1 = int(r_c.argmax())
    g_1 = dijkstra(graph, indices=t1, min_only=True)
    ok = np.isfinite(g_1) & (g_c >= 0)
    branch = np.where(ok, g_c + g_1 - g_c[t1], -1.0)
    if b > 0:
        r_1 = np.where(ok, g_1, 0.0) ** (1.0 - b) * _dists(q, q[t1]) ** b
        score = np.where(ok, r_c + r_1 - r_c[t1], -1.0)
    else:
        score = branch
    return g_c, t1, g_1, int(score.argmax()), branch, score


def _grow_stem(
    pts: np.ndarray,
    used: np.ndarray,
    c: np.ndarray,
    axis: np.ndarray,
    up: np.ndarray,
    link_m: float,
    cone_deg: float,
    cluster_m: float = 0.0,
    min_cluster: int = 1,
) -> np.ndarray | None:
    """The points the density test dropped that continue the stem below ``c``: those
    lower than ``c`` within ``cone_deg`` of ``axis`` (C minus the apices' midpoint,
    down the shoot) and reachable from ``c`` by steps of at most ``link_m``. With
    ``cluster_m > 0`` only those in groups of at least ``min_cluster`` chained by steps
    of at most ``cluster_m`` count (a trail, not strays). A thin stem's foot is sparse
    (a 2 mm rod seen edge-on, thinned by flying-pixel removal), so the graph loses it,
    while the surface above it is dense. Returns ``(K, 3)`` (``c`` included) or None."""
    dropped = np.ones(len(pts), dtype=bool)
    dropped[used] = False
    cand = pts[dropped]
    v = cand - c
    n = np.sqrt(np.einsum("ij,ij->i", v, v))
    a = _unit(axis)
    cand = cand[(v @ up < 0) & (v @ a >= np.cos(np.radians(cone_deg)) * n)]
    if len(cand) < max(min_cluster, 1):
        return None
    nodes = np.vstack([c, cand])
    pairs = cKDTree(nodes).query_pairs(link_m, output_type="ndarray")  # (P, 2), i < j
    if not len(pairs):
        return None
    m = len(nodes)
    if cluster_m > 0 and min_cluster > 1:  # groups of candidates chained within cluster_m
        d = np.linalg.norm(nodes[pairs[:, 0]] - nodes[pairs[:, 1]], axis=1)
        close = pairs[(d <= cluster_m) & (pairs[:, 0] > 0)]
        comp = _pieces(close, m)
        kept = np.bincount(comp)[comp] >= min_cluster
        kept[0] = True
        pairs = pairs[kept[pairs[:, 0]] & kept[pairs[:, 1]]]
    comp = _pieces(pairs, m)
    return nodes[comp == comp[0]]


def _pieces(pairs: np.ndarray, m: int) -> np.ndarray:
    """``(m,)`` labels of the connected pieces of ``m`` nodes joined by ``pairs``
    ``(P, 2)``: the strong components of the symmetric graph, built directly (scipy's
    COO route with ``directed=False`` costs 3-4x more on these small graphs)."""
    rows = np.concatenate([pairs[:, 0], pairs[:, 1]])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0]])
    graph = _csr(rows, cols, np.ones(len(rows)), m)
    return connected_components(graph, directed=True, connection="strong")[1]


def _trace_stem(
    points: np.ndarray,
    up: np.ndarray,
    c: np.ndarray,
    axis: np.ndarray,
    step_m: float,
    tube_m: float,
    wide_r_m: float,
    wide_n: int,
    max_steps: int,
) -> tuple[np.ndarray, float, int]:
    """Follow a stem down from ``c`` through ``points`` (the shoot's own and its
    surroundings): each step takes the mean of the points ahead (along the current
    direction, at most ``step_m``) within ``tube_m`` of the line, then turns half-way
    to the step just made. It stops where nothing lies ahead or where the new tip has
    ``wide_n`` or more points within ``wide_r_m`` outside the tube and not above it
    (along ``up``; the shoot's own blade is): a surface (the canopy the stem grows
    from) rather than a rod. Returns ``(tip, length, steps)``."""
    tip, d = c.copy(), _unit(axis)
    length, n = 0.0, 0
    for _ in range(max_steps):
        v = points - tip
        t = v @ d
        perp2 = np.einsum("ij,ij->i", v, v) - t * t
        ahead = (t > 0.0005) & (t <= step_m) & (perp2 <= tube_m**2)
        if not ahead.any():
            break
        new = points[ahead].mean(axis=0)
        length += float(np.linalg.norm(new - tip))
        prev, tip, n = tip, new, n + 1
        w = points - tip
        tw = w @ d
        ww = np.einsum("ij,ij->i", w, w)
        beside = (ww <= wide_r_m**2) & (ww - tw * tw > tube_m**2) & (w @ up <= tube_m)
        if length > wide_r_m and np.count_nonzero(beside) >= wide_n:
            break  # on a surface: the stem's foot
        d = _unit(d + _unit(tip - prev))
    return tip, length, n


def _stem_is_surface(
    q: np.ndarray, g_c: np.ndarray, stem_length_m: float, spacing: float, max_width_m: float
) -> bool:
    """Whether what lies between C and the parting of the paths to the apices is a
    surface, not a stem: wide, and spread across as a blade is.

    Each node of a voxelised cloud stands for about ``spacing**2`` of surface, so the
    nodes within 60 % of the stem's length of C (short of the parting, where bud and
    leaf begin) cover ``n * spacing**2`` over that length: an equivalent width. A stem
    2-3 mm thick is 3-5 mm wide by that measure from one side, up to 10 mm from every
    side; a blade is wider. The measure swells where the cloud's spacing is coarser than
    the stem's sampling, so the nodes must also spread across their main direction by
    at least 2.5 mm (standard deviation; a stem's is about its radius plus its bend, a
    blade 9 mm wide has 2.6 mm). Both passed means C is the apex of a leaf hanging below
    the stem's foot. On the simulated tuning scenes (0-17, 200-211) the widest stem of a
    well-posed shoot measured 10.8 mm (one view) and 11.7 mm (three), the hanging leaves
    13.7-16.3 mm and 2.6-3.1 mm across (one view). ``max_width_m <= 0`` turns the test
    off; a stem shorter than 8.3 mm (5 mm judged) is not judged."""
    length = 0.6 * stem_length_m
    if max_width_m <= 0 or length < 0.005:
        return False
    region = (g_c >= 0) & (g_c <= length)
    n = int(np.count_nonzero(region))
    if n < 4 or n * spacing * spacing / length <= max_width_m:
        return False
    across = np.linalg.eigvalsh(np.cov(q[region].T))[1]
    return bool(across >= 0.0025**2)


def _branch_axis(
    q: np.ndarray, g_c: np.ndarray, g_t: np.ndarray, g_o: np.ndarray, t: int, c: int, frac: float
) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The axis, unit, pointing to apex ``t``, of the nodes nearer (along the graph) to
    ``t`` than to the other apex (``g_t``, ``g_o``: the geodesic distances from them) and
    within ``frac`` of ``t``'s distance to C (node ``c``): the branch without its base,
    where bud and leaf meet; with the nodes' centroid and count, ``(axis, centre, n)``.
    None with fewer than 5 such nodes."""
    sel = (g_c >= 0) & np.isfinite(g_t) & np.isfinite(g_o) & (g_t < g_o) & (g_t <= frac * g_t[c])
    n = int(np.count_nonzero(sel))
    if n < 5:
        return None
    centre, axes, _ = principal_axis(q[sel])
    a = axes[:, 0]
    return (a if (q[t] - centre) @ a >= 0 else -a), centre, n


def _bud_axis(
    graph: csr_matrix,
    q: np.ndarray,
    g_c: np.ndarray,
    g_1: np.ndarray,
    t1: int,
    t2: int,
    c: int,
    frac: float,
    up: np.ndarray,
    max_tilt_deg: float,
) -> tuple[np.ndarray, np.ndarray, int] | None:
    """The bud's axis without labels, unit, towards its apex: :func:`_branch_axis` of
    ``T2``'s branch (the leaf is the longer branch, so ``T2`` is the bud's apex), or of
    ``T1``'s when ``T2``'s leans more than ``max_tilt_deg`` from ``up`` (a leaf's does; a
    bud's does not), as ``(axis, centre, n)``; None when both do or the shoot shows one
    branch."""
    if t1 == t2:
        return None
    g_2 = dijkstra(graph, indices=t2, min_only=True)
    cos_max = math.cos(math.radians(max_tilt_deg))
    for t, g_t, g_o in ((t2, g_2, g_1), (t1, g_1, g_2)):
        b = _branch_axis(q, g_c, g_t, g_o, t, c, frac)
        if b is not None and b[0] @ up >= cos_max:
            return b
    return None


def _on_path(g_c: np.ndarray, g_1: np.ndarray, t1: int, spacing: float) -> np.ndarray:
    """``(M,)`` bool: the nodes along the shortest path C->``T1`` (their detour through
    the path, ``g_C + g_1 - g_C(T1)``, within 3 spacings)."""
    return (g_c >= 0) & (g_1 >= 0) & (g_c + g_1 - g_c[t1] <= 3.0 * spacing)


def _hidden_direction(
    start: np.ndarray,
    direction: np.ndarray,
    length: float,
    seen_through: Callable[[np.ndarray], np.ndarray] | None,
    max_turn_deg: float,
    info: dict,
    n_samples: int = 8,
    step_deg: float = 5.0,
    n_azimuths: int = 16,
) -> np.ndarray:
    """The direction of a stem no view saw, from ``start`` for ``length``: the prior
    ``direction`` (down the bud's axis, or straight down) unless a view saw through the
    segment (``seen_through(points)`` > 0 at one of ``n_samples`` points along it: that
    view's depth lies behind it, so nothing stands there). Then the stem hid elsewhere,
    in the space no view saw into: of the directions within ``max_turn_deg`` of the prior
    (rings ``step_deg`` apart, ``n_azimuths`` round each), those whose segments no view
    saw through, and their mean is taken (``info["hidden_turned_deg"]``: its angle from
    the prior; ``info["hidden_start"]``: ``start``). The mean, not the nearest: the
    prior was wrong, and the middle of the hidden cone is the better guess than its edge
    (tuning scenes, 3 views, gt masks). No direction clear: the prior
    (``info["hidden_seen_through"]`` says so either way)."""
    d = _unit(direction)
    if seen_through is None or max_turn_deg <= 0 or length <= 0:
        return d
    ts = np.linspace(1.0 / n_samples, 1.0, n_samples) * length
    if not np.any(np.asarray(seen_through(start + ts[:, None] * d)) > 0):
        return d
    info["hidden_seen_through"] = True
    e1 = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    phi = np.linspace(0.0, 2.0 * math.pi, n_azimuths, endpoint=False)
    ring = np.cos(phi)[:, None] * e1 + np.sin(phi)[:, None] * e2
    turns = np.radians(np.arange(step_deg, max_turn_deg + 1e-9, step_deg))
    cand = (np.cos(turns)[:, None, None] * d + np.sin(turns)[:, None, None] * ring).reshape(-1, 3)
    free = np.asarray(seen_through((start + ts[None, :, None] * cand[:, None, :]).reshape(-1, 3)))
    clear = ~np.any(free.reshape(len(cand), n_samples) > 0, axis=1)
    if not clear.any():
        return d
    m = _unit(cand[clear].sum(axis=0))
    info["hidden_turned_deg"] = float(np.degrees(np.arccos(np.clip(m @ d, -1.0, 1.0))))
    info["hidden_start"] = np.array(start, dtype=np.float64)  # where the turned stretch begins
    return m


def _neck(g_c: np.ndarray, g_1: np.ndarray, t1: int, spacing: float, bin_m: float = 0.002) -> int:
    """The node of the path from C to ``T1`` where the cloud is narrowest, between 30 %
    and 90 % of the way: with C on a hanging leaf's apex and ``T1`` the bud's, the
    blade's base meeting the bud's (the geodesic distance from C is cut in ``bin_m``
    slices; the slice with the fewest nodes; the path node nearest its middle)."""
    total = float(g_c[t1])
    edges = np.arange(0.3 * total, 0.9 * total + bin_m, bin_m)
    if len(edges) < 2:
        return t1
    counts = np.histogram(g_c[g_c >= 0], edges)[0]
    k = int(counts.argmin())
    mid = 0.5 * (edges[k] + edges[k + 1])
    on_path = _on_path(g_c, g_1, t1, spacing).nonzero()[0]
    return int(on_path[np.abs(g_c[on_path] - mid).argmin()])


def _far_apex(
    q: np.ndarray, h: np.ndarray, g_c: np.ndarray, s: int, t1: int, far_m: float, up_frac: float
) -> int | None:
    """With one apex found (``T1``): the node of the shoot's upper part (at least
    ``up_frac`` of the way from C's height to ``T1``'s) farthest from the line C->``T1``,
    if it is ``far_m`` or more from it — the path to ``T1`` then ran through the other
    apex (a leaf whose base is hidden, reached where it touches the bud's tip); else
    None."""
    if h[t1] <= h[s]:
        return None
    cand = ((h >= h[s] + up_frac * (h[t1] - h[s])) & (g_c >= 0)).nonzero()[0]
    if not len(cand):
        return None
    axis = q[t1] - q[s]
    perp2 = line_distances2(q[cand], q[s], axis / np.linalg.norm(axis))
    x = int(perp2.argmax())
    return int(cand[x]) if perp2[x] >= far_m**2 else None


def _part_rise(
    h: np.ndarray, g_c: np.ndarray, g_1: np.ndarray, t1: int, on_path: np.ndarray, i
) -> tuple[np.ndarray, np.ndarray]:
    """Node(s) ``i``: where their branch leaves the path C->``T1`` (geodesic distance from
    C, clipped to the path) and how far they stand above that point of the path (``h``:
    the nodes' heights; ``on_path``: :func:`_on_path`, at least two nodes)."""
    band = on_path.nonzero()[0]
    o = np.argsort(g_c[band])
    part = np.clip((g_c[i] + g_c[t1] - g_1[i]) / 2.0, 0.0, g_c[t1])
    return part, h[i] - np.interp(part, g_c[band][o], h[band][o])


def _standing_apex(
    rise: np.ndarray,
    branch: np.ndarray,
    score: np.ndarray,
    t1: int,
    t2: int,
    stand_m: float,
    *,
    min_branch_m: float = 0.005,
    score_frac: float = 0.75,
) -> int | None:
    """When ``T2`` is in doubt (one apex, an apex off the line, or a moved one) and does
    not stand ``stand_m`` above where its branch leaves the path C->``T1`` (``rise``:
    :func:`_part_rise` of every node): the node that stands highest so, if it stands
    ``stand_m`` or more on a branch excess of at least ``min_branch_m`` and scores at
    least ``score_frac`` of ``T2`` — a bud lying against its leaf, whose tip the graph
    reaches by a short detour from the leaf's path but which stands up from it; else
    None. Unreachable nodes have a negative ``branch``."""
    if t2 != t1 and rise[t2] >= stand_m:
        return None
    ok = branch >= min_branch_m
    if not ok.any():
        return None
    best = int(np.where(ok, rise, -np.inf).argmax())
    if rise[best] < stand_m or (t2 != t1 and score[best] < score_frac * score[t2]):
        return None
    return best


def _rival_apex(
    graph: csr_matrix,
    rise_of: Callable[[np.ndarray], np.ndarray],
    branch: np.ndarray,
    score: np.ndarray,
    g_c: np.ndarray,
    t2: int,
    rise_m: float,
    *,
    score_frac: float = 0.75,
    min_branch_m: float = 0.005,
) -> int | None:
    """A second branch's end that stands up where ``T2`` does not: the best-scoring node
    that scores at least ``score_frac`` of ``T2``, stands at least ``rise_m`` higher above
    where its branch leaves the path C->``T1`` than ``T2`` does (``rise_of(nodes)``: their
    :func:`_part_rise`), and ends a branch of its own — a branch excess of at least
    ``2 * min_branch_m`` from the path C->``T1`` and from the path C->``T2``; else None.
    Of two near-equal reaches the bud's tip, which stands, is the apex, not a leaf's
    margin that hangs. The rise is asked only of ``T2`` and the nodes that pass the
    score and branch tests, the distances from ``T2`` computed only when one of them
    also stands high enough."""
    near = ((branch >= 2.0 * min_branch_m) & (score >= score_frac * score[t2])).nonzero()[0]
    if not len(near):
        return None
    rise = rise_of(np.r_[near, t2])
    near = near[rise[:-1] >= rise[-1] + rise_m]
    if not len(near):
        return None
    g_2 = dijkstra(graph, indices=t2, min_only=True)
    own = g_c[near] + g_2[near] - g_c[t2]  # the excess from the path C->T2 (inf: unreachable)
    near = near[np.isfinite(own) & (g_c[near] >= 0) & (own >= 2.0 * min_branch_m)]
    return int(near[score[near].argmax()]) if len(near) else None


def _second_apex(
    q: np.ndarray,
    h: np.ndarray,
    g_c: np.ndarray,
    g_1: np.ndarray,
    t1: int,
    t2: int,
    branch: np.ndarray,
    score: np.ndarray,
    on_path: np.ndarray,
    sink_m: float,
    short_m: float,
    min_branch_m: float,
    s: int = -1,
    low_frac: float = 0.0,
    fold_frac: float = 1.0,
    fold_m: float = 0.006,
) -> int:
    """``T2``, or a better second apex when ``T2`` hangs: a branch shorter than
    ``short_m`` whose end lies more than ``sink_m`` below the point where it leaves the
    path C->``T1`` is a blob beside the stem (a patch of flying pixels, a bit of leaf
    seen past an occluder), not the bud's or the leaf's apex, which stand up from where
    they part (or, a leaf splayed flat or drooping, is longer). The second apex is then
    the best-scoring node that neither hangs so nor makes a branch shorter than
    ``2 * min_branch_m``; if there is none, ``T2``. ``on_path``: :func:`_on_path`.

    With ``low_frac > 0`` (and C's node ``s``) a short branch whose end is *low* is no
    apex either: less than ``low_frac`` of the way from C's height to ``T1``'s, at the
    foot, where bud and leaf do not reach (they begin at the stem's top). The second
    apex is then the best-scoring node that is neither low, nor hangs, nor makes a
    short branch; if there is none, ``T1`` (the shoot shows one apex).

    With ``fold_frac < 1`` a branch of any length is no apex when it leaves the path
    C->``T1`` more than ``fold_frac`` of the way to ``T1`` and its end hangs more than
    ``fold_m`` below that point: bud and leaf part at the stem's top, not near the leaf's
    tip; such a branch is a fold of the blade (its far half seen past a gap, joined near
    the tip). The second apex is then the best-scoring node that neither hangs, nor
    makes a short branch, nor is such a fold; if there is none, ``T2``."""
    if on_path.sum() < 2:
        return t2

    def part_rise(i):
        return _part_rise(h, g_c, g_1, t1, on_path, i)

    part_2, rise_2 = part_rise(t2)
    if branch[t2] >= 2.0 * short_m and not (part_2 > fold_frac * g_c[t1] and rise_2 < -fold_m):
        return t2  # a long branch that is no fold: most shoots stop here, before the arrays
    part, rise = part_rise(slice(None))
    fold = (part > fold_frac * g_c[t1]) & (rise < -fold_m)
    ok = (rise >= -sink_m) & (branch >= 2.0 * min_branch_m) & ~fold
    if fold[t2]:
        return int(np.where(ok, score, -np.inf).argmax()) if ok.any() else t2
    if low_frac > 0 and s >= 0:
        low = h - h[s] < low_frac * (h[t1] - h[s])
        if low[t2]:
            ok &= ~low
            return int(np.where(ok, score, -np.inf).argmax()) if ok.any() else t1
    if rise[t2] >= -sink_m or not ok.any():
        return t2
    return int(np.where(ok, score, -np.inf).argmax())


def _rod_end(
    q: np.ndarray,
    h: np.ndarray,
    g_c: np.ndarray,
    on_path: np.ndarray,
    s: int,
    c: np.ndarray,
    stem_length_m: float,
    off_m: float,
    tube_m: float,
    rise_m: float,
    spacing: float = 0.0,
    patch_r_m: float = 0.0,
    patch_width_m: float = 0.0,
    patch_rise: float = 0.0,
    fit: tuple[float, float] = (0.4, 0.8),
) -> int | None:
    """The node where the stem's rod ends, when C (``c``, from the lowest node ``s``)
    lies beside it: the lowest node is then not the stem's foot but a patch level with
    it (on the simulated D405, flying pixels along the lower stem's silhouette that took
    the canopy's depth: they land on the canopy round the foot, under the leaning stem).

    The stem's line is the principal axis of the nodes along the path C->``T1``
    (``on_path``, :func:`_on_path`) between ``fit[0]`` and ``fit[1]`` of the stem's
    length from C. If
    C is more than ``off_m`` from that line, the rod's end is the lowest node below
    that stretch within ``tube_m`` of the line (on the path or not: the path from a
    patch beside the foot may join the stem above the foot) — if it is at most
    ``rise_m`` above the lowest node (a stem bent away from the line leaves the tube
    higher up, and is left as it is). Higher up, up to ``patch_rise`` of the stem's
    length, when the lowest node's patch is sparse: its nodes within ``patch_r_m``
    (``spacing``: the graph's, each node standing for about ``spacing**2`` of
    surface) cover less than a strip ``patch_width_m`` wide across that ball. A
    stem's foot, bent or not, is a rod at least its own width across; the flying
    pixels that took the canopy's depth are a scatter of a few nodes.
    ``patch_width_m <= 0`` turns that off. Returns the node, or None."""
    on_line = on_path & (g_c >= fit[0] * stem_length_m) & (g_c <= fit[1] * stem_length_m)
    if np.count_nonzero(on_line) < 4:
        return None
    pts = q[on_line]
    c0 = _mean0(pts)
    v = pts - c0
    m = v.T @ v
    d = pts[g_c[on_line].argmin()] - pts[g_c[on_line].argmax()]  # the chord, then
    for _ in range(4):  # power iteration: the principal axis of an elongated rod
        d = m @ d
        d = d / max(float(np.sqrt(d @ d)), 1e-300)
    if line_distances2(c, c0, d)[0] <= off_m**2:
        return None
    below = ((g_c >= 0) & (h < h[on_line].min())).nonzero()[0]  # any node, on the path or not
    below = below[line_distances2(q[below], c0, d) <= tube_m**2]
    if not len(below):
        return None
    e = int(below[h[below].argmin()])
    rise = h[e] - h[s]
    if rise <= rise_m:
        return e
    if patch_width_m > 0 and patch_r_m > 0 and rise <= patch_rise * stem_length_m:
        d = q - q[s]
        n = int(np.count_nonzero(np.einsum("ij,ij->i", d, d) <= patch_r_m**2))
        if n * spacing * spacing / (2.0 * patch_r_m) < patch_width_m:
            return e
    return None


def fit_harvestd(
    points: np.ndarray,
    up: np.ndarray,
    parts: np.ndarray | None = None,
    *,
    neighbors: int = 8,
    density_k: int = 4,
    density_factor: float = 2.0,
    edge_factor: float = 3.0,
    min_fragment: int = 6,
    link_max_m: float = 0.03,
    link_foot_max_m: float = 0.04,
    hidden_stem_m: float = 0.022,
    min_stem_points: int = 10,
    min_bud_points: int = 5,
    min_branch_m: float = 0.005,
    c_radius_m: float = 0.003,
    apex_radius_m: float = 0.003,
    stem_grow_m: float = 0.02,
    stem_grow_cone_deg: float = 50.0,
    stem_grow_min: int = 3,
    stem_grow_cluster_m: float = 0.003,
    stem_grow_min_cluster: int = 5,
    canopy: np.ndarray | None = None,
    canopy_radius_m: float = 0.004,
    canopy_drop_max_m: float = 0.04,
    line_ratio: float = 0.1,
    line_radius_factor: float = 4.0,
    max_stem_width_m: float = 0.013,
    apex_straightness: float = 0.5,
    trace_max_stem_m: float = 0.010,
    trace_step_m: float = 0.004,
    trace_tube_m: float = 0.0025,
    trace_wide_r_m: float = 0.005,
    trace_wide_n: int = 10,
    trace_min_m: float = 0.008,
    trace_max_steps: int = 15,
    rod_off_m: float = 0.004,
    rod_tube_m: float = 0.002,
    rod_rise_m: float = 0.003,
    rod_patch_r_m: float = 0.004,
    rod_patch_width_m: float = 0.0025,
    rod_patch_rise: float = 0.2,
    rod_min_stem_m: float = 0.012,
    apex_short_m: float = 0.015,
    apex_sink_m: float = 0.001,
    apex_low_frac: float = 0.15,
    apex_fold_frac: float = 0.8,
    apex_fold_m: float = 0.006,
    apex_far_m: float = 0.010,
    apex_far_up: float = 0.5,
    apex_stand_m: float = 0.007,
    apex_rival_m: float = 0.005,
    apex_rival_frac: float = 0.75,
    bud_stem_m: float = 0.018,
    bud_axis_frac: float = 0.7,
    bud_max_tilt_deg: float = 55.0,
    bud_start_max_m: float = 0.008,
    bud_start_off_m: float = 0.005,
    bud_start_tube_m: float = 0.003,
    bud_start_rise_m: float = 0.010,
    bud_start_min_nodes: int = 40,
    trace_bud_max_deg: float = 35.0,
    seen_through: Callable[[np.ndarray], np.ndarray] | None = None,
    hidden_turn_max_deg: float = 40.0,
    grow_seen_max: float = 0.5,
) -> PoseLine:
    """Our estimate: the keypoints A, B, C from the cloud's shape, and D->C from them.

    1. :func:`shoot_graph`: drop sparse points (but keep lines of points: thin stems),
       join the rest to their neighbours.
    2. C is the lowest node along ``up`` (the stem leaves the canopy at the shoot's
       bottom; the density test has removed the flying pixels that hang below it).
    3. The geodesic (along-the-graph) distance ``g_C`` from C: its farthest node is one
       apex, ``T1``. With ``g_1`` the distance from ``T1``, the other apex ``T2``
       maximises ``g_C + g_1 - g_C(T1)``, twice the length of the branch that leaves
       the path C->T1 to reach it; the leaf and the bud are the two branches of a
       shoot, so ``T1`` and ``T2`` are A and B. (Euclidean extremes do not work: a
       point on a splayed leaf's edge is often farther from C than the bud apex.)
       "Farthest" is by reach, ``g**(1 - b) * e**b`` with ``e`` the straight-line
       distance and ``b = apex_straightness`` (0.5; 0: geodesic alone): a blade seen
       past a gap or with a hole has detours in its graph that make an edge farther
       than the tip (:func:`_apices`). A branch shorter than ``min_branch_m`` is no
       branch: the cloud is one rod (or bud and leaf seen as one), and both apices
       are ``T1`` — unless a node in the upper part of the shoot (at least
       ``apex_far_up`` of the way from C's height to ``T1``'s) lies ``apex_far_m`` or
       more from the line C->``T1``: then the path to ``T1`` ran through the other apex
       (a leaf whose base is hidden, reached where it touches the bud's tip), and that
       farthest node is ``T2`` (``info["apex_far"]``). ``apex_far_m=0`` turns it off.
    4. Each keypoint is the mean of the nodes near its extreme node (C: within
       ``c_radius_m`` along the graph; an apex: within ``apex_radius_m``), which
       takes out the surface noise and the radius of the stem at its foot.
    3b. A second apex that hangs (not after the hanging-leaf test of 10 has fired):
       when ``T2`` ends a branch shorter than ``apex_short_m`` and lies more than
       ``apex_sink_m`` below the point where its branch leaves the path C->``T1``, it
       is a blob beside the stem, not an apex (:func:`_second_apex`); ``T2`` becomes
       the best-scoring node that does not hang (``info["second_apex_moved_m"]``).
       Nor is a short branch's end at the foot: less than ``apex_low_frac`` of the way
       from C's height to ``T1``'s (bud and leaf begin at the stem's top), a second
       foot point or a blob beside it; ``T2`` becomes the best-scoring node that is
       neither low nor hangs, or, with none, the shoot has one apex (and 3's test for
       an apex off the line runs); the stem's length (9) is then measured to where the
       paths to ``T1`` and the new ``T2`` part — with one apex, the whole path to
       ``T1``, so such a shoot counts as one whose stem was seen (on the tuning shoots
       it fired on, the foot was). ``apex_short_m=0`` turns both off,
       ``apex_low_frac=0`` the second. Nor is a branch of any length an apex when it
       leaves the path C->``T1`` more than ``apex_fold_frac`` of the way to ``T1`` and
       ends more than ``apex_fold_m`` below that point (bud and leaf part at the stem's
       top): a fold of the blade joined near its tip; ``T2`` becomes the best-scoring
       node that is none of these (``apex_fold_frac=1`` turns it off).
    3c. A bud's tip standing beside the leaf (not after 10's hanging-leaf test has
       fired): when ``T2`` is in doubt — one apex, an apex off the line, or a moved one
       — and does not stand ``apex_stand_m`` above where its branch leaves the path
       C->``T1``, the node that stands highest so becomes ``T2`` if it stands
       ``apex_stand_m`` or more, on a branch excess of at least ``min_branch_m``, and
       scores at least 3/4 of ``T2``'s reach excess (:func:`_standing_apex`,
       ``info["standing_apex_moved_m"]``). A node can stand higher than its branch is
       long only when its shortest paths to C and to ``T1`` leave it different ways: a
       bud lying against its leaf, reached up the bud from C and across the leaf from
       ``T1``, whose short detour from the leaf's path hid it from 3 and 3b.
       ``apex_stand_m=0`` turns it off.
    3d. Of two near-equal second apices, the one that stands (not in doubt, not after
       10's hanging-leaf test has fired): the best-scoring node with at least
       ``apex_rival_frac`` of ``T2``'s reach excess that stands ``apex_rival_m`` or more
       higher above where its branch leaves the path C->``T1`` than ``T2`` does, and
       ends a branch of its own (an excess of ``2 * min_branch_m`` from the paths to
       ``T1`` and to ``T2``), becomes ``T2`` (:func:`_rival_apex`,
       ``info["rival_apex_moved_m"]``): the bud's tip stands up where it parts from the
       leaf, a margin of the blade that reaches about as far hangs. ``apex_rival_m=0``
       turns it off.
    4b. Rod's end (not after the hanging-leaf test of 10 has fired; with at least
       ``rod_min_stem_m`` of stem): when C lies more than ``rod_off_m`` from the stem's
       line (the nodes along the path to ``T1`` between 40 and 80 % of the stem's
       length from C), the lowest node was a patch beside the foot, level with it — on
       the simulated D405, flying pixels along the leaning stem's silhouette that took
       the canopy's depth behind it. C moves to the lowest node below that stretch
       within ``rod_tube_m`` of the line, if it is at most ``rod_rise_m`` above the
       lowest node (a stem bent off the line leaves the tube higher up and is left
       alone) — or at most ``rod_patch_rise`` of the stem's length above it when the
       lowest node's patch is sparse: its nodes within ``rod_patch_r_m`` cover less
       than a strip ``rod_patch_width_m`` wide (each node about ``spacing**2``; a
       stem's foot is a rod at least its width across, flying pixels a scatter);
       the stem's length is then measured from there (``info["rod_end_moved_m"]``:
       the distance moved). ``rod_off_m=0`` turns it off; ``rod_patch_width_m=0``
       keeps the rise limit alone.
    5. With ``parts`` (``(N,)``, 1 stem, 2 bud, 3 leaf): C is the lowest *stem* node
       when there are at least ``min_stem_points`` (a drooping leaf apex can be lower
       than the stem's foot). The labels also tell A from B, and give the bud's axis
       to 6c.
    6. Stem foot (run before the stem's continuation of 6c, not after the hanging-leaf
       test of 10 has fired): the density test drops a thin stem's sparse foot, and a hidden stretch
       above it cuts the graph, so C can sit centimetres up the stem. The dropped
       points below C within ``stem_grow_cone_deg`` of the line (C minus the apices'
       midpoint) are grouped by chains of steps of at most ``stem_grow_cluster_m``;
       groups of at least ``stem_grow_min_cluster`` are a trail (a stray point is
       not). The trail points that a chain of steps of at most ``stem_grow_m``
       reaches from C continue the stem; with at least ``stem_grow_min`` of them, C
       moves to the mean of those within ``c_radius_m`` of the lowest, and the
       distance moved counts as seen stem (``info["stem_grown_m"]``, added to
       ``stem_length_m``). A dense streak of flying pixels below the stem looks the
       same to it: with a sensor whose flying pixels survive the image-space filter
       (``pipeline.isolate.flying_pixels``) set ``stem_grow_m=0``. With
       ``seen_through``, a trail more than ``grow_seen_max`` of whose points a view saw
       past is such a streak (a stem is opaque), and is refused
       (``info["stem_grow_seen_through"]``).
    6b. Stem through the surroundings (with ``canopy``; when the cloud holds less than
       ``trace_max_stem_m`` of stem and 6 found nothing): a mask that missed a thin
       stem leaves its depth among the surroundings. :func:`_trace_stem` follows a rod
       of points down from C (steps of ``trace_step_m`` within ``trace_tube_m`` of the
       line, turning with it) until it reaches a surface; a trace of at least
       ``trace_min_m`` in 3 steps or more moves C to its end (``info["stem_traced_m"]``),
       unless it leaves the bud's axis (6c) by more than ``trace_bud_max_deg``: a stem
       continues its bud, so that rod is a twig or another shoot's stem, and 6c runs
       instead (``info["trace_refused"]``; ``trace_bud_max_deg=0`` turns the check off).
       It is not counted as seen stem: the target stays flagged. ``trace_max_stem_m=0``
       turns it off.
    6c. The stem continued (``bud_stem_m``; not after 6b or the hanging-leaf test of
       10): a stem seen over less than ``bud_stem_m`` along the graph (the stem length of
       9, the sparse foot's trail of 6 counted) is hidden in part or whole, behind its
       own leaf or an old one, and C is the bottom of what was seen, or the foot of bud
       and leaf. The stem continues the
       bud, so C moves ``bud_stem_m`` minus the seen length down the bud's axis
       (``info["stem_continued_m"]``). The bud's axis: with labels, the principal axis
       of the bud's nodes; without, of the nodes nearer ``T2`` than ``T1`` along the
       graph and within ``bud_axis_frac`` of ``T2``'s distance from C
       (:func:`_branch_axis`: the leaf is the longer branch, so ``T2`` is the bud's apex;
       on the tuning scenes, three views on ground-truth masks, ``T2`` is nearer the
       true bud apex on 95 % of the shoots); when that leans more than
       ``bud_max_tilt_deg`` from ``up`` (a bud does not: it is the leaf's branch) ``T1``'s
       branch, under the same limit. ``stem_length_m`` stays what was seen, so the
       pipeline still flags the target below ``min_stem_length_m``: the continuation
       mends the guess, not the verdict. ``bud_stem_m=0`` turns it off.
       Where it starts: a "stem" seen over less than ``bud_start_max_m`` (no sparse
       trail) that ends more than ``bud_start_off_m`` from the bud's line (the axis
       through the centroid of the nodes it was fitted to, at least
       ``bud_start_min_nodes`` of them) is a leaf's base or a fold of it hanging beside
       the stem's top, not the stem: the start moves to the lowest node within
       ``bud_start_tube_m`` of that line and at most ``bud_start_rise_m`` above the old
       C, the stem's top under the bud (``info["stem_start_moved_m"]``);
       ``bud_start_max_m=0`` turns it off.
       Where it goes (with ``seen_through``, a callable giving for ``(K, 3)`` points in
       the cloud's frame how many views saw through each; the pipeline's
       :meth:`pipeline.fuse.FusionWindow.seen_through`): a continuation that a view saw
       through is not where the stem hid, and turns into the space no view saw into
       (:func:`_hidden_direction`, at most ``hidden_turn_max_deg``); so does the hidden
       stem under a hanging leaf (10).
    7. With ``canopy`` (``(M, 3)``: the depth points round the shoot that are not its
       own, in the same frame), and the hidden-stem branch of 10 not having fired (after
       6c, from the continued C): the stem grows
       out of the canopy, and a foot hidden behind old leaves ends on the surface
       under it, so C drops to the highest canopy point within ``canopy_radius_m``
       (across ``up``) below it, if that is at most ``canopy_drop_max_m`` down. A
       visible foot already stands on that surface and barely moves.
    8. D = (A + B + C) / 3; the direction is D->C.
    9. ``info["stem_length_m"]``: the stem's length along the graph, from C to where
       the paths to the two apices part. A shoot whose foot no view saw has next to
       none (C is then the bottom of the bud or the leaf, and the line is off by
       10-20 degrees); the pipeline flags such targets (``min_stem_length_m``).
    10. Without labels: when what lies between C and that parting is as wide as a blade
       (:func:`_stem_is_surface`, ``max_stem_width_m``) and the farthest apex stands
       10 mm or more above C, C was the apex of a leaf hanging below the stem's foot
       (``info["stem_surface"]``): that node becomes A
       and the farthest apex B. If the second branch is at least 10 mm long and a rod
       (its nodes' second principal variance at most ``line_ratio`` times the first)
       it is the stem, and its end is C; else the stem went unseen: C is put
       ``hidden_stem_m`` straight below the narrowest place of the path from A to B
       (:func:`_neck`: where the blade meets the bud), and the stem length is 0 (the
       pipeline flags the target). Where that reading would make D->C point up (no
       tea stem rises from its bud and leaf: the low blade was a piece of the canopy
       the mask took in, not a leaf of the shoot's), it is refused and the shoot read
       as before (``info["upward_refused"]``). When instead ``T1`` stands less than 10 mm above C,
       the second apex 10 mm or more, and the stretch from C is a blade: C is a leaf's
       apex hanging level with the stem's foot (whose low end the density test dropped),
       ``T1``, the node farthest from it, that foot, and ``T2`` the bud's apex. If what
       lies between ``T1`` and where its paths to C and to ``T2`` part is not a blade
       too, it is the stem: ``T1``'s end is C, the old C is A, and the stem's length is
       that stretch (``info["foot_at_t1"]``).

    Args:
        points: ``(N, 3)`` cleaned shoot cloud, metres, any frame (N >= 10).
        up: ``(3,)`` the direction opposite gravity in that frame.
        parts: optional ``(N,)`` int part labels.
        neighbors, density_k, density_factor, edge_factor, min_fragment, link_max_m,
            link_foot_max_m, line_ratio, line_radius_factor:
            see :func:`shoot_graph` (``up`` is the graph's too).
        min_branch_m: shortest second branch (3).
        c_radius_m, apex_radius_m: keypoint averaging radii (4), metres; 0 takes the
            extreme nodes themselves.
        min_stem_points, min_bud_points: the labels' stem (5) and bud (6c).
        hidden_stem_m: the hidden stem under a hanging leaf (10).
        seen_through, hidden_turn_max_deg: where a stem no view saw may go (6c, 10);
            None (the default) or ``hidden_turn_max_deg=0`` keeps the priors as they are.
        grow_seen_max: with ``seen_through``, a sparse foot's trail (6) more of whose
            points than this share a view saw through is refused: flying pixels.
        bud_stem_m, bud_axis_frac, bud_max_tilt_deg: the stem continued (6c).
        bud_start_max_m, bud_start_off_m, bud_start_tube_m, bud_start_rise_m,
            bud_start_min_nodes: where the continuation starts (6c).
        stem_grow_m, stem_grow_cone_deg, stem_grow_min, stem_grow_cluster_m,
            stem_grow_min_cluster: the stem foot's recovery (6); ``stem_grow_m=0``
            turns it off.
        canopy, canopy_radius_m, canopy_drop_max_m: C down to the surface under it (7).
        max_stem_width_m: widest "stem" (equivalent width) before it is a leaf (10).
        apex_straightness: weight of the straight-line distance in the apices' reach (3).
        trace_max_stem_m, trace_step_m, trace_tube_m, trace_wide_r_m, trace_wide_n,
            trace_min_m, trace_max_steps, trace_bud_max_deg: the stem traced through the
            surroundings (6b; ``trace_wide_n`` points within ``trace_wide_r_m`` beside the
            tip, not above it, are the surface it stops on).
        rod_off_m, rod_tube_m, rod_rise_m, rod_min_stem_m, rod_patch_r_m, rod_patch_width_m,
            rod_patch_rise: the rod's end (4b); ``rod_off_m=0`` turns it off.
        apex_short_m, apex_sink_m, apex_low_frac, apex_fold_frac, apex_fold_m: a second
            apex that hangs, is low, or is a fold of the blade (3b); ``apex_short_m=0``
            turns all three off.
        apex_far_m, apex_far_up: a second apex off the line when the graph saw one (3).
        apex_stand_m: a bud's tip standing beside the leaf's path (3c); 0 turns it off.
        apex_rival_m, apex_rival_frac: of two near-equal second apices, the one that
            stands (3d); ``apex_rival_m=0`` turns it off.
    """
    pts, u, lab = _check(points, up, parts, 10)
    used, graph, spacing, _ = shoot_graph(
        pts,
        neighbors,
        density_k,
        density_factor,
        edge_factor,
        min_fragment,
        link_max_m,
        line_ratio,
        line_radius_factor,
        u,
        link_foot_max_m,
    )
    q = pts[used]
    h = q @ u
    s = int(h.argmin())
    if lab is not None:  # labels say where the stem is: C is its lowest node, not a drooping leaf's
        stem_nodes = (lab[used] == STEM).nonzero()[0]
        if len(stem_nodes) >= min_stem_points:
            s = int(stem_nodes[h[stem_nodes].argmin()])
    info: dict = {
        "n_used": int(len(used)),
        "spacing_m": spacing,
        "stem_hidden": False,
        "one_apex": False,
    }
    g_c, t1, g_1, t2, branch, score = _apices(graph, s, q, apex_straightness)
    # where the paths C->T1 and C->T2 part: the top of the stem, the bottom of bud and leaf
    info["stem_length_m"] = _stem_length(g_c, g_1, t1, t2)

    def lone_apex() -> int:  # T1 alone, unless a node lies off the line C->T1 (3)
        info["one_apex"] = True
        far = _far_apex(q, h, g_c, s, t1, apex_far_m, apex_far_up) if apex_far_m > 0 else None
        if far is None:
            return t1
        info["one_apex"] = False  # the path to T1 ran through the other apex
        info["apex_far"] = True
        return far

    if branch[t2] < 2.0 * min_branch_m:  # no second branch: a rod, or bud and leaf as one
        t2 = lone_apex()
    apex1, apex2, stem = q[t1], q[t2], q[s]
    near_c = (g_c >= 0) & (g_c <= c_radius_m)
    if c_radius_m > 0:
        stem = _mean0(q[near_c])
    if apex_radius_m > 0:
        apex1 = _mean0(q[(g_1 >= 0) & (g_1 <= apex_radius_m)])
        apex2 = _mean_near(q, q[t2], apex_radius_m)
    stands = h[t1] - h[s] >= 2.0 * min_branch_m  # the far apex 10 mm above C: not a flat blob
    if lab is None and stands and _stem_is_surface(q, g_c, info["stem_length_m"], spacing, max_stem_width_m):
        before = (apex1, apex2, stem, dict(info))  # the reading without this step
        # the "stem" is as wide as a blade: the lowest node is a drooping leaf's apex.
        # Seen from there the bud's apex is the farthest node and the second branch, if
        # it is thin, is the stem: its end is C. Else the stem went unseen, and C is put
        # hidden_stem_m below the neck of the path from the leaf's apex to the bud's.
        a_leaf = stem
        arm = branch[t2] / 2.0  # the second branch's length
        stem_like = False
        if t2 != t1 and arm >= 2.0 * min_branch_m:  # 10 mm or more: the pipeline's "seen"
            g_2 = dijkstra(graph, indices=t2, min_only=True)
            rod = q[g_2 <= arm - 0.002]  # unreachable nodes are at inf
            if len(rod) >= 4:  # a stem is a rod: its nodes spread along one direction
                ev = np.linalg.eigvalsh(np.cov(rod.T))
                stem_like = bool(ev[1] <= line_ratio * ev[2])
        if stem_like:
            stem = apex2 if c_radius_m <= 0 else q[g_2 <= c_radius_m].mean(axis=0)
            info["stem_length_m"] = float(arm)
        else:
            neck = q[_neck(g_c, g_1, t1, spacing)]
            stem = neck + hidden_stem_m * _hidden_direction(
                neck, -u, hidden_stem_m, seen_through, hidden_turn_max_deg, info
            )
            info["stem_length_m"] = 0.0
            info["stem_hidden"] = True  # C is a prior: no canopy drop, no foot recovery
        apex1, apex2 = a_leaf, apex1
        info["stem_surface"] = True
        if (stem - (apex1 + apex2 + stem) / 3.0) @ u > 0.0:
            # D->C would point up: no shoot's stem rises from its bud and leaf, so the
            # low blade was not a leaf of this shoot's hanging below its foot (a piece
            # of the canopy its mask took in); the shoot is read as it was
            apex1, apex2, stem = before[:3]
            info.clear()
            info.update(before[3])
            info["upward_refused"] = True
    elif (
        lab is None
        and not stands
        and t2 != t1
        and h[t2] - h[s] >= 2.0 * min_branch_m
        and _stem_is_surface(q, g_c, info["stem_length_m"], spacing, max_stem_width_m)
    ):
        # a leaf's apex hanging level with the stem's foot, whose low end the density
        # test dropped: the farthest node from it, T1, is that foot, not standing above
        # it, and T2 the bud's apex. When what lies between T1 and where its paths to C
        # and to T2 part is no surface, that is the stem, and T1's end is C
        length_1 = _stem_length(g_1, g_c, s, t2)
        if not _stem_is_surface(q, g_1, length_1, spacing, max_stem_width_m):
            apex1 = stem
            stem = _mean0(q[(g_1 >= 0) & (g_1 <= c_radius_m)]) if c_radius_m > 0 else q[t1]
            info["stem_length_m"] = length_1
            info["stem_surface"] = True
            info["foot_at_t1"] = True
    on_path = _on_path(g_c, g_1, t1, spacing)  # T1 stays T1 from here on
    if apex_short_m > 0 and not info.get("stem_surface"):
        t2n = _second_apex(
            q,
            h,
            g_c,
            g_1,
            t1,
            t2,
            branch,
            score,
            on_path,
            apex_sink_m,
            apex_short_m,
            min_branch_m,
            s,
            apex_low_frac,
            apex_fold_frac,
            apex_fold_m,
        )
        if t2n != t2:  # T2 was a short branch hanging below where it leaves the path, or low: not an apex
            info["second_apex_moved_m"] = float(np.linalg.norm(q[t2n] - q[t2]))
            t2 = lone_apex() if t2n == t1 else t2n  # none stands up: one apex, or one off the line
            info["stem_length_m"] = _stem_length(g_c, g_1, t1, t2)
            apex2 = _mean_near(q, q[t2], apex_radius_m)
    in_doubt = info["one_apex"] or info.get("apex_far") or "second_apex_moved_m" in info
    if apex_stand_m > 0 and in_doubt and not info.get("stem_surface") and on_path.sum() >= 2:
        _, rise = _part_rise(h, g_c, g_1, t1, on_path, slice(None))
        t2s = _standing_apex(rise, branch, score, t1, t2, apex_stand_m, min_branch_m=min_branch_m)
        if t2s is not None:  # (3c) the bud's tip, standing up beside the leaf's path
            info["standing_apex_moved_m"] = float(np.linalg.norm(q[t2s] - q[t2]))
            info["one_apex"] = False
            t2 = t2s
            info["stem_length_m"] = _stem_length(g_c, g_1, t1, t2)
            apex2 = _mean_near(q, q[t2], apex_radius_m)
    elif apex_rival_m > 0 and not in_doubt and not info.get("stem_surface") and on_path.sum() >= 2:

        def rise_of(i: np.ndarray) -> np.ndarray:
            return _part_rise(h, g_c, g_1, t1, on_path, i)[1]

        lim = dict(score_frac=apex_rival_frac, min_branch_m=min_branch_m)
        t2r = _rival_apex(graph, rise_of, branch, score, g_c, t2, apex_rival_m, **lim)
        if t2r is not None:  # (3d) of two near-equal second apices, the one that stands up
            info["rival_apex_moved_m"] = float(np.linalg.norm(q[t2r] - q[t2]))
            t2 = t2r
            info["stem_length_m"] = _stem_length(g_c, g_1, t1, t2)
            apex2 = _mean_near(q, q[t2], apex_radius_m)
    c_node = s
    if rod_off_m > 0 and not info.get("stem_surface") and info["stem_length_m"] >= rod_min_stem_m:
        e = _rod_end(
            q,
            h,
            g_c,
            on_path,
            s,
            stem,
            info["stem_length_m"],
            rod_off_m,
            rod_tube_m,
            rod_rise_m,
            spacing,
            rod_patch_r_m,
            rod_patch_width_m,
            rod_patch_rise,
        )
        if e is not None:  # C was a patch beside the stem's foot: the rod's end is C
            c_node = e
            stem = _mean_near(q, q[e], c_radius_m)
            info["rod_end_moved_m"] = float(np.linalg.norm(q[e] - q[s]))
            # the stem from the rod's end to where bud and leaf part: along the path, or
            # straight (a lower bound) when the end is off the path from the old C
            band = on_path.nonzero()[0]
            p = band[np.abs(g_c[band] - info["stem_length_m"]).argmin()]
            info["stem_length_m"] = float(
                max(info["stem_length_m"] - g_c[e], np.linalg.norm(q[p] - q[e]), 0.0)
            )
    bud_line_memo: list = []

    def bud_line() -> tuple[np.ndarray, np.ndarray, int] | None:  # (6b, 6c), found once when first asked for
        """The bud's axis, the centroid of the nodes it was fitted to, and their count."""
        if not bud_line_memo:
            if lab is None:
                b = _bud_axis(graph, q, g_c, g_1, t1, t2, c_node, bud_axis_frac, u, bud_max_tilt_deg)
            else:  # the labelled bud's principal axis
                bud = q[lab[used] == BUD]
                b = None
                if len(bud) >= min_bud_points:
                    centre, axes, _ = principal_axis(bud)
                    a = axes[:, 0]
                    b = (a if a @ u >= 0 else -a), centre, len(bud)
            bud_line_memo.append(b)
        return bud_line_memo[0]

    # stem_hidden can only come from the hanging-leaf branch
    around = None if canopy is None or not len(canopy) else np.asarray(canopy, dtype=np.float64)
    if stem_grow_m > 0 and not info.get("stem_surface"):
        grown = _grow_stem(
            pts,
            used,
            q[c_node],
            stem - (apex1 + apex2) / 2,
            u,
            stem_grow_m,
            stem_grow_cone_deg,
            stem_grow_cluster_m,
            stem_grow_min_cluster,
        )
        if grown is not None and len(grown) >= stem_grow_min and seen_through is not None:
            if np.mean(np.asarray(seen_through(grown)) > 0) > grow_seen_max:
                grown = None  # a view saw past most of the trail: flying pixels, not a stem
                info["stem_grow_seen_through"] = True
        if grown is not None and len(grown) >= stem_grow_min:
            low = grown[(grown @ u).argmin()]
            stem = _mean_near(grown, low, c_radius_m)
            info["stem_grown_m"] = float(np.linalg.norm(q[c_node] - low))
            info["stem_length_m"] += info["stem_grown_m"]  # seen stem, though sparse
    if (
        trace_max_stem_m > 0
        and around is not None
        and info["stem_length_m"] < trace_max_stem_m
        and not info.get("stem_surface")
        and "stem_grown_m" not in info
    ):  # too little stem in the cloud (a mask that missed it): look for it round the shoot
        tip, length, n_steps = _trace_stem(
            np.vstack([around, pts]),
            u,
            stem,
            stem - (apex1 + apex2) / 2,
            trace_step_m,
            trace_tube_m,
            trace_wide_r_m,
            trace_wide_n,
            trace_max_steps,
        )
        ok = length >= trace_min_m and n_steps >= 3
        if ok and trace_bud_max_deg > 0 and (b := bud_line()) is not None:
            v = stem - tip  # a stem continues the bud: a trace that turns away is something else
            if v @ v > 0 and _unit(v) @ b[0] < math.cos(math.radians(trace_bud_max_deg)):
                ok = False
                info["trace_refused"] = True
        if ok:
            stem = tip
            info["stem_traced_m"] = length  # not counted as seen: the mask did not hold it
    if lab is not None:
        lq = lab[used]
        if lq[t1] == BUD or (lq[t1] != LEAF and lq[t2] == LEAF):  # rows A (leaf), B (bud)
            apex1, apex2 = apex2, apex1
    if (
        bud_stem_m > 0
        and info["stem_length_m"] < bud_stem_m
        and not info.get("stem_surface")
        and "stem_traced_m" not in info
    ):  # too little stem seen (a sparse foot's trail counted), none traced: it goes on down the bud's axis
        b = bud_line()
        if b is not None:
            a, centre, n_bud = b
            if (
                info["stem_length_m"] < bud_start_max_m
                and "stem_grown_m" not in info
                and n_bud >= bud_start_min_nodes
                and line_distances2(stem, centre, a)[0] > bud_start_off_m**2
            ):  # a short "stem" ending beside the bud's line: C was a leaf's base, not the stem's
                near = line_distances2(q, centre, a) <= bud_start_tube_m**2
                near &= (h <= h[c_node] + bud_start_rise_m) & (g_c >= 0)
                if near.any():  # the lowest node under the bud is where the stem goes on
                    k = int(np.where(near, h, np.inf).argmin())
                    info["stem_start_moved_m"] = float(np.linalg.norm(q[k] - stem))
                    stem = _mean_near(q, q[k], c_radius_m)
            info["stem_continued_m"] = bud_stem_m - info["stem_length_m"]
            a = _hidden_direction(stem, -a, info["stem_continued_m"], seen_through, hidden_turn_max_deg, info)
            stem = stem + info["stem_continued_m"] * a
    if around is not None and not info["stem_hidden"]:
        rel = around - stem
        h = rel @ u
        below = (np.einsum("ij,ij->i", rel, rel) - h * h <= canopy_radius_m**2) & (h < 0)
        below &= h >= -canopy_drop_max_m
        if below.any():  # the stem reaches down to the surface right under C
            drop = float(h[below].max())
            stem = stem + drop * u
            info["canopy_drop_m"] = -drop
    d_point = (apex1 + apex2 + stem) / 3.0
    v = stem - d_point
    if math.sqrt(v.dot(v)) < 1e-6:  # all three keypoints together: a blob, no pose
        line = fit_lsq(pts, u)
        info["fallback"] = "lsq"
        return PoseLine("harvestd", line.point, line.direction, line.stem_point, None, line.residual_m, info)
    direction = _unit(v)
    keypoints = np.stack([apex1, apex2, stem])
    info["c_to_b_m"] = float(np.linalg.norm(apex2 - stem))  # C to the bud's apex, straight
    return PoseLine(
        "harvestd", d_point, direction, stem, keypoints, line_residual_rms(pts, d_point, direction), info
    )


def stem_seen(stem_length_m, min_stem_length_m: float, c_to_b_m=None, min_c_to_b_m: float = 0.0):
    """The pipeline's verdict on a harvestd pose (``quality.stem_seen``): enough stem
    seen (``info["stem_length_m"]``, a float or an array) for C to be the stem's foot,
    and, with ``c_to_b_m`` (``info["c_to_b_m"]``, same shape), C far enough from the
    bud's apex B for a stem and a whole bud to lie between them: where a mask stops
    short of the stem, what passes for 10-20 mm of stem is the bud's own lower part,
    and C sits a bud's length or less below B. NaN (no keypoints) passes that test."""
    seen = stem_length_m >= min_stem_length_m
    if c_to_b_m is None or min_c_to_b_m <= 0:
        return seen
    with np.errstate(invalid="ignore"):
        return seen & ~(np.asarray(c_to_b_m, dtype=np.float64) < min_c_to_b_m)


# --------------------------------------------------------------------------- registry

#: every tea pose method by name; each is ``f(points, up, parts=None, **params) -> PoseLine``
METHODS: dict[str, Callable[..., PoseLine]] = {
    "lsq": fit_lsq,
    "pso-wls": fit_pso_wls,
    "harvestd": fit_harvestd,
}


def estimate(
    method: str, points: np.ndarray, up: np.ndarray, parts: np.ndarray | None = None, **params
) -> PoseLine:
    """Run the tea pose method ``method`` (a :data:`METHODS` name) on one shoot cloud.

    Args:
        method: ``"lsq"``, ``"pso-wls"`` or ``"harvestd"``.
        points: ``(N, 3)`` cleaned shoot cloud, metres, any frame.
        up: ``(3,)`` the direction opposite gravity in the same frame (in the camera
            frame: ``-pipeline.core.down_in_camera(frame)``).
        parts: optional ``(N,)`` part labels (1 stem, 2 bud, 3 leaf); only
            ``harvestd`` reads them.
        params: the method's keyword parameters.
    """
    fn = METHODS.get(method)
    if fn is None:
        raise ValueError(f"tea pose: unknown method {method!r} (available: {', '.join(METHODS)})")
    return fn(points, up, parts, **params)
