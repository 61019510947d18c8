"""harvestd with the shoot's surroundings: a stem foot hidden behind old leaves ends on
the canopy surface under it, and C is put there."""

from __future__ import annotations

import numpy as np

from pipeline.tea import estimate

UP = np.array([0.0, 0.0, 1.0])


def shoot_on_canopy(rng, hidden_to_m: float):
    """A vertical stem from C = origin up 25 mm, seen only above ``hidden_to_m``; a bud
    on up to 45 mm and a leaf blade splayed 40 deg; a canopy plane at z = 0 round it
    (the shoot's own footprint left out)."""

    def rod(z0, z1, r, n, tilt_x=0.0):
        t = rng.uniform(z0, z1, n)
        a = rng.uniform(0, 2 * np.pi, n)
        return np.column_stack([r * np.cos(a) + tilt_x * (t - z0), r * np.sin(a), t])

    stem = rod(hidden_to_m, 0.025, 0.0012, 150)
    bud = rod(0.025, 0.045, 0.0022, 500)
    s = rng.uniform(0, 0.035, 900)
    w = rng.uniform(-0.008, 0.008, 900) * np.sin(np.pi * s / 0.035)
    leaf = np.column_stack([s * np.sin(np.radians(40)), w, 0.025 + s * np.cos(np.radians(40))])
    xy = rng.uniform(-0.03, 0.03, (4000, 2))
    canopy = np.column_stack([xy, rng.normal(0, 3e-4, 4000)])
    canopy = canopy[np.hypot(canopy[:, 0], canopy[:, 1]) > 0.003]
    A, B, C = leaf[np.argmax(leaf[:, 2])], np.array([0.0, 0.0, 0.045]), np.zeros(3)
    return np.vstack([stem, bud, leaf]), canopy, A, B, C


def test_a_hidden_stem_foot_is_put_on_the_canopy_under_it():
    pts, canopy, *_ = shoot_on_canopy(np.random.default_rng(0), hidden_to_m=0.015)
    blind = estimate("harvestd", pts, UP, bud_stem_m=0.0)  # the stem not continued (6c)
    told = estimate("harvestd", pts, UP, canopy=canopy, bud_stem_m=0.0)
    assert blind.stem_point[2] > 0.013  # the lowest visible point
    assert abs(told.stem_point[2]) < 0.002 and told.info["canopy_drop_m"] > 0.013
    # continued down the bud's axis to 18 mm of stem first, then dropped the rest
    both = estimate("harvestd", pts, UP, canopy=canopy)
    assert both.info["stem_continued_m"] > 0.002 and both.info["canopy_drop_m"] > 0.005
    assert abs(both.stem_point[2]) < 0.002


def test_a_visible_foot_on_the_canopy_barely_moves():
    pts, canopy, *_ = shoot_on_canopy(np.random.default_rng(1), hidden_to_m=0.0005)
    blind = estimate("harvestd", pts, UP)
    told = estimate("harvestd", pts, UP, canopy=canopy)
    assert np.linalg.norm(told.stem_point - blind.stem_point) < 0.002


def test_a_surface_too_far_below_or_beside_is_ignored():
    pts, canopy, *_ = shoot_on_canopy(np.random.default_rng(2), hidden_to_m=0.015)
    blind = estimate("harvestd", pts, UP)
    deep = estimate("harvestd", pts, UP, canopy=canopy - [0, 0, 0.05])
    beside = estimate("harvestd", pts, UP, canopy=canopy[np.hypot(canopy[:, 0], canopy[:, 1]) > 0.01])
    for line in (deep, beside):
        np.testing.assert_allclose(line.stem_point, blind.stem_point)
        assert "canopy_drop_m" not in line.info


def test_a_stem_the_mask_missed_is_traced_through_the_surroundings():
    """A mask that holds bud and leaf but not the stem (the bundled model misses thin
    stems): the stem's depth is among the surroundings, above the canopy. Traced from
    the cloud's bottom through the surroundings, C ends at the stem's foot on the
    canopy; the traced stem is not counted as seen (the target stays flagged)."""
    for seed in range(3, 7):
        rng = np.random.default_rng(seed)
        pts, canopy, A, B, C = shoot_on_canopy(rng, hidden_to_m=0.0005)
        own = pts[pts[:, 2] >= 0.025]  # bud and leaf only
        stem = pts[(pts[:, 2] < 0.025) & (np.hypot(pts[:, 0], pts[:, 1]) < 0.002)]
        around = np.vstack([canopy, stem[::3]])  # the surroundings are sampled coarser
        traced = estimate("harvestd", own, UP, canopy=around)
        off = estimate("harvestd", own, UP, canopy=around, trace_max_stem_m=0.0, bud_stem_m=0.0)
        assert traced.info["stem_traced_m"] > 0.015, seed
        # it stops where the canopy is within reach, a few mm above the surface
        assert np.linalg.norm(traced.stem_point - C) < 0.004, seed
        # with the trace off C stays at the bud's foot, 15 mm and more above the traced C
        assert off.stem_point[2] > 0.02, seed
        assert off.stem_point[2] - traced.stem_point[2] > 0.015, seed
        assert traced.info["stem_length_m"] < 0.010  # flagged: the stem was not in its mask


def test_a_trace_that_turns_away_from_the_bud_is_refused():
    """A rod among the surroundings leaving the foot of bud and leaf 30 deg off the
    bud's axis (a twig, another shoot's stem), with the shoot's own stem hidden: the
    trace follows it unless it may not turn more than ``trace_bud_max_deg`` from the
    bud's axis; refused, the stem is continued down the bud's axis instead."""
    tilt = np.radians(30.0)
    down, across = np.array([np.sin(tilt), 0.0, -np.cos(tilt)]), np.array([np.cos(tilt), 0.0, np.sin(tilt)])
    for seed in (3, 7):
        rng = np.random.default_rng(seed)
        pts, canopy, A, B, C = shoot_on_canopy(rng, hidden_to_m=0.0005)
        own = pts[pts[:, 2] >= 0.025]  # the stem hidden
        t, a = rng.uniform(0, 0.03, 120), rng.uniform(0, 2 * np.pi, 120)
        rod = np.array([0, 0, 0.025]) + np.outer(t, down)
        rod += 0.0012 * (np.outer(np.cos(a), across) + np.outer(np.sin(a), [0.0, 1.0, 0.0]))
        around = np.vstack([canopy, rod[rod[:, 2] > 0.001][::3]])
        strict = estimate("harvestd", own, UP, canopy=around, trace_bud_max_deg=20.0)
        loose = estimate("harvestd", own, UP, canopy=around, trace_bud_max_deg=35.0)
        assert loose.info["stem_traced_m"] > 0.02 and np.linalg.norm(loose.stem_point - C) > 0.01, seed
        assert strict.info["trace_refused"] and "stem_traced_m" not in strict.info, seed
        assert strict.info["stem_continued_m"] > 0.01 and np.linalg.norm(strict.stem_point - C) < 0.002, seed


def test_no_stem_round_the_shoot_no_trace():
    """Bud and leaf over a canopy with nothing between: no trace (the canopy rule puts
    C on the surface under the cloud instead)."""
    rng = np.random.default_rng(4)
    pts, canopy, *_ = shoot_on_canopy(rng, hidden_to_m=0.0005)
    own = pts[pts[:, 2] >= 0.025]
    line = estimate("harvestd", own, UP, canopy=canopy)
    assert "stem_traced_m" not in line.info
