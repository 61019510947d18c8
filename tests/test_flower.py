"""The flower profile (``pipeline.flower``, the flower seed's PCA pose, diameter and
plucking point): pinned on analytic clouds with exact answers, then through the
pipeline and ``harvestd eval flower`` on simulated greenhouse benches, measured
against the truth the simulator keeps beside each frame."""

from __future__ import annotations

import dataclasses
import json
import logging

import numpy as np
import pytest
from pydantic import ValidationError
from scipy.spatial.transform import Rotation

from pipeline.clean import largest_cluster
from pipeline.config import PipelineConfig
from pipeline.core import Pipeline
from pipeline.flower import (
    SEED_FIT_MM,
    SEED_UPPER_MM,
    FlowerPoseError,
    estimate_flower,
    hull_centre,
)
from pipeline.instances import Instance
from service.eval_flower import FlowerBenchmark, flower_errors, run
from service.eval_tea import truth_instances
from service.messages import validate
from sim_drivers.camera import SimCamera

DOWN = np.array([0.0, 1.0, 0.0])  # a level camera's down: the image's +y


def _disc(
    axis: np.ndarray, centre: np.ndarray, radius: float, n: int = 1500, noise: float = 2e-4, seed: int = 0
):
    """A flat flower face: ``n`` points uniform on a disc across ``axis`` (unit), noisy."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(size=n))
    t = rng.uniform(0, 2 * np.pi, n)
    e1 = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis, e1)
    pts = centre + (r * np.cos(t))[:, None] * e1 + (r * np.sin(t))[:, None] * e2
    return pts + rng.normal(0, noise, pts.shape)


@pytest.mark.parametrize("tilt_deg", [0.0, 20.0, 40.0])
def test_a_flat_face_gives_its_normal_its_width_and_its_centre(tilt_deg):
    # the face's normal, signed down the stem, is the main axis; d is the disc's diameter
    axis = Rotation.from_euler("x", tilt_deg, degrees=True).apply(DOWN)
    centre = np.array([0.01, -0.02, 0.30])
    pts = _disc(axis, centre, 0.020)
    line = SEED_UPPER_MM["pansy"]
    pose = estimate_flower(pts, DOWN, line)
    assert np.degrees(np.arccos(pose.axis @ axis)) < 1.0  # signed too: ``axis`` points down
    assert abs(pose.diameter_m - 0.040) < 0.0012  # the hull of 1,500 points nearly reaches the rim
    assert abs(pose.inscribed_m - 0.040) < 0.003
    assert np.linalg.norm(pose.top - centre) < 0.001
    h = pose.height_m
    assert h == pytest.approx((0.36 * 1e3 * pose.diameter_m + 43.20) * 1e-3)  # the seed's pansy line
    # where the seed's line puts it on the true face: 57.6 mm below its centre
    true_pp = centre + (0.36 * 40.0 + 43.20) * 1e-3 * axis
    assert np.linalg.norm(pose.plucking_point - true_pp) < 0.0015
    # across the true stem from the camera's side, at the true plucking point
    ray = true_pp / np.linalg.norm(true_pp)
    across = ray - (ray @ axis) * axis
    assert np.degrees(np.arccos(pose.approach @ (across / np.linalg.norm(across)))) < 2.0
    assert pose.residual_m < 5e-4
    assert abs(pose.axes[1] @ axis) < 0.02 and abs(pose.axes[2] @ axis) < 0.02  # the face's directions


def test_a_streak_of_flying_pixels_off_the_rim_is_cut_away_before_the_pose():
    # the D405's flying pixels off a head's rim run along the viewing ray, dense enough
    # for SOR to keep: they pull the PCA over unless the largest cluster is taken first
    centre = np.array([0.0, 0.0, 0.30])
    face = _disc(DOWN, centre, 0.018, n=900)
    # a level camera looks along z, the face across y (down): the streak leaves the rim
    # away from the camera and down, past a gap of 5 mm
    ray = np.array([0.0, 0.5, np.sqrt(0.75)])
    t = np.linspace(0.010, 0.040, 120)[:, None]
    streak = centre + np.array([0.018, 0.0, 0.0]) + t * ray
    cloud = np.vstack([face, streak])
    np.testing.assert_array_equal(largest_cluster(cloud, 0.003, 5), face)
    np.testing.assert_array_equal(largest_cluster(cloud, 0.0, 5), cloud)  # off: the whole cloud
    sparse = np.arange(30)[:, None] * np.array([0.01, 0.0, 0.0])  # no point has a neighbour
    assert len(largest_cluster(sparse, 0.003, 5)) == 30
    line = SEED_UPPER_MM["pansy"]
    whole = estimate_flower(cloud, DOWN, line)
    cut = estimate_flower(largest_cluster(cloud, 0.003, 5), DOWN, line)
    assert np.degrees(np.arccos(cut.axis @ DOWN)) < 1.0
    assert np.degrees(np.arccos(whole.axis @ DOWN)) > 10.0


def test_the_top_centre_is_the_surface_on_the_axis_not_the_highest_point():
    # a face with a raised rim (a marigold's inner petals, a snapdragon's hood rise above
    # the centre): the top centre is the surface at the centre, not the rim's height
    rng = np.random.default_rng(1)
    n = 3000
    r = 0.018 * np.sqrt(rng.uniform(size=n))
    t = rng.uniform(0, 2 * np.pi, n)
    depth = 0.30 - 0.004 * (r / 0.018) ** 2  # the rim 4 mm nearer the camera than the centre
    pts = np.column_stack([r * np.cos(t), r * np.sin(t), depth])
    down = np.array([0.0, 0.0, 1.0])  # looking straight down
    pose = estimate_flower(pts, down, SEED_FIT_MM["marigold"])
    assert np.degrees(np.arccos(pose.axis @ down)) < 1.0
    assert abs(pose.top[2] - 0.30) < 0.0005
    assert np.linalg.norm(pose.top[:2]) < 0.001


def test_the_hull_centre_is_the_point_farthest_from_the_boundary():
    sq = np.array([[0, 0], [2, 0], [2, 2], [0, 2], [1, 1], [0.5, 1.5]], float)
    centre, r, width, corners = hull_centre(sq)
    np.testing.assert_allclose(centre, [1, 1], atol=1e-9)
    assert r == pytest.approx(1.0)
    assert width == pytest.approx(np.sqrt(8))
    assert len(corners) == 4
    # a 3-4-5 right triangle: its incircle has radius (3 + 4 - 5) / 2 = 1 at (1, 1)
    centre, r, width, _ = hull_centre(np.array([[0, 0], [4, 0], [0, 3]], float))
    np.testing.assert_allclose(centre, [1, 1], atol=1e-9)
    assert r == pytest.approx(1.0)
    assert width == pytest.approx(5.0)


def test_the_hull_centre_is_the_linear_programme_s_on_random_hulls():
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(3, 600))
        xy = rng.normal(size=(n, 2)) * rng.uniform(0.2, 3.0, 2) if trial % 2 else rng.uniform(-1, 1, (n, 2))
        eq = ConvexHull(xy).equations
        lp = linprog(
            [0, 0, -1.0],
            A_ub=np.column_stack([eq[:, :2], np.ones(len(eq))]),
            b_ub=-eq[:, 2],
            bounds=[(None, None), (None, None), (0, None)],
        )
        centre, r, _, _ = hull_centre(xy)
        assert r == pytest.approx(lp.x[2], rel=1e-9)
        assert np.all(eq[:, :2] @ centre + eq[:, 2] <= -r + 1e-9)  # inside, r from every edge
    # a rectangle's centres are a segment: any of them, at the half-height
    centre, r, width, _ = hull_centre(np.array([[0, 0], [4, 0], [4, 1], [0, 1]], float))
    assert r == pytest.approx(0.5) and centre[1] == pytest.approx(0.5) and 0.5 <= centre[0] <= 3.5
    assert width == pytest.approx(np.hypot(4, 1))


def test_clouds_without_a_pose_are_refused_with_a_clear_error():
    line = SEED_UPPER_MM["marigold"]
    good = _disc(DOWN, np.array([0.0, 0.0, 0.3]), 0.02, n=50)
    with pytest.raises(FlowerPoseError, match="at least 10"):
        estimate_flower(good[:9], DOWN, line)
    bad = good.copy()
    bad[3, 2] = np.nan
    with pytest.raises(FlowerPoseError, match="non-finite"):
        estimate_flower(bad, DOWN, line)
    rod = np.column_stack([np.linspace(0, 0.03, 40), np.zeros(40), np.full(40, 0.3)])
    with pytest.raises(FlowerPoseError, match="no polygon"):
        estimate_flower(rod, DOWN, line)
    with pytest.raises(FlowerPoseError, match="down"):
        estimate_flower(good, np.zeros(3), line)
    with pytest.raises(FlowerPoseError, match=r"\(N, 3\)"):
        estimate_flower(good[:, :2], DOWN, line)


def test_the_flower_profile_config_refuses_what_it_cannot_run():
    cfg = PipelineConfig(profile="flower")
    assert {k: (v.a, v.b_mm) for k, v in cfg.flower.heights.items()} == dict(SEED_UPPER_MM)
    # the bundled model knows every simulated crop: the flower pipeline keeps its flowers
    det = Pipeline(cfg).segmenter.detector
    assert sorted(det.names[i] for i in det.keep) == ["marigold", "pansy", "snapdragon"]
    with pytest.raises(ValidationError, match="fuse.views"):
        PipelineConfig(profile="flower", fuse={"views": 3})
    with pytest.raises(ValidationError, match="young tissue"):
        PipelineConfig(profile="flower", segmenter={"type": "color"})
    with pytest.raises(ValidationError):
        PipelineConfig(profile="flower", flower={"heights": {"pansy": {"a": -1.0, "b_mm": 3.0}}})


class _Masks:
    """The simulator's masks for the frame (set before each frame), as a segmenter."""

    def __init__(self, instances):
        self.instances = instances

    def segment(self, color, depth_m):
        return list(self.instances)


def _truth_frame(seed: int):
    cam = SimCamera(profile="flower", seed=seed, realtime=False)
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    return frame, truth, {t.instance_id: t for t in truth.targets}


def test_the_pipeline_plucks_simulated_flowers_where_the_seed_says():
    frame, truth, byid = _truth_frame(34)
    pipeline = Pipeline(PipelineConfig(profile="flower"))
    found = truth_instances(truth)
    pipeline.segmenter = _Masks([inst for inst, _ in found])
    result = pipeline.process(frame)
    msg = validate(result.to_message("r1", "d405", 1))
    assert msg["profile"] == "flower"
    assert len(result.targets) >= 0.9 * len(found) > 5
    assert pipeline.poses_rejected == len(found) - len(result.targets)
    ids = {id(inst): k for inst, k in found}
    errs = {"pansy": [], "marigold": [], "snapdragon": []}
    for target, t in zip(result.targets, msg["targets"], strict=True):
        assert t["action"] == "pluck"
        assert t["quality"]["diameter_mm"] == pytest.approx(target.diameter_mm)
        assert t["quality"]["pluck_depth_mm"] == pytest.approx(target.pluck_depth_mm)
        tr = byid[ids[id(target.extras["instance"])]]
        e = flower_errors(target, tr)
        errs[tr.species].append(e)
        a, b = SEED_UPPER_MM[tr.species]
        assert target.pluck_depth_mm == pytest.approx(a * target.diameter_mm + b)
    flat = errs["pansy"] + errs["marigold"]
    assert len(errs["pansy"]) >= 3 and len(flat) >= 6
    # a flat face seen from above: the seed's PCA axis, top and diameter hold
    assert np.median([e["axis_deg"] for e in flat]) < 6.0
    assert np.median([e["top_mm"] for e in flat]) < 2.5
    assert np.median([abs(e["diameter_mm"]) for e in flat]) < 4.0
    # the simulator's h is the seed's fit line (and a few mm), so the upper line cuts deeper
    assert np.median([e["depth_mm"] for e in flat]) > 10.0
    assert np.median([abs(e["depth_fit_mm"]) for e in flat]) < 5.0


def test_a_class_without_a_height_line_is_counted_not_published(caplog):
    frame, truth, _ = _truth_frame(32)
    found = [inst for inst, _ in truth_instances(truth)]
    plain = Pipeline(PipelineConfig(profile="flower"))
    plain.segmenter = _Masks(found)
    n_plain = len(plain.process(frame).targets)
    others = plain.poses_rejected  # the frame's own: flowers seen by too few points
    odd = [Instance("dahlia", i.score, i.box, i.mask) for i in found[:2]]
    pipeline = Pipeline(PipelineConfig(profile="flower"))
    pipeline.segmenter = _Masks(odd + found[2:])
    with caplog.at_level(logging.WARNING, logger="pipeline.core"):
        result = pipeline.process(frame)
        pipeline.process(frame)
    assert all(t.class_name != "dahlia" for t in result.targets)
    assert len(result.targets) == n_plain - 2
    assert pipeline.poses_rejected == 2 * (2 + others)  # two a frame, twice, and the frame's own
    assert sum("dahlia" in r.getMessage() for r in caplog.records) == 1  # warned once
    # a line of its own publishes it, and the seed's lines stay
    cfg = PipelineConfig(profile="flower", flower={"heights": {"dahlia": {"a": 0.5, "b_mm": 20.0}}})
    assert sorted(cfg.flower.heights) == ["dahlia", "marigold", "pansy", "snapdragon"]
    pipeline = Pipeline(cfg)
    pipeline.segmenter = _Masks(odd + found[2:])
    dahlias = [t for t in pipeline.process(frame).targets if t.class_name == "dahlia"]
    assert len(dahlias) == 2
    assert all(t.pluck_depth_mm == pytest.approx(0.5 * t.diameter_mm + 20.0) for t in dahlias)


def test_a_frame_without_a_pose_signs_the_axis_away_from_the_camera():
    # without a pose "down" is a level camera's guess (the image's +y); a flower seen from
    # above has its axis across that guess, and the stem behind the face the camera sees
    face = _disc(np.array([0.0, 0.0, 1.0]), np.array([0.01, 0.0, 0.30]), 0.02)
    line = SEED_UPPER_MM["pansy"]
    for seed in range(10):
        pose = estimate_flower(_disc(np.array([0.0, 0.0, 1.0]), face.mean(0), 0.02, seed=seed), None, line)
        assert pose.axis[2] > 0.99 and pose.plucking_point[2] > pose.top[2] + 0.04
    frame, truth, byid = _truth_frame(34)
    found = truth_instances(truth)
    pipeline = Pipeline(PipelineConfig(profile="flower"))
    pipeline.segmenter = _Masks([inst for inst, _ in found])
    posed = pipeline.process(frame).targets
    unposed = pipeline.process(dataclasses.replace(frame, T_world_camera=None)).targets
    assert len(unposed) == len(posed) > 5
    # the camera looks down 20 deg from vertical: away from it is down the flat faces' stems
    ids = {id(inst): k for inst, k in found}
    flat = [t for t in unposed if t.class_name in ("pansy", "marigold")]
    assert len(flat) >= 6
    assert all(t.axis @ byid[ids[id(t.extras["instance"])]].camera.axis > 0.5 for t in flat)
    # with the pose, world down signs them: the same way on all but a flower leaning away
    agree = [float(a.axis @ b.axis) > 0.999 for a, b in zip(posed, unposed, strict=True)]
    assert sum(agree) >= 0.8 * len(agree)


def test_height_lines_that_would_cut_at_or_above_the_top_are_refused():
    for bad, what in (
        ({"a": 0.0, "b_mm": -10.0}, "b_mm"),
        ({"a": 0.0, "b_mm": 0.0}, "both 0"),
        ({"a": -0.1, "b_mm": 5.0}, "a"),
    ):
        with pytest.raises(ValidationError, match=what):
            PipelineConfig(profile="flower", flower={"heights": {"pansy": bad}})


def test_a_tea_instance_without_depth_is_counted_too():
    cam = SimCamera(profile="tea", seed=31, realtime=False)
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    found = [inst for inst, _ in truth_instances(truth)]
    depth = frame.depth.copy()
    x0, y0, x1, y1 = found[0].box
    depth[y0:y1, x0:x1][found[0].mask] = 0  # no depth on the first shoot
    pipeline = Pipeline(PipelineConfig())
    pipeline.segmenter = _Masks(found)
    result = pipeline.process(dataclasses.replace(frame, depth=depth))
    assert pipeline.poses_rejected >= 1
    assert len(result.targets) == len(found) - pipeline.poses_rejected


def test_eval_flower_reports_every_species_against_the_truth():
    report = run(FlowerBenchmark(seed=31, scenes=2))
    rows = report.pop("_per_flower")
    c = report["counts"]
    assert c["flowers_labelled"] >= len(rows) > 10
    assert c["targets_unmatched"] == 0  # the truth's own masks
    json.dumps(report)  # JSON-ready
    blk = report["all"]
    assert blk["n"] == len(rows)
    assert blk["recall"] == pytest.approx(len(rows) / c["flowers_labelled"])
    axis = np.array([r["axis_deg"] for r in rows])
    assert blk["axis_deg"]["max"] == pytest.approx(axis.max())
    assert blk["axis_deg"]["median"] == pytest.approx(np.median(axis))
    depth = np.array([r["depth_mm"] for r in rows])
    assert blk["depth_mm"]["mean"] == pytest.approx(depth.mean())
    assert blk["depth_mm"]["mean_abs"] == pytest.approx(np.abs(depth).mean())
    for s, b in report["species"].items():
        assert b["n"] == sum(r["species"] == s for r in rows)


def test_eval_flower_cli(capsys):
    from service.cli import main

    assert main(["eval", "flower", "--seed", "33", "--scenes", "1", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert set(report) == {"benchmark", "species", "all", "counts"}
    assert report["benchmark"]["seed"] == 33
    assert main(["eval", "flower", "--scenes", "0"]) == 2
    assert "--scenes" in capsys.readouterr().err
    assert main(["eval", "flower", "--scenes", "1", "--segmenter", "grabcut"]) == 2  # gt masks: none runs
    assert "--masks model" in capsys.readouterr().err


def test_eval_flower_takes_the_crop_s_scene(tmp_path, capsys):
    from service.cli import main

    scene = tmp_path / "pansies.yaml"
    scene.write_text("marigold_share: 0.0\nsnapdragon_share: 0.0\n")  # a bench of pansies only
    assert main(["eval", "flower", "--seed", "33", "--scenes", "1", "--scene", str(scene), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["species"]["pansy"]["n"] > 3
    assert report["species"]["marigold"]["n"] == report["species"]["snapdragon"]["n"] == 0
    scene.write_text("pansy_petals: 5\n")
    assert main(["eval", "flower", "--scenes", "1", "--scene", str(scene)]) == 2
    assert "pansy_petals" in capsys.readouterr().err


def test_the_service_publishes_plucking_targets_with_the_flower_example(zenoh_pair, plain_subscriber):
    from helpers_sim import serve_example

    # a smaller frame: a quicker test
    cfg, pipeline, messages, summary = serve_example(
        "flower-sim.yaml", {"width": 424, "height": 240, "seed": 31}, zenoh_pair[0], plain_subscriber, 60.0
    )
    assert cfg.pipeline.profile == "flower" and cfg.camera.params()["profile"] == "flower"
    assert len(messages) >= 2, f"no flower targets arrived; the service said {summary}"
    for m in messages:
        validate(m, "harvestd.targets/1")
        assert m["profile"] == "flower"
        for t in m["targets"]:
            assert t["action"] == "pluck" and t["class"] in ("marigold", "snapdragon", "pansy")
            assert t["quality"]["pluck_depth_mm"] > 34.5  # the seed's upper lines: b >= 34.57 mm
    # the simulated flowers are 22-60 mm across; a mask that holds part of one is smaller
    d = [t["quality"]["diameter_mm"] for m in messages for t in m["targets"]]
    assert 22.0 < np.median(d) < 60.0 and max(d) < 90.0
    # the status counts what the pipeline gave no target (read after the last frame)
    assert summary["counters"]["poses_rejected"] == pipeline.poses_rejected


def test_the_demo_report_names_flowers_and_their_plucking_points():
    from service.cli import _harvest_lines

    h = {"picks": 3, "shoots": 3, "off_mm": {"median": 21.1, "max": 33.9}, "cut": 2, "missed": 1}
    flower = _harvest_lines({**h, "cut_radius_mm": 10.0, "kind": "flower"})
    assert flower == [
        "  picks:    3 executed on 3 flower(s); the cutter's approach point was 21.1 mm (median), 33.9 mm "
        "(max) from the nearest flower's true plucking point (simulator truth)",
        "  harvest:  2 flower(s) cut from the scene (a stem within 10 mm of the cutter), "
        "1 pick(s) cut nothing",
    ]
    tea = _harvest_lines({**h, "cut_radius_mm": 10.0, "kind": "shoot"})
    assert tea[0].startswith("  picks:    3 executed on 3 shoot(s);") and "true picking point" in tea[0]
    assert _harvest_lines({**h, "cut_radius_mm": 10.0}) == tea  # a summary without a kind: tea's
