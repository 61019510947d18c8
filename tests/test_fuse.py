"""Multi-view fusion: frames, association across views, the window, patch registration,
the mask vote, and the pipeline fusing a simulated arc of views."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.types import Intrinsics
from pipeline.config import ColorSegmenterConfig, FuseConfig, IcpConfig, PipelineConfig
from pipeline.core import Pipeline
from pipeline.fuse import FusionWindow, drop_pieces, refine_patch, seen_through, to_camera, to_world
from pipeline.metrics import angle_error_deg


def pose(rotvec_deg=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


def blob(rng, centre, n=400, radius=0.008) -> np.ndarray:
    return np.asarray(centre) + rng.normal(0, radius / 2, (n, 3))


def bumpy_surface(rng, n=6000, half=0.04) -> np.ndarray:
    """A canopy-like patch with structure in every direction (ICP has something to lock on)."""
    xy = rng.uniform(-half, half, (n, 2))
    z = 0.006 * np.sin(70 * xy[:, 0]) * np.cos(55 * xy[:, 1]) + 0.004 * np.exp(-(xy**2).sum(1) / 2e-4)
    return np.column_stack([xy, z + 0.3])


def test_world_and_camera_frames_are_inverse():
    rng = np.random.default_rng(0)
    T = pose((10, -20, 35), (0.1, 0.4, 0.3))
    p = rng.normal(size=(50, 3))
    np.testing.assert_allclose(to_camera(to_world(p, T), T), p, atol=1e-12)
    np.testing.assert_allclose(to_world(np.zeros((1, 3)), T)[0], T[:3, 3])


def test_two_shoots_seen_from_two_poses_form_two_tracks_of_two_views():
    rng = np.random.default_rng(1)
    world = [np.array([0.0, 0.4, 0.0]), np.array([0.05, 0.42, 0.01])]
    window = FusionWindow(FuseConfig(views=3))
    for T in (pose((180, 0, 0), (0, 0.3, 0.3)), pose((170, 10, 30), (0.05, 0.28, 0.31))):
        clouds = [to_camera(blob(rng, c), T) for c in world]
        ids = window.add_view(clouds[::-1], T)  # order within a view does not matter
    assert len(window.tracks) == 2
    for tid, centre in zip(ids[::-1], world, strict=True):
        t = window.track(tid)
        assert t.n_views == 2 and len(t.points()) == 800
        np.testing.assert_allclose(t.centroid(), centre, atol=1e-3)


def test_an_instance_far_from_every_track_starts_a_new_one():
    rng = np.random.default_rng(2)
    window = FusionWindow(FuseConfig(views=2, max_centroid_m=0.03))
    first = window.add_view([blob(rng, (0, 0, 0.3))], np.eye(4))
    second = window.add_view([blob(rng, (0.04, 0, 0.3)), blob(rng, (0.001, 0, 0.3))], np.eye(4))
    assert second[1] == first[0] and second[0] != first[0]


def test_the_window_keeps_only_the_last_n_views():
    rng = np.random.default_rng(3)
    window = FusionWindow(FuseConfig(views=2))
    ids = [window.add_view([blob(rng, (0, 0, 0.3), n=100)], np.eye(4))[0] for _ in range(4)]
    assert len(set(ids)) == 1
    assert window.track(ids[0]).n_views == 2 and len(window.track(ids[0]).points()) == 200


def test_a_view_from_where_one_was_taken_replaces_it_and_keeps_the_other_places():
    rng = np.random.default_rng(5)
    here, there = pose((180, 0, 0), (0, 0.3, 0.3)), pose((150, 0, 0), (0, 0.45, 0.35))
    near = pose((180.5, 0, 0.5), (0.004, 0.3, 0.3))  # 4 mm and under a degree from `here`
    shoot = np.array([0.0, 0.4, 0.0])
    kept = FusionWindow(FuseConfig(views=3, same_view_m=0.01, same_view_deg=3.0))
    plain = FusionWindow(FuseConfig(views=3))
    for T in (here, there, near, here, near):  # a look elsewhere, then standing still
        cloud = [to_camera(blob(rng, shoot, n=100), T)]
        k, p = kept.add_view(cloud, T)[0], plain.add_view(cloud, T)[0]
    # the window holds `there` and the newest frame from `here`; without it, 3 copies of here
    assert kept.track(k).n_views == 2 and len(kept.track(k).points()) == 200
    assert [v for v, _ in kept._live] == [1, 4] and kept.replaced == 3
    np.testing.assert_array_equal(kept.track(k).pieces[0].T_world_camera, there)
    assert plain.track(p).n_views == 3 and plain.replaced == 0
    assert not any(np.array_equal(q.T_world_camera, there) for q in plain.track(p).pieces)
    # further than either tolerance is another view
    far = FusionWindow(FuseConfig(views=3, same_view_m=0.01, same_view_deg=3.0))
    for T in (here, pose((184, 0, 0), (0, 0.3, 0.3)), pose((180, 0, 0), (0.011, 0.3, 0.3))):
        t = far.add_view([to_camera(blob(rng, shoot, n=100), T)], T)[0]
    assert far.track(t).n_views == 3 and far.replaced == 0


def test_single_view_fusion_never_associates():
    rng = np.random.default_rng(4)
    window = FusionWindow(FuseConfig(views=1))
    a = window.add_view([blob(rng, (0, 0, 0.3))], np.eye(4))
    b = window.add_view([blob(rng, (0, 0, 0.3))], np.eye(4))
    assert a != b and len(window.tracks) == 1


def test_patch_icp_undoes_a_small_pose_error():
    rng = np.random.default_rng(5)
    target = bumpy_surface(rng)
    error = pose((0.8, -0.6, 1.0), (0.003, -0.002, 0.002))
    source = bumpy_surface(rng) @ error[:3, :3].T + error[:3, 3]  # other samples, misplaced
    T, info = refine_patch(source, target, IcpConfig(enabled=True))
    assert info["accepted"] and info["fitness"] > 0.9
    fixed = T @ error
    assert np.linalg.norm(fixed[:3, 3] + fixed[:3, :3] @ [0, 0, 0.3] - [0, 0, 0.3]) < 0.0007
    assert np.degrees(Rotation.from_matrix(fixed[:3, :3]).magnitude()) < 0.3


@pytest.mark.parametrize("method", ["point_to_plane", "colored"])
def test_patch_icp_refuses_a_patch_that_does_not_overlap(method):
    rng = np.random.default_rng(6)
    target = bumpy_surface(rng)
    source = bumpy_surface(rng) + [0.2, 0.0, 0.0]
    colors = np.full((len(target), 3), 0.5)
    T, info = refine_patch(source, target, IcpConfig(enabled=True, method=method), colors, colors)
    assert not info["accepted"]
    np.testing.assert_array_equal(T, np.eye(4))


@pytest.mark.parametrize("scope", ["view", "patch"])
def test_window_registration_pulls_a_misplaced_view_onto_its_track(scope):
    rng = np.random.default_rng(7)
    canopy = bumpy_surface(rng)
    shoot = blob(rng, (0.0, 0.0, 0.315), n=300, radius=0.004)
    icp = IcpConfig(enabled=True, scope=scope)
    window = FusionWindow(FuseConfig(views=2, icp=icp))
    window.add_view([shoot], np.eye(4), patches_camera=[np.vstack([canopy, shoot])])
    # the camera is where the first one was (the world's origin), the arm reports this:
    error = pose((0.5, 0.7, -0.4), (0.002, 0.003, -0.001))
    second_shoot = blob(rng, (0.0, 0.0, 0.315), n=300, radius=0.004)
    patch = np.vstack([bumpy_surface(rng), second_shoot])
    tid = window.add_view([second_shoot], error, patches_camera=[patch])[0]
    assert window.icp_log[-1]["accepted"] and len(window.icp_log) == 1
    piece = window.track(tid).pieces[-1]
    assert np.linalg.norm(piece.points.mean(axis=0) - second_shoot.mean(axis=0)) < 0.001
    # the piece keeps the pose it was fused with: the corrected one, near the truth (identity)
    assert np.linalg.norm(piece.T_world_camera[:3, 3]) < 0.001


def test_view_registration_comes_before_association():
    """A view 12 mm off is one motion for all its shoots: registered as a whole it joins
    the tracks it belongs to; unregistered every shoot starts a new track."""
    rng = np.random.default_rng(8)
    canopy = bumpy_surface(rng, n=12000, half=0.06)
    centres = [(-0.03, -0.02, 0.312), (0.025, 0.0, 0.314), (0.0, 0.03, 0.313)]
    error = pose((0.6, -0.5, 0.8), (0.008, -0.006, 0.003))  # reported; 12 mm and more at the shoots
    counts = {}
    for enabled in (False, True):
        window = FusionWindow(FuseConfig(views=2, icp=IcpConfig(enabled=enabled)))
        shoots = [blob(rng, c, n=300, radius=0.003) for c in centres]
        window.add_view(shoots, np.eye(4), patches_camera=[np.vstack([canopy, s]) for s in shoots])
        again = [blob(rng, c, n=300, radius=0.003) for c in centres]
        patches = [np.vstack([bumpy_surface(rng, n=12000, half=0.06), s]) for s in again]
        ids = window.add_view(again, error, patches_camera=patches)
        counts[enabled] = sum(window.track(t).n_views == 2 for t in ids)
        if enabled:
            assert [e["scope"] for e in window.icp_log] == ["view"] and window.icp_log[0]["accepted"]
            for t, c in zip(ids, centres, strict=True):
                np.testing.assert_allclose(window.track(t).pieces[-1].points.mean(axis=0), c, atol=0.0015)
    assert counts == {False: 0, True: 3}


def test_a_pipeline_that_forgets_its_views_fuses_from_the_next_frame_on_its_own():
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd", fuse=FuseConfig(views=3))
    pipe = Pipeline(cfg)
    for seq in range(3):
        fused = pipe.process(cam.frame_at(seq)).targets
    assert max(t.n_views for t in fused) == 3
    pipe.forget_views()
    assert pipe.window.tracks == {}
    after = pipe.process(cam.frame_at(3)).targets
    assert after and all(t.n_views == 1 for t in after)
    again = pipe.process(cam.frame_at(4)).targets
    assert max(t.n_views for t in again) == 2  # the window fills again


def test_pipeline_fuses_an_arc_of_simulated_views():
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
    fuse = FuseConfig(views=3, mask_vote={"enabled": True})  # auto: off for the colour segmenter
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd", fuse=fuse)
    pipe = Pipeline(cfg)
    results = [pipe.process(cam.frame_at(seq)) for seq in range(3)]
    assert all(t.n_views == 1 for t in results[0].targets)
    last = results[2].targets
    assert len(last) >= 5
    assert np.mean([t.n_views == 3 for t in last]) >= 0.5
    assert "fuse" in results[2].timings_ms
    assert pipe.window.vote_counts["points"] > 0  # the views' masks voted on the fused points
    assert all(
        t.mask_agreement is None and "mask_agreement" not in t.to_dict(0)["quality"]
        for t in results[0].targets
    )
    fused = [t for t in last if t.n_views > 1]
    assert fused and all(0.5 < t.mask_agreement <= 1.0 for t in fused)
    assert all(t.to_dict(0)["quality"]["mask_agreement"] == t.mask_agreement for t in fused)
    # each view's own pose of a fused shoot, against the fused one: most agree closely
    spread = [t.view_spread_deg for t in fused if t.view_spread_deg is not None]
    assert len(spread) >= 0.5 * len(fused) and "views" in results[2].timings_ms
    assert np.median(spread) < 10.0
    assert all(t.to_dict(0)["quality"].get("view_spread_deg") == t.view_spread_deg for t in fused)
    assert all(t.view_spread_deg is None for t in results[0].targets)
    # the views' consensus is the fused targets' only: one view has nothing to agree with
    assert results[0].targets and all("axis_from_views" not in t.extras for t in results[0].targets)
    assert all("axis_from_views" in t.extras for t in fused if t.view_spread_deg is not None)
    # every target carries its pose risk: one view's from the one-view score, a fused
    # one's from the fused score (below)
    assert all(t.pose_risk is not None for t in results[0].targets)
    assert all(0.0 < t.to_dict(0)["quality"]["pose_risk"] < 1.0 for t in fused)
    assert any(t.n_views == 1 for t in last)
    assert all(t.pose_risk is not None for t in last if t.n_views == 1)


def test_fused_targets_take_the_fused_score_with_their_views_mean_detection_score(tmp_path):
    """``pipeline.pose_risk`` scores the one-view targets, ``pose_risk_fused`` the fused
    ones, reading the mean of the detection scores of the track's views; null turns
    the fused score off and leaves the one-view one."""
    from pipeline.pose_risk import FIGURES, PoseRisk
    from sim_drivers.camera import SimCamera

    k = len(FIGURES)
    one = tmp_path / "one.json"  # a constant 0.2
    PoseRisk(list(FIGURES), [0.0] * k, [1.0] * k, [0.0] * k, [0.0] * k, float(np.log(0.2 / 0.8))).save(one)
    by_score = tmp_path / "fused.json"  # the detection score alone: logistic((s - 0.7) / 0.1)
    mean = [0.7 if f == "det_score" else 0.0 for f in FIGURES]
    scale = [0.1 if f == "det_score" else 1.0 for f in FIGURES]
    weights = [1.0 if f == "det_score" else 0.0 for f in FIGURES]
    PoseRisk(list(FIGURES), mean, scale, [0.0] * k, weights, 0.0).save(by_score)

    def process(fused_score):
        cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
        cfg = PipelineConfig(
            segmenter=ColorSegmenterConfig(),
            fuse=FuseConfig(views=3),
            pose_risk=str(one),
            pose_risk_fused=fused_score,
        )
        pipe = Pipeline(cfg)
        return pipe, [pipe.process(cam.frame_at(seq)) for seq in range(3)][-1].targets

    pipe, last = process(str(by_score))
    singles = [t for t in last if t.n_views == 1]
    fused = [t for t in last if t.n_views > 1]
    assert fused and singles and all(t.pose_risk == pytest.approx(0.2) for t in singles)
    # each fused target's track: the one whose last piece is this view's, with its score
    latest = max(p.view for tr in pipe.window.tracks.values() for p in tr.pieces)
    tracks = {tr.pieces[-1].score: tr for tr in pipe.window.tracks.values() if tr.pieces[-1].view == latest}
    checked = 0
    for t in fused:
        tr = tracks[t.score]
        assert len(tr.pieces) == t.n_views and all(p.score is not None for p in tr.pieces)
        m = np.mean([p.score for p in tr.pieces])
        assert t.pose_risk == pytest.approx(1.0 / (1.0 + np.exp(-(m - 0.7) / 0.1)), rel=1e-9)
        checked += not np.isclose(m, t.score)  # the mean, not this view's score
    assert checked > 0
    _, off = process(None)
    assert any(t.n_views > 1 for t in off) and any(t.n_views == 1 for t in off)
    assert all(t.pose_risk is None for t in off if t.n_views > 1)
    assert all(t.pose_risk == pytest.approx(0.2) for t in off if t.n_views == 1)
    with pytest.raises(ValueError, match=r"pipeline\.pose_risk_fused: .*nope\.json: no such file"):
        Pipeline(PipelineConfig(pose_risk_fused=str(tmp_path / "nope.json")))


def test_a_fused_target_takes_its_views_axis_in_its_own_frame():
    """With the consensus forced (any disagreement, any agreement), every fused shoot
    with two views posed takes the mean of its views' own axes (world), turned back
    into the frame's optical frame, with C and the picking point on the new line."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
    fuse = FuseConfig(
        views=3, mask_vote={"enabled": True}, view_consensus_min_deg=1e-3, view_consensus_agree_deg=180.0
    )
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd", fuse=fuse)
    pipe = Pipeline(cfg)
    last = [pipe.process(cam.frame_at(seq)) for seq in range(3)][-1].targets
    turned = [t for t in last if t.extras.get("axis_from_views")]
    assert len(turned) >= 3
    means = []
    for track in pipe.window.tracks.values():
        own = [p.own_axis for p in track.pieces if p.own_axis is not None]
        if len(own) >= 2:
            means.append(np.sum(own, axis=0) / np.linalg.norm(np.sum(own, axis=0)))
    R_wc = cam.frame_at(2).T_world_camera[:3, :3]  # exact poses: the view's own
    for t in turned:
        assert min(float(angle_error_deg(R_wc @ t.axis, m)) for m in means) < 1e-6
        c = t.extras["stem_point"]
        np.testing.assert_allclose(t.action_point, c - cfg.pick_offset_m * t.axis, atol=1e-12)
        off = (c - t.axis_point) - ((c - t.axis_point) @ t.axis) * t.axis
        assert np.linalg.norm(off) < 1e-12  # C on the new line through D
    for t in last:  # targets stay in the frame's optical frame, in front of the camera
        assert 0.15 < t.action_point[2] < 0.5 and abs(np.linalg.norm(t.axis) - 1) < 1e-9


def relative_error(T0: np.ndarray, T1: np.ndarray, truth0: np.ndarray, truth1: np.ndarray) -> tuple:
    """How far view 1's pose is from view 0's, against the truth: (deg, m at 0.3 m ahead)."""
    R = np.linalg.inv(T0 @ np.linalg.inv(truth0)) @ (T1 @ np.linalg.inv(truth1))
    c = truth1[:3, 3] + 0.3 * truth1[:3, 2]
    deg = np.degrees(Rotation.from_matrix(R[:3, :3]).magnitude())
    return deg, np.linalg.norm(R[:3, :3] @ c + R[:3, 3] - c)


@pytest.mark.parametrize(
    "scope,method",
    [("view", "point_to_plane"), ("view", "colored"), ("patch", "point_to_plane"), ("patch", "colored")],
)
def test_pipeline_registers_views_when_the_reported_poses_are_noisy(scope, method):
    from sim_drivers.camera import SimCamera

    path = {"type": "arc", "n_views": 2, "span_deg": 40.0, "pose_noise_m": 0.002, "pose_noise_deg": 0.5}
    cam = SimCamera(seed=32, realtime=False, path=path)
    icp = IcpConfig(enabled=True, method=method, scope=scope)
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), fuse=FuseConfig(views=2, icp=icp))
    pipe = Pipeline(cfg)
    results = [pipe.process(cam.frame_at(seq)) for seq in range(2)]
    log = pipe.window.icp_log
    accepted = [e for e in log if e["accepted"]]
    assert accepted and any(t.n_views == 2 for t in results[1].targets)
    assert all(
        e["moved_m"] <= icp.max_correction_m and e["angle_deg"] <= icp.max_correction_deg for e in accepted
    )
    if scope == "patch":
        assert len(log) >= 3 and {e["scope"] for e in log} == {"patch"}
        if method == "point_to_plane":  # coloured ICP turns many of these patches 5-10 deg: refused
            assert len(accepted) >= 0.8 * len(log)
        return
    assert len(log) == 1 and log[0]["scope"] == "view"  # one registration for the second view
    truth = [cam.ground_truth(seq) for seq in range(2)]
    poses = {p.view: p.T_world_camera for t in pipe.window.tracks.values() for p in t.pieces}
    before = relative_error(
        truth[0].T_world_camera_reported,
        truth[1].T_world_camera_reported,
        truth[0].T_world_camera,
        truth[1].T_world_camera,
    )
    after = relative_error(poses[0], poses[1], truth[0].T_world_camera, truth[1].T_world_camera)
    assert before[1] > 0.002 and after[1] < 0.3 * before[1] and after[0] < 0.2 * before[0]


def test_fused_targets_come_back_where_this_view_saw_its_shoots():
    """The fused cloud goes back into the frame with the pose registration gave this view,
    so its targets sit on the shoots the camera sees now, not off by the correction."""
    from sim_drivers.camera import SimCamera

    path = {"type": "arc", "n_views": 2, "span_deg": 40.0, "pose_noise_m": 0.004, "pose_noise_deg": 1.0}
    cam = SimCamera(seed=32, realtime=False, path=path)
    seg = ColorSegmenterConfig()
    icp = IcpConfig(enabled=True, max_correction_m=0.04)
    fused = Pipeline(PipelineConfig(segmenter=seg, estimator="harvestd", fuse=FuseConfig(views=2, icp=icp)))
    alone = Pipeline(PipelineConfig(segmenter=seg, estimator="harvestd"))
    last = [fused.process(cam.frame_at(seq)) for seq in range(2)][-1]
    single = {t.box_xyxy: t for t in alone.process(cam.frame_at(1)).targets}
    e = fused.window.icp_log[-1]
    assert e["accepted"] and e["moved_m"] > 0.004  # the reported pose was that far off
    gaps = [
        np.linalg.norm(np.asarray(t.axis_point) - single[t.box_xyxy].axis_point)
        for t in last.targets
        if t.n_views == 2 and t.box_xyxy in single
    ]
    assert len(gaps) >= 4 and np.median(gaps) < 0.003


# --- the mask vote: a shoot in front of a flat canopy, rendered analytically -------------

K_VOTE = Intrinsics(width=160, height=120, fx=400.0, fy=400.0, cx=80.0, cy=60.0)
SHOOT_Z, CANOPY_Z = 0.30, 0.32  # a 10 x 20 mm plate 2 cm above the canopy


def render(T_world_camera: np.ndarray, occluders=()) -> tuple[np.ndarray, np.ndarray]:
    """Depth (H, W) and the shoot's pixels of a camera looking down world +z;
    ``occluders``: ``(x0, x1, y0, y1, z)`` plates nearer the camera (not the shoot's)."""
    v, u = np.mgrid[0 : K_VOTE.height, 0 : K_VOTE.width]
    rays = np.stack([(u - K_VOTE.cx) / K_VOTE.fx, (v - K_VOTE.cy) / K_VOTE.fy, np.ones_like(u, float)], -1)
    R, o = T_world_camera[:3, :3], T_world_camera[:3, 3]
    d = rays @ R.T  # world directions (z component > 0)

    def plate(x0, x1, y0, y1, z):
        t = (z - o[2]) / d[..., 2]
        hit = o + t[..., None] * d
        return t, (hit[..., 0] >= x0) & (hit[..., 0] <= x1) & (hit[..., 1] >= y0) & (hit[..., 1] <= y1)

    t, on_shoot = plate(-0.005, 0.005, -0.010, 0.010, SHOOT_Z)
    t = np.where(on_shoot, t, (CANOPY_Z - o[2]) / d[..., 2])
    for occ in occluders:
        t_occ, on = plate(*occ)
        t = np.where(on, t_occ, t)
        on_shoot &= ~on
    return (t * rays[..., 2]).astype(np.float32), on_shoot  # depth is the camera-frame z


def view_cloud(depth: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, tuple, np.ndarray]:
    ys, xs = np.nonzero(mask)
    box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    crop = mask[box[1] : box[3], box[0] : box[2]]
    z = depth[ys, xs].astype(np.float64)
    pts = np.stack([(xs - K_VOTE.cx) * z / K_VOTE.fx, (ys - K_VOTE.cy) * z / K_VOTE.fy, z], 1)
    return pts, box, crop


def vote_window(masks_of: dict[int, callable], enabled: bool = True, occluders=(), **vote):
    """Views 0, 1, 2 at x = 0, +15, -15 mm; ``masks_of[view](shoot_pixels)`` its mask;
    ``vote``: more ``mask_vote`` keys."""
    config = FuseConfig(views=3, mask_vote={"enabled": enabled, **vote}, max_centroid_m=0.05)
    window = FusionWindow(config)
    ids = []
    for view, mask_of in masks_of.items():
        T = pose((0, 0, 0), ((0.0, 0.015, -0.015)[view], 0.0, 0.0))
        depth, shoot = render(T, occluders)
        pts, box, crop = view_cloud(depth, mask_of(shoot))
        ids += window.add_view([pts], T, depth_m=depth, intrinsics=K_VOTE, masks=[(box, crop)])
    assert len(set(ids)) == 1
    return window, ids[0]


def spill(px):
    from scipy.ndimage import binary_dilation

    return lambda shoot: binary_dilation(shoot, iterations=px)


def outside_mm(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each point's distance from the shoot's plate in x / y (L2 and L1), mm."""
    dx = np.maximum(np.abs(pts[:, 0]) - 0.005, 0) * 1e3
    dy = np.maximum(np.abs(pts[:, 1]) - 0.010, 0) * 1e3
    return np.hypot(dx, dy), dx + dy


def test_mask_vote_drops_the_canopy_a_mask_took_past_the_shoot_s_edge():
    """Point by point (the whole-piece drop off): the spill goes, the shoot stays."""
    masks = {0: spill(8), 1: lambda s: s, 2: lambda s: s}  # view 0 spills 8 px
    window, tid = vote_window(masks, piece_drop_share=0)
    raw, fused = window.track(tid).points(), window.points(tid)
    px_mm = CANOPY_Z / K_VOTE.fx * 1e3  # 0.8 mm
    l2, l1 = outside_mm(raw)
    canopy = np.isclose(raw[:, 2], CANOPY_Z, atol=1e-4)
    far, near = canopy & (l2 > 4.5 * px_mm), canopy & (l1 < 2 * px_mm)  # beyond / within 3 px
    assert far.sum() > 300 and near.sum() > 100
    kept = np.isin(raw.view([("", raw.dtype)] * 3), fused.view([("", fused.dtype)] * 3)).ravel()
    assert not kept[far].any()  # the spill the other views see outside their masks
    assert kept[near].all()  # within the masks' 3 px growth: the edge's benefit of the doubt
    assert kept[~canopy].all()  # every point of the shoot
    assert window.vote_counts["dropped"] == (~kept).sum()
    off, tid_off = vote_window(masks, enabled=False)
    assert len(off.points(tid_off)) == len(off.track(tid_off).points())


def test_a_view_whose_mask_spilled_is_dropped_whole_and_the_agreement_is_the_point_vote_s():
    """By default a piece the vote takes more than 10 % of goes whole: view 0's mask
    spilled 8 px, so its points along the shoot go with its canopy; views 1 and 2 hold
    the shoot. The agreement published stays the point vote's share."""
    masks = {0: spill(8), 1: lambda s: s, 2: lambda s: s}
    window, tid = vote_window(masks)
    assert window.config.mask_vote.piece_drop_share == 0.10
    pieces = window.track(tid).pieces
    raw, (fused, agreed) = window.track(tid).points(), window.voted_points(tid)
    point, keep = window.votes(tid)
    n0 = len(pieces[0].points)
    assert 1 - point[:n0].mean() > 0.10  # the point vote took more than a tenth of view 0
    assert not keep[:n0].any() and keep[n0:].all()  # view 0 gone whole, views 1 and 2 whole
    np.testing.assert_array_equal(fused, raw[n0:])
    assert agreed == pytest.approx(point.mean()) and agreed > len(fused) / len(raw)
    l2, _ = outside_mm(fused)
    assert l2.max() < 3 * CANOPY_Z / K_VOTE.fx * 1e3  # nothing of the spill is left
    # view 0's shoot points went with it; the point vote alone keeps them
    point_only, tid_p = vote_window(masks, piece_drop_share=0)
    assert len(point_only.points(tid_p)) == len(fused) + point[:n0].sum()
    shoot0 = ~np.isclose(pieces[0].points[:, 2], CANOPY_Z, atol=1e-4)
    assert shoot0.sum() > 100 and point[:n0][shoot0].all()
    # a looser share keeps view 0 (its spill only, point by point)
    loose, tid_l = vote_window(masks, piece_drop_share=0.95)
    assert len(loose.points(tid_l)) == int(loose.votes(tid_l)[0].sum())


def test_the_window_hands_drop_pieces_its_config(monkeypatch):
    import pipeline.fuse as fuse

    seen = []
    real = fuse.drop_pieces

    def spy(keep, share, min_pieces):
        seen.append((share, min_pieces, [len(k) for k in keep]))
        return real(keep, share, min_pieces)

    monkeypatch.setattr(fuse, "drop_pieces", spy)
    masks = {0: spill(8), 1: lambda s: s, 2: lambda s: s}
    window, tid = vote_window(masks, piece_drop_share=0.2, piece_drop_min_pieces=3)
    window.votes(tid)
    assert seen == [(0.2, 3, [len(p.points) for p in window.track(tid).pieces])]


def test_drop_pieces_drops_only_the_pieces_voted_against_and_never_all():
    k = [
        np.r_[np.ones(85, bool), np.zeros(15, bool)],
        np.r_[np.ones(95, bool), np.zeros(5, bool)],
        np.ones(40, bool),
    ]
    out = drop_pieces(k, 0.10)
    assert not out[0].any()  # 15 % taken: whole
    np.testing.assert_array_equal(out[1], k[1])  # 5 %: point by point
    np.testing.assert_array_equal(out[2], k[2])
    assert drop_pieces(k, 0.15)[0].sum() == 85  # over the share, not at it
    assert drop_pieces(k, 0.0) is k  # off
    two = k[:2]
    assert drop_pieces(two, 0.10, min_pieces=3) is two  # too few pieces
    assert not drop_pieces(two, 0.10)[0].any()
    both = [k[0], np.r_[np.ones(50, bool), np.zeros(50, bool)]]
    assert drop_pieces(both, 0.10) is both  # each would go: the point vote stands
    empty = [np.zeros(0, bool), k[0]]
    out = drop_pieces(empty, 0.10)  # an empty piece is not voted against: it keeps k[0] company
    assert len(out[0]) == 0 and not out[1].any()


def test_mask_vote_keeps_what_only_one_of_two_other_views_misses():
    """A view whose mask misses the shoot's lower half votes its points out; the third
    view votes them in, and a tie keeps them. With only the two views they go."""

    def half(shoot):
        out = shoot.copy()
        out[: np.nonzero(shoot.any(axis=1))[0].mean().astype(int)] = False
        return out

    three, tid = vote_window({0: lambda s: s, 1: half, 2: lambda s: s})
    assert len(three.points(tid)) == len(three.track(tid).points())
    two, tid2 = vote_window({0: lambda s: s, 1: half}, piece_drop_share=0)
    raw, fused = two.track(tid2).points(), two.points(tid2)
    assert 0.2 * len(raw) < len(raw) - len(fused) < 0.5 * len(raw)
    assert fused[:, 1].min() > -0.010 + 0.002  # view 0's half the other mask lacks: gone
    # with two views the vote cannot tell which mask is wrong: by default the piece it
    # took more than a tenth of goes whole (view 0, the right one here), the other stays
    dropped, tid3 = vote_window({0: lambda s: s, 1: half})
    n0 = len(dropped.track(tid3).pieces[0].points)
    np.testing.assert_array_equal(dropped.points(tid3), dropped.track(tid3).points()[n0:])


def test_mask_vote_leaves_points_the_other_views_cannot_see():
    """Two plates 15 cm from the cameras hide the shoot's middle from views 1 and 2 (not
    from view 0): those views see a nearer surface outside their masks there, which says
    nothing about view 0's points behind it."""
    occluders = [(0.004, 0.011, -0.003, 0.003, 0.15), (-0.011, -0.004, -0.003, 0.003, 0.15)]
    exact = {v: (lambda s: s) for v in range(3)}
    depth0, shoot0 = render(pose(), occluders)
    depth1, shoot1 = render(pose(t=(0.015, 0, 0)), occluders)
    assert shoot0.sum() > shoot1.sum() + 50  # view 1 lost a band of the shoot, view 0 did not
    window, tid = vote_window(exact, occluders=occluders)
    assert len(window.points(tid)) == len(window.track(tid).points())


def test_the_window_keeps_its_own_copy_of_each_view_s_depth_and_wants_a_mask_per_cloud():
    window = FusionWindow(FuseConfig(views=2))
    depth, shoot = render(pose())
    pts, box, crop = view_cloud(depth, shoot)
    window.add_view([pts], np.eye(4), depth_m=depth, intrinsics=K_VOTE, masks=[(box, crop)])
    depth[:] = np.nan  # the driver reuses its buffer for the next frame
    depth1, shoot1 = render(pose(t=(0.015, 0, 0)))
    pts1, box1, crop1 = view_cloud(depth1, binary_dilation_px(shoot1, 8))
    tid = window.add_view(
        [pts1], pose(t=(0.015, 0, 0)), depth_m=depth1, intrinsics=K_VOTE, masks=[(box1, crop1)]
    )[0]
    assert len(window.points(tid)) < len(window.track(tid).points())  # view 0 still voted
    with pytest.raises(ValueError, match="2 masks for 1 clouds"):
        window.add_view([pts], np.eye(4), depth_m=depth1, intrinsics=K_VOTE, masks=[(box, crop)] * 2)


def binary_dilation_px(mask: np.ndarray, px: int) -> np.ndarray:
    return spill(px)(mask)


def test_views_that_came_without_depth_and_masks_cast_no_vote():
    rng = np.random.default_rng(9)
    window = FusionWindow(FuseConfig(views=2))
    ids = [window.add_view([blob(rng, (0, 0, 0.3))], np.eye(4))[0] for _ in range(2)]
    points, agreement = window.voted_points(ids[0])
    assert ids[0] == ids[1] and agreement is None and len(points) == 800


def test_the_vote_decides_auto_by_the_segmenter():
    """On by default, off with the colour segmenter (its masks miss the stems in every
    view, and the vote would take out the stem one view held)."""
    from pipeline.config import MaskVoteConfig, YoloSegmenterConfig

    assert MaskVoteConfig().enabled == "auto"
    assert (
        MaskVoteConfig().resolved("yolo").enabled is True and MaskVoteConfig().resolved(None).enabled is True
    )
    assert MaskVoteConfig().resolved("color").enabled is False
    assert MaskVoteConfig(enabled=True).resolved("color").enabled is True  # said so: kept
    views = FuseConfig(views=3)
    color = Pipeline(PipelineConfig(segmenter=ColorSegmenterConfig(), fuse=views)).window.config
    yolo = Pipeline(PipelineConfig(segmenter=YoloSegmenterConfig(), fuse=views)).window.config
    assert color.mask_vote.enabled is False and yolo.mask_vote.enabled is True


# --- seen through: the free space the views' depth shows -------------------------------


def test_seen_through_counts_the_views_whose_depth_lies_behind_a_point():
    window, _ = vote_window({v: (lambda s: s) for v in range(3)})
    tol = 0.003
    pts = np.array(
        [
            [0.012, 0.0, 0.31],  # beside the shoot, between the cameras and the canopy
            [0.0, 0.0, 0.31],  # under the shoot's plate: hidden in every view
            [0.0, 0.0, SHOOT_Z],  # on the shoot: seen, not seen through
            [0.012, 0.0, CANOPY_Z - 0.002],  # on the canopy within the tolerance
            [0.012, 0.0, 0.33],  # behind the canopy
            [0.5, 0.0, 0.31],  # outside every image
        ]
    )
    np.testing.assert_array_equal(window.seen_through(pts, tol), [3, 0, 0, 0, 0, 0])
    window.reset()
    np.testing.assert_array_equal(window.seen_through(pts, tol), np.zeros(6))


def test_seen_through_needs_depth_round_the_pixel_and_keeps_a_thin_stem_by_its_neighbours():
    T = pose()
    depth, _ = render(T)
    X = np.array([[0.012, 0.0, 0.31]])
    u = int(round(K_VOTE.fx * X[0, 0] / X[0, 2] + K_VOTE.cx))
    v = int(round(K_VOTE.fy * X[0, 1] / X[0, 2] + K_VOTE.cy))
    assert seen_through(X, [(depth, K_VOTE, T)], 0.003)[0] == 1
    holes = depth.copy()
    holes[v - 1 : v + 2, u - 1 : u + 2] = np.nan  # no depth round it: nothing observed
    assert seen_through(X, [(holes, K_VOTE, T)], 0.003)[0] == 0
    one = depth.copy()
    one[v + 1, u - 1] = np.nan  # one pixel of the square without depth: a hole, not free space
    assert seen_through(X, [(one, K_VOTE, T)], 0.003)[0] == 0
    assert seen_through(X, [(one, K_VOTE, T)], 0.003, radius_px=0)[0] == 1  # the pixel itself saw past
    stem = depth.copy()
    stem[:, u + 1] = X[0, 2]  # a stem one pixel beside, at the point's depth
    assert seen_through(X, [(stem, K_VOTE, T)], 0.003, radius_px=1)[0] == 0
    assert seen_through(X, [(stem, K_VOTE, T)], 0.003, radius_px=0)[0] == 1


def test_the_window_tests_against_its_own_views_only():
    window = FusionWindow(FuseConfig(views=2, max_centroid_m=0.05))
    X = np.array([[0.012, 0.0, 0.31]])
    for view, x in enumerate((0.0, 0.015, -0.015)):
        T = pose((0, 0, 0), (x, 0.0, 0.0))
        depth, shoot = render(T)
        pts, _, _ = view_cloud(depth, shoot)
        window.add_view([pts], T, depth_m=depth, intrinsics=K_VOTE)
        assert window.seen_through(X, 0.003)[0] == min(view + 1, 2)  # the last two views
    # one view alone (a view's own pose reads only its own): the newest, and an expired one
    assert window.seen_through(X, 0.003, view=2)[0] == 1 and window.seen_through(X, 0.003, view=0)[0] == 0
    window.add_view([pts], T)  # a view without its depth image counts for nothing
    assert window.seen_through(X, 0.003)[0] == 1


def test_the_piece_drop_s_config_is_checked():
    from pipeline.config import MaskVoteConfig

    masks = {0: spill(8), 1: lambda s: s, 2: lambda s: s}
    off, tid = vote_window(masks, piece_drop_share=0)  # 0 is allowed, and turns the drop off
    point, keep = off.votes(tid)
    np.testing.assert_array_equal(keep, point)
    on, tid_on = vote_window(masks)
    assert not np.array_equal(*on.votes(tid_on))  # the default drops view 0 whole here
    for bad in ({"piece_drop_share": -0.1}, {"piece_drop_share": 1.0}, {"piece_drop_min_pieces": 1}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            MaskVoteConfig(**bad)


def test_targets_whose_stem_was_not_seen_say_where_to_look_again_and_that_view_joins_them():
    """``look_again``: on the targets whose stem harvestd continued or does not trust, a
    camera pose opposite the views that saw it, looking at C; sent there (the
    simulator renders the pose), the camera's next frame fuses into the shoot's track."""
    from service.messages import validate
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd", fuse=FuseConfig(views=4))
    pipe = Pipeline(cfg)
    frames = [cam.frame_at(seq) for seq in range(3)]
    result = [pipe.process(f) for f in frames][-1]
    for t in result.targets:  # exactly the targets whose pose wants it
        wants = t.stem_seen is False or t.stem_continued_mm > 0 or bool(t.extras.get("stem_hidden"))
        assert (t.look_again is not None) == wants
        assert ("look_again" in t.to_dict(0)) == wants
    asked = [t for t in result.targets if t.look_again is not None and t.n_views == 3]
    assert asked
    msg = validate(result.to_message("robot1", "d405", 30))
    assert any("look_again" in m for m in msg["targets"])
    for i, (u, m) in enumerate(
        zip(result.targets, msg["targets"], strict=True)
    ):  # one batched quaternion call
        if u.look_again is not None:
            alone = u.to_dict(i)["look_again"]
            assert m["look_again"]["position"] == alone["position"]
            np.testing.assert_allclose(
                m["look_again"]["quaternion_xyzw"], alone["quaternion_xyzw"], atol=1e-12
            )
    T_w2 = frames[2].T_world_camera
    t = asked[0]
    T = t.look_again
    C = t.extras["stem_point"]
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-9)
    np.testing.assert_allclose(T[:3, 2], (C - T[:3, 3]) / np.linalg.norm(C - T[:3, 3]), atol=1e-9)
    # in the world: 45 deg above C, on the side of the row the arc's views are not
    eye_w = T_w2[:3, :3] @ T[:3, 3] + T_w2[:3, 3]
    C_w = T_w2[:3, :3] @ C + T_w2[:3, 3]
    rel = eye_w - C_w
    assert math.degrees(math.asin(rel[2] / np.linalg.norm(rel))) == pytest.approx(45.0, abs=1e-6)
    arc_eyes = np.array([f.T_world_camera[:3, 3] for f in frames]) - C_w
    assert np.all(arc_eyes[:, :2] @ rel[:2] < 0)
    # go there: the frame from that pose joins the shoot's track (nearest D, a fourth view)
    D_w = T_w2[:3, :3] @ t.axis_point + T_w2[:3, 3]
    frame, _ = cam.look_from(T_w2 @ T, 10)
    again = pipe.process(frame).targets
    Tf = frame.T_world_camera
    near = min(again, key=lambda u: np.linalg.norm(Tf[:3, :3] @ u.axis_point + Tf[:3, 3] - D_w))
    assert np.linalg.norm(Tf[:3, :3] @ near.axis_point + Tf[:3, 3] - D_w) < 0.005
    assert near.n_views == 4
    # null turns it off
    off = Pipeline(cfg.model_copy(update={"look_again_elevation_deg": None}))
    off_targets = off.process(frames[0]).targets
    assert off_targets and all(u.look_again is None for u in off_targets)


def test_a_target_whose_look_again_cannot_be_placed_still_goes_out(monkeypatch):
    """A pose the planner refuses (ValueError) costs that target its look_again, not
    the frame its targets."""
    import pipeline.core as core
    from sim_drivers.camera import SimCamera

    def refuse(*a, **k):
        raise ValueError("look_again_pose: target, eyes and up must be finite")

    cam = SimCamera(seed=31, realtime=False)
    frame = cam.frame_at(0)
    pipe = Pipeline(PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd"))
    wanted = [t for t in pipe.process(frame).targets if t.look_again is not None]
    assert wanted
    monkeypatch.setattr(core, "look_again_pose", refuse)
    targets = (
        Pipeline(PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd"))
        .process(frame)
        .targets
    )
    assert len(targets) >= len(wanted) and all(t.look_again is None for t in targets)


def _patch_reference(depth_m, K, box, centre, radius_m, depth_range_m, color, exclude):
    """patch_points as documented, the slow way: every pixel of the box grown by the
    radius' size at the centroid's depth, back-projected, kept within the radius."""
    H, W = depth_m.shape
    grow = int(np.ceil(radius_m * K.fx / max(float(centre[2]), 1e-3)))
    x0, y0, x1, y1 = box
    x0, y0, x1, y1 = max(x0 - grow, 0), max(y0 - grow, 0), min(x1 + grow, W), min(y1 + grow, H)
    near, far = depth_range_m
    near, far = max(near, centre[2] - radius_m - 1e-4), min(far, centre[2] + radius_m + 1e-4)
    keep = np.zeros((H, W), bool)
    with np.errstate(invalid="ignore"):
        keep[y0:y1, x0:x1] = (depth_m[y0:y1, x0:x1] >= near) & (depth_m[y0:y1, x0:x1] <= far)
    if exclude is not None:
        bx0, by0, bx1, by1 = box
        keep[by0:by1, bx0:bx1] &= ~exclude
    vs, us = np.nonzero(keep)
    z = depth_m[vs, us].astype(np.float64)
    pts = np.stack([(us - K.cx) * z / K.fx, (vs - K.cy) * z / K.fy, z], axis=1)
    inside = np.sum((pts - centre) ** 2, axis=1) <= radius_m * radius_m
    rgb = None if color is None else color[vs[inside], us[inside]].astype(np.float64) / 255.0
    return pts[inside], rgb


def test_the_local_patch_is_every_point_within_the_radius_in_image_order():
    from drivers.types import Intrinsics
    from pipeline.fuse import patch_points

    rng = np.random.default_rng(11)
    K = Intrinsics(160, 120, 120.0, 121.0, 79.5, 60.2)
    # a rough surface 0.2-0.4 m away, holes, and NaN (a flying pixel removed)
    depth = (0.3 + 0.05 * np.sin(np.arange(160) / 9.0)[None] + 0.03 * rng.standard_normal((120, 160))).astype(
        np.float32
    )
    depth[rng.random(depth.shape) < 0.05] = np.nan
    color = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    checked = 0
    for _ in range(300):
        u, v = int(rng.integers(0, 160)), int(rng.integers(0, 120))
        w, h = int(rng.integers(2, 60)), int(rng.integers(2, 60))
        box = (max(u - w, 0), max(v - h, 0), min(u + w, 160), min(v + h, 120))
        z = float(rng.uniform(0.15, 0.45))
        centre = np.array([(u - K.cx) * z / K.fx + rng.normal(0, 0.01), (v - K.cy) * z / K.fy, z])
        radius = float(rng.choice([0.005, 0.02, 0.05, 0.2]))
        exclude = rng.random((box[3] - box[1], box[2] - box[0])) < 0.5 if rng.random() < 0.5 else None
        args = (depth, K, box, centre, radius, (0.07, 0.5), color, exclude)
        got, got_rgb = patch_points(*args)
        want, want_rgb = _patch_reference(*args)
        assert np.array_equal(got, want) and np.array_equal(got_rgb, want_rgb)  # same points, same order
        checked += len(want) > 0
    assert checked > 100  # most cases keep points: the comparison is not of empty arrays
