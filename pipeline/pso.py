"""A small, vectorised particle-swarm optimiser (the tea seed's Eq. 13), box-bounded.

The tea seed tunes one weight exponent per shoot with PSO; this is the textbook
global-best swarm with inertia, written so that the cost function is called once per
iteration with every particle at once (``(n_particles, dim)`` in, ``(n_particles,)``
out) and no Python loop runs over particles. It is seeded, so a given problem always
gives the same answer. pyswarms is not used: it is unmaintained, and one scalar does
not need it.

Update (Eq. 13), per particle ``i`` and iteration ``t``::

    v <- beta v + c1 r1 (pbest_i - s) + c2 r2 (gbest - s)
    s <- clip(s + v, lower, upper)

with ``r1, r2`` uniform in [0, 1) per particle and dimension.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PSOResult:
    """Outcome of :func:`minimize`.

    ``x`` is the best position found ``(dim,)``, ``cost`` its cost, ``n_evaluations``
    the number of particle evaluations (particles x (iterations + 1)), ``history`` the
    best cost after each iteration ``(iterations + 1,)``, non-increasing.
    """

    x: np.ndarray
    cost: float
    n_evaluations: int
    history: np.ndarray


def minimize(
    cost: Callable[[np.ndarray], np.ndarray],
    lower: np.ndarray | float,
    upper: np.ndarray | float,
    n_particles: int = 16,
    iterations: int = 25,
    inertia: float = 0.7,
    c1: float = 1.5,
    c2: float = 1.5,
    max_speed: float = 0.25,
    seed: int = 0,
    tol: float = 0.0,
    patience: int = 0,
) -> PSOResult:
    """Minimise ``cost`` over the box ``[lower, upper]`` with a global-best swarm.

    Args:
        cost: ``(n_particles, dim)`` positions -> ``(n_particles,)`` costs; non-finite
            costs count as +inf.
        lower, upper: ``(dim,)`` bounds (or scalars for ``dim = 1``), ``lower < upper``.
        n_particles, iterations: swarm size and number of updates.
        inertia, c1, c2: Eq. 13's beta (inertia weight) and the cognitive and social
            learning factors.
        max_speed: velocity limit per dimension as a fraction of the box width.
        seed: seed of the generator of the initial swarm and of ``r1, r2``.
        tol, patience: stop early once the best cost has improved by less than
            ``tol`` over ``patience`` iterations (``patience = 0`` never stops early).

    Particles start uniformly spread over the box (a stratified draw, so even a small
    swarm covers it) with zero velocity.
    """
    lo = np.atleast_1d(np.asarray(lower, dtype=np.float64))
    hi = np.atleast_1d(np.asarray(upper, dtype=np.float64))
    if lo.shape != hi.shape or lo.ndim != 1 or np.any(~(lo < hi)):
        raise ValueError(f"pso.minimize: need lower < upper of the same (dim,) shape, got {lo} {hi}")
    if n_particles < 1 or iterations < 0:
        raise ValueError(
            f"pso.minimize: need n_particles >= 1 and iterations >= 0, got {n_particles}, {iterations}"
        )
    dim = lo.size
    width = hi - lo
    rng = np.random.default_rng(seed)
    # stratified start: particle k in stratum k of each dimension, strata shuffled per dimension
    strata = np.argsort(rng.random((n_particles, dim)), axis=0)
    x = lo + width * (strata + rng.random((n_particles, dim))) / n_particles
    v = np.zeros_like(x)
    vmax = max_speed * width

    def evaluate(pos: np.ndarray) -> np.ndarray:
        c = np.asarray(cost(pos), dtype=np.float64).reshape(n_particles)
        return np.where(np.isfinite(c), c, np.inf)

    f = evaluate(x)
    pbest, pbest_f = x.copy(), f.copy()
    g = int(np.argmin(pbest_f))
    history = [pbest_f[g]]
    n_eval = n_particles
    for _ in range(iterations):
        r1 = rng.random((n_particles, dim))
        r2 = rng.random((n_particles, dim))
        v = inertia * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x)
        np.clip(v, -vmax, vmax, out=v)
        x = np.clip(x + v, lo, hi)
        f = evaluate(x)
        n_eval += n_particles
        better = f < pbest_f
        pbest[better], pbest_f[better] = x[better], f[better]
        g = int(np.argmin(pbest_f))
        history.append(pbest_f[g])
        if patience and len(history) > patience and history[-1 - patience] - history[-1] <= tol:
            break
    return PSOResult(pbest[g].copy(), float(pbest_f[g]), n_eval, np.asarray(history))
