"""The pose risk (pipeline/pose_risk.py) and its fit (tools/fit_pose_risk.py): the AUC,
the regression, a pose's figures, a fused shoot's detection score, the file, and that
the fit's shoots are the benchmark's."""

from __future__ import annotations

import importlib.util
import json
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from pipeline import pose_risk
from pipeline.config import PipelineConfig
from pipeline.tea import estimate
from service.eval_tea import Benchmark, run

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("fit_pose_risk", REPO / "tools" / "fit_pose_risk.py")
fit_tool = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fit_tool)


def test_auc_on_hand_computed_cases():
    bad = np.array([True, True, False, False])
    assert pose_risk.auc(bad, [4, 3, 2, 1]) == 1.0  # every bad one above every good one
    assert pose_risk.auc(bad, [1, 2, 3, 4]) == 0.0
    assert pose_risk.auc(bad, [1, 1, 1, 1]) == 0.5  # ties count half
    # pairs (bad, good): (3,2) yes, (3,4) no, (1,2) no, (1,4) no -> 1 of 4
    assert pose_risk.auc(bad, [3, 1, 2, 4]) == 0.25
    assert pose_risk.auc(bad, [3, np.nan, 2, 4]) == 0.5  # NaN left out: (3,2) yes, (3,4) no
    assert np.isnan(pose_risk.auc(np.array([True, True]), [1, 2]))  # one kind only


def test_the_regression_finds_the_figure_that_tells_bad_from_good():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(400, 3))
    y = X[:, 1] + 0.3 * rng.normal(size=400) > 0.8  # the middle figure decides
    w = pose_risk.fit_logistic(X, y)
    assert abs(w[1]) > 3 * max(abs(w[0]), abs(w[2])) and w[1] > 0 and w[-1] < 0
    assert pose_risk.auc(y, X @ w[:-1]) > 0.95


def test_a_pose_s_figures_on_an_analytic_shoot():
    # a vertical rod of points from z = 0 (C) to 40 mm, with two apices spread at the top
    rng = np.random.default_rng(1)
    z = rng.uniform(0.0, 0.04, 600)
    pts = np.column_stack([0.0005 * rng.normal(size=600), 0.0005 * rng.normal(size=600), z])
    pts = np.vstack([pts, [[0.012, 0.0, 0.05]] * 20, [[-0.01, 0.0, 0.048]] * 20])
    line = estimate("harvestd", pts, np.array([0.0, 0.0, 1.0]))
    f = dict(
        zip(pose_risk.FIGURES, pose_risk.pose_figures(line, pts, np.array([0.0, 0.0, 1.0])), strict=True)
    )
    assert f["residual_mm"] == pytest.approx(1e3 * line.residual_m)
    assert f["d_to_c_mm"] == pytest.approx(1e3 * np.linalg.norm(line.stem_point - line.point))
    assert f["tilt_deg"] == pytest.approx(
        np.degrees(np.arccos(-line.direction[2])), abs=1e-9
    )  # the line points down the shoot
    assert f["log_points"] == pytest.approx(np.log(len(pts)))
    assert 40.0 < f["extent_mm"] < 60.0  # the cloud's span along the line
    assert f["stem_continued"] == 0.0  # 43 mm of stem seen: more than the 18 mm prior
    longer = estimate("harvestd", pts, np.array([0.0, 0.0, 1.0]), bud_stem_m=0.08)  # a prior past it
    g = pose_risk.pose_figures(longer, pts, np.array([0.0, 0.0, 1.0]))
    assert g[pose_risk.FIGURES.index("stem_continued")] == 1.0
    assert longer.info["stem_continued_m"] == pytest.approx(0.08 - longer.info["stem_length_m"])
    assert np.isnan(f["det_score"])  # no instance given: the fit's median stands in
    scored = pose_risk.pose_figures(line, pts, np.array([0.0, 0.0, 1.0]), 0.62)
    assert scored[pose_risk.FIGURES.index("det_score")] == 0.62


def test_a_fused_shoot_s_detection_score_is_its_views_mean():
    from types import SimpleNamespace as Piece

    assert pose_risk.views_score([Piece(score=0.6), Piece(score=0.9), Piece(score=None)]) == pytest.approx(
        0.75
    )
    assert pose_risk.views_score([Piece(score=None)], 0.4) == 0.4  # none scored: the fallback
    assert pose_risk.views_score([]) is None


def test_the_bundled_scores_are_the_configured_defaults():
    one, fused = pose_risk.load_configured("bundled"), pose_risk.load_configured("bundled", fused=True)
    assert one.fitted_on["views"] == 1 and fused.fitted_on["views"] == 3
    assert pose_risk.risk_path("bundled", fused=True) == pose_risk.BUNDLED_FUSED_RISK_PATH
    cfg = PipelineConfig()
    assert cfg.pose_risk == "bundled" and cfg.pose_risk_fused == "bundled"
    with pytest.raises(pose_risk.PoseRiskError, match=r"^pipeline\.pose_risk_fused: .*nope\.json"):
        pose_risk.load_configured("/nonexistent/nope.json", fused=True)


def test_a_bundled_score_on_another_segmenter_s_masks_is_warned_of(caplog):
    from pipeline.core import Pipeline, warn_foreign_masks

    def cfg(segmenter, **kw):
        return PipelineConfig.model_validate({"segmenter": segmenter, **kw})

    # the masks it was fitted on: the bundled model, or its int8 copy
    assert warn_foreign_masks(PipelineConfig()) is None
    assert warn_foreign_masks(cfg({"type": "yolo", "model": "bundled-int8"})) is None
    # other masks: the fields named, the segmenter named, the way out given
    msg = warn_foreign_masks(cfg({"type": "grabcut"}))
    assert msg.startswith("pipeline.pose_risk and pipeline.pose_risk_fused: the bundled score")
    assert "segmenter is grabcut" in msg and "tools/fit_pose_risk.py" in msg and "null" in msg
    msg = warn_foreign_masks(cfg({"type": "yolo", "model": "/opt/models/tea-seg.onnx"}, pose_risk=None))
    assert msg.startswith("pipeline.pose_risk_fused: ") and "yolo (/opt/models/tea-seg.onnx)" in msg
    # a score of one's own, or none, is not warned of
    assert warn_foreign_masks(cfg({"type": "color"}, pose_risk=None, pose_risk_fused="/x.json")) is None
    # the pipeline says it when it is made, once, as a warning
    caplog.clear()
    with caplog.at_level("WARNING", logger="pipeline.core"):
        Pipeline(cfg({"type": "color"}))
    (rec,) = [r for r in caplog.records if r.name == "pipeline.core"]
    assert rec.getMessage() == warn_foreign_masks(cfg({"type": "color"}))  # of the pipeline's own config
    caplog.clear()
    with caplog.at_level("WARNING", logger="pipeline.core"):
        Pipeline(PipelineConfig())
    assert not [r for r in caplog.records if r.name == "pipeline.core"]


def test_the_line_angle_with_a_true_end():
    down = np.array([0.0, 0.0, -1.0])
    assert fit_tool._line_angle(np.zeros(3), np.array([0.0, 0.0, -0.03]), down) == pytest.approx(0.0)
    assert fit_tool._line_angle(np.zeros(3), np.array([0.03, 0.0, 0.0]), down) == pytest.approx(90.0)
    assert fit_tool._line_angle(np.zeros(3), np.array([0.0, 0.0, 0.03]), down) == pytest.approx(180.0)
    assert fit_tool._line_angle(np.zeros(3), np.zeros(3), down) == 180.0  # no line: the worst


def test_the_study_s_shoots_and_angles_are_the_benchmark_s(tmp_path):
    rows = fit_tool.shoot_rows(31, 1, 1, "gt")
    per = run(Benchmark(seed=31, scenes=1, views=1))["_per_shoot"]["harvestd"]
    np.testing.assert_allclose(rows["angle_deg"], per["angle_deg"])  # one view: no view check
    assert rows["X"].shape == (len(per["angle_deg"]), len(pose_risk.FIGURES))
    cfg = PipelineConfig()
    trusted = (per["stem_length_m"] >= cfg.min_stem_length_m) & (per["c_to_b_m"] >= cfg.min_c_to_b_m)
    assert 0 < trusted.sum() < len(trusted)
    np.testing.assert_array_equal(rows["trusted"], trusted)
    r = fit_tool.study({"a": rows, "b": rows})
    assert r["trusted"] == 2 * trusted.sum() and r["sets"]["a"]["trusted"] == trusted.sum()
    assert set(r["single_auc"]) == set(pose_risk.FIGURES)
    assert "set a:" in fit_tool.format_report(r)
    # each set scored by the fit on the others: one dot per trusted shoot
    assert len(r["_per_shoot"]) == 2 * trusted.sum()
    assert sorted(a for _, a in r["_per_shoot"]) == sorted(2 * list(rows["angle_deg"][rows["trusted"]]))
    # fused: the angle as the benchmark publishes it, after the view check (a loose
    # consensus, so that some shoots take their views' axis), the views' mean detection score
    loose = tmp_path / "loose.yaml"
    loose.write_text("pipeline: {fuse: {view_consensus_min_deg: 1.0, view_consensus_agree_deg: 10.0}}\n")
    fused = fit_tool.shoot_rows(31, 1, 2, "gt", config=str(loose))
    two = run(Benchmark(seed=31, scenes=1, views=2, config=str(loose)))["_per_shoot"]["harvestd"]
    assert two["axis_from_views"].sum() > 0
    np.testing.assert_allclose(fused["angle_deg"], two["angle_deg"])
    det = fused["X"][:, pose_risk.FIGURES.index("det_score")]
    assert (det == 1.0).all()  # ground-truth masks score 1 in every view
    fit_tool.draw_figure(r, str(tmp_path / "risk.png"))
    import cv2

    assert cv2.imread(str(tmp_path / "risk.png")).shape == (420, 640, 3)


def test_a_score_fits_saves_loads_and_reads_a_missing_figure_as_the_median(tmp_path):
    rng = np.random.default_rng(2)
    X = rng.normal(size=(300, len(pose_risk.FIGURES))) * 5 + 20
    bad = X[:, 0] > 24  # the residual decides
    X[:3, 4] = np.nan  # poses without apices
    score = pose_risk.PoseRisk.fit(X, bad, {"note": "test"})
    assert score.median[4] == pytest.approx(np.nanmedian(X[:, 4]))
    p = score.risk(X)
    assert p.shape == (300,) and pose_risk.auc(bad, p) > 0.95
    # the chance is the logistic of the standardised figures (NaN as the median), weighted
    filled_X = np.where(np.isfinite(X), X, np.asarray(score.median))
    z = ((filled_X - np.asarray(score.mean)) / np.asarray(score.scale)) @ np.asarray(
        score.weights
    ) + score.bias
    np.testing.assert_allclose(p, 1.0 / (1.0 + np.exp(-z)), rtol=1e-6, atol=1e-12)
    x = X[10].copy()
    x[4] = np.nan
    filled = x.copy()
    filled[4] = score.median[4]
    assert score.risk(x) == pytest.approx(score.risk(filled))
    path = tmp_path / "risk.json"
    score.save(path)
    again = pose_risk.PoseRisk.load(path)
    assert again == score and again.risk(X[5]) == score.risk(X[5])
    with pytest.raises(ValueError, match="expected X"):
        pose_risk.PoseRisk.fit(X[:, :3], bad)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (None, "no such file"),
        ("{not json", "not a pose-risk file"),
        ('{"figures": []}', "needs the keys"),
        ("FIGURES_REORDERED", "refit it with tools/fit_pose_risk.py"),
        ("SHORT", f"need {len(pose_risk.FIGURES)} numbers each"),
        ("NAN", "finite and the scales positive"),
        ("ZERO_SCALE", "finite and the scales positive"),
        ("WORDS", "numbers expected"),
    ],
)
def test_a_broken_score_file_is_refused_with_what_is_wrong(tmp_path, text, message):
    k = len(pose_risk.FIGURES)
    good = pose_risk.PoseRisk(list(pose_risk.FIGURES), [0.0] * k, [1.0] * k, [0.0] * k, [0.1] * k, 0.0)
    d = json.loads(json.dumps(asdict(good)))
    if text == "FIGURES_REORDERED":
        d["figures"] = d["figures"][::-1]
    elif text == "SHORT":
        d["weights"] = d["weights"][:-1]
    elif text == "NAN":
        d["mean"][0] = float("nan")
    elif text == "ZERO_SCALE":
        d["scale"][2] = 0.0
    elif text == "WORDS":
        d["median"][1] = "ten"
    path = tmp_path / "risk.json"
    if text is not None:
        path.write_text(text if text.startswith("{") else json.dumps(d))
    with pytest.raises(pose_risk.PoseRiskError, match=message) as e:
        pose_risk.PoseRisk.load(path)
    assert str(path) in str(e.value)


def test_the_bundled_score_is_the_fit_tool_s_output_with_its_defaults():
    score = pose_risk.PoseRisk.load(pose_risk.risk_path("bundled"))
    made = score.fitted_on
    assert made["tool"] == "tools/fit_pose_risk.py" and made["masks"] == "model" and made["views"] == 1
    assert tuple(made["seeds"]) == fit_tool.DEFAULT_SEEDS and made["scenes"] == fit_tool.DEFAULT_SCENES
    assert 0 < made["bad"] < made["shoots"]
    # it reads the pose's doubts the way the study found them: a longer residual, a
    # shorter line D -> C and a shorter cloud along it raise the risk
    w = dict(zip(pose_risk.FIGURES, score.weights, strict=True))
    assert w["residual_mm"] > 0 and w["d_to_c_mm"] < 0 and w["extent_mm"] < 0


def test_the_fit_takes_eval_tea_s_crops_and_scenarios(tmp_path, capsys):
    far = fit_tool.shoot_rows(31, 1, 1, "gt", scenario="far")
    per = run(Benchmark(seed=31, scenes=1, views=1, scenario="far"))["_per_shoot"]["harvestd"]
    np.testing.assert_allclose(far["angle_deg"], per["angle_deg"])
    assert fit_tool.main(["--seeds", "31", "--scenes", "1", "--scene", str(tmp_path / "none.yaml")]) == 2
    assert "--scene" in capsys.readouterr().err


def test_on_the_model_s_masks_the_true_c_mends_the_line_and_the_true_d_does_not():
    # the study's finding, on scenes it was not fitted on: the model's error is C, and
    # D and C err together (the true D alone makes the line worse). Two scenes: since the
    # masks follow their stems (25 December) one scene's C alone mends less (31: 0.76x,
    # 32: 0.51x; the two 0.64x, the fit's three sets 0.63-0.68x)
    rows = fit_tool.shoot_rows(31, 2, 1, "model")
    t = rows["trusted"]
    assert t.sum() >= 20
    est, true_c, true_d = (rows[k][t].mean() for k in ("angle_deg", "angle_true_c_deg", "angle_true_d_deg"))
    assert true_c < 0.7 * est and true_d > est
