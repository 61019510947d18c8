"""The tea pose bound (tools/tea_pose_bound.py): how much of a stem a cloud holds, and
where an estimator that knew the seen stem exactly would put C."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from service.eval_tea import Benchmark
from sim_drivers.tea import Keypoints, ShootGeometry

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("tea_pose_bound", REPO / "tools" / "tea_pose_bound.py")
bound = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bound)


def _stem(length_m: float = 0.03, diameter_m: float = 0.002) -> ShootGeometry:
    """A straight stem leaning 30 deg in x from C at the origin, with a bud above it."""
    d = np.array([np.sin(np.radians(30)), 0.0, np.cos(np.radians(30))])
    C = np.zeros(3)
    top = C + length_m * d
    kp = Keypoints.from_abc(top + [0.03, 0.0, 0.02], top + 0.02 * d, C)
    return ShootGeometry(
        instance_id=1,
        keypoints=kp,
        stem_axis=C + np.outer(np.linspace(0, length_m, 8), d),
        bud_axis=d,
        leaf_axis=np.array([1.0, 0.0, 0.0]),
        stem_length_m=length_m,
        stem_diameter_m=diameter_m,
        bud_length_m=0.02,
        bud_diameter_m=0.005,
        leaf_length_m=0.035,
        leaf_width_m=0.015,
        splay_deg=40.0,
        growth_tilt_deg=30.0,
    )


def _surface(g: ShootGeometry, lo_m: float, hi_m: float, n: int, rng) -> np.ndarray:
    """``n`` points on the stem's surface between arc lengths ``lo_m`` and ``hi_m``."""
    d = g.bud_axis
    e1 = np.cross(d, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    t = rng.uniform(lo_m, hi_m, n)
    a = rng.uniform(0, 2 * np.pi, n)
    r = g.stem_diameter_m / 2
    return np.outer(t, d) + r * (np.outer(np.cos(a), e1) + np.outer(np.sin(a), e2))


def test_the_lowest_seen_stem_point_is_read_off_the_stem_axis():
    rng = np.random.default_rng(0)
    g = _stem()
    upper = _surface(g, 0.010, 0.029, 200, rng)
    leaf = np.array([[0.004, 0.0, 0.002], [0.005, 0.001, 0.0]])  # beside the foot, 4-5 mm off the axis
    assert bound.seen_stem_bottom(np.vstack([upper, leaf]), g) == pytest.approx(0.010, abs=3e-4)
    whole = _surface(g, 0.0, 0.029, 300, rng)
    assert bound.seen_stem_bottom(whole, g) < 5e-4
    # nothing on the stem, or only its top 2 mm (where the bud sits): none of it seen
    assert bound.seen_stem_bottom(leaf, g) == pytest.approx(0.03, abs=1e-3)
    assert bound.seen_stem_bottom(_surface(g, 0.0285, 0.03, 20, rng), g) == pytest.approx(0.03, abs=1e-3)
    assert bound.seen_stem_bottom(np.zeros((0, 3)), g) == pytest.approx(0.03, abs=1e-3)


def test_the_bounds_c_follows_the_seen_stem_with_the_prior():
    g = _stem(length_m=0.03)
    d = g.bud_axis
    # the foot seen: C itself
    assert np.allclose(bound.bound_stem_point(g, 0.001, 0.018), g.keypoints.C)
    # 10 mm seen (bottom 20 mm up): 8 mm more down the axis, 12 mm above C
    assert np.allclose(bound.bound_stem_point(g, 0.020, 0.018), 0.012 * d, atol=1e-4)
    # 22 mm seen, more than the prior: the lowest point seen
    assert np.allclose(bound.bound_stem_point(g, 0.008, 0.018), 0.008 * d, atol=1e-4)
    # a prior longer than the stem: past C along the axis
    assert np.allclose(bound.bound_stem_point(g, 0.025, 0.040), -0.010 * d, atol=1e-4)


def test_a_scene_run_reports_every_shoot_with_the_foot_seen_bound_exact():
    """One scene, one view: every shoot gets a row; where the foot was seen the bound's
    C is the true C, so with the true apices its angle is 0; where it was not, the
    prior guesses the hidden length, and the angle is not 0."""
    r = bound.run(Benchmark(seed=3, scenes=1, views=1), 0.018)
    assert r["n"] >= 15 and len(r["shoots"]) == r["n"]
    seen = [x for x in r["shoots"] if x["lowest_seen_mm"] <= 1.5]
    hidden = [x for x in r["shoots"] if x["lowest_seen_mm"] > 1.5]
    assert seen and hidden
    assert max(x["bound_true_apices_deg"] for x in seen) < 1e-6
    assert min(x["bound_true_apices_deg"] for x in hidden) > 1e-6
    for x in r["shoots"]:
        assert np.isfinite([x["harvestd_deg"], x["bound_deg"], x["bound_harvestd_apices_deg"]]).all()
    assert r["bound"]["mean"] < r["harvestd"]["mean"]


def test_the_figure_marks_the_shoots_above_the_line(tmp_path):
    """Two shoots: one under 7.5 deg (drawn blue), one above it (drawn red, named)."""
    import cv2

    shoots = [
        {"shoot": "1/1", "harvestd_deg": 1.0, "bound_deg": 0.5},
        {"shoot": "1/2", "harvestd_deg": 12.0, "bound_deg": 0.3},
    ]
    r = {"benchmark": {"seed": 1, "scenes": 1, "views": 3}, "n": 2, "shoots": shoots}
    path = tmp_path / "bound.png"
    bound.draw_figure(r, str(path))
    img = cv2.imread(str(path))
    assert img.shape == (560, 560, 3)
    red = (img[:, :, 2] > 180) & (img[:, :, 0] < 80) & (img[:, :, 1] < 80)
    blue = (img[:, :, 0] > 150) & (img[:, :, 2] < 60)
    assert red.sum() > 20 and blue.sum() > 10
    # the red shoot is drawn above the 7.5 deg line: in the upper part of the plot
    assert np.nonzero(red)[0].min() < 560 // 2
    with pytest.raises(OSError):
        bound.draw_figure(r, str(tmp_path / "no" / "such" / "dir" / "x.png"))
