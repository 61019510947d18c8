"""Image-space flying-pixel rejection: mixed depths on an edge go, surfaces and a thin stem stay."""

from __future__ import annotations

import numpy as np

from pipeline.isolate import depth_support, flying_pixels


def stem_over_canopy(rng):
    """A 3 px wide stem 0.30 m away over a canopy at 0.40 m, with the stereo camera's
    flying pixels: depths drawn between the two on the pixels beside the stem."""
    z = np.full((60, 80), 0.40, np.float32)
    z[:, 39:42] = 0.30
    fly = np.zeros_like(z, dtype=bool)
    fly[:, [38, 42]] = rng.random((60, 2)) < 0.6
    z[fly] = rng.uniform(0.31, 0.39, fly.sum())
    z[0, 0] = np.nan
    return z, fly


def test_support_counts_neighbours_at_the_same_depth():
    z = np.full((5, 5), 0.3, np.float32)
    z[2, 2] = 0.35
    s = depth_support(z, 0.003, 0.0)
    assert s[2, 2] == 0 and s[0, 0] == 3 and s[1, 1] == 7 and s[0, 2] == 5


def test_flying_pixels_go_and_the_stem_and_canopy_stay():
    z, fly = stem_over_canopy(np.random.default_rng(0))
    drop = flying_pixels(z, 0.003, 0.01, 2)
    assert drop[fly].mean() > 0.95
    assert not drop[:, 39:42].any() and not drop[:, :30].any()
    assert not drop[0, 0]  # no depth, nothing to drop


def test_min_support_zero_drops_nothing():
    z, _ = stem_over_canopy(np.random.default_rng(1))
    assert not flying_pixels(z, 0.003, 0.01, 0).any()
