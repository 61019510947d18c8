"""Pose-line metrics (tea seed Eqs. 18-21) on cases worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.metrics import angle_error_deg, bootstrap_mean_ci, line_distance, mad, summarize

X, Y, Z = np.eye(3)


# --------------------------------------------------------------------------- angle (Eq. 18)


def test_angle_of_perpendicular_and_equal_directions():
    assert angle_error_deg(X, Y) == pytest.approx(90.0)
    assert angle_error_deg(X, 7.0 * X) == pytest.approx(0.0, abs=1e-12)


def test_angle_at_45_and_60_degrees_ignores_lengths():
    assert angle_error_deg(X, X + Y) == pytest.approx(45.0)
    assert angle_error_deg(3 * X, [1.0, np.sqrt(3.0), 0.0]) == pytest.approx(60.0)


def test_directed_angle_tells_an_upside_down_line_from_a_right_one():
    # the pose line D->C has a sense: pointing up the shoot is a 180-degree error
    assert angle_error_deg(Z, -Z) == pytest.approx(180.0)
    assert angle_error_deg(Z, -Z, directed=False) == pytest.approx(0.0, abs=1e-12)
    assert angle_error_deg(X, -(X + Y)) == pytest.approx(135.0)
    assert angle_error_deg(X, -(X + Y), directed=False) == pytest.approx(45.0)


def test_angle_is_exact_for_tiny_angles():
    # arccos of a rounded cosine would give ~1e-6 degrees of noise here
    tiny = np.radians(1e-7)
    assert angle_error_deg(X, [np.cos(tiny), np.sin(tiny), 0.0]) == pytest.approx(1e-7, rel=1e-6)


def test_angle_broadcasts_over_shoots():
    est = np.array([X, Y, -X])
    np.testing.assert_allclose(angle_error_deg(est, X), [0.0, 90.0, 180.0], atol=1e-12)


def test_angle_refuses_a_zero_direction():
    with pytest.raises(ValueError, match="zero-length"):
        angle_error_deg(np.zeros(3), X)


# --------------------------------------------------------------------------- distance (Eq. 19)


def test_skew_lines_distance_is_their_common_perpendicular():
    # the x axis, and the line through (0, 0, 2) along y: closest points (0,0,0) and (0,0,2)
    assert line_distance([5.0, 0, 0], X, [0, -3.0, 2.0], Y) == pytest.approx(2.0)
    # a skew pair at 45 degrees: x axis and the line through (0, 1.5, 0) along (1, 0, 1)
    assert line_distance(np.zeros(3), 4 * X, [0.0, 1.5, 0.0], X + Z) == pytest.approx(1.5)


def test_distance_does_not_depend_on_the_sign_of_the_directions():
    d1 = line_distance(np.zeros(3), X, [0.0, 0, 2.0], Y)
    d2 = line_distance(np.zeros(3), -X, [0.0, 0, 2.0], Y)
    d3 = line_distance([0.0, 0, 2.0], Y, np.zeros(3), X)
    assert d1 == pytest.approx(2.0) and d2 == pytest.approx(2.0) and d3 == pytest.approx(2.0)


def test_intersecting_lines_are_at_distance_zero():
    # both pass through (1, 2, 3)
    p = np.array([1.0, 2.0, 3.0])
    assert line_distance(p - 2 * X, X, p + Y + Z, Y + Z) == pytest.approx(0.0, abs=1e-12)


def test_parallel_lines_use_the_point_to_line_distance():
    # the formula is 0/0 here; the answer is the 3-4-5 offset between the lines
    assert line_distance(np.zeros(3), X, [10.0, 3.0, 4.0], X) == pytest.approx(5.0)
    assert line_distance(np.zeros(3), X, [-2.0, 3.0, 4.0], -2.5 * X) == pytest.approx(5.0)
    assert line_distance(np.zeros(3), X, [4.0, 0.0, 0.0], X) == pytest.approx(0.0)


def test_nearly_parallel_lines_do_not_blow_up():
    eps = 1e-12
    d = line_distance(np.zeros(3), X, [0.0, 3.0, 4.0], [1.0, eps, 0.0])
    assert d == pytest.approx(5.0, rel=1e-6)


def test_distance_broadcasts_over_shoots():
    d = line_distance(
        np.zeros((3, 3)), np.array([X, X, X]), np.array([[0, 0, 2.0], [0, 3, 4.0], [1, 0, 0]]), Y
    )
    np.testing.assert_allclose(d, [2.0, 4.0, 0.0])


# --------------------------------------------------------------------------- summaries (Eqs. 20-21)


def test_mad_is_the_median_of_absolute_deviations_from_the_median():
    # median 3; deviations 2, 1, 0, 1, 97 -> median 1 (the outlier does not move it)
    assert mad([1, 2, 3, 4, 100]) == 1.0
    # median 2; deviations 1, 1, 0, 0, 2, 4, 7 -> 1
    assert mad([1, 1, 2, 2, 4, 6, 9]) == 1.0
    # even count: median 2.5; deviations 1.5, 0.5, 0.5, 1.5 -> 1.0
    assert mad([1.0, 2.0, 3.0, 4.0]) == 1.0
    assert mad([7.0]) == 0.0


def test_summary_of_a_small_set():
    s = summarize([1.0, 2.0, 3.0, 4.0, 100.0])
    assert (s.n, s.max, s.mean, s.median, s.mad) == (5, 100.0, 22.0, 3.0, 1.0)
    assert s.as_dict()["ci95_mean"] == list(s.ci95_mean)


def test_bootstrap_interval_contains_the_mean_and_is_reproducible():
    x = np.random.default_rng(5).gamma(2.0, 1.5, size=60)
    lo, hi = bootstrap_mean_ci(x, seed=3)
    assert lo < x.mean() < hi
    assert (lo, hi) == bootstrap_mean_ci(x, seed=3)
    # ~ mean +- 1.96 standard errors for a sample this size
    se = x.std(ddof=1) / np.sqrt(len(x))
    assert hi - lo == pytest.approx(2 * 1.96 * se, rel=0.2)


def test_bootstrap_interval_narrows_with_more_shoots():
    rng = np.random.default_rng(1)
    small, large = rng.normal(3.0, 1.0, 20), rng.normal(3.0, 1.0, 500)
    w_small = np.subtract(*bootstrap_mean_ci(small)[::-1])
    w_large = np.subtract(*bootstrap_mean_ci(large)[::-1])
    assert w_large < 0.4 * w_small


def test_one_value_has_a_zero_width_interval():
    assert bootstrap_mean_ci([2.5]) == (2.5, 2.5)


def test_summary_refuses_missing_estimates():
    with pytest.raises(ValueError, match="non-finite"):
        summarize([1.0, np.nan])
    with pytest.raises(ValueError, match="no errors"):
        summarize([])
