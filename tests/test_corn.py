"""The corn profile (``pipeline.corn``, the corn seed's rolling angles and grasp points):
its statistics pinned on samples with known answers, the two methods on analytic
blades with known angles, then through the pipeline, ``harvestd eval corn`` and the
service on simulated maize rows, measured against the simulator's truth."""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import warnings

import numpy as np
import pytest
from pydantic import ValidationError
from scipy import stats

from pipeline.config import PipelineConfig
from pipeline.core import Pipeline
from pipeline.corn import (
    GMEANS_CRITICAL,
    CornLeafError,
    CornParams,
    anderson_darling,
    choose_cluster,
    estimate_corn_leaf,
    gmeans_1d,
    gmm_1d,
    kmeans_1d,
    method_params,
)
from service.eval_cli import FixedSegmenter
from service.eval_corn import CornBenchmark, _Surfaces, judge_target, run
from service.eval_tea import truth_instances
from service.messages import validate
from sim_drivers.camera import SimCamera

#: the simulated corn camera's orientation (robot frame <- optical frame): level across
#: the row, looking 30 deg down into it, from 0.60 m up in the lane
R_WC = np.array([[1.0, 0.0, 0.0], [0.0, -0.5, math.sqrt(3) / 2], [0.0, -math.sqrt(3) / 2, -0.5]])
EYE = np.array([0.0, 0.034, 0.60])
SEED = method_params("seed", CornParams(voxel_m=0.004))


def _blade(pieces, width=0.08, step=0.002, noise=3e-4, seed=0, origin=(0.0, 0.38, 0.40)):
    """An analytic blade along the robot's x, in the camera frame: ``pieces`` is a list of
    ``(length_m, angle_deg or (from, to))``, a constant rolling angle or a twist from one
    to the other (smoothstep), or ``(length_m, None)``, a gap (hidden). The upper-face
    normal at rolling angle phi is ``(0, cos phi, sin phi)``: ``arccos(n . y) = phi``.
    Returns camera-frame points and, per constant piece, its true angle and centre."""
    rng = np.random.default_rng(seed)
    pts, truth = [], []
    s0 = 0.0
    for length, angle in pieces:
        s = np.arange(s0, s0 + length, step)
        if angle is not None:
            if isinstance(angle, tuple):
                x = (s - s0) / length
                phi = np.radians(angle[0] + (angle[1] - angle[0]) * x * x * (3 - 2 * x))
            else:
                phi = np.full(len(s), np.radians(angle))
            tau = np.arange(-width / 2, width / 2, step)
            S, T = np.meshgrid(s, tau, indexing="ij")
            P = np.stack([S, T * np.sin(phi)[:, None], -T * np.cos(phi)[:, None]], -1).reshape(-1, 3)
            pts.append(P)
            if not isinstance(angle, tuple):
                truth.append((float(angle), P.mean(axis=0)))
        s0 += length
    world = np.vstack(pts) + np.asarray(origin)
    world = world + rng.normal(0.0, noise, world.shape)
    cam = (world - EYE) @ R_WC  # R^T (p - eye), row-wise
    return cam, [(a, (c + np.asarray(origin) - EYE) @ R_WC) for a, c in truth]


# --------------------------------------------------------------------------- statistics


def test_the_anderson_darling_statistic_is_scipy_s_adjusted_for_estimated_parameters():
    rng = np.random.default_rng(1)
    for x in (rng.normal(3.0, 2.0, 500), rng.uniform(0, 1, 200), rng.exponential(1.0, 1000)):
        n = len(x)
        with warnings.catch_warnings():  # scipy >= 1.17 asks for a p-value method; not used here
            warnings.simplefilter("ignore", FutureWarning)
            a2 = stats.anderson(x, "norm").statistic
        want = a2 * (1 + 4 / n - 25 / n**2)
        assert anderson_darling(x) == pytest.approx(want, rel=1e-9)
    # a Gaussian sample passes G-means' test, two Gaussians 20 sd apart fail it by far
    assert anderson_darling(rng.normal(90.0, 3.0, 2000)) < GMEANS_CRITICAL
    two = np.r_[rng.normal(60.0, 3.0, 1000), rng.normal(120.0, 3.0, 1000)]
    assert anderson_darling(two) > 50 * GMEANS_CRITICAL
    assert anderson_darling(np.ones(50)) == 0.0 and anderson_darling(np.arange(5.0)) == 0.0


def test_one_dimensional_k_means_is_lloyd_s():
    rng = np.random.default_rng(2)
    x = np.r_[rng.normal(40, 5, 300), rng.normal(75, 8, 200), rng.normal(130, 4, 400)]
    init = np.array([50.0, 90.0, 100.0])
    c, lab = kmeans_1d(x, init)
    ref = init.copy()  # the textbook loop, every value against every centre
    for _ in range(200):
        r = np.argmin(np.abs(x[:, None] - ref[None]), axis=1)
        ref = np.array([x[r == j].mean() for j in range(3)])
    assert c == pytest.approx(np.sort(ref), abs=1e-9)
    assert np.array_equal(lab, np.argmin(np.abs(x[:, None] - c[None]), axis=1))
    for j in range(3):
        assert c[j] == pytest.approx(x[lab == j].mean(), abs=1e-9)


@pytest.mark.parametrize("means", [(90.0,), (60.0, 110.0), (45.0, 80.0, 130.0)])
def test_g_means_finds_how_many_gaussians_there_are(means):
    rng = np.random.default_rng(3)
    x = np.concatenate([rng.normal(m, 3.0, 800) for m in means])
    c, lab = gmeans_1d(x, max_k=6, min_points=30)
    assert len(c) == len(means)
    assert c == pytest.approx(np.array(means), abs=0.5)
    assert len(np.unique(lab)) == len(means)


def test_g_means_stops_at_max_k_and_at_small_sides():
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(m, 2.0, 500) for m in (40.0, 80.0, 120.0, 160.0)])
    assert len(gmeans_1d(x, max_k=2, min_points=30)[0]) == 2
    # a group of 20 beside 2,000 is not split off when a side needs 30
    y = np.r_[rng.normal(90.0, 3.0, 2000), rng.normal(140.0, 1.0, 20)]
    assert len(gmeans_1d(y, max_k=6, min_points=30)[0]) == 1
    assert len(gmeans_1d(y, max_k=6, min_points=10)[0]) == 2


def test_the_mixture_recovers_its_components():
    rng = np.random.default_rng(5)
    x = np.r_[rng.normal(62.0, 3.0, 3000), rng.normal(105.0, 6.0, 1000)]
    c, lab = kmeans_1d(x, np.array([50.0, 120.0]))
    mu, var, w, resp = gmm_1d(x, lab, 2)
    assert mu == pytest.approx([62.0, 105.0], abs=0.4)
    assert np.sqrt(var) == pytest.approx([3.0, 6.0], abs=0.3)
    assert w == pytest.approx([0.75, 0.25], abs=0.02)
    assert resp[np.argmin(np.abs(x - 62.0)), 0] > 0.99
    # a value between them is shared by Bayes' rule on the fitted components
    i = int(np.argmin(np.abs(x - 75.0)))
    joint = w * np.exp(-0.5 * (x[i] - mu) ** 2 / var) / np.sqrt(2 * np.pi * var)
    assert resp[i] == pytest.approx(joint / joint.sum(), rel=1e-9)


# --------------------------------------------------------------------------- the leaf


@pytest.mark.parametrize("method", ["harvestd", "seed"])
def test_two_segments_and_the_twist_between_them(method):
    cam, truth = _blade([(0.12, 70.0), (0.04, (70.0, 120.0)), (0.12, 120.0)])
    params = CornParams(voxel_m=0.004) if method == "harvestd" else SEED
    leaf = estimate_corn_leaf(cam, R_WC, params)
    flat = sorted(leaf.segments, key=lambda s: -s.n_points)[:2]
    flat.sort(key=lambda s: s.rolling_angle_deg)
    for seg, (angle, centre) in zip(flat, truth, strict=True):
        assert seg.rolling_angle_deg == pytest.approx(angle, abs=1.0)
        assert np.linalg.norm(seg.grasp_point - centre) < 0.012
        # the normal is the blade's, (0, cos phi, sin phi) in the robot frame, either face
        n_true = R_WC.T @ [0.0, math.cos(math.radians(angle)), math.sin(math.radians(angle))]
        assert abs(seg.normal @ n_true) > math.cos(math.radians(2.0))
        assert abs(seg.axis @ R_WC[0]) > 0.98  # along the blade: the robot's x
    # what else is found lies in the twist: between the two angles, fewer points
    for seg in leaf.segments:
        if seg not in flat:
            assert 72.0 < seg.rolling_angle_deg < 118.0
            assert seg.n_points < min(f.n_points for f in flat) / 3
    angles = [s.rolling_angle_deg for s in leaf.segments]
    assert angles == sorted(angles)
    # each point's label names the segment whose grasp point is its points' mean
    for j, seg in enumerate(leaf.segments):
        assert np.allclose(leaf.points[leaf.labels == j].mean(axis=0), seg.grasp_point)


def test_one_noisy_flat_blade_is_one_segment_where_the_seed_s_g_means_splits_it():
    # 2 mm of depth noise, the D405's at 0.4-0.5 m: the normals' angles are not one
    # Gaussian, and G-means splits them
    cam, _ = _blade([(0.25, 90.0)], noise=2e-3, seed=0)
    seed = estimate_corn_leaf(cam, R_WC, SEED)
    assert seed.k > 1 and len(seed.segments) > 1
    assert all(80.0 < s.rolling_angle_deg < 100.0 for s in seed.segments)
    ours = estimate_corn_leaf(cam, R_WC, CornParams(voxel_m=0.004))
    assert len(ours.segments) == 1  # the groups merged: one segment, nearly all its points
    assert ours.segments[0].rolling_angle_deg == pytest.approx(90.0, abs=0.5)
    assert ours.segments[0].n_points > 0.9 * ours.n_points


def test_a_leaf_seen_in_two_pieces_at_one_angle_gives_two_places_to_grasp():
    cam, truth = _blade([(0.10, 100.0), (0.06, None), (0.10, 100.0)])
    ours = estimate_corn_leaf(cam, R_WC, CornParams(voxel_m=0.004))
    assert len(ours.segments) == 2
    assert all(abs(s.rolling_angle_deg - 100.0) < 1.0 for s in ours.segments)
    centres = sorted([s.grasp_point for s in ours.segments], key=lambda p: p @ R_WC[0])
    for got, (_, want) in zip(centres, truth, strict=True):
        assert np.linalg.norm(got - want) < 0.01
    # the seed keeps one cluster of the box's points: one piece, one target
    assert len(estimate_corn_leaf(cam, R_WC, SEED).segments) == 1


def test_points_without_a_neighbourhood_have_no_normal_not_open3d_s_default():
    from pipeline.corn import upper_normals

    cam, _ = _blade([(0.10, 60.0)])
    lonely = np.array([[0.3, 0.3, 0.9], [0.3, 0.305, 0.9]])  # two points 5 mm apart, far from the blade
    normals, ok = upper_normals(np.vstack([cam, lonely]), R_WC, np.array([0.0, 0.0, 1.0]), 0.02, 30)
    assert ok[: len(cam)].all() and not ok[len(cam) :].any()
    world = normals[: len(cam)] @ R_WC.T
    assert (world[:, 2] >= 0).all()  # the upper face's
    assert np.degrees(np.arccos(np.median(world[:, 1]))) == pytest.approx(60.0, abs=0.5)


def test_the_seed_s_cluster_choice_is_points_over_distance():
    rng = np.random.default_rng(6)
    far = rng.normal([0.0, 0.0, 0.5], 0.01, (100, 3))  # 100 / 0.5 m = 200
    near = rng.normal([0.0, 0.0, 0.2], 0.01, (60, 3))  # 60 / 0.2 m = 300
    pts = np.vstack([far, near])
    labels = np.r_[np.zeros(100, int), np.ones(60, int)]
    assert choose_cluster(pts, labels) == 1
    assert choose_cluster(pts, np.r_[np.zeros(100, int), np.full(60, -1)]) == 0
    assert choose_cluster(pts, np.full(160, -1)) is None


def test_bad_leaf_points_get_a_clear_error():
    cam, _ = _blade([(0.12, 90.0)])
    with pytest.raises(CornLeafError, match="non-finite"):
        estimate_corn_leaf(np.vstack([cam, [[np.nan, 0.0, 0.4]]]), R_WC)
    with pytest.raises(CornLeafError, match="at least"):
        estimate_corn_leaf(cam[:5], R_WC)
    with pytest.raises(CornLeafError, match=r"\(N, 3\)"):
        estimate_corn_leaf(cam[:, :2], R_WC)
    with pytest.raises(CornLeafError, match="rotation"):
        estimate_corn_leaf(cam, np.full((3, 3), np.nan))
    scattered = np.random.default_rng(7).uniform(-1.0, 1.0, (200, 3)) + [0.0, 0.0, 2.0]
    with pytest.raises(CornLeafError, match="no cluster"):
        estimate_corn_leaf(scattered, R_WC)


def test_the_corn_config_refuses_what_it_cannot_run():
    ok = PipelineConfig.model_validate({"profile": "corn"})
    assert ok.corn.method == "harvestd" and ok.corn.points_from == "mask"
    assert (
        PipelineConfig.model_validate({"profile": "corn", "corn": {"method": "seed"}}).corn.points_from
        == "box"
    )
    bad = [
        ({"fuse": {"views": 3}}, "poses each view alone"),
        ({"segmenter": {"type": "color"}}, "not corn leaves"),
        ({"corn": {"reference_axis": [0, 0, 1]}}, "along up"),
        ({"corn": {"up": [0, 0, 0]}}, "non-zero"),
        ({"corn": {"method": "pca"}}, "method"),
        ({"corn": {"max_segments": 0}}, "max_segments"),
        ({"corn": {"points": "hull"}}, "points"),
    ]
    for extra, msg in bad:
        with pytest.raises(ValidationError, match=msg):
            PipelineConfig.model_validate({"profile": "corn", **extra})


# --------------------------------------------------------------------------- simulated rows


@pytest.fixture(scope="module")
def corn_view():
    cam = SimCamera(profile="corn", seed=41, sensor="d405", realtime=False)
    return cam.frame_at(0), cam.ground_truth(0)


def _truth_pipeline(**corn) -> Pipeline:
    p = Pipeline(PipelineConfig.model_validate({"profile": "corn", "max_targets": 500, "corn": corn}))
    p.segmenter = FixedSegmenter()
    return p


def test_the_pipeline_grasps_simulated_leaves_at_their_rolling_angles(corn_view):
    frame, truth = corn_view
    p = _truth_pipeline()
    p.segmenter.instances = [i for i, _ in truth_instances(truth)]
    result = p.process(frame)
    assert len(result.targets) >= 20
    surfaces = _Surfaces(truth)
    judged = [judge_target(t, truth, surfaces) for t in result.targets]
    on = [j for j in judged if j["on"] is not None]
    assert len(on) >= 0.9 * len(judged)
    assert np.median([j["angle_deg"] for j in on]) < 1.0
    assert np.percentile([j["angle_deg"] for j in on], 90) < 3.0
    assert np.median([j["surface_mm"] for j in on]) < 3.0
    msg = result.to_message("robot1", "d405", 0)
    validate(msg, "harvestd.targets/1")
    for t, target in zip(msg["targets"], result.targets, strict=True):
        q = t["quality"]
        assert t["action"] == "grasp" and t["class"] == "corn_leaf"
        assert q["rolling_angle_deg"] == pytest.approx(target.rolling_angle_deg)
        assert q["leaf_segments"] == len(target.extras["leaf"].segments)
    # the approach is along the leaf's normal: near the true normal at the segment's grasp
    # point (the blade arches, and the piece seen is not the whole segment: 5-7 deg median
    # apart on scenes 0, 1, 41), and its own rolling angle is the segment's
    off, rolled = [], []
    R = frame.T_world_camera[:3, :3]
    for t, j in zip(result.targets, judged, strict=True):
        if j["on"] is not None:
            k, s = j["on"]
            seg = truth.targets[k - 1].segments[s]
            off.append(np.degrees(np.arccos(min(abs(float(np.dot(t.approach, seg.normal_camera))), 1.0))))
            n = R @ -t.approach
            n = n if n[2] >= 0 else -n  # the upper face's
            rolled.append(abs(np.degrees(np.arccos(np.clip(n[1], -1.0, 1.0))) - seg.rolling_angle_deg))
    assert np.median(off) < 10.0
    assert np.median(rolled) < 2.0
    # targets of one leaf share its box; every labelled leaf is a target's or counted
    boxes = {t.box_xyxy for t in result.targets}
    assert len(boxes) + p.poses_rejected == len(p.segmenter.instances)


def test_a_corn_frame_without_a_pose_is_counted_and_said_once(corn_view, caplog):
    frame, truth = corn_view
    p = _truth_pipeline()
    p.segmenter.instances = [i for i, _ in truth_instances(truth)]
    unposed = dataclasses.replace(frame, T_world_camera=None)
    with caplog.at_level(logging.WARNING, logger="pipeline.core"):
        assert p.process(unposed).targets == []
        assert p.process(unposed).targets == []
    assert p.poses_rejected == 2 * len(p.segmenter.instances)
    said = [r for r in caplog.records if "no camera pose" in r.getMessage()]
    assert len(said) == 1 and "camera_pose" in said[0].getMessage()


def test_the_seed_s_box_points_take_a_neighbour_s_leaf_where_ours_keep_the_mask(corn_view):
    frame, truth = corn_view
    instances = [i for i, _ in truth_instances(truth)]
    surfaces = _Surfaces(truth)
    own = {}
    for method in ("seed", "harvestd"):
        p = _truth_pipeline(method=method)
        p.segmenter.instances = instances
        res = p.process(frame)
        hits = []
        for t in res.targets:
            j = judge_target(t, truth, surfaces)
            k = t.extras["instance"]
            x0, y0, x1, y1 = k.box
            ids = truth.instance_ids[y0:y1, x0:x1][k.mask]
            mine = int(np.bincount(ids).argmax())
            if j["on"] is not None:  # on a segment (not a twist, a stalk, the soil): whose?
                hits.append(j["on"][0] == mine)
        own[method] = float(np.mean(hits))
    assert own["harvestd"] > 0.95
    assert own["seed"] < 0.5  # its box's nearest, largest cluster is often a leaf in front


def test_eval_corn_reports_both_methods_on_the_same_leaves(corn_view):
    report = run(CornBenchmark(seed=41, scenes=1))
    assert set(report["methods"]) == {"seed", "harvestd"}
    n = report["counts"]["segments"]
    assert n > 10
    ours, seed = report["methods"]["harvestd"], report["methods"]["seed"]
    for m in (ours, seed):
        assert m["segments"]["n"] == n and 0 < m["segments"]["found"] <= n
    assert ours["segments"]["angle_deg"]["rmse"] < 3.0
    assert ours["targets"]["over_10_deg"] <= seed["targets"]["over_10_deg"]
    # it judges every target the pipeline publishes on the scene, run here on its own
    frame, truth = corn_view
    p = _truth_pipeline()
    p.segmenter.instances = [i for i, _ in truth_instances(truth)]
    assert ours["targets"]["n"] == len(p.process(frame).targets)


def test_eval_corn_cli(capsys):
    from service.cli import main

    assert main(["eval", "corn", "--seed", "42", "--scenes", "1", "--methods", "harvestd", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert list(out["methods"]) == ["harvestd"] and out["benchmark"]["seed"] == 42
    assert main(["eval", "corn", "--methods", "pca"]) == 2
    assert "--methods" in capsys.readouterr().err
    assert main(["eval", "corn", "--segmenter", "grabcut"]) == 2
    assert "--masks model" in capsys.readouterr().err


def test_the_service_publishes_grasp_targets_with_the_corn_example(zenoh_pair, plain_subscriber):
    from helpers_sim import serve_example

    # a smaller frame: a quicker test; a corn frame takes ~1 s: the last one may finish
    cfg, pipeline, messages, summary = serve_example(
        "corn-sim.yaml",
        {"width": 424, "height": 240, "seed": 41},
        zenoh_pair[0],
        plain_subscriber,
        90.0,
        30.0,
    )
    assert cfg.pipeline.profile == "corn" and cfg.camera.params()["profile"] == "corn"
    assert len(messages) >= 2, f"no corn targets arrived; the service said {summary}"
    for m in messages:
        validate(m, "harvestd.targets/1")
        assert m["profile"] == "corn" and m["T_base_frame"] is not None
        for t in m["targets"]:
            assert t["action"] == "grasp" and t["class"] == "corn_leaf"
            assert 30.0 <= t["quality"]["rolling_angle_deg"] <= 150.0  # the simulator's range, 40-140
    assert summary["counters"]["poses_rejected"] == pipeline.poses_rejected


def test_the_steps_from_the_seed_s_method_to_ours_run_as_the_benchmark_does():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "corn_steps.py"
    spec = importlib.util.spec_from_file_location("corn_steps", path)
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    variants = tool.steps()
    names = list(variants)
    assert names[0] == "seed" and variants["seed"] == ("box", method_params("seed", CornParams(voxel_m=0.0)))
    assert variants[names[-2]] == ("mask", method_params("harvestd", CornParams(voxel_m=0.0)))
    # the variants' first and ours give what the methods give on the same scene
    pick = {k: variants[k] for k in ("seed", names[-2])}
    report = run(CornBenchmark(seed=42, scenes=1), variants=pick)
    methods = run(CornBenchmark(seed=42, scenes=1))["methods"]
    for name, method in (("seed", "seed"), (names[-2], "harvestd")):
        got, want = report["methods"][name], methods[method]
        assert got["segments"] == want["segments"] and got["targets"] == want["targets"]
