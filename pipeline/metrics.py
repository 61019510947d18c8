"""Pose-line error metrics of the tea seed (Eqs. 18-21) and their summaries.

A pose is a 3D line: a point on it and a direction. Two poses are compared by the
angle between their directions (Eq. 18) and by the shortest distance between the two
infinite lines (Eq. 19); a set of per-shoot errors is summarised by its maximum,
mean, median and median absolute deviation (Eqs. 20-21), and the mean gets a
bootstrap confidence interval so that two methods measured on a few dozen shoots
can be told apart honestly.

Readings of the seed chosen here (see docs/tea-pose.md):

- Eq. 18 is printed without an absolute value, ``arccos(u1.u2 / |u1||u2|)``: that is
  the *directed* angle, 0..180 degrees, and the tea pose line D->C has a sense (it
  points down the shoot, to the cut). :func:`angle_error_deg` reports the directed
  angle by default; ``directed=False`` gives the undirected line angle
  ``arccos(|u1.u2| / |u1||u2|)``, 0..90 degrees. For every estimator here the sense
  is fixed by gravity, so the two agree unless an estimate points up the shoot.
- Eq. 19's numerator is signed as printed; a distance is its absolute value. When the
  lines are parallel ``u1 x u2`` vanishes and the formula is 0/0: the distance is then
  the distance from a point of one line to the other.
- Eqs. 20-21 print the mean as a bare sum; it is the mean (the seed's tables are
  means). The "median absolute deviation" is ``median(|x - median(x)|)`` as the
  equations write it, unscaled (no 1.4826 normal-consistency factor).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

#: |u1 x u2| / (|u1||u2|) below this (sine of ~0.006 degrees) counts as parallel
_PARALLEL_SIN = 1e-7


def _as_vectors(v: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"{name}: expected (..., 3) vectors, got shape {a.shape}")
    return a


def angle_error_deg(u1: np.ndarray, u2: np.ndarray, directed: bool = True) -> np.ndarray:
    """Angle between direction vectors, degrees (Eq. 18).

    Args:
        u1, u2: ``(..., 3)`` directions (any length but zero), broadcast together.
        directed: True for the angle between the directions, 0..180; False for the
            angle between the lines they span, 0..90.

    Returns:
        ``(...)`` float64 degrees (a 0-d array for single vectors).
    """
    a, b = _as_vectors(u1, "u1"), _as_vectors(u2, "u2")
    na, nb = np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1)
    if np.any(na == 0) or np.any(nb == 0):
        raise ValueError("angle_error_deg: zero-length direction")
    # atan2(|a x b|, a.b) is exact near 0 and 180 degrees where arccos loses digits
    dot = np.sum(a * b, axis=-1)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    if not directed:
        dot = np.abs(dot)
    return np.degrees(np.arctan2(cross, dot))


def line_distance(p1: np.ndarray, u1: np.ndarray, p2: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Shortest distance between the infinite lines ``p1 + s u1`` and ``p2 + t u2`` (Eq. 19).

    ``d = |(u1 x u2) . (p2 - p1)| / |u1 x u2|``; for parallel lines (the cross product
    vanishes) the distance from ``p2`` to the first line, ``|u1 x (p2 - p1)| / |u1|``.

    Args:
        p1, p2: ``(..., 3)`` a point on each line (same unit as the result, e.g. metres).
        u1, u2: ``(..., 3)`` their directions (non-zero, any length); all four broadcast.

    Returns:
        ``(...)`` float64 distances, in the unit of the points.
    """
    p1, u1 = _as_vectors(p1, "p1"), _as_vectors(u1, "u1")
    p2, u2 = _as_vectors(p2, "p2"), _as_vectors(u2, "u2")
    mn = p2 - p1
    n = np.cross(u1, u2)
    n_len = np.linalg.norm(n, axis=-1)
    n1 = np.linalg.norm(u1, axis=-1)
    n2 = np.linalg.norm(u2, axis=-1)
    if np.any(n1 == 0) or np.any(n2 == 0):
        raise ValueError("line_distance: zero-length direction")
    parallel = n_len <= _PARALLEL_SIN * n1 * n2
    skew = np.abs(np.sum(n * mn, axis=-1)) / np.where(parallel, 1.0, n_len)
    point_to_line = np.linalg.norm(np.cross(u1, mn), axis=-1) / n1
    return np.where(parallel, point_to_line, skew)


def mad(x: np.ndarray) -> float:
    """Median absolute deviation from the median, ``median(|x - median(x)|)`` (Eqs.
    20-21), unscaled, of a ``(N,)`` sample (N >= 1)."""
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError("mad: empty sample")
    return float(np.median(np.abs(a - np.median(a))))


def bootstrap_mean_ci(
    x: np.ndarray, level: float = 0.95, n_resamples: int = 2000, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap confidence interval of the mean of a ``(N,)`` sample.

    All resamples are drawn at once (an ``(n_resamples, N)`` index array), from a
    generator seeded with ``seed``, so the interval is reproducible. Returns
    ``(low, high)``; for one value both are that value.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError("bootstrap_mean_ci: empty sample")
    if not 0 < level < 1:
        raise ValueError(f"bootstrap_mean_ci: level must be in (0, 1), got {level}")
    rng = np.random.default_rng(seed)
    means = a[rng.integers(0, a.size, size=(n_resamples, a.size))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


@dataclass(frozen=True)
class ErrorSummary:
    """Summary of per-shoot errors (Eqs. 20-21), in the unit of the errors.

    ``mad`` is ``median(|x - median(x)|)``; ``ci95_mean`` the seeded percentile
    bootstrap 95 % interval of the mean; ``n`` the number of shoots.
    """

    n: int
    max: float
    mean: float
    median: float
    mad: float
    ci95_mean: tuple[float, float]

    def as_dict(self) -> dict:
        d = asdict(self)
        d["ci95_mean"] = list(self.ci95_mean)
        return d


def summarize(x: np.ndarray, seed: int = 0, n_resamples: int = 2000) -> ErrorSummary:
    """Max / mean / median / MAD and the bootstrap 95 % CI of the mean of ``(N,)`` errors.

    Non-finite values are refused: a failed estimate must be counted by the caller,
    not silently dropped from the statistics.
    """
    a = np.asarray(x, dtype=np.float64).ravel()
    if a.size == 0:
        raise ValueError("summarize: no errors to summarise")
    if not np.all(np.isfinite(a)):
        raise ValueError("summarize: non-finite errors (count failed estimates separately)")
    return ErrorSummary(
        n=int(a.size),
        max=float(a.max()),
        mean=float(a.mean()),
        median=float(np.median(a)),
        mad=mad(a),
        ci95_mean=bootstrap_mean_ci(a, 0.95, n_resamples, seed),
    )
