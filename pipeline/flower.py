"""Flower pose and plucking point: the flower seed's method (its sections 2.2.2-2.2.3
and 3.3; docs/flower.md).

For one flower's cleaned cloud (camera optical frame, metres):

1. **Pose** -- principal component analysis of the cloud: its three principal vectors
   are the flower's pose. The seed draws the *main* one as the flower's vertical
   vector, along which the plucking point lies under the flower's top. A flower seen
   from above shows its face (a pansy's petals, a marigold's dome, a snapdragon
   floret's lips), and the face's points spread across it, not along it: the main
   axis is the direction of *least* spread, the face's normal. It is signed to point
   from the top down the stem (``down``: world down in the camera frame; without it,
   away from the camera).
2. **Diameter** ``d`` -- the seed: the smallest convex polygon enclosing the flower's
   points (its convex hull). We take the cloud's points projected on the plane across
   the main axis, so ``d`` is metric whatever the flower's tilt, and ``d`` the hull's
   width (the largest distance between two of its corners). The seed does not say
   which of the polygon's sizes is ``d``; on simulated flowers the width matches the
   simulator's ``d`` (the smallest circle about the axis that holds the head) within
   2.5-4.4 mm mean absolute error, twice the inscribed circle is 7-11 mm short
   (docs/flower.md, "Readings of the seed").
3. **Centre** -- the point of the polygon farthest from its boundary (the seed's
   words; for a convex polygon the centre of its largest inscribed circle), and the
   **top centre** above it: the median depth along the main axis of
   the cloud's points within ``top_radius`` of the line through the centre (the seed:
   "the center point of the flower is found among the top points of the 3D cloud").
4. **Plucking point** -- the top centre moved down the main axis by ``h = a * d + b``
   (mm), the species' line: the seed's Table 4 gives the least-squares fit of a
   flower's height on its diameter and, used for cutting, the upper bound of its 85 %
   interval (so the cut stays below the calyx); :data:`SEED_UPPER_MM` and
   :data:`SEED_FIT_MM`.

The approach is the tea profile's: across the axis from the camera's side, at the
plucking point.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from pipeline.geometry import perpendicular_part

#: the seed's Table 4: h = a * d + b (d, h in mm), the upper boundary of the 85 %
#: interval it cuts with
SEED_UPPER_MM: Mapping[str, tuple[float, float]] = {
    "pansy": (0.36, 43.20),
    "snapdragon": (0.38, 34.57),
    "marigold": (0.66, 37.91),
}
#: the same table's regression lines (the flower's height as measured, on average)
SEED_FIT_MM: Mapping[str, tuple[float, float]] = {
    "pansy": (0.36, 26.33),
    "snapdragon": (0.38, 5.33),
    "marigold": (0.66, 7.10),
}

#: fewer cleaned points than this and there is no face to take a pose from
MIN_POINTS = 10


class FlowerPoseError(ValueError):
    """A cloud the flower pose cannot be taken from (too few points, not finite, flat
    to a line)."""


@dataclass(frozen=True)
class FlowerPose:
    """One flower's pose in the frame of its cloud (metres).

    Attributes:
        axis: ``(3,)`` unit main axis, from the top centre down the stem.
        axes: ``(3, 3)`` the principal vectors as rows: the main axis, then the face's
            two directions (largest spread first).
        centroid: ``(3,)`` the cloud's centroid.
        top: ``(3,)`` the top centre.
        plucking_point: ``(3,)`` ``top + height_m * axis``.
        approach: ``(3,)`` unit direction the tool travels as it reaches the plucking
            point (across the axis, from the camera's side).
        diameter_m: ``d``, the hull's width across the axis.
        height_m: ``h`` the species' line gives for ``d``.
        inscribed_m: the diameter of the hull's largest inscribed circle (its centre is
            the flower's centre); a hull much narrower one way than the other is a
            flower seen in part.
        residual_m: RMS distance of the points from the face's plane (through the
            centroid, across the axis): how flat the face is.
        n_points: the cloud's points.
        n_top: the points the top centre was taken from.
    """

    axis: np.ndarray
    axes: np.ndarray
    centroid: np.ndarray
    top: np.ndarray
    plucking_point: np.ndarray
    approach: np.ndarray
    diameter_m: float
    height_m: float
    inscribed_m: float
    residual_m: float
    n_points: int
    n_top: int


def pluck_height_m(diameter_m: float, line_mm: tuple[float, float]) -> float:
    """``h`` in metres from ``d`` in metres by a species' line ``(a, b)``, ``h = a d + b``
    in millimetres."""
    a, b = line_mm
    return (a * 1e3 * diameter_m + b) * 1e-3


def hull_centre(xy: np.ndarray) -> tuple[np.ndarray, float, float, np.ndarray]:
    """The convex hull of ``xy`` ``(N, 2)``: ``(centre (2,), inscribed radius, width,
    corners (K, 2))``, the centre the point of the hull farthest from its boundary (its
    Chebyshev centre, where its largest inscribed circle sits) and the width the largest
    distance between two corners. Raises :class:`FlowerPoseError` for points on a line
    or fewer than three.

    The centre is where the hull, its edges all moved inwards at the same speed, shrinks
    to a point: an edge is gone when its two neighbours' moved lines meet on it, and the
    last three edges' lines meet at the centre, at the inscribed radius from each. The
    same inscribed radius as the linear programme (maximise ``r`` with ``n_i . x + r <=
    b_i`` for every edge) to 1e-13 on 2,000 random hulls (a throwaway check;
    ``tests/test_flower.py`` checks 300 against scipy's ``linprog``), in a fraction of its
    time (docs/flower.md, "Speed")."""
    try:
        hull = ConvexHull(np.asarray(xy, dtype=np.float64))
    except (QhullError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FlowerPoseError(f"flower pose: the points across the axis span no polygon ({first})") from e
    corners = hull.points[hull.vertices]  # counter-clockwise for a 2-D hull
    d = np.roll(corners, -1, axis=0) - corners
    length = np.hypot(d[:, 0], d[:, 1])
    ok = length > 1e-12
    normal = np.column_stack([d[ok, 1], -d[ok, 0]]) / length[ok, None]  # outward
    lines = [
        (float(a), float(b), float(a * x + b * y)) for (a, b), (x, y) in zip(normal, corners[ok], strict=True)
    ]
    centre, radius = _shrink_to_centre(lines)
    diff = corners[:, None, :] - corners[None, :, :]
    width = float(np.sqrt(np.max(np.einsum("ijk,ijk->ij", diff, diff))))
    return centre, radius, width, corners


def _meet(a: tuple, b: tuple, c: tuple) -> tuple[float, float, float] | None:
    """Where three edge lines ``n . x = b`` (``(nx, ny, b)``, unit outward ``n``), each
    moved inwards by ``t``, meet: ``(x, y, t)`` solving ``n_j . x + t = b_j`` (Cramer's
    rule), None where they do not (two of them parallel and the third not between)."""
    (a1, b1, d1), (a2, b2, d2), (a3, b3, d3) = a, b, c
    det = a1 * (b2 - b3) - b1 * (a2 - a3) + (a2 * b3 - a3 * b2)
    if abs(det) < 1e-15:
        return None
    x = (d1 * (b2 - b3) - b1 * (d2 - d3) + (d2 * b3 - d3 * b2)) / det
    y = (a1 * (d2 - d3) - d1 * (a2 - a3) + (a2 * d3 - a3 * d2)) / det
    t = (a1 * (b2 * d3 - b3 * d2) - b1 * (a2 * d3 - a3 * d2) + d1 * (a2 * b3 - a3 * b2)) / det
    return x, y, t


def _shrink_to_centre(lines: list[tuple[float, float, float]]) -> tuple[np.ndarray, float]:
    """The Chebyshev centre and inscribed radius of the convex polygon whose edge lines
    are ``lines`` in order round it (:func:`hull_centre`)."""
    k = len(lines)
    prev, nxt = [(i - 1) % k for i in range(k)], [(i + 1) % k for i in range(k)]
    alive, version = [True] * k, [0] * k

    def gone_at(i: int) -> float:
        m = _meet(lines[prev[i]], lines[i], lines[nxt[i]])
        return math.inf if m is None or m[2] < 0 else m[2]

    heap = [(gone_at(i), i, 0) for i in range(k)]
    heapq.heapify(heap)
    left = k
    while left > 3:
        _, i, v = heapq.heappop(heap)
        if not alive[i] or v != version[i]:
            continue  # gone already, or its time changed when a neighbour went
        alive[i] = False
        left -= 1
        p, q = prev[i], nxt[i]
        nxt[p], prev[q] = q, p
        for j in (p, q):
            version[j] += 1
            heapq.heappush(heap, (gone_at(j), j, version[j]))
    i = alive.index(True)
    m = _meet(lines[prev[i]], lines[i], lines[nxt[i]])
    if m is None:  # cannot happen for a triangle; guard against rounding all the same
        raise FlowerPoseError("flower pose: the hull has no centre")
    return np.array([m[0], m[1]]), max(m[2], 0.0)


def estimate_flower(
    points: np.ndarray,
    down: np.ndarray | None,
    height_line_mm: tuple[float, float],
    top_radius_frac: float = 0.1,
    top_radius_min_m: float = 0.002,
) -> FlowerPose:
    """The seed's pose and plucking point of one flower (the module docstring).

    Args:
        points: ``(N, 3)`` the flower's cleaned cloud, camera optical frame, metres.
        down: world down in the same frame (signs the main axis: from the top down), or
            None where it is not known (a frame without a pose): the axis then points
            away from the camera (the origin), as the stem lies behind the face it sees.
        height_line_mm: the species' ``(a, b)`` of ``h = a d + b`` in mm
            (:data:`SEED_UPPER_MM` for the seed's).
        top_radius_frac, top_radius_min_m: the top centre is taken from the points
            within ``max(top_radius_min_m, top_radius_frac * d)`` of the axis through
            the centre.

    Raises:
        FlowerPoseError: fewer than :data:`MIN_POINTS` points, a non-finite one, or a
            cloud with no spread across its axis.
    """
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise FlowerPoseError(f"flower pose: points must be (N, 3), got shape {pts.shape}")
    if len(pts) < MIN_POINTS:
        raise FlowerPoseError(f"flower pose: {len(pts)} points, at least {MIN_POINTS} needed")
    if not np.isfinite(pts).all():
        raise FlowerPoseError("flower pose: non-finite points (NaN or inf depth got through)")
    c = pts.mean(axis=0)
    if down is None:
        dn = c  # away from the camera
    else:
        dn = np.asarray(down, dtype=np.float64)
        if dn.shape != (3,) or not np.isfinite(dn).all() or np.linalg.norm(dn) == 0:
            raise FlowerPoseError(f"flower pose: down must be a non-zero (3,) vector, got {down!r}")
    w, v = np.linalg.eigh(np.cov((pts - c).T))  # ascending variances
    axis = v[:, 0]
    if axis @ dn < 0:
        axis = -axis
    e1 = v[:, 2]  # the face's widest direction
    e2 = np.cross(axis, e1)
    rel = pts - c
    xy = np.column_stack([rel @ e1, rel @ e2])
    centre, radius, width, _ = hull_centre(xy)
    if width <= 0:
        raise FlowerPoseError("flower pose: the cloud has no width across its axis")
    r_top = max(top_radius_min_m, top_radius_frac * width)
    near = np.einsum("ij,ij->i", xy - centre, xy - centre) <= r_top * r_top
    along = rel @ axis
    if not near.any():  # the centre fell in a hole of the face: the nearest points
        k = np.argsort(np.einsum("ij,ij->i", xy - centre, xy - centre))[: max(3, len(pts) // 50)]
        near = np.zeros(len(pts), dtype=bool)
        near[k] = True
    top = c + centre[0] * e1 + centre[1] * e2 + float(np.median(along[near])) * axis
    h = pluck_height_m(width, height_line_mm)
    pluck = top + h * axis
    ray = pluck / np.linalg.norm(pluck)
    approach = perpendicular_part(ray, axis)
    n = np.linalg.norm(approach)
    approach = ray if n < 1e-6 else approach / n
    return FlowerPose(
        axis=axis,
        axes=np.stack([axis, e1, e2]),
        centroid=c,
        top=top,
        plucking_point=pluck,
        approach=approach,
        diameter_m=width,
        height_m=h,
        inscribed_m=2.0 * radius,
        residual_m=float(math.sqrt(max(w[0], 0.0))),
        n_points=len(pts),
        n_top=int(near.sum()),
    )
