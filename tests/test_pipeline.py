"""The pipeline's stages on inputs whose answer is known by construction."""

import numpy as np
import pytest

from drivers.types import Intrinsics, RGBDFrame
from pipeline.clean import clean, statistical_outliers, voxel_down
from pipeline.config import ColorSegmenterConfig, PipelineConfig
from pipeline.core import Pipeline, down_in_camera
from pipeline.geometry import knn, line_residual_rms, principal_axis
from pipeline.instances import Instance
from pipeline.isolate import backproject_instance
from pipeline.segment import ColorSegmenter
from pipeline.target import tool_rotation
from service.messages import validate

K = Intrinsics(848, 480, 434.5, 433.9, 424.3, 240.7)
YOUNG = (150, 200, 80)  # light yellow-green
OLD = (45, 85, 35)  # dark mature-leaf green


def _scene(depths=(0.25, 0.25), touching=False):
    """Two young-tissue rectangles on a dark canopy; depth per rectangle."""
    color = np.zeros((480, 848, 3), np.uint8)
    color[:] = OLD
    depth = np.full((480, 848), 0.40, np.float32)
    x1 = 420 if touching else 440
    color[200:300, 300:420] = YOUNG
    depth[200:300, 300:420] = depths[0]
    color[200:300, x1:540] = YOUNG
    depth[200:300, x1:540] = depths[1]
    return color, depth


def test_backprojection_recovers_the_points_that_made_the_pixels():
    rng = np.random.default_rng(1)
    depth = rng.uniform(0.1, 0.4, (480, 848)).astype(np.float32)
    mask = rng.random((50, 60)) > 0.5
    inst = Instance("x", 1.0, (100, 200, 160, 250), mask)
    pts, pix = backproject_instance(depth, K, inst, (0.07, 0.5))
    assert len(pts) == mask.sum()
    # projecting the points again must land on the pixels they came from
    u = K.fx * pts[:, 0] / pts[:, 2] + K.cx
    v = K.fy * pts[:, 1] / pts[:, 2] + K.cy
    np.testing.assert_allclose(u, pix[:, 0], atol=1e-6)
    np.testing.assert_allclose(v, pix[:, 1], atol=1e-6)
    np.testing.assert_allclose(pts[:, 2], depth[pix[:, 1], pix[:, 0]], rtol=1e-6)


def test_backprojection_ignores_nan_and_out_of_range_depth():
    depth = np.full((480, 848), 0.2, np.float32)
    depth[0:5, :] = np.nan
    depth[5:10, :] = 0.9
    inst = Instance("x", 1.0, (0, 0, 848, 20), np.ones((20, 848), bool))
    pts, _ = backproject_instance(depth, K, inst, (0.07, 0.5))
    assert len(pts) == 10 * 848
    assert np.all(np.isfinite(pts))


def test_voxel_and_sor_remove_far_outliers_and_keep_the_body():
    rng = np.random.default_rng(2)
    body = rng.normal(0, 0.003, (3000, 3)) + [0, 0, 0.25]
    outliers = rng.uniform(-0.05, 0.05, (30, 3)) + [0, 0, 0.25]
    outliers = outliers[np.linalg.norm(outliers - [0, 0, 0.25], axis=1) > 0.03]
    pts = np.vstack([body, outliers])
    keep = statistical_outliers(pts, 20, 2.0)
    assert keep[: len(body)].mean() > 0.95
    assert keep[len(body) :].mean() < 0.2
    down = voxel_down(body, 0.002)
    assert len(down) < len(body)
    assert np.all(np.abs(down.mean(axis=0) - body.mean(axis=0)) < 5e-4)
    assert len(clean(pts, 0.001, 20, 2.0)) > 0


def test_principal_axis_of_a_noisy_cylinder_is_its_axis():
    rng = np.random.default_rng(3)
    axis = np.array([0.3, -0.2, 0.93])
    axis /= np.linalg.norm(axis)
    t = rng.uniform(-0.02, 0.02, 4000)
    a = rng.uniform(0, 2 * np.pi, 4000)
    u = np.cross(axis, [1, 0, 0])
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    pts = (
        np.outer(t, axis)
        + 0.002 * (np.outer(np.cos(a), u) + np.outer(np.sin(a), w))
        + rng.normal(0, 2e-4, (4000, 3))
    )
    c, axes, var = principal_axis(pts)
    assert abs(abs(axes[:, 0] @ axis) - 1) < 1e-4
    assert var[0] > 10 * var[1]
    assert line_residual_rms(pts, c, axes[:, 0]) == pytest.approx(0.002, rel=0.1)


def test_knn_finds_the_exact_nearest_neighbours_a_brute_force_search_finds():
    rng = np.random.default_rng(11)
    pts = rng.uniform(-0.02, 0.02, (600, 3))
    d_all = np.linalg.norm(pts[:, None, :] - pts[None, :, :], axis=2)
    truth = np.argsort(d_all, axis=1, kind="stable")[:, :9]  # random points: no ties
    dist, idx = knn(pts, 9)
    np.testing.assert_array_equal(idx, truth)
    np.testing.assert_allclose(dist, np.take_along_axis(d_all, truth, axis=1), rtol=0, atol=1e-15)
    assert np.all(idx[:, 0] == np.arange(600)) and np.all(dist[:, 0] == 0.0)  # each its own first
    q = rng.uniform(-0.02, 0.02, (5, 3))
    dq, iq = knn(pts, 1, q)
    brute = np.linalg.norm(q[:, None, :] - pts[None, :, :], axis=2)
    np.testing.assert_array_equal(iq[:, 0], brute.argmin(axis=1))
    np.testing.assert_allclose(dq[:, 0], brute.min(axis=1), rtol=0, atol=1e-15)
    with pytest.raises(ValueError, match="knn"):
        knn(pts[:3], 4)
    with pytest.raises(ValueError, match="knn"):
        knn(pts[:, :2], 1)


def test_tool_rotation_points_z_along_approach_and_x_along_the_organ():
    R = tool_rotation(np.array([0, 0, 1.0]), np.array([0.1, 1.0, 0.3]))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0, 0, 1])
    assert R[:, 0] @ np.array([0.1, 1.0, 0]) / np.linalg.norm([0.1, 1.0]) > 0.999
    # a degenerate axis (parallel to the approach) still gives a rotation
    R = tool_rotation(np.array([0, 0, 1.0]), np.array([0, 0, 2.0]))
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)


def test_color_segmenter_finds_young_tissue_and_splits_at_depth_jumps():
    seg = ColorSegmenter(ColorSegmenterConfig())
    color, depth = _scene()
    found = seg.segment(color, depth)
    assert len(found) == 2
    # touching in the image but 3 cm apart in depth: still two
    color, depth = _scene(depths=(0.22, 0.25), touching=True)
    assert len(seg.segment(color, depth)) == 2
    # touching and at the same depth: one
    color, depth = _scene(touching=True)
    assert len(seg.segment(color, depth)) == 1
    # no valid depth: nothing
    assert seg.segment(color, np.full_like(depth, np.nan)) == []
    # dark canopy only: nothing
    assert seg.segment(np.full_like(color, OLD), depth) == []


def test_pipeline_gives_a_valid_message_with_a_target_per_shoot():
    color, depth_m = _scene(depths=(0.22, 0.25))
    frame = RGBDFrame(
        color, (depth_m / 1e-4).astype(np.uint16), 1e-4, K, 10, 20, 3, "cam_optical",
        T_world_camera=np.diag([1.0, -1.0, -1.0, 1.0]),  # looking straight down
    )
    result = Pipeline(PipelineConfig(segmenter=ColorSegmenterConfig())).process(frame)
    assert len(result.targets) == 2
    for t in result.targets:
        # a flat patch seen face-on: the pose line lies in the patch, down = +z cam
        assert abs(t.axis[2]) < 0.2
        assert t.n_points >= 30
    msg = validate(result.to_message("robot1", "d405", 30))
    assert msg["seq"] == 3 and len(msg["targets"]) == 2
    assert set(msg["timings_ms"]) >= {"segment", "isolate", "clean", "estimate", "total"}
    # harvestd says how long a stem it saw, and whether that is enough to trust C
    cfg = PipelineConfig()
    for q in (t["quality"] for t in msg["targets"]):
        long_enough = q["stem_length_mm"] >= 1e3 * cfg.min_stem_length_m
        assert q["stem_seen"] == (long_enough and q["c_to_b_mm"] >= 1e3 * cfg.min_c_to_b_m)
    pca = Pipeline(PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="pca")).process(frame)
    quality = [t["quality"] for t in pca.to_message("robot1", "d405", 30)["targets"]]
    assert len(quality) == 2
    harvestd_only = ("stem_seen", "stem_length_mm", "stem_continued_mm", "c_to_b_mm")
    assert not any(k in q for q in quality for k in harvestd_only)


def test_down_in_camera_follows_the_camera_pose():
    frame = RGBDFrame(
        np.zeros((480, 848, 3), np.uint8), np.zeros((480, 848), np.uint16), 1e-3, K, 0, 0, 0, "c",
        T_world_camera=np.diag([1.0, -1.0, -1.0, 1.0]),
    )
    np.testing.assert_allclose(down_in_camera(frame), [0, 0, 1])


def test_color_segmenter_on_the_simulated_tea_row_finds_most_shoots():
    """Good enough for a weight-free fallback on a row it was not tuned on (seed 7):
    most shoots matched at mask IoU >= 0.5, almost nothing that is not a shoot."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(realtime=False, seed=7)
    with cam:
        frame = cam.read()
        truth = cam.ground_truth(frame.seq)
    found = ColorSegmenter().segment(frame.color, frame.depth_m())
    ids = truth.instance_ids
    gt_ids = [t.instance_id for t in truth.targets if (ids == t.instance_id).any()]
    masks = [i.full_mask(*ids.shape) for i in found]
    best = []
    for g in gt_ids:
        gm = ids == g
        best.append(max(((gm & m).sum() / (gm | m).sum() for m in masks), default=0.0))
    on_shoots = [(m & (ids > 0)).sum() / m.sum() for m in masks]
    assert np.mean(np.array(best) >= 0.5) >= 0.6
    assert sum(f < 0.5 for f in on_shoots) <= 2


def test_targets_say_how_far_their_stem_was_continued():
    """On a simulated tea frame (bundled model, one view: many stems short or missing
    in the masks) the targets carry ``quality.stem_continued_mm``: 0 where the stem
    seen reached 18 mm, else the rest of the way to 18 mm down the bud's axis (or 0
    where no bud axis was found); the picking point moved with C."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(realtime=False, seed=31)
    with cam:
        frame = cam.read()
    result = Pipeline(PipelineConfig()).process(frame)
    msg = validate(result.to_message("robot1", "d405", 30))
    quality = [t["quality"] for t in msg["targets"]]
    assert len(quality) >= 8
    continued = [q for q in quality if q["stem_continued_mm"] > 0]
    assert continued and len(continued) < len(quality)
    for q in continued:
        assert q["stem_continued_mm"] == pytest.approx(18.0 - q["stem_length_mm"])
    for t in result.targets:  # the picking point stays pick_offset_m up the line from C
        c = t.extras["stem_point"]
        np.testing.assert_allclose(t.action_point, c - PipelineConfig().pick_offset_m * t.axis, atol=1e-9)
    # the prior is the service config's (pipeline.harvestd): off, nothing is continued
    off = Pipeline(PipelineConfig(harvestd={"bud_stem_m": 0.0})).process(frame)
    assert [t.stem_continued_mm for t in off.targets] == [0.0] * len(off.targets)
    assert len(off.targets) == len(result.targets)


def test_the_pieces_harvestd_joins_are_the_configured_reach(monkeypatch):
    """``pipeline.harvestd.link_max_m`` (30 mm by default) is the gap up to which a piece
    cut off from a shoot's cloud is joined to it, ``link_foot_max_m`` (40 mm) that of a
    piece wholly below the rest, in the pipeline's own poses."""
    import pipeline.tea as tea
    from sim_drivers.camera import SimCamera

    cam = SimCamera(realtime=False, seed=31)
    with cam:
        frame = cam.read()
    seen = []
    graph = tea.shoot_graph

    def spy(points, *args, **kw):
        seen.append((args[5], args[9]))  # link_max_m, link_foot_max_m, as fit_harvestd passes them
        return graph(points, *args, **kw)

    monkeypatch.setattr(tea, "shoot_graph", spy)
    n = len(Pipeline(PipelineConfig()).process(frame).targets)
    assert n >= 8 and len(seen) >= n and set(seen) == {(0.03, 0.04)}
    seen.clear()
    Pipeline(PipelineConfig(harvestd={"link_max_m": 0.05, "link_foot_max_m": 0.0})).process(frame)
    assert seen and set(seen) == {(0.05, 0.0)}


def test_one_view_targets_carry_the_configured_pose_risk(tmp_path):
    """Every one-view harvestd target of a simulated frame says how likely its pose is
    wrong (``quality.pose_risk``, the bundled score by default); the score is the
    configured file's, and it changes no pose."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(realtime=False, seed=31)
    with cam:
        frame = cam.read()
    result = Pipeline(PipelineConfig()).process(frame)
    msg = validate(result.to_message("robot1", "d405", 30))
    risks = [t["quality"]["pose_risk"] for t in msg["targets"]]
    assert len(risks) >= 8 and len(set(risks)) > 1
    assert risks == [t.pose_risk for t in result.targets]  # published as computed
    assert [t.pose_risk for t in result.targets] == [t.extras["pose_risk"] for t in result.targets]
    off = Pipeline(PipelineConfig(pose_risk=None)).process(frame)
    assert all("pose_risk" not in t.to_dict(0)["quality"] for t in off.targets)
    for a, b in zip(result.targets, off.targets, strict=True):
        np.testing.assert_array_equal(a.axis, b.axis)
    # a score that reads the residual alone ranks the targets by their residual
    from pipeline.pose_risk import FIGURES, PoseRisk

    k = len(FIGURES)
    weights = [1.0 if f == "residual_mm" else 0.0 for f in FIGURES]
    path = tmp_path / "residual.json"
    PoseRisk(list(FIGURES), [0.0] * k, [1.0] * k, [0.0] * k, weights, -5.0).save(path)
    by_residual = Pipeline(PipelineConfig(pose_risk=str(path))).process(frame).targets
    expected = [1 / (1 + np.exp(-(t.residual_mm - 5.0))) for t in by_residual]
    np.testing.assert_allclose([t.pose_risk for t in by_residual], expected, rtol=1e-9)
    # one that reads the segmenter's confidence alone: each target's own detection score
    weights = [1.0 if f == "det_score" else 0.0 for f in FIGURES]
    mean = [0.7 if f == "det_score" else 0.0 for f in FIGURES]
    scale = [0.1 if f == "det_score" else 1.0 for f in FIGURES]
    PoseRisk(list(FIGURES), mean, scale, [0.0] * k, weights, 0.0).save(path)
    by_score = Pipeline(PipelineConfig(pose_risk=str(path))).process(frame).targets
    assert len({t.score for t in by_score}) > 1
    expected = [1 / (1 + np.exp(-(t.score - 0.7) / 0.1)) for t in by_score]
    np.testing.assert_allclose([t.pose_risk for t in by_score], expected, rtol=1e-9)
    with pytest.raises(ValueError, match=r"pipeline\.pose_risk: .*nope\.json: no such file"):
        Pipeline(PipelineConfig(pose_risk=str(tmp_path / "nope.json")))
    Pipeline(PipelineConfig(pose_risk=str(tmp_path / "nope.json"), estimator="pca"))  # harvestd's only


def test_the_harvestd_config_defaults_are_the_estimators():
    import inspect

    from pipeline.config import HarvestdConfig
    from pipeline.tea import fit_harvestd

    defaults = inspect.signature(fit_harvestd).parameters
    for name, value in HarvestdConfig().model_dump().items():
        assert defaults[name].default == value, name
    with pytest.raises(ValueError, match="bud_stem_m"):
        PipelineConfig(harvestd={"bud_stem_m": -0.01})
