"""Tea pose methods (lsq, pso-wls, harvestd) pinned on analytic clouds and on the
simulator, plus the particle swarm they use.

Analytic clouds have exact answers: a noisy cylinder (its axis), a bent rod (its
chord), and one-bud-one-leaf shoots built here from a stem tube, a bud spindle and a
flat leaf blade splayed away from the bud (their keypoints A, B, C, so the seed's
line D->C). The simulator gives the real thing: shoots back-projected from a noisy
D405 frame through the pipeline's own isolation and cleaning, measured against the
ground truth the simulator keeps beside the frame.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import find_objects
from scipy.spatial.transform import Rotation

from pipeline import pso
from pipeline.clean import clean
from pipeline.config import PipelineConfig
from pipeline.geometry import line_residual_rms
from pipeline.instances import Instance
from pipeline.isolate import backproject_instance
from pipeline.metrics import angle_error_deg, line_distance
from pipeline.tea import (
    BUD,
    LEAF,
    METHODS,
    STEM,
    PoseLine,
    _part_rise,
    _rival_apex,
    _standing_apex,
    carry_labels,
    estimate,
    fit_pso_wls,
    layer_centroids,
    shoot_graph,
    stem_seen,
    to_tea_pose,
    up_frame,
    wls_lines,
)

UP = np.array([0.0, 0.0, 1.0])


def unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def tilted(tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    t, a = np.radians(tilt_deg), np.radians(azimuth_deg)
    return np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), np.cos(t)])


def basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing ``axis`` to an orthonormal frame."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = unit(ref - (ref @ axis) * axis)
    return e1, np.cross(axis, e1)


def tube(rng, centre_fn, length: float, radius: float, n: int) -> np.ndarray:
    """``n`` points on a tube of ``radius`` around the curve ``centre_fn(s)``,
    ``s`` in 0..1 (``centre_fn`` returns ``(n, 3)`` and the unit tangent frame)."""
    s = rng.uniform(0.0, 1.0, n)
    theta = rng.uniform(0.0, 2 * np.pi, n)
    centre, e1, e2 = centre_fn(s)
    return centre + radius * (np.cos(theta)[:, None] * e1 + np.sin(theta)[:, None] * e2)


def cylinder(rng, axis, length=0.05, radius=0.0012, n=1500, noise=1e-4, base=(0.1, -0.05, 0.3)):
    axis = unit(axis)
    e1, e2 = basis(axis)

    def centre(s):
        return np.asarray(base) + np.outer(s * length, axis), e1, e2

    pts = tube(rng, centre, length, radius, n)
    return pts + rng.normal(0.0, noise, pts.shape)


def shoot(
    rng,
    tilt_deg=15.0,
    azimuth_deg=30.0,
    splay_deg=45.0,
    stem_m=0.028,
    bud_m=0.020,
    leaf_m=0.040,
    leaf_w=0.018,
    noise=1.5e-4,
    density=1.0,
):
    """A one-bud-one-leaf shoot in the world frame (z up): ``(points (N, 3), parts (N,),
    A, B, C)``; about one point per mm^2 of surface (``density``)."""
    C = np.array([0.02, 0.45, 0.0])
    g = tilted(tilt_deg, azimuth_deg)
    e1, e2 = basis(g)
    n_stem = int(density * 2 * np.pi * 1.2 * stem_m * 1e3)
    stem = tube(rng, lambda s: (C + np.outer(s * stem_m, g), e1, e2), stem_m, 0.0012, n_stem)
    top = C + stem_m * g
    # bud: a spindle 2.5 mm in radius at its widest, pointed at the apex
    n_bud = int(density * 2 * np.pi * 1.8 * bud_m * 1e3)
    s = rng.uniform(0.0, 1.0, n_bud)
    r = 0.0025 * np.sin(np.pi * np.clip(0.15 + 0.85 * s, 0, 1)) ** 0.8
    th = rng.uniform(0, 2 * np.pi, n_bud)
    bud = top + np.outer(s * bud_m, g) + r[:, None] * (np.cos(th)[:, None] * e1 + np.sin(th)[:, None] * e2)
    B = top + bud_m * g
    # leaf: a flat pointed blade from 88 % up the stem, splayed from the bud axis
    q = unit(np.cos(rng.uniform(0, 2 * np.pi)) * e1 + np.sin(rng.uniform(0, 2 * np.pi)) * e2)
    q = unit(q - (q @ g) * g)
    u = np.cos(np.radians(splay_deg)) * g + np.sin(np.radians(splay_deg)) * q
    lateral = unit(np.cross(u, q))
    attach = C + 0.88 * stem_m * g
    n_leaf = int(density * 0.6 * leaf_m * leaf_w * 1e6)
    x = rng.uniform(0.0, 1.0, n_leaf)
    half = 0.5 * leaf_w * np.sin(np.pi * x) ** 0.7
    y = rng.uniform(-1.0, 1.0, n_leaf) * half
    leaf = attach + np.outer(x * leaf_m, u) + np.outer(y, lateral)
    A = attach + leaf_m * u
    pts = np.concatenate([stem, bud, leaf])
    parts = np.concatenate([np.full(len(stem), STEM), np.full(len(bud), BUD), np.full(len(leaf), LEAF)])
    return pts + rng.normal(0.0, noise, pts.shape), parts, A, B, C


def pose_line_truth(A, B, C) -> tuple[np.ndarray, np.ndarray]:
    D = (A + B + C) / 3.0
    return D, unit(C - D)


# --------------------------------------------------------------------------- registry and API


def test_every_method_is_registered_and_returns_a_down_pointing_unit_line():
    pts, parts, *_ = shoot(np.random.default_rng(0))
    assert set(METHODS) == {"lsq", "pso-wls", "harvestd"}
    for name in METHODS:
        line = estimate(name, pts, UP, parts)
        assert isinstance(line, PoseLine) and line.method == name
        assert np.linalg.norm(line.direction) == pytest.approx(1.0)
        assert line.direction @ UP < 0, name  # D->C runs down the shoot
        assert line.point.shape == line.stem_point.shape == (3,)
        # the residual is the cloud's RMS distance to the line it reports
        assert line.residual_m == pytest.approx(line_residual_rms(pts, line.point, line.direction), rel=1e-9)
        assert 0 < line.residual_m < 0.02, name


def test_unknown_method_and_bad_inputs_are_refused_with_a_reason():
    pts, *_ = shoot(np.random.default_rng(0))
    with pytest.raises(ValueError, match="unknown method 'pca'.*lsq, pso-wls, harvestd"):
        estimate("pca", pts, UP)
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        estimate("lsq", pts[:, :2], UP)
    bad = pts.copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        estimate("harvestd", bad, UP)
    with pytest.raises(ValueError, match="up must be"):
        estimate("pso-wls", pts, np.zeros(3))
    with pytest.raises(ValueError, match="parts must be"):
        estimate("harvestd", pts, UP, np.ones(5))
    with pytest.raises(ValueError, match="at least 10 points"):
        estimate("harvestd", pts[:6], UP)


@pytest.mark.parametrize("name", sorted(METHODS))
def test_methods_work_in_any_frame(name):
    """Rotating and moving the cloud together with "up" moves the line with them."""
    pts, parts, *_ = shoot(np.random.default_rng(3))
    R = Rotation.from_euler("xyz", [40, -70, 25], degrees=True).as_matrix()
    t = np.array([0.3, -0.1, 0.25])
    a = estimate(name, pts, UP, parts)
    b = estimate(name, pts @ R.T + t, R @ UP, parts)
    assert angle_error_deg(R @ a.direction, b.direction) < 0.05
    np.testing.assert_allclose(R @ a.stem_point + t, b.stem_point, atol=2e-4)


def test_to_tea_pose_puts_the_picking_point_up_the_line_from_c():
    pts, parts, *_ = shoot(np.random.default_rng(1))
    cam = pts + np.array([0.0, 0.0, 0.3])  # a camera 0.3 m away, looking along +z
    line = estimate("harvestd", cam, UP, parts)
    pose = to_tea_pose(line, 0.005)
    np.testing.assert_allclose(pose.pick_point, line.stem_point - 0.005 * line.direction)
    assert abs(pose.approach @ pose.axis) < 1e-9 and np.linalg.norm(pose.approach) == pytest.approx(1.0)


def test_labels_follow_points_through_down_sampling():
    ref = np.array([[0.0, 0, 0], [0.01, 0, 0], [0.02, 0, 0]])
    labels = np.array([STEM, BUD, LEAF])
    np.testing.assert_array_equal(carry_labels(ref, labels, ref[[2, 0]] + 1e-4), [LEAF, STEM])


# --------------------------------------------------------------------------- analytic clouds


@pytest.mark.parametrize("name", sorted(METHODS))
@pytest.mark.parametrize("tilt", [0.0, 25.0])
def test_a_noisy_cylinder_gives_its_axis(name, tilt):
    rng = np.random.default_rng(int(tilt))
    axis = tilted(tilt, 120.0)
    pts = cylinder(rng, axis)
    line = estimate(name, pts, UP)
    # a straight rod has its apices at the top: D->C runs down the axis
    assert angle_error_deg(line.direction, -axis) < 2.0
    assert line_distance(line.point, line.direction, pts.mean(axis=0), axis) < 1.5e-3


@pytest.mark.parametrize("name", sorted(METHODS))
def test_a_bent_shoot_gives_its_chord(name):
    """A stem bowed by 4 mm over 50 mm: every method follows the chord, not the bow."""
    rng = np.random.default_rng(7)
    g = tilted(20.0, 60.0)
    e1, e2 = basis(g)
    length, bow = 0.05, 0.004

    def centre(s):
        c = np.outer(s * length, g) + np.outer(4 * bow * s * (1 - s), e1)
        tangent = unit(length * g[None] + np.outer(4 * bow * (1 - 2 * s), e1))
        n1 = np.cross(tangent, e2)
        return c, n1 / np.linalg.norm(n1, axis=1, keepdims=True), np.broadcast_to(e2, c.shape)

    pts = tube(rng, centre, length, 0.0012, 2000) + rng.normal(0, 1e-4, (2000, 3))
    line = estimate(name, pts, UP)
    assert angle_error_deg(line.direction, -g) < 4.0


def test_harvestd_finds_the_keypoints_of_a_shoot_and_lsq_does_not():
    rng = np.random.default_rng(11)
    harvestd, lsq, pso_wls = [], [], []
    for k in range(8):
        tilt, az, splay = rng.uniform(0, 30), rng.uniform(0, 360), rng.uniform(30, 60)
        pts, parts, A, B, C = shoot(rng, tilt, az, splay)
        D, d = pose_line_truth(A, B, C)
        line = estimate("harvestd", pts, UP)
        harvestd.append(float(angle_error_deg(line.direction, d)))
        lsq.append(float(angle_error_deg(estimate("lsq", pts, UP).direction, d)))
        pso_wls.append(float(angle_error_deg(estimate("pso-wls", pts, UP).direction, d)))
        # the keypoints themselves: C at the stem's foot, the two apices at A and B
        apices = line.keypoints[:2]
        assert np.linalg.norm(line.stem_point - C) < 3e-3, k
        assert min(np.linalg.norm(apices - A, axis=1)) < 3e-3, k
        assert min(np.linalg.norm(apices - B, axis=1)) < 3e-3, k
        assert line_distance(line.point, line.direction, D, d) < 1.5e-3
    assert max(harvestd) < 4.0
    assert np.mean(harvestd) < 0.25 * np.mean(lsq)
    assert np.mean(harvestd) < 0.5 * np.mean(pso_wls)
    # the splayed leaf is what fools an axis fit: tens of degrees
    assert np.mean(lsq) > 10.0


def test_part_labels_name_the_apices():
    pts, parts, A, B, C = shoot(np.random.default_rng(4), splay_deg=50.0)
    line = estimate("harvestd", pts, UP, parts)
    np.testing.assert_allclose(line.keypoints[0], A, atol=3e-3)  # row 0 is A (leaf)
    np.testing.assert_allclose(line.keypoints[1], B, atol=3e-3)
    np.testing.assert_allclose(line.keypoints[2], C, atol=3e-3)


def test_a_hidden_stem_is_continued_down_the_bud_with_or_without_parts():
    rng = np.random.default_rng(9)
    pts, parts, A, B, C = shoot(rng, tilt_deg=20.0, splay_deg=40.0, stem_m=0.024)
    seen = parts != STEM  # the stem is behind an old leaf: only bud and leaf are seen
    D, d = pose_line_truth(A, B, C)
    cut = estimate("harvestd", pts[seen], UP, bud_stem_m=0.0)  # C at the foot of bud and leaf
    blind = estimate("harvestd", pts[seen], UP, bud_stem_m=0.024)
    told = estimate("harvestd", pts[seen], UP, parts[seen], bud_stem_m=0.024)
    assert np.linalg.norm(cut.stem_point - C) > 0.018  # C at the foot of bud and leaf, 22 mm up
    for line in (blind, told):
        # the seen stem stays what it was: the pipeline still flags the target
        assert line.info["stem_length_m"] < PipelineConfig().min_stem_length_m
        assert line.info["stem_continued_m"] > 0.014  # the seen stem was under 10 mm
        assert np.linalg.norm(line.stem_point - C) < 4e-3
        assert angle_error_deg(line.direction, d) < 0.3 * angle_error_deg(cut.direction, d)


def test_the_stem_is_not_continued_along_a_branch_that_leans_like_no_bud():
    # a shoot lying 70 deg from vertical: its bud's axis leans past bud_max_tilt_deg (55)
    pts, parts, A, B, C = shoot(np.random.default_rng(9), tilt_deg=70.0, splay_deg=40.0, stem_m=0.024)
    seen = parts != STEM
    assert "stem_continued_m" not in estimate("harvestd", pts[seen], UP, bud_stem_m=0.024).info
    assert (
        "stem_continued_m" in estimate("harvestd", pts[seen], UP, bud_stem_m=0.024, bud_max_tilt_deg=80).info
    )


def test_when_t2s_branch_leans_like_a_leaf_the_stem_is_continued_along_t1s():
    # a bud longer than its leaf (T1 is the bud's apex) and the leaf splayed flat: T2's
    # branch leans past 55 deg, so the stem goes on along T1's, the bud's
    for seed in range(3):
        pts, parts, A, B, C = shoot(
            np.random.default_rng(seed),
            tilt_deg=10.0,
            splay_deg=65.0,
            stem_m=0.024,
            bud_m=0.035,
            leaf_m=0.022,
        )
        seen = parts != STEM
        d = pose_line_truth(A, B, C)[1]
        line = estimate("harvestd", pts[seen], UP, bud_stem_m=0.024)
        along_t2 = estimate("harvestd", pts[seen], UP, bud_stem_m=0.024, bud_max_tilt_deg=89.0)
        assert np.linalg.norm(line.stem_point - C) < 3e-3, seed
        assert np.linalg.norm(along_t2.stem_point - C) > 0.015, seed  # down the leaf's axis
        assert angle_error_deg(line.direction, d) < 4.0
        assert angle_error_deg(along_t2.direction, d) > 20.0


@pytest.mark.parametrize("seed", [0, 4, 8])
def test_a_short_stem_ending_beside_the_buds_line_is_continued_from_under_the_bud(seed):
    """Only the stem's top 3 mm in view, and a fold of the leaf's base hanging 2 mm
    lower, 6.5 mm to the side: the lowest node is on the leaf, not the stem, and the
    stem continued from there runs beside the true one. The start moves to the lowest
    node within 3 mm of the bud's line: the stem's top, under the bud."""
    rng = np.random.default_rng(seed)
    stem_m = 0.024
    pts, parts, A, B, C = shoot(rng, 15.0, 30.0, 45.0, stem_m=stem_m, bud_m=0.02, leaf_m=0.035)
    g = tilted(15.0, 30.0)
    seen = ~((parts == STEM) & ((pts - C) @ g < stem_m - 0.003))
    base = pts[(parts == LEAF) & (np.linalg.norm(pts - (C + 0.88 * stem_m * g), axis=1) < 0.006)]
    fold = base - 0.002 * UP + 0.0065 * unit(np.cross(g, A - C))
    cloud = np.vstack([pts[seen], fold])
    _, d = pose_line_truth(A, B, C)
    line = estimate("harvestd", cloud, UP)
    beside = estimate("harvestd", cloud, UP, bud_start_max_m=0.0)  # the rule off
    assert "stem_start_moved_m" not in beside.info and angle_error_deg(beside.direction, d) > 9.0
    assert line.info["stem_start_moved_m"] > 0.005 and line.info["stem_length_m"] < 0.008
    assert angle_error_deg(line.direction, d) < angle_error_deg(beside.direction, d) - 4.0
    assert angle_error_deg(line.direction, d) < 6.0


def test_a_stem_seen_long_enough_is_not_continued():
    pts, parts, A, B, C = shoot(np.random.default_rng(9), tilt_deg=20.0, splay_deg=40.0, stem_m=0.024)
    line = estimate("harvestd", pts, UP)
    assert line.info["stem_length_m"] > 0.018 and "stem_continued_m" not in line.info
    assert np.linalg.norm(line.stem_point - C) < 3e-3


def test_the_stem_length_tells_a_seen_foot_from_a_hidden_one():
    rng = np.random.default_rng(21)
    threshold = PipelineConfig().min_stem_length_m
    for k in range(6):
        length = rng.uniform(0.018, 0.035)
        tilt, az, splay = rng.uniform(0, 30), rng.uniform(0, 360), rng.uniform(30, 60)
        pts, parts, A, B, C = shoot(rng, tilt, az, splay, stem_m=length)
        seen = estimate("harvestd", pts, UP).info["stem_length_m"]
        # along the graph, from C to where the bud's and the leaf's paths part (the
        # leaf leaves 88 % up; a path over a tube's surface zigzags a little)
        assert 0.8 * length < seen < 1.5 * length, (k, seen, length)
        assert not estimate("harvestd", pts, UP).info.get("stem_surface")
        hidden = estimate("harvestd", pts[parts != STEM], UP).info["stem_length_m"]
        assert hidden < 0.8 * threshold < seen, (k, hidden)


def test_c_is_trusted_only_with_room_for_a_stem_and_a_bud_below_the_buds_apex():
    """quality.stem_seen also asks that C lie ``min_c_to_b_m`` (22 mm) or more from the
    bud's apex: where a mask stops short of the stem, 10-20 mm of the bud's own lower
    part passes for the stem seen, and C is then less than a bud's length below B."""
    cfg = PipelineConfig()
    for seed in range(3):
        rng = np.random.default_rng(40 + seed)
        pts, _, _, B, C = shoot(rng, tilt_deg=15.0, splay_deg=45.0, stem_m=0.028, bud_m=0.020, leaf_m=0.03)
        info = estimate("harvestd", pts, UP).info
        assert abs(info["c_to_b_m"] - np.linalg.norm(B - C)) < 0.004  # apices are means inside the tip
        assert stem_seen(info["stem_length_m"], cfg.min_stem_length_m, info["c_to_b_m"], cfg.min_c_to_b_m)
        # 15 mm of "stem" under 6 mm of "bud": long enough a stem, too short a span
        pts, _, _, B, C = shoot(rng, tilt_deg=15.0, splay_deg=45.0, stem_m=0.015, bud_m=0.006, leaf_m=0.03)
        info = estimate("harvestd", pts, UP).info
        assert info["stem_length_m"] >= cfg.min_stem_length_m
        assert info["c_to_b_m"] < cfg.min_c_to_b_m
        assert not stem_seen(info["stem_length_m"], cfg.min_stem_length_m, info["c_to_b_m"], cfg.min_c_to_b_m)
        assert stem_seen(info["stem_length_m"], cfg.min_stem_length_m, info["c_to_b_m"], 0.0)  # 0: off
    # arrays, as harvestd eval tea splits its shoots; no keypoints (NaN) passes the span test
    got = stem_seen(
        np.array([0.012, 0.012, 0.005, 0.012]), 0.010, np.array([0.030, 0.015, 0.030, np.nan]), 0.022
    )
    assert got.tolist() == [True, False, False, True]


def test_with_parts_a_leaf_hanging_below_the_stems_foot_is_not_taken_for_c():
    pts, parts, A, B, C = shoot(np.random.default_rng(12), tilt_deg=0.0, splay_deg=140.0)
    assert A[2] < C[2] - 0.003  # the leaf apex is the lowest point of this shoot
    told = estimate("harvestd", pts, UP, parts)
    assert np.linalg.norm(told.stem_point - C) < 3e-3
    assert angle_error_deg(told.direction, pose_line_truth(A, B, C)[1]) < 3.0


@pytest.mark.parametrize("seed", [10, 14, 17])
def test_without_parts_a_leaf_hanging_below_the_stems_foot_is_told_from_a_stem(seed):
    """A broad leaf (45 x 50 mm) hanging lower than the stem's foot: its apex is the
    lowest point, and without the surface test the blade passes for a long stem."""
    pts, parts, A, B, C = shoot(np.random.default_rng(seed), 0.0, splay_deg=140.0, leaf_w=0.045, leaf_m=0.05)
    assert A[2] < C[2] - 0.003
    _, d = pose_line_truth(A, B, C)
    seen_length = PipelineConfig().min_stem_length_m
    # the foot is hidden: only the blade and the bud are in view
    hidden = parts != STEM
    off = estimate("harvestd", pts[hidden], UP, max_stem_width_m=0.0)
    on = estimate("harvestd", pts[hidden], UP)
    assert off.info["stem_length_m"] > seen_length and not off.info.get("stem_surface")
    assert angle_error_deg(off.direction, d) > 60.0  # the line runs up the blade
    assert on.info["stem_surface"] and on.info["stem_hidden"]
    assert on.info["stem_length_m"] == 0.0  # the pipeline flags it: stem unseen
    np.testing.assert_allclose(on.keypoints[0], A, atol=3e-3)  # the low apex is the leaf's
    np.testing.assert_allclose(on.keypoints[1], B, atol=3e-3)
    assert angle_error_deg(on.direction, d) < 15.0  # C from the hidden-stem prior
    # the stem in view: the second branch is a rod, and its end is C
    full = estimate("harvestd", pts, UP)
    assert full.info["stem_surface"] and not full.info["stem_hidden"]
    assert 0.8 * 0.028 < full.info["stem_length_m"] < 1.2 * 0.028
    assert np.linalg.norm(full.stem_point - C) < 3e-3
    assert angle_error_deg(full.direction, d) < 4.0


@pytest.mark.parametrize("seed", [3, 23, 27])
def test_a_blade_of_canopy_under_the_foot_is_no_hanging_leaf_when_the_stem_would_rise(seed):
    """A piece of the canopy the mask took in, a blade 16 mm wide hanging 14 mm under the
    stem's foot, passes for a leaf of the shoot's hanging below it (the stem's width
    test sees a blade); read so, C would sit above D and the line point up, which no tea
    shoot does: the reading is refused and C stays on the stem."""
    rng = np.random.default_rng(seed)
    pts, _, A, B, C = shoot(rng, tilt_deg=10.0, splay_deg=35.0, leaf_m=0.05, stem_m=0.012)
    u, v = rng.uniform(-0.008, 0.008, 300), rng.uniform(0.0, 0.014, 300)
    blade = C + np.outer(u, [1.0, 0, 0]) + np.outer(-v, [0, 0.3, 1.0]) + rng.normal(0, 1.5e-4, (300, 3))
    got = estimate("harvestd", np.vstack([pts, blade]), UP)
    assert got.info.get("upward_refused")
    # read as without the hanging-leaf step (its blade test off), to the bit
    plain = estimate("harvestd", np.vstack([pts, blade]), UP, max_stem_width_m=0.0)
    assert np.array_equal(got.stem_point, plain.stem_point) and np.array_equal(got.direction, plain.direction)
    assert angle_error_deg(got.direction, pose_line_truth(A, B, C)[1]) < 5.0
    assert np.linalg.norm(got.stem_point - C) < 0.016  # at the blade's low end, not up at the bud (32 mm)


@pytest.mark.parametrize("seed", [1, 3, 5])
def test_a_leaf_hanging_level_with_the_foot_is_told_from_it(seed):
    """A long leaf splayed 100 deg from a leaning stem droops to the foot's height, and
    the foot's lowest 0.4 mm is not in the cloud (the density test drops a sparse foot):
    the lowest node is the leaf's apex, and the node farthest from it is the foot, not
    the bud's apex standing above it. The blade between is a surface, the stem a rod:
    the foot is C."""
    pts, parts, A, B, C = shoot(np.random.default_rng(seed), 28.0, 185.0, 100.0, 0.027, 0.012, 0.046, 0.025)
    pts = pts[~((parts == STEM) & (pts[:, 2] < C[2] + 4e-4))]
    _, d = pose_line_truth(A, B, C)
    blind = estimate("harvestd", pts, UP, max_stem_width_m=0.0)  # without the surface tests
    assert np.linalg.norm(blind.stem_point - A) < 3e-3  # the lowest node is the leaf's apex
    line = estimate("harvestd", pts, UP)
    assert line.info["foot_at_t1"] and not line.info["stem_hidden"]
    assert np.linalg.norm(line.stem_point - C) < 3e-3
    np.testing.assert_allclose(line.keypoints[0], A, atol=3e-3)  # the low end is the leaf's apex
    np.testing.assert_allclose(line.keypoints[1], B, atol=3e-3)
    assert angle_error_deg(line.direction, d) < 4.0
    assert 0.8 * 0.027 < line.info["stem_length_m"] < 1.2 * 0.027
    assert angle_error_deg(blind.direction, d) > 90.0  # and the line points up the shoot


@pytest.mark.parametrize("seed", [2, 3, 6])
def test_a_long_branch_hanging_from_near_the_leafs_tip_is_no_apex(seed):
    """A flap of blade 32 mm long hanging from 4 mm short of the leaf's apex (its far
    half seen past a gap, joined near the tip) makes a longer branch than the bud's, so
    it is T2; it leaves the path to T1 near T1 and hangs, which no bud does."""
    rng = np.random.default_rng(seed)
    pts, parts, A, B, C = shoot(rng, 10.0, 30.0, 50.0, leaf_m=0.045, bud_m=0.015)
    side = unit(np.cross(UP, A - C))
    t, w = rng.uniform(0.0, 1.0, 250), rng.uniform(-0.002, 0.002, 250)
    flap = A - 0.004 * unit(A - C) - np.outer(t * 0.032, UP) + np.outer(w, side)
    cloud = np.vstack([pts, flap + rng.normal(0.0, 1.5e-4, flap.shape)])
    _, d = pose_line_truth(A, B, C)
    line = estimate("harvestd", cloud, UP)
    # the rule off (and 3d's rival, which stands up where the flap hangs, on some seeds finds the bud)
    taken = estimate("harvestd", cloud, UP, apex_fold_frac=1.0, apex_rival_m=0.0)  # the flap's end is T2
    assert np.linalg.norm(taken.keypoints[1] - B) > 0.02 and angle_error_deg(taken.direction, d) > 15.0
    assert "second_apex_moved_m" in line.info
    np.testing.assert_allclose(line.keypoints[1], B, atol=3e-3)
    assert angle_error_deg(line.direction, d) < 2.0


def test_the_graph_keeps_a_thin_stem_as_a_line_of_points_and_drops_strays():
    """A leaf (a dense 1 mm grid) with a stem under it seen as one line of points
    1.3 mm apart (a 2 mm stem on a 1 mm voxel grid): the 4th-neighbour test calls the
    line sparse; the line test keeps it. Scattered stray points stay dropped."""
    rng = np.random.default_rng(3)
    gx, gy = np.meshgrid(np.arange(0, 0.02, 0.001), np.arange(0, 0.02, 0.001))
    leaf = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    t = np.arange(1, 20) * 0.0013
    stem = np.stack([0.01 + 0.2 * t, 0.01 + 0.0 * t, -t], axis=1) + rng.normal(0, 1e-4, (19, 3))
    strays = np.array([0.01, 0.01, 0.01]) + rng.uniform(-0.01, 0.01, (8, 3)) + [0, 0, 0.02]
    pts = np.concatenate([leaf, stem, strays])
    is_stem = np.zeros(len(pts), bool)
    is_stem[len(leaf) : len(leaf) + len(stem)] = True
    is_stray = np.zeros(len(pts), bool)
    is_stray[-len(strays) :] = True
    for ratio, stem_kept in ((0.0, False), (0.1, True)):
        used, graph, spacing, _ = shoot_graph(pts, line_ratio=ratio, edge_factor=3.0)
        kept = np.zeros(len(pts), bool)
        kept[used] = True
        assert spacing == pytest.approx(0.001, rel=0.05)
        assert kept[: len(leaf)].all() and not kept[is_stray].any()
        assert (kept[is_stem].mean() > 0.8) == stem_kept, kept[is_stem].mean()
    # kept, the stem is part of the graph: its lowest node is within one step of the
    # foot (the line's last point has neighbours on one side only, and goes)
    used, _, _, _ = shoot_graph(pts, line_ratio=0.1, edge_factor=3.0)
    assert np.linalg.norm(pts[used][np.argmin(pts[used][:, 2])] - stem[-1]) < 0.0015


def test_the_shoot_graph_is_the_symmetric_neighbour_graph_a_plain_construction_gives():
    """On a dense connected cloud every point is a node, and the graph is the k-NN
    graph made symmetric, edges no longer than ``edge_factor`` spacings, weighted by
    length: built here with scipy's k-d tree and its COO route, independently of the
    mutual-pair test and the direct CSR of :func:`shoot_graph`."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(21)
    gx, gy = np.meshgrid(np.arange(0, 0.03, 0.001), np.arange(0, 0.02, 0.001))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) + rng.normal(0, 2e-4, (gx.size, 3))
    used, graph, spacing, piece = shoot_graph(pts, neighbors=8, edge_factor=3.0)
    assert len(used) == len(pts) and np.array_equal(np.sort(used), np.arange(len(pts)))
    assert np.all(piece == len(pts))
    dist, nb = cKDTree(pts).query(pts, 9)
    assert spacing == pytest.approx(np.median(dist[:, 4]), rel=1e-12)
    keep = dist[:, 1:] <= 3.0 * spacing
    i = np.repeat(np.arange(len(pts)), 8)[keep.ravel()]
    j = nb[:, 1:][keep]
    w = dist[:, 1:][keep]
    ref = coo_matrix((w, (i, j)), shape=(len(pts),) * 2).tocsr()
    ref = ref.maximum(ref.T)  # an edge either way, its length once
    order = np.argsort(used)  # graph nodes back to point order
    got = graph[order][:, order]
    assert got.nnz == ref.nnz
    assert abs(got - ref).max() < 1e-15
    assert abs(graph - graph.T).max() == 0.0  # symmetric to the bit


def _plain_graph(pts: np.ndarray, spacing: float):
    """The symmetric 8-NN graph of ``pts``, edges up to 3 spacings, by scipy's k-d
    tree and COO route (what :func:`shoot_graph` builds another way)."""
    from scipy.sparse import coo_matrix
    from scipy.spatial import cKDTree

    dist, nb = cKDTree(pts).query(pts, 9)
    keep = dist[:, 1:] <= 3.0 * spacing
    i = np.repeat(np.arange(len(pts)), 8)[keep.ravel()]
    ref = coo_matrix((dist[:, 1:][keep], (i, nb[:, 1:][keep])), shape=(len(pts),) * 2).tocsr()
    return ref.maximum(ref.T)


def test_the_shoot_graph_keeps_the_main_piece_and_links_a_fragment_by_its_shortest_gap():
    """A sheet, a 3 x 3 patch of the same shoot seen past a gap, and a 5-point clump
    (dense, but smaller than ``min_fragment``): the clump goes; the patch 10 or 25 mm
    away is joined to the sheet by one edge, its shortest gap; 35 mm away (beyond the
    default ``link_max_m``, 30 mm) it goes too, unless the limit is raised, and 60 mm
    away it goes. Either way the graph is the plain construction's on the nodes kept,
    to the bit."""
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    gx, gy = np.meshgrid(np.arange(0, 0.03, 0.001), np.arange(0, 0.02, 0.001))
    sheet = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) + rng.normal(0, 1e-4, (gx.size, 3))
    px, py = np.meshgrid(np.arange(3) * 0.001, np.arange(3) * 0.001)
    patch = np.stack([px.ravel(), py.ravel(), np.zeros(9)], axis=1)
    clump = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]]) * 0.001 + [0.015, -0.03, 0.0]
    cases = ((0.010, {}, True), (0.025, {}, True), (0.035, {}, False), (0.035, {"link_max_m": 0.04}, True))
    for gap, limit, linked in (*cases, (0.060, {"link_max_m": 0.04}, False)):
        frag = patch + [0.029 + gap, 0.008, 0.0]
        pts = np.concatenate([clump, sheet, frag])  # the clump first: the nodes after it renumbered
        used, graph, spacing, piece = shoot_graph(pts, neighbors=8, edge_factor=3.0, **limit)
        n_clump, n_sheet, n_frag = len(clump), len(sheet), len(frag)
        want = n_clump + np.arange(n_sheet + (n_frag if linked else 0))
        assert np.array_equal(np.sort(used), want)
        assert np.all(piece[used < n_clump + n_sheet] == n_sheet)
        assert np.all(piece[used >= n_clump + n_sheet] == n_frag)
        ref = _plain_graph(pts, spacing)[want][:, want].tolil()
        if linked:  # one edge each way: the patch's nearest point to the sheet's
            d, j = cKDTree(sheet).query(frag)
            f = int(np.argmin(d))
            ref[n_sheet + f, j[f]] = ref[j[f], n_sheet + f] = d[f]
        ref = ref.tocsr()
        order = np.argsort(used)
        got = graph[order][:, order]
        assert got.nnz == ref.nnz
        assert abs(got - ref).max() < 1e-15
        assert abs(graph - graph.T).max() == 0.0


def test_a_piece_wholly_below_the_shoot_is_joined_from_farther_its_stem_s_foot():
    """With ``up``, a piece beyond ``link_max_m`` (30 mm) but within ``link_foot_max_m``
    (40 mm) is joined when all of it lies under the largest piece's lowest point (a
    stem's foot seen past a hidden stretch), not when it reaches as high (a neighbour's
    leaf beside or above); ``link_foot_max_m`` at or under ``link_max_m`` turns it off."""
    rng = np.random.default_rng(6)
    gx, gy = np.meshgrid(np.arange(0, 0.03, 0.001), np.arange(0, 0.02, 0.001))
    sheet = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1) + rng.normal(0, 1e-4, (gx.size, 3))
    zs, xs, ys = np.meshgrid(np.arange(10), np.arange(2), np.arange(2), indexing="ij")  # a 2 x 2 mm rod
    # 35 mm under the sheet, 10 mm long
    rod = np.stack([xs.ravel(), ys.ravel(), -zs.ravel()], axis=1) * 0.001 + [0.015, 0.01, -0.035]
    beside = rod + [0.049, 0.0, 0.039]  # 35 mm off the sheet's edge, from 4 mm above its plane to 5 below
    up = np.array([0.0, 0.0, 1.0])
    for piece, kw, linked in (
        (rod, {"up": up, "link_foot_max_m": 0.04}, True),
        (rod, {"up": up, "link_foot_max_m": 0.03}, False),
        (rod, {"link_foot_max_m": 0.04}, False),  # no up: no below
        (rod, {"up": up, "link_foot_max_m": 0.04, "link_max_m": 0.02}, True),
        (rod + [0, 0, -0.01], {"up": up, "link_foot_max_m": 0.04}, False),  # 45 mm: too far
        (beside, {"up": up, "link_foot_max_m": 0.04}, False),
        (beside + [0, 0, -0.006], {"up": up, "link_foot_max_m": 0.04}, True),  # as far, but wholly lower
    ):
        pts = np.concatenate([sheet, piece])
        used, _, _, _ = shoot_graph(pts, neighbors=8, edge_factor=3.0, **kw)
        assert (len(used) == len(pts)) is linked, kw


def test_harvestd_takes_the_rods_end_not_a_patch_beside_the_foot():
    """Flying pixels along a leaning stem's silhouette that took the canopy's depth land
    on the canopy just under it: a small patch level with the foot and 6 mm beside it,
    lower than the foot by a millimetre. The lowest node is then in the patch; harvestd
    sees that it lies off the stem's line and takes the rod's end. Without the patch, or
    with the stem's foot itself bent off the line (it ends higher up the path than the
    rise allowed), C stays the lowest node."""
    rng = np.random.default_rng(8)
    tilt, azimuth = 20.0, 30.0
    pts, _, A, B, C = shoot(rng, tilt_deg=tilt, azimuth_deg=azimuth, splay_deg=50.0)
    lean = tilted(90.0, azimuth)  # horizontal, the way the stem leans
    side = np.cross(UP, lean)
    r = 0.002 * np.sqrt(rng.uniform(0, 1, 14))
    a = rng.uniform(0, 2 * np.pi, 14)
    patch = C + 0.006 * lean + np.outer(r * np.cos(a), lean) + np.outer(r * np.sin(a), side)
    patch[:, 2] = C[2] - rng.uniform(0.001, 0.0015, 14)
    cloud = np.concatenate([pts, patch])
    D, d = pose_line_truth(A, B, C)
    plain = estimate("harvestd", cloud, UP, rod_off_m=0.0)
    line = estimate("harvestd", cloud, UP)
    assert np.linalg.norm(plain.stem_point - C) > 0.004  # C in the patch
    assert np.linalg.norm(line.stem_point - C) < 0.0025, line.stem_point - C  # as on the plain shoot
    assert line.info["rod_end_moved_m"] > 0.004
    assert angle_error_deg(line.direction, d) < angle_error_deg(plain.direction, d) - 2.0
    # no patch: C is the foot already and is left alone
    alone = estimate("harvestd", pts, UP)
    assert "rod_end_moved_m" not in alone.info
    assert np.linalg.norm(alone.stem_point - C) < 0.0025  # at the foot
    # the foot bent 8 mm off the line over its lowest 12 mm: the rod within the tube
    # ends 6 mm up the path, more than the 3 mm rise allowed, so the bent foot stays C
    # (a gentler bend, back within the tube 3 mm or less above the foot, is taken in)
    h = (pts - C) @ UP
    low = h < 0.012
    bent = pts.copy()
    bent[low] += np.outer(0.008 * ((0.012 - h[low]) / 0.012) ** 2, side)
    kept = estimate("harvestd", bent, UP)
    assert "rod_end_moved_m" not in kept.info
    assert np.linalg.norm(kept.stem_point - (C + 0.008 * side)) < 0.0025  # at the bent foot


def test_harvestd_takes_the_rods_end_above_a_sparse_patch_lower_down():
    """Where the canopy slopes away under a leaning stem, the flying pixels that took its
    depth land lower than the foot: here 4-4.5 mm, over the 3 mm rise the rod's end is
    allowed. A scatter of eight nodes is no stem's foot (they cover less than a 2.5 mm
    strip across the 4 mm ball round the lowest node), so the rod's end is taken up to
    20 % of the stem's length above it. A dense patch there (a surface, 25 nodes) and
    a sparse one further down than that (9 mm, more than 20 % of the 26-29 mm stem)
    leave C where the rise limit left it."""
    rng = np.random.default_rng(8)
    pts, _, A, B, C = shoot(rng, tilt_deg=20.0, azimuth_deg=30.0, splay_deg=50.0)
    lean = tilted(90.0, 30.0)
    side = np.cross(UP, lean)
    r = 0.002 * np.sqrt(rng.uniform(0, 1, 8))
    a = rng.uniform(0, 2 * np.pi, 8)
    patch = C + 0.006 * lean + np.outer(r * np.cos(a), lean) + np.outer(r * np.sin(a), side)
    patch[:, 2] = C[2] - rng.uniform(0.004, 0.0045, 8)
    D, d = pose_line_truth(A, B, C)
    cloud = np.concatenate([pts, patch])
    limit_only = estimate("harvestd", cloud, UP, rod_patch_width_m=0.0)
    line = estimate("harvestd", cloud, UP)
    assert np.linalg.norm(limit_only.stem_point - C) > 0.005  # C in the patch
    assert "rod_end_moved_m" not in limit_only.info
    assert np.linalg.norm(line.stem_point - C) < 0.0025, line.stem_point - C
    assert line.info["rod_end_moved_m"] > 0.005
    assert angle_error_deg(line.direction, d) < angle_error_deg(limit_only.direction, d) - 2.0
    # a dense patch at the same place: a surface, not a scatter
    gx, gy = np.meshgrid(np.arange(-2, 3) * 0.0008, np.arange(-2, 3) * 0.0008)
    dense = C + 0.006 * lean + np.outer(gx.ravel(), lean) + np.outer(gy.ravel(), side)
    dense[:, 2] = C[2] - 0.0042
    kept = estimate("harvestd", np.concatenate([pts, dense]), UP)
    assert "rod_end_moved_m" not in kept.info
    assert np.linalg.norm(kept.stem_point - C) > 0.005
    # the sparse patch 9 mm down: beyond 20 % of the stem's length
    deep = patch.copy()
    deep[:, 2] = C[2] - 0.009
    low = estimate("harvestd", np.concatenate([pts, deep]), UP)
    assert 0.2 * line.info["stem_length_m"] < 0.009 - 0.002
    assert "rod_end_moved_m" not in low.info


def test_harvestd_does_not_take_a_spur_at_the_foot_for_the_second_apex():
    """Bud and leaf seen as one (here: the leaf left out), and a 12 mm spur of points
    leaving the stem 1 mm above its foot and rising 2 mm (a second foot point seen past
    an occluder, flying pixels along the canopy). The spur is the only second branch,
    so it would be taken for the second apex, the stem measured to where it leaves (a
    millimetre or two: flagged, and continued 15 mm up the bud's axis). Its end is at
    the foot's height, where bud and leaf do not reach: with ``apex_low_frac`` it is no
    apex, the shoot has one, and C stays at the foot."""
    rng = np.random.default_rng(3)
    pts, parts, A, B, C = shoot(rng, tilt_deg=15.0, azimuth_deg=30.0, splay_deg=40.0)
    side = np.cross(UP, tilted(90.0, 30.0))
    t = np.linspace(0, 1, 60)
    spur = C + 0.001 * UP + np.outer(t, 0.012 * side + 0.002 * UP) + rng.normal(0, 2e-4, (60, 3))
    cloud = np.concatenate([pts[parts != LEAF], spur])
    off = estimate("harvestd", cloud, UP, apex_low_frac=0.0)
    assert np.linalg.norm(off.keypoints[1] - spur[-1]) < 0.003  # the spur's end as an apex
    assert off.info["stem_length_m"] < 0.005 and "stem_continued_m" in off.info
    assert np.linalg.norm(off.stem_point - C) > 0.01
    on = estimate("harvestd", cloud, UP)
    assert on.info["second_apex_moved_m"] > 0.03 and on.info["one_apex"]
    assert np.linalg.norm(on.keypoints[1] - B) < 0.003
    assert "stem_continued_m" not in on.info and on.info["stem_length_m"] > 0.02
    assert np.linalg.norm(on.stem_point - C) < 0.0025
    # the whole shoot: the leaf is the second apex, standing up, and the rule does nothing
    whole, whole_off = (estimate("harvestd", pts, UP, apex_low_frac=f) for f in (0.15, 0.0))
    assert "second_apex_moved_m" not in whole.info
    assert np.array_equal(whole.keypoints, whole_off.keypoints)
    assert np.linalg.norm(whole.stem_point - C) < 0.0025


def test_harvestd_does_not_take_a_blob_hanging_beside_the_stem_for_the_bud():
    """A short bud (12 mm), a leaf close to it (25 deg), and a blob of 16 points joined
    to the stem half-way up by a thin bridge, 9 mm out and 4 mm below where it joins:
    by reach the blob's end beats the bud's apex as the second branch. It hangs below
    where it leaves the path to the leaf's apex, on a branch shorter than 15 mm, so
    harvestd takes the next best node that does not hang: the bud's apex. Shoots
    without a blob, and a leaf drooping below its base (a long branch), keep theirs."""
    lateral = tilted(90.0, 120.0)
    side = np.cross(UP, lateral)
    for seed in range(6):
        rng = np.random.default_rng(seed)
        pts, _, A, B, C = shoot(rng, tilt_deg=10.0, azimuth_deg=30.0, splay_deg=25.0, bud_m=0.012)
        joint = C + 0.012 * tilted(10.0, 30.0)
        centre = joint + 0.009 * lateral - np.array([0.0, 0.0, 0.004])
        r, a = 0.0015 * np.sqrt(rng.uniform(0, 1, 16)), rng.uniform(0, 2 * np.pi, 16)
        blob = centre + np.outer(r * np.cos(a), side) + np.outer(r * np.sin(a), np.cross(side, UP))
        bridge = joint + np.outer(np.linspace(0, 1, 8)[1:-1], centre - joint)
        cloud = np.concatenate([pts, bridge, blob + rng.normal(0, 1e-4, blob.shape)])
        _, d = pose_line_truth(A, B, C)
        # 3b off (and 6c, and 3d's rival, which on some seeds finds the bud standing up as well)
        plain = estimate("harvestd", cloud, UP, apex_short_m=0.0, bud_stem_m=0.0, apex_rival_m=0.0)
        line = estimate("harvestd", cloud, UP)
        assert min(np.linalg.norm(plain.keypoints[:2] - B, axis=1)) > 0.015  # the blob, not the bud
        assert min(np.linalg.norm(line.keypoints[:2] - B, axis=1)) < 0.004, seed
        assert line.info["second_apex_moved_m"] > 0.015
        assert angle_error_deg(line.direction, d) < 1.5 < angle_error_deg(plain.direction, d)
        alone = estimate("harvestd", pts, UP)
        assert "second_apex_moved_m" not in alone.info
    for seed in range(3):  # a leaf drooping 10 deg below the horizontal: its apex stays
        pts, _, A, B, C = shoot(np.random.default_rng(seed), tilt_deg=10.0, splay_deg=100.0)
        line = estimate("harvestd", pts, UP)
        assert "second_apex_moved_m" not in line.info
        assert min(np.linalg.norm(line.keypoints[:2] - A, axis=1)) < 0.004


def test_harvestd_finds_a_second_apex_the_path_to_the_first_runs_through():
    """The leaf's base hidden and its blade reached only where it touches the bud's tip
    (a 16 mm bridge of points): the path from C to the leaf's apex runs through the bud's
    apex, so no branch leaves it and the geodesic rule sees one apex (both apices the
    leaf's: 10 deg off). The bud's apex is 10 mm or more from the line C->T1 in the
    upper half of the shoot; harvestd takes it as the second apex. A shoot whose leaf is
    hidden altogether is one rod, and keeps one apex."""
    g = tilted(10.0, 30.0)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        pts, parts, A, B, C = shoot(
            rng, tilt_deg=10.0, azimuth_deg=30.0, splay_deg=35.0, bud_m=0.025, leaf_m=0.045
        )
        attach = C + 0.88 * 0.028 * g
        seen = ~((parts == LEAF) & (np.linalg.norm(pts - attach, axis=1) < 0.0225))
        pts, parts = pts[seen], parts[seen]
        leaf = pts[parts == LEAF]
        touch = leaf[np.argmin(np.linalg.norm(leaf - B, axis=1))]
        bridge = B + np.linspace(0, 1, 20)[:, None] * (touch - B)
        cloud = np.concatenate([pts, bridge])
        _, d = pose_line_truth(A, B, C)
        plain = estimate("harvestd", cloud, UP, apex_far_m=0.0)
        line = estimate("harvestd", cloud, UP)
        assert plain.info["one_apex"] and min(np.linalg.norm(plain.keypoints[:2] - B, axis=1)) > 0.02
        assert not line.info["one_apex"] and line.info["apex_far"]
        assert min(np.linalg.norm(line.keypoints[:2] - B, axis=1)) < 0.003
        assert angle_error_deg(line.direction, d) < 1.5
        assert angle_error_deg(plain.direction, d) > 8.0
    pts, parts, *_ = shoot(np.random.default_rng(0), tilt_deg=10.0, splay_deg=35.0)
    rod = estimate("harvestd", pts[parts != LEAF], UP)
    assert rod.info["one_apex"] and "apex_far" not in rod.info


def test_standing_apex_on_hand_made_arrays():
    """:func:`_part_rise` and :func:`_standing_apex` on six nodes: a path C->T1 (nodes
    0-3, rising 25 mm over 50 mm of graph), a bud's tip (4) that the graph reaches from C
    up the bud (40 mm) and from T1 across the leaf it touches (20 mm) — its branch leaves
    the path 35 mm from C, where the path is 17.5 mm up, and it stands 12.5 mm above that
    — and a leaf edge (5) that stands 1.25 mm below its point of the path. The tip
    replaces a second apex in doubt that does not stand, unless it scores under 3/4 of
    it, stands less than ``stand_m`` or is on a branch shorter than ``min_branch_m``; a
    second apex that stands itself stays."""
    mm = 1e-3
    g_c = np.array([0.0, 20.0, 35.0, 50.0, 40.0, 45.0]) * mm
    g_1 = np.array([50.0, 30.0, 15.0, 0.0, 20.0, 10.0]) * mm
    h = np.array([0.0, 10.0, 17.5, 25.0, 30.0, 20.0]) * mm
    on_path = np.array([True, True, True, True, False, False])
    branch = g_c + g_1 - g_c[3]  # 0 on the path, 10 mm for the tip, 5 mm for the edge
    score = np.array([0.0, 0.0, 0.0, 0.0, 7.0, 8.0]) * mm
    part, rise = _part_rise(h, g_c, g_1, 3, on_path, slice(None))
    assert part / mm == pytest.approx([0.0, 20.0, 35.0, 50.0, 35.0, 42.5])
    assert rise / mm == pytest.approx([0.0, 0.0, 0.0, 0.0, 12.5, -1.25])

    def stand(t2, sc=score, stand_m=0.007, **limits):
        return _standing_apex(rise, branch, sc, 3, t2, stand_m, **limits)

    assert stand(3) == 4  # one apex: the tip becomes the second
    assert stand(5) == 4  # the edge does not stand
    assert stand(5, sc=score * np.array([1, 1, 1, 1, 0.7, 1])) is None  # 4.9 < 0.75 x 8
    assert stand(5, sc=score * np.array([1, 1, 1, 1, 0.7, 1]), score_frac=0.6) == 4
    assert stand(3, stand_m=0.013) is None  # 12.5 mm is not 13
    assert stand(3, min_branch_m=0.011) is None  # a 10 mm branch excess is too short
    unreachable = branch.copy()
    unreachable[4] = -1.0
    assert _standing_apex(rise, unreachable, score, 3, 3, 0.007) is None
    standing = rise.copy()
    standing[5] = 0.00875  # the edge stands 8.75 mm above its point of the path: it stays
    assert _standing_apex(standing, branch, score, 3, 5, 0.007) is None


def test_harvestd_takes_a_bud_tip_standing_beside_the_leaf_on_a_simulated_shoot():
    """Scene 1202's shoot 7 (three views, ground-truth masks; a tuning scene): its bud
    lies against its leaf, so the graph reaches the bud's tip by a detour of 5 mm from
    the path to the leaf's apex, and the second apex hung below that path and was moved
    to the middle of the blade, 17 mm from the bud's tip (12 deg off). The tip stands
    7 mm above where its branch leaves the path: the standing rule takes it, and the
    pose is within 2 deg. Scene 1119's shoot 15, whose moved second apex is the bud's tip
    and a node of the blade stands higher but scores under 3/4 of it, keeps it."""
    from pipeline.core import harvestd_params
    from service.eval_tea import Benchmark, scene_shoots
    from sim_drivers.tea import build_tea_scene

    pcfg = PipelineConfig()
    pcfg = pcfg.model_copy(update={"fuse": pcfg.fuse.for_segmenter(None)})
    hp = harvestd_params(pcfg)
    for seed, sh, fixed in ((1202, 7, True), (1119, 15, False)):
        shoots, _ = scene_shoots(Benchmark(views=3), seed, pcfg, None)
        s = next(x for x in shoots if x.shoot == sh)
        B = build_tea_scene(seed).targets[sh - 1].keypoints.B
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        kw = dict(canopy=s.surroundings, seen_through=s.seen_through, **hp)
        plain = estimate("harvestd", pts, UP, apex_stand_m=0.0, **kw)
        line = estimate("harvestd", pts, UP, **kw)
        to_b = [1e3 * min(np.linalg.norm(x.keypoints[:2] - B, axis=1)) for x in (plain, line)]
        err = [angle_error_deg(x.direction, s.direction) for x in (plain, line)]
        assert "second_apex_moved_m" in plain.info
        if fixed:
            assert to_b[0] > 12.0 and to_b[1] < 3.0, to_b
            assert err[0] > 10.0 and err[1] < 2.0, err
            assert line.info["standing_apex_moved_m"] > 0.012
        else:
            assert to_b[0] < 3.0 and to_b == pytest.approx(to_b[:1] * 2)
            assert "standing_apex_moved_m" not in line.info
            assert err[1] == err[0]


def test_rival_apex_on_hand_made_arrays():
    """:func:`_rival_apex` on a seven-node graph: the path C->T1 (nodes 0-3, 50 mm,
    rising 25 mm), ``T2`` (4) ending a 20 mm branch off node 1 and hanging 5 mm below
    where it leaves the path, a bud's tip (5) on an 18 mm branch off node 2 standing
    12.5 mm above it, and node 6 on ``T2``'s own branch. The tip, scoring 0.8 of ``T2``,
    replaces it; not under the score fraction, the rise or the branch length asked, nor
    when ``T2`` stands itself. Node 6 scores higher than the tip and stands 11 mm
    higher than ``T2``, but it is on ``T2``'s branch: never taken."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    mm = 1e-3
    edges = [(0, 1, 20.0), (1, 2, 15.0), (2, 3, 15.0), (1, 6, 10.0), (6, 4, 10.0), (2, 5, 18.0)]
    i, j, w = (np.array(x) for x in zip(*edges, strict=True))
    graph = csr_matrix((np.r_[w, w] * mm, (np.r_[i, j], np.r_[j, i])), shape=(7, 7))
    g_c = dijkstra(graph, indices=0)
    g_1 = dijkstra(graph, indices=3)
    assert g_c / mm == pytest.approx([0.0, 20.0, 35.0, 50.0, 40.0, 53.0, 30.0])
    h = np.array([0.0, 10.0, 17.5, 25.0, 5.0, 30.0, 16.0]) * mm
    on_path = np.array([True, True, True, True, False, False, False])
    branch = g_c + g_1 - g_c[3]
    _, rise = _part_rise(h, g_c, g_1, 3, on_path, slice(None))
    assert rise / mm == pytest.approx([0.0, 0.0, 0.0, 0.0, -5.0, 12.5, 6.0])
    score = np.array([0.0, 0.0, 0.0, 0.0, 20.0, 16.0, 25.0]) * mm

    def rival(sc=score, r=rise, rise_m=0.005, **limits):
        return _rival_apex(graph, lambda i: r[i], branch, sc, g_c, 4, rise_m, **limits)

    assert rival() == 5
    low = score.copy()
    low[5] = 14.0 * mm  # under 0.75 x 20
    assert rival(sc=low) is None
    assert rival(sc=low, score_frac=0.6) == 5
    assert rival(rise_m=0.018) is None  # the tip stands 17.5 mm higher than T2, not 18
    assert rival(min_branch_m=0.019) is None  # its branch excess is 36 mm, under 38
    standing = rise.copy()
    standing[4] = 10.0 * mm  # T2 stands 10 mm itself: the tip is 2.5 mm higher
    assert rival(r=standing) is None
    alone = score.copy()
    alone[5] = 0.0  # without the tip, node 6 passes every test but its own branch
    assert rival(sc=alone) is None


def test_harvestd_takes_the_standing_one_of_two_near_equal_apices_on_a_simulated_shoot():
    """Scene 531's shoot 9 (three views, ground-truth masks; a tuning scene): the second
    apex, not in doubt, ends a long branch of the leaf's margin that hangs 8 mm below
    where it leaves the path to the leaf's apex, 25 mm from the bud's tip; the tip ends
    a branch of its own with about the same reach and stands 9.5 mm up. The rival rule
    takes the tip: the second apex within 2 mm of it, the pose within 1 deg (4.6 deg
    without)."""
    from pipeline.core import harvestd_params
    from service.eval_tea import Benchmark, scene_shoots
    from sim_drivers.tea import build_tea_scene

    pcfg = PipelineConfig()
    pcfg = pcfg.model_copy(update={"fuse": pcfg.fuse.for_segmenter(None)})
    hp = harvestd_params(pcfg)
    shoots, _ = scene_shoots(Benchmark(views=3), 531, pcfg, None)
    s = next(x for x in shoots if x.shoot == 9)
    B = build_tea_scene(531).targets[8].keypoints.B
    pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
    kw = dict(canopy=s.surroundings, seen_through=s.seen_through, **hp)
    plain = estimate("harvestd", pts, UP, apex_rival_m=0.0, **kw)
    line = estimate("harvestd", pts, UP, **kw)
    to_b = [1e3 * np.linalg.norm(x.keypoints[1] - B) for x in (plain, line)]  # the second apex
    err = [angle_error_deg(x.direction, s.direction) for x in (plain, line)]
    assert to_b[0] > 20.0 and to_b[1] < 2.0, to_b
    assert err[0] > 4.0 and err[1] < 1.0, err
    # its second apex was in doubt by no other rule (3d's case, not 3c's), and 3d moved it
    doubt = {"apex_far", "second_apex_moved_m", "standing_apex_moved_m"} & set(plain.info)
    assert not plain.info["one_apex"] and not doubt, doubt
    assert line.info["rival_apex_moved_m"] > 0.02


def test_harvestd_finds_the_leaf_apex_past_a_gap_in_the_blade():
    """A wide blade seen in two pieces (a band across it at 60-70 % of its length
    hidden, as by an occluding stalk): the tip piece joins the graph by its shortest
    link, which makes its near edge's far corner geodesically farther from C than the
    tip. Picked by reach (sqrt of geodesic x straight-line distance) the apex is the
    tip; picked by geodesic distance alone it is that corner on some shoots."""
    off_by_geodesic = []
    for seed in range(8):
        rng = np.random.default_rng(60 + seed)
        pts, parts, A, B, C = shoot(rng, splay_deg=60.0, leaf_w=0.024, leaf_m=0.045)
        attach = C + 0.88 * 0.028 * unit(B - C)
        x = (pts - attach) @ unit(A - attach) / np.linalg.norm(A - attach)
        seen = ~((parts == LEAF) & (x > 0.6) & (x < 0.7))
        reach = estimate("harvestd", pts[seen], UP)
        geodesic = estimate("harvestd", pts[seen], UP, apex_straightness=0.0)
        err = [min(np.linalg.norm(line.keypoints[:2] - A, axis=1)) for line in (reach, geodesic)]
        assert err[0] < 0.003, (seed, err)
        assert angle_error_deg(reach.direction, pose_line_truth(A, B, C)[1]) < 2.0
        off_by_geodesic.append(err[1] > 0.010)
    assert 1 <= sum(off_by_geodesic) < 8, off_by_geodesic  # the case arises, and not always


def sparse_foot_shoot(rng, gap=(0.010, 0.022), keep_every=8):
    """:func:`shoot` (10 deg tilt) with its stem hidden between ``gap`` (metres up the
    stem) and seen below it as a sparse trail: every ``keep_every``-th point (a 2 mm
    rod that got few depth samples)."""
    pts, parts, A, B, C = shoot(rng, tilt_deg=10.0)
    up_stem = (pts - C) @ tilted(10.0, 30.0)
    stem = parts == STEM
    hidden = stem & (up_stem > gap[0]) & (up_stem < gap[1])
    foot = np.flatnonzero(stem & (up_stem <= gap[0]))
    thinned = np.zeros(len(pts), dtype=bool)
    thinned[foot[np.arange(len(foot)) % keep_every != 0]] = True
    keep = ~hidden & ~thinned
    return pts[keep], parts[keep], A, B, C


def test_harvestd_follows_a_sparse_stem_foot_across_a_gap():
    """The density test drops a sparse trail at the stem's foot, and the graph ends at
    the hidden stretch above it; the foot recovery finds the trail (a cluster of 5 or
    more points chained within 3 mm, in the cone below C) and puts C at its bottom. The
    trail counts as seen stem (the pose is trusted)."""
    for seed in range(6):
        pts, _, A, B, C = sparse_foot_shoot(np.random.default_rng(40 + seed))
        off = estimate("harvestd", pts, UP, stem_grow_m=0.0, bud_stem_m=0.0)
        on = estimate("harvestd", pts, UP)
        assert np.linalg.norm(off.stem_point - C) > 0.015  # C at the top of the hidden stretch
        assert np.linalg.norm(on.stem_point - C) < 0.004, seed  # the trail's lowest point
        assert on.info["stem_grown_m"] > 0.012 and stem_seen(on.info["stem_length_m"], 0.010)
        assert angle_error_deg(on.direction, pose_line_truth(A, B, C)[1]) < 3.0


def test_harvestd_continues_a_stem_still_short_after_its_sparse_foot():
    """A 36 mm stem seen at its top (30-36 mm), hidden over 24-30 mm, seen as a sparse
    trail over 18-24 mm and hidden below: the foot recovery follows the trail, but seen
    and trail together make 14-17 mm of stem, less than the 18 mm prior, so the stem
    goes on down the bud's axis from the trail's bottom, for what the prior leaves."""
    for seed in range(40, 43):
        rng = np.random.default_rng(seed)
        pts, parts, A, B, C = shoot(rng, tilt_deg=10.0, stem_m=0.036)
        up_stem = (pts - C) @ tilted(10.0, 30.0)
        stem = parts == STEM
        hidden = stem & (((up_stem > 0.024) & (up_stem < 0.030)) | (up_stem < 0.018))
        trail = np.flatnonzero(stem & (up_stem >= 0.018) & (up_stem <= 0.024))
        thinned = np.zeros(len(pts), dtype=bool)
        thinned[trail[np.arange(len(trail)) % 8 != 0]] = True
        cloud = pts[~hidden & ~thinned]
        grown = estimate("harvestd", cloud, UP, bud_stem_m=0.0)
        line = estimate("harvestd", cloud, UP)
        assert line.info["stem_grown_m"] > 0.008 and line.info["stem_length_m"] < 0.018
        assert line.info["stem_continued_m"] > 0.001
        moved = np.linalg.norm(line.stem_point - grown.stem_point)
        assert abs(moved - line.info["stem_continued_m"]) < 0.002  # down the axis, C dropping little
        assert np.linalg.norm(line.stem_point - C) < np.linalg.norm(grown.stem_point - C) - 0.001
        d = pose_line_truth(A, B, C)[1]
        assert angle_error_deg(line.direction, d) < angle_error_deg(grown.direction, d)


def test_harvestd_ignores_scattered_points_below_the_stem():
    """Stray depth under the shoot (isolated points, no cluster of 5 within 3 mm) is not a
    stem's foot: C stays on the stem."""
    rng = np.random.default_rng(5)
    pts, parts, A, B, C = shoot(rng, tilt_deg=10.0)
    strays = C + rng.uniform([-0.015, -0.015, -0.03], [0.015, 0.015, -0.004], (8, 3))
    line = estimate("harvestd", np.concatenate([pts, strays]), UP)
    assert np.linalg.norm(line.stem_point - C) < 3e-3
    assert "stem_grown_m" not in line.info or line.info["stem_grown_m"] < 0.003


def test_harvestd_without_foot_recovery_ignores_a_flying_pixel_streak():
    """A dense streak of flying pixels under the stem (depth mixed between the stem's edge
    and the canopy) is, to the foot recovery, a sparse stem foot: it follows it. With
    ``stem_grow_m=0`` (for a sensor whose flying pixels survive the image-space filter)
    the density test alone decides, and the streak does not become C."""
    rng = np.random.default_rng(5)
    pts, parts, A, B, C = shoot(rng, tilt_deg=10.0)
    streak = C + np.outer(rng.uniform(0.004, 0.03, 25), unit([0.3, -0.2, -1.0]))
    streak += rng.normal(0, 1e-3, streak.shape)
    both = np.concatenate([pts, streak])
    assert np.linalg.norm(estimate("harvestd", both, UP, stem_grow_m=0.0).stem_point - C) < 3e-3
    assert np.linalg.norm(estimate("harvestd", both, UP).stem_point - C) > 0.01


# --------------------------------------------------------------------------- pso-wls pieces


def test_wls_lines_solve_the_seeds_weighted_normal_equations():
    rng = np.random.default_rng(2)
    z = np.sort(rng.uniform(-0.02, 0.03, 25))
    xy = np.stack([0.3 * z + 0.01, -0.2 * z], axis=1) + rng.normal(0, 1e-3, (25, 2))
    alphas = np.array([-4.0, 0.0, 3.0])
    slope, icpt = wls_lines(z, xy, alphas)
    zn = (z - z.min()) / (z.max() - z.min())
    for k, a in enumerate(alphas):
        w = np.exp(a * zn)
        for j in range(2):
            # np.polyfit minimises sum((w_p * residual)^2): w_p = sqrt(omega)
            ref = np.polyfit(z, xy[:, j], 1, w=np.sqrt(w))
            np.testing.assert_allclose([slope[k, j], icpt[k, j]], ref, rtol=1e-9, atol=1e-12)


def test_layer_centroids_average_each_slab():
    h = np.array([0.0, 0.0005, 0.0021, 0.0029, 0.0090])
    xy = np.array([[1.0, 0], [3.0, 0], [0, 2.0], [0, 4.0], [5.0, 5.0]])
    z, c = layer_centroids(h, xy, 0.002)
    np.testing.assert_allclose(z, [0.00025, 0.0025, 0.009])
    np.testing.assert_allclose(c, [[2.0, 0], [0, 3.0], [5.0, 5.0]])


def test_pso_wls_alpha_minimises_the_boundary_distance_and_is_seeded():
    pts, *_ = shoot(np.random.default_rng(6))
    best = fit_pso_wls(pts, UP, seed=1)
    again = fit_pso_wls(pts, UP, seed=1)
    assert best.info["alpha"] == again.info["alpha"]
    grid = [fit_pso_wls(pts, UP, alpha=a).info["fitness_m"] for a in np.linspace(-10, 10, 41)]
    assert best.info["fitness_m"] <= min(grid) + 1e-5
    assert -10.0 <= best.info["alpha"] <= 10.0


def test_pso_wls_layers_can_follow_the_principal_axis():
    axis = tilted(30.0, 0.0)
    pts = cylinder(np.random.default_rng(8), axis)
    line = fit_pso_wls(pts, UP, axis="pca")
    assert line.info["axis"] == "pca" and angle_error_deg(line.direction, -axis) < 2.0
    with pytest.raises(ValueError, match="axis must be"):
        fit_pso_wls(pts, UP, axis="x")


def test_up_frame_is_a_rotation_with_up_last():
    for up in (UP, unit([0.2, -0.9, 0.3]), unit([1.0, 0.0, 0.0])):
        R = up_frame(up)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_allclose(R[2], up)


# --------------------------------------------------------------------------- the swarm


def test_pso_finds_the_minimum_of_a_bowl_calling_the_cost_once_per_iteration():
    calls = []

    def bowl(x):
        calls.append(x.shape)
        return np.sum((x - [0.3, -1.2]) ** 2, axis=1)

    res = pso.minimize(bowl, [-5.0, -5.0], [5.0, 5.0], n_particles=12, iterations=40, seed=0)
    np.testing.assert_allclose(res.x, [0.3, -1.2], atol=1e-3)
    assert len(calls) == 41 and all(s == (12, 2) for s in calls) and res.n_evaluations == 12 * 41
    assert np.all(np.diff(res.history) <= 0)


def test_pso_stays_in_its_box_and_is_reproducible():
    def slope(x):
        return x[:, 0]  # minimum beyond the lower bound

    a = pso.minimize(slope, -2.0, 3.0, seed=4)
    b = pso.minimize(slope, -2.0, 3.0, seed=4)
    assert a.x[0] == pytest.approx(-2.0, abs=1e-6) and a.x[0] >= -2.0
    assert a.x[0] == b.x[0] and a.cost == b.cost


def test_pso_treats_non_finite_costs_as_worst_and_refuses_an_empty_box():
    res = pso.minimize(lambda x: np.where(x[:, 0] > 0, np.nan, (x[:, 0] + 1) ** 2), -3.0, 3.0, seed=2)
    assert res.x[0] == pytest.approx(-1.0, abs=1e-3)
    with pytest.raises(ValueError, match="lower < upper"):
        pso.minimize(lambda x: x[:, 0], 1.0, 1.0)


def test_pso_stops_early_once_it_no_longer_improves():
    res = pso.minimize(lambda x: np.zeros(len(x)), -1.0, 1.0, iterations=50, patience=3, seed=0)
    assert len(res.history) == 4


# --------------------------------------------------------------------------- the simulator


def sim_shoot_clouds(seed: int):
    """Every labelled shoot of frame 0 of a simulated D405 over the tea row: its cloud
    back-projected from the noisy depth through the pipeline's isolation and cleaning
    (camera frame), part labels carried through the voxel grid, "up" in the camera
    frame, and its keypoints (camera frame)."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=seed, realtime=False, cache_frames=1)
    frame = cam.frame_at(0)
    truth = cam.ground_truth(0)
    depth = frame.depth_m()
    up = frame.T_world_camera[:3, :3].T @ UP
    boxes = find_objects(truth.instance_ids)
    out = []
    for t in truth.labelled():
        sl = boxes[t.instance_id - 1]
        box = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
        inst = Instance(t.class_name, 1.0, box, truth.instance_ids[sl] == t.instance_id)
        raw, px = backproject_instance(depth, frame.intrinsics, inst, (0.07, 0.50))
        if len(raw) < 30:
            continue
        pts = clean(raw, 0.001, 20, 2.0)
        if len(pts) < 30:
            continue
        parts = carry_labels(raw, truth.part_ids[px[:, 1], px[:, 0]], pts)
        out.append((pts, parts, up, t.camera))
    return out


@pytest.fixture(scope="module")
def sim_clouds():
    # scenes not used while tuning harvestd (seeds 0-17 were)
    return sim_shoot_clouds(31) + sim_shoot_clouds(32)


def test_on_simulated_single_views_harvestd_beats_the_seeds_methods(sim_clouds):
    assert len(sim_clouds) >= 25
    errors = {}
    for name, use_parts in (("lsq", False), ("pso-wls", False), ("harvestd", False), ("harvestd", True)):
        key = name + (" +parts" if use_parts else "")
        errors[key] = np.array(
            [
                float(
                    angle_error_deg(estimate(name, p, up, lab if use_parts else None).direction, kp.direction)
                )
                for p, lab, up, kp in sim_clouds
            ]
        )
    mean = {k: v.mean() for k, v in errors.items()}
    assert mean["harvestd"] < mean["pso-wls"] and mean["harvestd"] < mean["lsq"], mean
    assert mean["harvestd"] < 0.5 * min(mean["pso-wls"], mean["lsq"]), mean
    assert np.median(errors["harvestd"]) < 3.0, mean
    # a hidden stem is continued down the bud's axis with or without the parts (which
    # name the bud instead of taking T2 for it): both far better than the seed's methods
    assert mean["harvestd +parts"] < 0.5 * min(mean["pso-wls"], mean["lsq"]), mean
    cut = np.array(
        [
            float(angle_error_deg(estimate("harvestd", p, up, bud_stem_m=0.0).direction, kp.direction))
            for p, lab, up, kp in sim_clouds
        ]
    )
    assert mean["harvestd"] < 0.9 * cut.mean(), (mean, cut.mean())


def test_the_view_check_measures_the_views_spread_and_takes_their_axis_where_they_agree():
    from pipeline.core import view_check
    from pipeline.fuse import ViewPiece

    rng = np.random.default_rng(41)
    # three views of one shoot: its dense cloud dealt out into three samplings
    pts, _, A, B, C = shoot(rng, density=3.0)
    deal = rng.integers(0, 3, len(pts))
    pieces = [ViewPiece(k, pts[deal == k]) for k in range(3)]
    _, truth = pose_line_truth(A, B, C)
    cfg = PipelineConfig()
    assert all(len(p.points) >= cfg.fuse.view_spread_min_points for p in pieces)
    fused = estimate("harvestd", pts, UP).direction
    assert angle_error_deg(fused, truth) < 5.0
    axis, spread = view_check(pieces, fused, cfg)
    assert axis is None and spread < cfg.fuse.view_consensus_min_deg  # the views agree with it
    # each piece was posed once, and keeps its own axis for the next frame's check
    assert all(p.own_posed and angle_error_deg(p.own_axis, truth) < 10.0 for p in pieces)
    own = np.array([p.own_axis for p in pieces])
    # a fused axis 40 deg off what the views say alone: where they agree with each other
    # (within view_consensus_agree_deg) their mean is taken, else the spread is about 40 deg
    off = Rotation.from_rotvec(np.radians(40.0) * unit(np.cross(fused, UP))).apply(fused)
    pair = max(angle_error_deg(own[i], own[j]) for i in range(3) for j in range(i + 1, 3))
    tight = cfg.model_copy(
        update={"fuse": cfg.fuse.model_copy(update={"view_consensus_agree_deg": pair + 0.1})}
    )
    axis, spread = view_check(pieces, off, tight)
    assert axis is not None and angle_error_deg(axis, own.sum(axis=0)) < 1e-6 and spread <= pair
    # the fused pose's hidden stem was turned out of seen space, and the consensus's line
    # puts C back (projected onto it, as with_axis does) where a view saw through: the
    # fused axis stays; with no turn to undo the consensus is taken as before
    line = estimate("harvestd", pts, UP)
    m = unit(own.sum(axis=0))
    c_new = line.point + ((line.stem_point - line.point) @ m) * m

    def seen_at(p):
        return lambda x: (np.linalg.norm(x - p, axis=1) < 1e-9).astype(int)

    ends = (line.point, line.stem_point)
    turned = {"hidden_turned_deg": 20.0}
    assert view_check(pieces, off, tight, seen_at(line.stem_point), ends, turned)[0] is not None
    assert view_check(pieces, off, tight, seen_at(c_new), ends, {})[0] is not None
    axis, refused = view_check(pieces, off, tight, seen_at(c_new), ends, turned)
    assert axis is None and 32.0 < refused < 48.0  # the spread about the fused axis
    loose = cfg.model_copy(
        update={"fuse": cfg.fuse.model_copy(update={"view_consensus_agree_deg": pair - 0.1})}
    )
    axis, spread = view_check(pieces, off, loose)
    assert axis is None and 32.0 < spread < 48.0
    off_cfg = cfg.model_copy(update={"fuse": cfg.fuse.model_copy(update={"view_consensus_min_deg": 0.0})})
    assert view_check(pieces, off, off_cfg)[0] is None  # the consensus off: the spread alone
    # one view to pose (the others too small), or the check off: nothing
    small = [ViewPiece(0, pieces[0].points)] + [ViewPiece(k, pieces[k].points[:100]) for k in (1, 2)]
    assert view_check(small, fused, cfg) == (None, None)
    assert small[0].own_posed and not small[1].own_posed
    none = cfg.model_copy(update={"fuse": cfg.fuse.model_copy(update={"view_spread_min_points": 0})})
    assert view_check([ViewPiece(k, p.points) for k, p in enumerate(pieces)], fused, none) == (None, None)
    # one view that says something else (a flat scatter: posed lying down) does not move
    # the median of three, nor is it a consensus; a view cleaning leaves nothing of is left out
    flat = ViewPiece(3, np.column_stack([rng.uniform(0, 0.03, (300, 2)), np.zeros(300)]))
    axis, spread = view_check(pieces[:2] + [flat], fused, cfg)
    assert axis is None and spread < 5.0 and angle_error_deg(flat.own_axis, fused) > 45.0
    blob = ViewPiece(4, np.tile(pts[:1], (300, 1)))
    assert view_check([pieces[0], blob], fused, cfg) == (None, None)
    assert blob.own_posed and blob.own_axis is None


def test_a_pose_turned_onto_another_axis_keeps_d_and_moves_c_onto_the_new_line():
    from pipeline.tea import with_axis

    rng = np.random.default_rng(5)
    pts, _, A, B, C = shoot(rng)
    pose = to_tea_pose(estimate("harvestd", pts + [0.0, 0.0, 0.3], UP), 0.005)
    turn = Rotation.from_rotvec(np.radians(12.0) * unit(np.cross(pose.axis, UP)))
    new = with_axis(pose, 2.0 * turn.apply(pose.axis), pts + [0.0, 0.0, 0.3], 0.005)
    assert (
        angle_error_deg(new.axis, turn.apply(pose.axis)) < 1e-9 and abs(np.linalg.norm(new.axis) - 1) < 1e-12
    )
    np.testing.assert_allclose(new.axis_point, pose.axis_point)
    # C on the new line through D, the picking point 5 mm up it, the approach across it
    assert line_residual_rms(new.stem_point[None], new.axis_point, new.axis) < 1e-12
    np.testing.assert_allclose(new.pick_point, new.stem_point - 0.005 * new.axis, atol=1e-12)
    assert abs(new.approach @ new.axis) < 1e-9
    assert new.residual_m == pytest.approx(line_residual_rms(pts + [0.0, 0.0, 0.3], new.axis_point, new.axis))


def _looking_down(x_split: float, xy: np.ndarray, z_cam: float, z_canopy: float, z_leaf: float):
    """A camera straight above ``xy`` at height ``z_cam`` (world z up), its depth
    image a canopy at height ``z_canopy`` seen past an old leaf at ``z_leaf`` that covers
    every ray reaching its height at world x < ``x_split``: ``(depth, intrinsics,
    T_world_camera)`` as :func:`pipeline.fuse.seen_through` reads a view."""
    from drivers.types import Intrinsics

    K = Intrinsics(width=320, height=320, fx=300.0, fy=300.0, cx=160.0, cy=160.0)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z down, x along world x
    T[:3, 3] = [xy[0], xy[1], z_cam]
    u = np.arange(K.width)
    d_leaf, d_canopy = z_cam - z_leaf, z_cam - z_canopy
    x_at_leaf = xy[0] + (u - K.cx) * d_leaf / K.fx
    row = np.where(x_at_leaf < x_split, d_leaf, d_canopy).astype(np.float32)
    return np.tile(row, (K.height, 1)), K, T


def test_a_continuation_a_view_saw_through_turns_into_the_space_it_did_not():
    """The stem under bud and leaf hidden from a camera above by an old leaf that covers
    only the side away from where the bud's axis points (-x): the continuation down that
    axis (+x) crosses rays that reached the canopy behind it, so the stem is not there;
    it turns into the leaf's shadow, by no more than the limit, and every point of the
    turned stem is hidden. A leaf covering everything hides the prior: nothing moves."""
    from pipeline.fuse import seen_through

    pts, parts, A, B, C = shoot(
        np.random.default_rng(9), tilt_deg=20.0, azimuth_deg=180.0, splay_deg=40.0, stem_m=0.024
    )
    seen = parts != STEM
    prior = estimate("harvestd", pts[seen], UP)
    start = estimate("harvestd", pts[seen], UP, bud_stem_m=0.0).stem_point  # the seen bottom
    assert prior.info["stem_continued_m"] > 0.014
    assert prior.stem_point[0] > start[0] + 0.002  # the prior leaves towards +x
    z_top = float(pts[:, 2].max())
    half = _looking_down(start[0] + 0.001, start[:2], z_top + 0.25, C[2] - 0.03, z_top + 0.01)
    whole = _looking_down(np.inf, start[:2], z_top + 0.25, C[2] - 0.03, z_top + 0.01)
    seg = np.linspace(0.125, 1.0, 8)[:, None]

    def free(view):
        return lambda x: seen_through(x, [view], 0.003, 1)

    assert free(half)(start + seg * (prior.stem_point - start)).max() == 1  # the prior is seen through
    covered = estimate("harvestd", pts[seen], UP, seen_through=free(whole))
    np.testing.assert_array_equal(covered.stem_point, prior.stem_point)
    assert "hidden_seen_through" not in covered.info
    turned = estimate("harvestd", pts[seen], UP, seen_through=free(half))
    assert turned.info["hidden_seen_through"]
    assert 5.0 <= turned.info["hidden_turned_deg"] <= 40.0
    length = turned.info["stem_continued_m"]
    assert length == prior.info["stem_continued_m"]  # the same length, another way
    np.testing.assert_allclose(np.linalg.norm(turned.stem_point - start), length, atol=1e-9)
    assert turned.stem_point[0] < start[0] + 0.001  # into the shadow
    assert free(half)(start + seg * (turned.stem_point - start)).max() == 0
    off = estimate("harvestd", pts[seen], UP, seen_through=free(half), hidden_turn_max_deg=0.0)
    np.testing.assert_array_equal(off.stem_point, prior.stem_point)


def test_a_hidden_stem_under_a_hanging_leaf_turns_out_of_seen_space_too():
    pts, parts, A, B, C = shoot(np.random.default_rng(10), 0.0, splay_deg=140.0, leaf_w=0.045, leaf_m=0.05)
    hidden = parts != STEM
    prior = estimate("harvestd", pts[hidden], UP)
    assert prior.info["stem_hidden"]
    neck = prior.stem_point + 0.022 * UP  # 22 mm straight below the neck
    # every point on the +x side of the neck's vertical was seen through
    turned = estimate(
        "harvestd", pts[hidden], UP, seen_through=lambda x: (x[:, 0] > neck[0] - 1e-4).astype(int)
    )
    assert turned.info["stem_hidden"] and 5.0 <= turned.info["hidden_turned_deg"] <= 40.0
    np.testing.assert_allclose(np.linalg.norm(turned.stem_point - neck), 0.022, atol=1e-9)
    assert turned.stem_point[0] < neck[0]


def test_a_sparse_foot_s_trail_a_view_saw_through_is_refused_as_flying_pixels():
    """The trail of :func:`test_harvestd_follows_a_sparse_stem_foot_across_a_gap`,
    with a view that saw past most of it (flying pixels, not an opaque stem): it is not
    followed, and the stem is continued from the top of the gap instead. Seen past on a
    few of its points only (under ``grow_seen_max``), or not at all, it is followed."""
    pts, _, A, B, C = sparse_foot_shoot(np.random.default_rng(40))
    top = C + 0.010 * tilted(10.0, 30.0)  # the trail is the stem's lowest 10 mm

    def past(share):  # a view saw past the trail's lowest ``share`` of its height
        return lambda x: (((x - C) @ UP) < share * ((top - C) @ UP) + 1e-4).astype(int)

    followed = estimate("harvestd", pts, UP)
    for share in (0.0, 0.3):
        line = estimate("harvestd", pts, UP, seen_through=past(share))
        np.testing.assert_array_equal(line.stem_point, followed.stem_point)
        assert "stem_grow_seen_through" not in line.info
    refused = estimate("harvestd", pts, UP, seen_through=past(1.0))
    assert refused.info["stem_grow_seen_through"] and "stem_grown_m" not in refused.info
    assert refused.info["stem_continued_m"] > 0.005  # the stem goes on from the gap's top
    assert np.linalg.norm(refused.stem_point - C) > 0.004
    kept = estimate("harvestd", pts, UP, seen_through=past(1.0), grow_seen_max=1.0)
    np.testing.assert_array_equal(kept.stem_point, followed.stem_point)
