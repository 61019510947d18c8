"""``harvestd eval tea``: the JSON shape and sanity of a tiny benchmark, the scenarios,
instance matching by mask IoU, and the command line."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from pipeline.instances import Instance
from service.cli import main
from service.eval_tea import (
    SCENARIOS,
    Benchmark,
    MaskPixels,
    apply_scenario,
    format_tables,
    mask_pixels,
    match_instances,
    run,
)

METHODS = ("lsq", "pso-wls", "harvestd")
STATS = ("max", "mean", "median", "mad", "mean_ci95")


@dataclass
class FakeTarget:
    instance_id: int
    class_name: str | None = "tea_Y"


@dataclass
class FakeTruth:
    instance_ids: np.ndarray
    part_ids: np.ndarray
    targets: tuple

    def labelled(self):
        return [t for t in self.targets if t.class_name]


def two_shoots() -> FakeTruth:
    ids = np.zeros((40, 60), np.int32)
    ids[5:15, 5:15] = 1  # 100 px
    ids[20:30, 30:50] = 2  # 200 px
    parts = np.zeros_like(ids, dtype=np.uint8)
    parts[5:8, 5:15] = 1  # stem rows of shoot 1
    parts[8:15, 5:10] = 2
    parts[8:15, 10:15] = 3
    parts[20:30, 30:50] = 3
    return FakeTruth(ids, parts, (FakeTarget(1), FakeTarget(2)))


@pytest.fixture(scope="module")
def report():
    return run(Benchmark(seed=31, scenes=1, views=2))


def test_fused_shoots_take_the_fused_score_and_one_view_shoots_the_other(report, tmp_path):
    off = tmp_path / "off.yaml"
    off.write_text("pipeline: {pose_risk_fused: null}\n")
    r = run(Benchmark(seed=31, scenes=1, views=2, config=str(off)))["_per_shoot"]["harvestd"]
    fused = np.isfinite(r["mask_agreement"])  # the vote: a shoot two views saw
    assert 0 < fused.sum() < len(fused)
    assert np.isnan(r["pose_risk"][fused]).all() and np.isfinite(r["pose_risk"][~fused]).all()
    np.testing.assert_array_equal(
        r["pose_risk"][~fused], report["_per_shoot"]["harvestd"]["pose_risk"][~fused]
    )
    assert np.isfinite(report["_per_shoot"]["harvestd"]["pose_risk"][fused]).all()


def test_report_has_the_documented_shape(report):
    json.dumps({k: v for k, v in report.items() if k != "_per_shoot"})
    assert report["benchmark"]["views"] == 2 and report["benchmark"]["masks"] == "gt"
    assert set(report["methods"]) == set(METHODS)
    for m in METHODS:
        r = report["methods"][m]
        assert {"n", "recall", "angle_deg", "distance_mm"} <= set(r)
        for key in ("angle_deg", "distance_mm"):
            assert set(r[key]) >= set(STATS)
            lo, hi = r[key]["mean_ci95"]
            per_shoot = report["_per_shoot"][m][key]  # the table's figures are the shoots' own
            assert r[key]["median"] == pytest.approx(float(np.median(per_shoot)))
            assert r[key]["max"] == pytest.approx(float(per_shoot.max())) and lo <= r[key]["mean"] <= hi


def test_every_method_is_scored_on_the_same_shoots(report):
    ns = {report["methods"][m]["n"] for m in METHODS}
    recalls = {report["methods"][m]["recall"] for m in METHODS}
    assert len(ns) == 1 and len(recalls) == 1
    n = ns.pop()
    assert 12 <= n <= report["counts"]["shoots"] <= 18  # one scene of 18 shoots, most seen
    assert 0.6 <= recalls.pop() <= 1.0


def test_values_are_sane(report):
    m = report["methods"]
    for name in METHODS:
        angles = report["_per_shoot"][name]["angle_deg"]
        assert m[name]["angle_deg"]["mean"] == pytest.approx(float(angles.mean()))
        assert 0 <= m[name]["distance_mm"]["mean"] < 20
    # ours is the one that finds D->C on gt masks with two views; the line fits do not
    assert m["harvestd"]["angle_deg"]["median"] < 5.0
    assert m["harvestd"]["angle_deg"]["mean"] < m["pso-wls"]["angle_deg"]["mean"]
    assert report["counts"]["mean_views_per_shoot"] > 1.5


def test_shoots_are_split_by_whether_the_simulator_saw_their_stem(report):
    for name in METHODS:
        r = report["methods"][name]
        seen, hidden = r["by_stem"]["seen"], r["by_stem"]["hidden"]
        assert seen["n"] + hidden["n"] == r["n"]
        assert seen["n"] > 0  # most shoots of a scene show their stem in some view
        over = seen["n_angle_over_7.5_deg"] + hidden["n_angle_over_7.5_deg"]
        assert over == r["n_angle_over_7.5_deg"]
        per = report["_per_shoot"][name]
        assert seen["angle_deg"]["max"] == pytest.approx(per["angle_deg"][per["stem_seen"]].max())
    assert "stem seen" in format_tables(report) and "stem hidden" in format_tables(report)


def test_harvestd_s_own_verdict_on_the_stem_splits_its_shoots(report):
    f = report["methods"]["harvestd"]["flagged"]
    per = report["_per_shoot"]["harvestd"]
    trusted = per["stem_length_m"] >= f["min_stem_length_mm"] / 1e3
    assert f["stem_seen"]["n"] == trusted.sum() > 0
    assert f["stem_seen"]["n"] + f["stem_unseen"]["n"] == report["methods"]["harvestd"]["n"]
    assert f["stem_seen"]["angle_deg"]["max"] == pytest.approx(per["angle_deg"][trusted].max())
    assert "flagged" not in report["methods"]["lsq"]  # only harvestd measures the stem
    assert "harvestd says stem seen" in format_tables(report)
    # what the arm takes: trusted, and the views agreed on at least 95 % of the points
    agree = per["mask_agreement"]  # NaN: a shoot one view saw, nothing to vote with
    voted = np.isfinite(agree)
    assert voted.sum() > 10 and ((agree[voted] > 0.5) & (agree[voted] <= 1)).all()
    agreed = trusted & ~(agree < f["min_mask_agreement"])
    # ... and the fused pose within 30 deg of its views' own (NaN: fewer than two posed)
    spread = per["view_spread_deg"]
    assert np.isfinite(spread).sum() > 10 and np.nanmedian(spread) < 10.0
    over = spread > f["max_view_spread_deg"]
    # ... and its pose risk at most 0.5: every shoot has one, a fused one from the fused score
    risk = per["pose_risk"]
    assert np.isfinite(risk).all() and ((risk > 0) & (risk < 1)).all()
    risky = risk > f["max_pose_risk"]
    assert f["arm_takes"]["n"] == (agreed & ~over & ~risky).sum()
    assert f["views_disagree"]["n"] == (agreed & over).sum()
    assert f["pose_risky"]["n"] == (agreed & ~over & risky).sum()
    assert f["min_mask_agreement"] == 0.95 and f["max_view_spread_deg"] == 30.0 and f["max_pose_risk"] == 0.5
    # the shoots whose axis came from their views' agreeing own poses are counted
    turned = per["axis_from_views"]
    h = report["methods"]["harvestd"]
    assert h.get("axis_from_views", {"n": 0})["n"] == turned.sum()  # reported where there are any
    assert not (turned & ~np.isfinite(spread)).any()  # only where two views or more were posed
    assert "the arm takes" in format_tables(report)


def test_shoots_that_take_their_views_axis_report_the_spread_about_it(tmp_path):
    # a loose consensus (views within 10 deg of each other, fused pose 1 deg off them) so
    # that seed 31's two views turn some shoots; the default turns none of its 18
    path = tmp_path / "loose.yaml"
    path.write_text("pipeline: {fuse: {view_consensus_min_deg: 1.0, view_consensus_agree_deg: 10.0}}\n")
    r = run(Benchmark(seed=31, scenes=1, views=2, config=str(path)))
    per = r["_per_shoot"]["harvestd"]
    turned, spread = per["axis_from_views"], per["view_spread_deg"]
    assert turned.sum() > 0 and r["methods"]["harvestd"]["axis_from_views"]["n"] == turned.sum()
    # the published spread is about the axis taken, the views' mean: within their agreement
    assert (spread[turned] <= 10.0).all() and (spread[turned] > 0).all()


@pytest.fixture(scope="module")
def model_report():
    return run(Benchmark(seed=31, scenes=1, views=1, masks="model"))


def test_the_arm_refuses_one_view_poses_its_score_doubts(tmp_path, capsys, model_report):
    # the bundled model's masks, one view: every trusted shoot gets the pipeline's
    # quality.pose_risk, and the arm takes those at most max_pose_risk
    r = model_report
    per = r["_per_shoot"]["harvestd"]
    risk, f = per["pose_risk"], r["methods"]["harvestd"]["flagged"]
    assert np.isfinite(risk).all() and f["max_pose_risk"] == 0.5
    assert np.isnan(r["_per_shoot"]["lsq"]["pose_risk"]).all()  # harvestd's figures only
    trusted = (per["stem_length_m"] >= f["min_stem_length_mm"] / 1e3) & (
        per["c_to_b_m"] >= f["min_c_to_b_mm"] / 1e3
    )
    assert f["arm_takes"]["n"] == (trusted & (risk <= 0.5)).sum()
    assert f["pose_risky"]["n"] == (trusted & (risk > 0.5)).sum()
    # a score that doubts everything: the arm takes nothing, the report says why
    from pipeline.pose_risk import FIGURES, PoseRisk

    k = len(FIGURES)
    doubt = tmp_path / "doubt.json"
    PoseRisk(list(FIGURES), [0.0] * k, [1.0] * k, [0.0] * k, [0.0] * k, 3.0).save(doubt)
    cfg = tmp_path / "doubt.yaml"
    cfg.write_text(f"pipeline: {{pose_risk: {doubt}}}\n")
    d = run(Benchmark(seed=31, scenes=1, views=1, masks="model", config=str(cfg)))
    fd = d["methods"]["harvestd"]["flagged"]
    assert fd["arm_takes"]["n"] == 0 and fd["pose_risky"]["n"] == trusted.sum()
    assert "refused for their own figures (pose risk > 0.5)" in format_tables(d)
    # both off: no score, nothing refused for it
    off = tmp_path / "off.yaml"
    off.write_text("pipeline: {pose_risk: null}\narm_client: {max_pose_risk: null}\n")
    o = run(Benchmark(seed=31, scenes=1, views=1, masks="model", config=str(off)))
    assert np.isnan(o["_per_shoot"]["harvestd"]["pose_risk"]).all()
    assert o["methods"]["harvestd"]["flagged"]["arm_takes"]["n"] == trusted.sum()
    # a score file that is not there: refused before the first scene, naming the field
    missing = tmp_path / "missing.yaml"
    missing.write_text(f"pipeline: {{pose_risk: {tmp_path / 'nope.json'}}}\n")
    capsys.readouterr()
    assert main(["eval", "tea", "--scenes", "1", "--config", str(missing)]) == 2
    err = capsys.readouterr().err
    assert "pipeline.pose_risk:" in err and "nope.json: no such file" in err and "scene 2000" not in err


def test_mask_pixels_count_the_shoot_its_stem_and_what_is_not_its_own():
    truth = two_shoots()  # shoot 1: rows 5-14, cols 5-14, its stem rows 5-7; shoot 2: rows 20-29
    ids, parts = truth.instance_ids, truth.part_ids
    # rows 6-24, cols 5-14: shoot 1 but its top row (20 px of its 30 stem px), 50 px of
    # nothing (rows 15-19), 0 of shoot 2 (cols 30-49)
    a = mask_pixels(Instance("tea_Y", 0.9, (5, 6, 15, 25), np.ones((19, 10), bool)), 1, ids, parts)
    assert (a.views, a.area, a.shoot, a.shoot_found, a.stem, a.stem_found) == (1, 190, 100, 90, 30, 20)
    assert (a.other_shoots, a.rest, a.foreign) == (0, 100, 100)
    assert not a.merged  # 53 % foreign, none of it another shoot's
    # rows 10-29, cols 10-34: 25 px of shoot 1, 50 of shoot 2, the rest nothing; as shoot 2
    b = mask_pixels(Instance("tea_Y", 0.9, (10, 10, 35, 30), np.ones((20, 25), bool)), 2, ids, parts)
    assert (b.area, b.shoot, b.shoot_found, b.stem, b.other_shoots, b.rest) == (500, 200, 50, 0, 25, 425)
    # the mask only where shoot 1 and 2 are: mostly shoot 2 with 25 % of shoot 1's
    m = ids[10:30, 10:35] > 0
    c = mask_pixels(Instance("tea_Y", 0.9, (10, 10, 35, 30), m), 2, ids, parts)
    assert (c.area, c.shoot_found, c.other_shoots, c.rest) == (75, 50, 25, 0) and c.merged
    # a tenth foreign or less is not merged: shoot 2 whole, with 20 px of shoot 1 (9 %)
    d = ids == 2
    d[5:7, 5:15] = True
    sl = mask_pixels(Instance("tea_Y", 0.9, (0, 0, 60, 40), d), 2, ids, parts)
    assert (sl.area, sl.other_shoots, sl.rest) == (220, 20, 0) and not sl.merged
    total = MaskPixels()
    for x in (a, b, c):
        total.add(x)
    assert (total.views, total.area, total.other_shoots, total.stem_found) == (3, 765, 50, 20)


def _view_masks(seed: int):
    """The bundled model's masks of a scene's one view, each with the true shoot it
    matched (None: none), and the view's truth."""
    from pipeline.segment import make_segmenter
    from service.config import load as load_config
    from service.eval_tea import camera_config
    from sim_drivers.camera import SimCamera

    cam = SimCamera(**camera_config(Benchmark(seed=seed, scenes=1, views=1, masks="model"), seed))
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    found = make_segmenter(load_config(None).pipeline.segmenter).segment(frame.color, frame.depth_m())
    return list(zip(found, match_instances(found, truth), strict=True)), truth


def test_model_masks_are_described_and_split_by_a_neighbour_s_share(report, model_report):
    m = model_report["masks"]
    # the shares, recounted here from the segmenter's masks of the scene's one view
    pairs, truth = _view_masks(31)
    H, W = truth.instance_ids.shape
    stem_in = stem = own_in = own = foreign = area = 0
    for inst, k in pairs:
        if k is None:
            continue
        full = inst.full_mask(H, W)
        mine = truth.instance_ids == k
        s = mine & (truth.part_ids == 1)
        stem_in, stem = stem_in + (full & s).sum(), stem + s.sum()
        own_in, own = own_in + (full & mine).sum(), own + mine.sum()
        foreign, area = foreign + (full & ~mine).sum(), area + full.sum()
    assert m["views"] == sum(k is not None for _, k in pairs)
    assert m["stem_px_found"] == pytest.approx(stem_in / stem)
    assert m["shoot_px_found"] == pytest.approx(own_in / own)
    assert m["foreign_px"] == pytest.approx(foreign / area)
    assert 0.3 < m["stem_px_found"] < m["shoot_px_found"] < 1.0  # the model misses stems most
    assert "model masks (" in format_tables(model_report) and "holding part of a neighbour" in format_tables(
        model_report
    )
    # ground-truth masks: no such section, nothing merged
    assert "masks" not in report and not report["_per_shoot"]["harvestd"]["merged"].any()


def test_masks_that_hold_part_of_a_neighbour_are_counted_and_scored():
    """Seed 34 (one view, every shoot posed): the masks more than 10 % foreign and mostly
    another shoot's, recounted from the segmenter's masks here, are the report's merged
    shoots; the arm takes those of them its verdicts pass, counted from the per-shoot
    arrays; and they are posed worse than the rest."""
    r = run(Benchmark(seed=34, scenes=1, views=1, masks="model"))
    m, per = r["masks"], r["_per_shoot"]["harvestd"]
    pairs, truth = _view_masks(34)
    assert r["counts"]["posed"] == sum(k is not None for _, k in pairs)  # each matched mask posed
    ids, (H, W) = truth.instance_ids, truth.instance_ids.shape
    flags = {}
    for inst, k in pairs:
        if k is None:
            continue
        full = inst.full_mask(H, W)
        other, rest = (full & (ids > 0) & (ids != k)).sum(), (full & (ids == 0)).sum()
        flags[k] = bool(other + rest > 0.1 * full.sum() and other > rest)
    merged = sum(flags.values())
    assert m["merged"]["n"] == merged >= 2
    f = r["methods"]["harvestd"]["flagged"]
    trusted = (per["stem_length_m"] >= f["min_stem_length_mm"] / 1e3) & (
        per["c_to_b_m"] >= f["min_c_to_b_mm"] / 1e3
    )
    takes = per["merged"] & trusted & (per["pose_risk"] <= f["max_pose_risk"])
    assert 0 < m["merged_arm_takes"]["n"] == takes.sum() < merged
    # shoot by shoot (posed in the order of their true ids): the recount's verdicts
    assert per["merged"].tolist() == [flag for _, flag in sorted(flags.items())]
    assert m["merged"]["angle_deg"]["mean"] > m["not_merged"]["angle_deg"]["mean"]


def test_tilt_moves_the_views_and_lands_in_the_report():
    from service.eval_tea import camera_config

    assert "tilt_deg" not in camera_config(Benchmark(), 2000)  # the profile's own
    assert camera_config(Benchmark(tilt_deg=35.0), 2000)["tilt_deg"] == 35.0
    r = run(Benchmark(seed=31, scenes=1, views=1, tilt_deg=35.0))
    assert r["benchmark"]["tilt_deg"] == 35.0 and r["methods"]["harvestd"]["n"] > 0


def test_stem_missing_takes_the_depth_of_every_stem():
    truth = two_shoots()
    depth = np.full(truth.instance_ids.shape, 0.3, np.float32)
    apply_scenario("stem-missing", depth, truth, np.random.default_rng(0))
    assert np.isnan(depth[truth.part_ids == 1]).all() and np.isfinite(depth[truth.part_ids != 1]).all()


def test_partial_takes_about_half_of_each_bud_and_leaf():
    truth = two_shoots()
    depth = np.full(truth.instance_ids.shape, 0.3, np.float32)
    apply_scenario("partial", depth, truth, np.random.default_rng(0))
    for k, part in ((1, 2), (1, 3), (2, 3)):
        sel = (truth.instance_ids == k) & (truth.part_ids == part)
        assert 0.3 <= np.isnan(depth[sel]).mean() <= 0.7
    assert np.isfinite(depth[truth.part_ids == 1]).all()


def test_instances_match_true_shoots_by_mask_iou():
    truth = two_shoots()
    good = Instance("tea_Y", 0.9, (5, 5, 15, 13), np.ones((8, 10), bool))  # IoU 0.8 with shoot 1
    poor = Instance("tea_Y", 0.9, (30, 20, 50, 24), np.ones((4, 20), bool))  # IoU 0.4 with shoot 2
    twin = Instance("tea_Y", 0.8, (5, 5, 15, 12), np.ones((7, 10), bool))  # IoU 0.7, shoot 1 taken
    assert match_instances([poor, twin, good], truth) == [None, None, 1]


def test_looking_again_gives_the_shoots_it_plans_for_one_more_view_and_leaves_the_rest(report, capsys):
    again = run(Benchmark(seed=31, scenes=1, views=2, look_again=True))
    assert again["benchmark"]["look_again"] is True and again["benchmark"]["look_again_elevation_deg"] == 45.0
    h0, h1 = report["_per_shoot"]["harvestd"], again["_per_shoot"]["harvestd"]
    looked = h1["looked_again"]
    assert len(looked) == len(h0["looked_again"]) and not h0["looked_again"].any()
    assert looked.sum() == again["counts"]["looked_again"] >= 1 and report["counts"]["looked_again"] == 0
    assert again["counts"]["mean_views_per_shoot"] > report["counts"]["mean_views_per_shoot"]
    for m in METHODS:  # the shoots it did not look at are posed as before, to the bit
        for key in ("angle_deg", "distance_mm"):
            a, b = report["_per_shoot"][m][key], again["_per_shoot"][m][key]
            assert np.array_equal(a[~looked], b[~looked]), (m, key)
            assert not np.array_equal(a[looked], b[looked]), (m, key)  # and those it did are not
    # which: every shoot the pipeline would flag, and only shoots with less than bud_stem_m seen
    flagged = (h0["stem_length_m"] < 0.010) | (h0["c_to_b_m"] < 0.022)
    assert flagged.any()  # else the first check below has nothing to check
    assert np.all(looked[flagged]) and np.all(h0["stem_length_m"][looked] < 0.018)
    print(format_tables({k: v for k, v in again.items() if k != "_per_shoot"}))
    assert "shoots looked at again (one more view each)" in capsys.readouterr().out


def test_looking_again_in_the_camera_frame_takes_the_truth_with_the_looked_view_s_pose():
    """With exact poses the camera frame changes nothing, a look again included (the
    looked-at shoot's last view is the planned one: its true pose is what the truth is
    moved with); with noisy ones and ICP the looks still happen and their errors are finite."""
    world, camera = (
        run(Benchmark(seed=31, scenes=1, views=2, look_again=True, frame=f)) for f in ("world", "camera")
    )
    w, c = world["_per_shoot"]["harvestd"], camera["_per_shoot"]["harvestd"]
    assert w["looked_again"].any() and np.array_equal(w["looked_again"], c["looked_again"])
    np.testing.assert_allclose(c["angle_deg"], w["angle_deg"], atol=1e-6)
    noisy = run(
        Benchmark(
            seed=31,
            scenes=1,
            views=2,
            look_again=True,
            pose_noise_mm=2,
            pose_noise_deg=1,
            icp=True,
            frame="camera",
        )
    )["_per_shoot"]["harvestd"]
    assert noisy["looked_again"].any() and np.all(np.isfinite(noisy["angle_deg"]))


def test_look_again_s_elevation_is_checked(capsys):
    with pytest.raises(ValueError, match="look-again-elevation"):
        run(Benchmark(seed=31, scenes=1, look_again=True, look_again_elevation_deg=0.0))
    assert main(["eval", "tea", "--scenes", "1", "--look-again", "--look-again-elevation", "91"]) == 2
    assert "look-again-elevation" in capsys.readouterr().err


def test_cli_prints_one_json_object(capsys):
    assert main(["eval", "tea", "--seed", "32", "--scenes", "1", "--views", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"benchmark", "methods"} and out["benchmark"]["views"] == 1
    assert set(out["methods"]) == set(METHODS)


def test_cli_refuses_bad_arguments_in_one_line(capsys):
    assert main(["eval", "tea", "--scenes", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("harvestd eval tea:") and "\n" not in err
    assert set(SCENARIOS) == {"none", "stem-missing", "partial", "far"}


def test_errors_in_the_camera_frame_leave_out_the_first_view_s_reported_pose():
    """With exact poses the camera frame changes nothing; with a wrong reported pose and
    the views registered, the world-frame errors carry the first view's error (every
    view is registered to it) and the camera-frame ones, what the pipeline publishes,
    do not."""
    exact = {f: run(Benchmark(seed=31, scenes=1, views=2, frame=f)) for f in ("world", "camera")}
    exact = {f: r["_per_shoot"] for f, r in exact.items()}
    for m in METHODS:
        np.testing.assert_allclose(exact["camera"][m]["angle_deg"], exact["world"][m]["angle_deg"], atol=1e-9)
    noisy = {
        f: run(Benchmark(seed=31, scenes=1, views=2, pose_noise_mm=3, pose_noise_deg=1, icp=True, frame=f))
        for f in ("world", "camera")
    }
    mm = {f: noisy[f]["methods"]["harvestd"]["distance_mm"]["mean"] for f in noisy}
    assert mm["camera"] < 0.5 * mm["world"]
    with pytest.raises(ValueError, match="--frame"):
        run(Benchmark(seed=31, scenes=1, frame="tool"))


def test_a_service_config_s_pipeline_is_what_the_benchmark_runs(tmp_path, capsys):
    path = tmp_path / "no-vote.yaml"
    path.write_text(
        "pipeline:\n  fuse: {views: 1, mask_vote: {enabled: false}, view_spread_min_points: 0}\n"
        "arm_client: {min_mask_agreement: 0.5, max_view_spread_deg: null}\n"
    )
    r = run(Benchmark(seed=31, scenes=1, views=2, config=str(path)))
    assert np.isnan(r["_per_shoot"]["harvestd"]["mask_agreement"]).all()  # no vote: nothing measured
    assert r["methods"]["harvestd"]["flagged"]["min_mask_agreement"] == 0.5
    assert np.isnan(r["_per_shoot"]["harvestd"]["view_spread_deg"]).all()  # the view check off
    assert r["methods"]["harvestd"]["flagged"]["max_view_spread_deg"] is None
    assert r["counts"]["mean_views_per_shoot"] > 1.2  # the benchmark's views, not the config's
    bad = tmp_path / "bad.yaml"
    bad.write_text("pipeline: {fuse: {mask_vote: {depth_tol_m: -1}}}\n")
    assert main(["eval", "tea", "--scenes", "1", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("harvestd eval tea:") and "depth_tol_m" in err and "\n" not in err


def test_the_simulated_crop_of_scene_is_what_the_benchmark_renders(tmp_path, capsys):
    from service.eval_tea import camera_config, scene_shoots
    from sim_drivers.scene import load_scene_file as load_scene

    long_stems = {"stem_length_mm": [50.0, 60.0], "bud_length_mm": [26.0, 30.0]}
    assert "scene" not in camera_config(Benchmark(), 2000)  # the profile's own crop
    assert camera_config(Benchmark(scene=long_stems), 2000)["scene"] == long_stems
    far = camera_config(Benchmark(scenario="far", scene={"stem_length_mm": [30.0, 40.0]}), 2000)["scene"]
    assert far["stem_length_mm"] == [30.0, 40.0] and far["bud_length_mm"] == [9.0, 15.0]  # the file wins

    from pipeline.config import PipelineConfig

    def span_mm(b):  # D (the centroid of A, B and C) to C (the stem's foot), per shoot
        shoots, _ = scene_shoots(b, 31, PipelineConfig(), None)
        return np.array([np.linalg.norm(s.D - s.C) * 1e3 for s in shoots])

    default, grown = span_mm(Benchmark(views=1)), span_mm(Benchmark(views=1, scene=long_stems))
    assert len(default) > 5 and len(grown) > 5
    # C is 50-60 mm below the stem's top (15-40 mm in the profile's crop), B 26 mm or more above it
    assert grown.min() > 45 and default.min() < 30
    assert np.median(grown) > np.median(default) + 15

    plain = tmp_path / "crop.yaml"
    plain.write_text("stem_length_mm: [50, 60]\nbud_length_mm: [26, 30]\n")
    service = tmp_path / "service.yaml"
    service.write_text("camera: {name: d405, type: sim, scene: {stem_length_mm: [50, 60]}}\npipeline: {}\n")
    assert load_scene(str(plain)) == {"stem_length_mm": [50, 60], "bud_length_mm": [26, 30]}
    assert load_scene(str(service)) == {"stem_length_mm": [50, 60]}  # a service config's camera.scene
    (tmp_path / "empty.yaml").write_text("")
    assert load_scene(str(tmp_path / "empty.yaml")) == {}

    bad = {
        "typo.yaml": ("stem_lenght_mm: [50, 60]\n", "--scene.stem_lenght_mm: unknown tea scene parameter"),
        "reversed.yaml": ("stem_length_mm: [60, 50]\n", "--scene.stem_length_mm: expected 0 < lo <= hi"),
        "list.yaml": ("- 50\n- 60\n", "expected a mapping of scene parameters"),
        "broken.yaml": ("stem_length_mm: [50, 60\n", "is not YAML"),
        "camera.yaml": ("camera: [1, 2]\n", "camera must be a mapping"),
    }
    for name, (text, message) in bad.items():
        (tmp_path / name).write_text(text)
        assert main(["eval", "tea", "--scenes", "1", "--scene", str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err.strip()
        assert err.startswith("harvestd eval tea:") and message in err and "\n" not in err, (name, err)
    assert main(["eval", "tea", "--scenes", "1", "--scene", str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_a_crop_s_report_names_its_crop(capsys):
    b = Benchmark(seed=31, scenes=1, views=1, scene={"stem_length_mm": [30.0, 60.0]})
    r = run(b)
    assert r["benchmark"]["scene"] == {"stem_length_mm": [30.0, 60.0]}
    assert "crop stem_length_mm 30-60" in format_tables(r).splitlines()[0]
    assert r["methods"]["harvestd"]["n"] > 5


def test_the_shoots_the_views_consensus_turned_are_counted_and_scored_as_published(tmp_path):
    path = tmp_path / "always-turn.yaml"  # any disagreement, any agreement: every fused shoot turns
    path.write_text("pipeline:\n  fuse: {view_consensus_min_deg: 0.001, view_consensus_agree_deg: 180}\n")
    r = run(Benchmark(seed=31, scenes=1, views=2, config=str(path)))
    plain = run(Benchmark(seed=31, scenes=1, views=2))
    per, h = r["_per_shoot"]["harvestd"], r["methods"]["harvestd"]
    turned = per["axis_from_views"]
    assert turned.sum() > 10 and h["axis_from_views"]["n"] == turned.sum()
    assert np.isfinite(per["view_spread_deg"][turned]).all()  # two views or more posed
    assert "took the axis of its views' agreeing own poses" in format_tables(r)
    # the turned shoots are scored on the axis they took; the others as without the check
    before = plain["_per_shoot"]["harvestd"]["angle_deg"]
    assert (per["angle_deg"][turned] != before[turned]).all()
    np.testing.assert_array_equal(per["angle_deg"][~turned], before[~turned])
    assert not r["_per_shoot"]["lsq"]["axis_from_views"].any()  # the check is harvestd's
    assert "axis_from_views" not in r["methods"]["lsq"]


def test_a_hidden_stem_a_view_saw_through_is_turned_counted_and_scored_as_published(tmp_path):
    """Scene 401 (a tuning scene), three views: one shoot's stem is continued down its
    bud's axis through space a view saw the canopy behind; the stem turns into the
    space no view saw into, and its pose improves (8.0 -> 3.2 deg on this VM). With the
    test off (``see_through.tol_m: 0``) nothing turns and the rest is the same."""
    off = tmp_path / "no-see-through.yaml"
    off.write_text("pipeline:\n  see_through: {tol_m: 0}\n")
    r = run(Benchmark(seed=401, scenes=1, views=3))
    plain = run(Benchmark(seed=401, scenes=1, views=3, config=str(off)))
    per, h = r["_per_shoot"]["harvestd"], r["methods"]["harvestd"]
    turned = per["hidden_turned"]
    assert turned.sum() >= 1 and h["hidden_turned"]["n"] == turned.sum()
    assert (
        not plain["_per_shoot"]["harvestd"]["hidden_turned"].any()
        and "hidden_turned" not in plain["methods"]["harvestd"]
    )
    assert "turned a hidden stem out of space a view saw through" in format_tables(r)
    before = plain["_per_shoot"]["harvestd"]["angle_deg"]
    assert (per["angle_deg"][turned] < before[turned] - 2.0).all()
    np.testing.assert_array_equal(per["angle_deg"][~turned], before[~turned])
    for other in ("lsq", "pso-wls"):  # the test is harvestd's
        np.testing.assert_array_equal(
            r["_per_shoot"][other]["angle_deg"], plain["_per_shoot"][other]["angle_deg"]
        )


def test_a_view_s_piece_dropped_whole_is_reported_apart_from_the_point_vote():
    """Seed 34, three views, the bundled model's masks: a shoot loses a view's whole
    piece (two did before the segmenter's mask NMS). The point vote took more than a
    tenth of each piece that went whole and at most a tenth of each that stayed, the
    agreement counts only the point vote's, and with what went only with its piece
    (``piece_dropped``) every point of a piece is out."""
    from pipeline.config import PipelineConfig
    from pipeline.segment import make_segmenter
    from service.eval_tea import scene_shoots

    pcfg = PipelineConfig()
    shoots, _ = scene_shoots(Benchmark(views=3, masks="model"), 34, pcfg, make_segmenter(pcfg.segmenter))

    def rows(a):
        return {tuple(p) for p in np.asarray(a)}

    dropped = [s for s in shoots if s.piece_dropped is not None and len(s.piece_dropped)]
    assert len(dropped) >= 1
    for s in dropped:
        out, whole = rows(s.voted_out), rows(s.piece_dropped)
        n_raw = len(s.points) + len(s.voted_out)
        assert s.mask_agreement == pytest.approx(1 - (len(s.voted_out) - len(s.piece_dropped)) / n_raw)
        gone = [p for p in s.pieces if rows(p.points) <= out]
        assert gone  # a view's piece, gone whole
        for p in s.pieces:
            taken = len(rows(p.points) & (out - whole))  # by the point vote
            assert (taken > 0.10 * len(p.points)) == any(p is g for g in gone), (taken, len(p.points))
    # shoots that lost no whole piece: everything the vote took, the point vote took
    for s in shoots:
        if s.voted_out is not None and (s.piece_dropped is None or not len(s.piece_dropped)):
            n_raw = len(s.points) + len(s.voted_out)
            assert s.mask_agreement == pytest.approx(len(s.points) / n_raw)


def test_one_view_shoots_carry_their_instance_s_detection_score():
    """The pose risk's ``det_score``: with one view each shoot carries the score of the
    instance it came from (the segmenter's own, run again here on the same frame);
    ground-truth masks score 1.0; a shoot several views fused carries none."""
    from pipeline.config import PipelineConfig
    from pipeline.segment import make_segmenter
    from service.eval_tea import camera_config, scene_shoots
    from sim_drivers.camera import SimCamera

    pcfg = PipelineConfig()
    seg = make_segmenter(pcfg.segmenter)
    b = Benchmark(views=1, masks="model")
    shoots, _ = scene_shoots(b, 31, pcfg, seg)
    cam = SimCamera(**camera_config(b, 31))
    frame = cam.frame_at(0)
    found = seg.segment(frame.color, frame.depth_m())
    scores = [s.det_score for s in shoots]
    assert len(shoots) > 5 and all(x is not None for x in scores) and len(set(scores)) > 3
    assert set(scores) <= {i.score for i in found}
    assert {s.det_score for s in scene_shoots(Benchmark(views=1), 31, pcfg, None)[0]} == {1.0}
    fused, _ = scene_shoots(Benchmark(views=3), 31, pcfg, None)
    assert len(fused) > 5 and all(s.n_views > 1 and s.det_score is None for s in fused)


def test_c_and_the_picking_point_see_a_c_moved_along_the_line_that_eq_19_does_not():
    """The picking-point columns: each shoot's true picking point is 5 mm up its true
    stem from C; with the true C moved 10 mm along the true line the seed's errors stay
    to the bit (Eq. 19 measures the line, not where C is on it) and every method's C
    error moves by up to 10 mm -- the median by several."""
    from dataclasses import replace

    from pipeline.config import PipelineConfig
    from service.eval_tea import measure, scene_shoots
    from sim_drivers.harvest import distance_to_stem

    pcfg = PipelineConfig()
    fused, _ = scene_shoots(Benchmark(views=3), 31, pcfg, None)
    for s in fused:
        assert distance_to_stem(s.stem_axis, s.pick) < 1e-9
        assert np.linalg.norm(s.pick - s.C) == pytest.approx(pcfg.pick_offset_m, rel=0.05)
    r, n = measure(fused, pcfg)
    step = 0.010
    moved = [replace(s, C=s.C + step * s.direction, pick=s.pick + step * s.direction) for s in fused]
    r2, n2 = measure(moved, pcfg)
    assert n2 == n > 10
    for m in METHODS:
        for key in ("angle_deg", "distance_mm"):
            np.testing.assert_array_equal(r2[m][key], r[m][key])
        shift = r2[m]["c_mm"] - r[m]["c_mm"]
        if m == "harvestd":  # its C lies within a few mm of the true one: the truth moved away
            assert np.mean(shift > 0) > 0.9, shift
        assert np.abs(np.median(r2[m]["c_mm"]) - np.median(r[m]["c_mm"])) > 3.0
        assert not np.array_equal(r2[m]["pick_mm"], r[m]["pick_mm"])
    # on ground-truth masks with three views harvestd's picking point is within a few mm
    h = r["harvestd"]
    assert np.median(h["pick_mm"]) < 4.0 and h["pick_cuts"].mean() > 0.9
    assert np.median(h["pick_mm"]) < np.median(r["lsq"]["pick_mm"])


def test_the_report_gives_the_picking_point_and_what_the_arm_takes_of_it(report):
    per = report["_per_shoot"]
    for m in METHODS:
        r = report["methods"][m]
        for key in ("c_mm", "pick_mm"):
            assert set(r[key]) >= set(STATS)
            assert r[key]["max"] == pytest.approx(float(per[m][key].max()))
        assert r["n_pick_misses"] == int((~per[m]["pick_cuts"]).sum())
    takes = report["methods"]["harvestd"]["flagged"]["arm_takes"]
    assert 0 < takes["pick_mm"]["median"] <= takes["pick_mm"]["max"] <= per["harvestd"]["pick_mm"].max()
    assert report["benchmark"]["cut_radius_mm"] == 10.0 and report["benchmark"]["pick_offset_mm"] == 5.0
    assert "the picking point (5 mm up from C)" in format_tables(report)
    # ground-truth masks: one mask per shoot and view, so one track per shoot
    assert report["extra_targets"]["tracks"] == 0 and report["extra_targets"]["arm_takes"]["n"] == 0


def test_tracks_the_benchmark_did_not_take_are_counted_as_the_targets_they_are(tmp_path):
    """The bundled model's masks, three views: the fusion makes tracks besides each
    shoot's -- a shoot's second track, a track of masks matching no shoot -- and the
    pipeline would publish them too. Without the segmenter's mask NMS the model lets
    shoots through twice (two classes, two boxes) and the second tracks are more: each
    lies mostly on its shoot, and the arm would cut a stem with those it takes. With one view,
    the tracks matching no shoot are the masks that match none, counted here anew."""
    from pipeline.config import PipelineConfig
    from pipeline.isolate import backproject_instance, flying_pixels
    from pipeline.segment import make_segmenter
    from service.eval_tea import camera_config, scene_shoots
    from sim_drivers.camera import SimCamera

    raw = tmp_path / "raw.yaml"
    raw.write_text("pipeline: {segmenter: {type: yolo, mask_nms_iou: null}}\n")
    reports = {
        name: run(Benchmark(seed=34, scenes=1, views=3, masks="model", config=config))
        for name, config in (("nms", None), ("raw", str(raw)))
    }
    for rep in reports.values():
        assert "other tracks, published as targets too" in format_tables(rep)
    x = reports["raw"]["extra_targets"]
    assert x["duplicates"] > reports["nms"]["extra_targets"]["duplicates"]
    # those the arm takes lie on shoots: their picking points a few mm from a stem
    t = x["arm_takes"]
    assert t["n"] > 0 and t["stem_nearest_mm"]["median"] < 5.0 and t["cut_nothing"] < t["n"]
    # each second track lies mostly on its shoot's scored track
    pcfg = PipelineConfig()
    pcfg = pcfg.model_copy(update={"segmenter": pcfg.segmenter.model_copy(update={"mask_nms_iou": None})})
    seg = make_segmenter(pcfg.segmenter, "tea")
    extras = []
    shoots, _ = scene_shoots(Benchmark(views=3, masks="model"), 34, pcfg, seg, extras)
    scored = {s.shoot: s.points for s in shoots}
    dups = [e for e in extras if e.extra == "duplicate"]
    assert len(dups) == x["duplicates"] > 0
    for e in dups:
        d = np.linalg.norm(e.points[:, None, :] - scored[e.shoot][None, :, :], axis=2).min(axis=1)
        assert np.median(d) < 0.004, (e.shoot, np.median(d))  # most of it on the shoot
    # one view: a track per mask with enough points, so those matching no shoot are the
    # segmenter's masks that match_instances leaves without one
    one = run(Benchmark(seed=34, scenes=1, views=1, masks="model", config=str(raw)))["extra_targets"]
    b = Benchmark(views=1, masks="model")
    cam = SimCamera(**camera_config(b, 34))
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    depth = frame.depth_m()
    found = seg.segment(frame.color, depth)
    keys = match_instances(found, truth)
    fp = pcfg.flying_pixels
    depth[flying_pixels(depth, fp.tol_m, fp.tol_rel, fp.min_support)] = np.nan
    unmatched = [
        inst
        for inst, key in zip(found, keys, strict=True)
        if key is None
        and len(backproject_instance(depth, frame.intrinsics, inst, pcfg.depth_range_m)[0]) >= pcfg.min_points
    ]
    assert one["duplicates"] == 0 and one["tracks"] == len(unmatched) > 0
