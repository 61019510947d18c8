"""Multi-view fusion: frames, association across views, the window, patch registration,
and the pipeline fusing a simulated arc of views."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.config import ColorSegmenterConfig, FuseConfig, IcpConfig, PipelineConfig
from pipeline.core import Pipeline
from pipeline.fuse import FusionWindow, refine_patch, to_camera, to_world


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
    assert np.linalg.norm(error[:3, 3]) > 0.003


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


def test_pipeline_fuses_an_arc_of_simulated_views():
    from sim_drivers.camera import SimCamera

    cam = SimCamera(seed=31, realtime=False, path={"type": "arc", "n_views": 3, "span_deg": 80.0})
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), estimator="harvestd", fuse=FuseConfig(views=3))
    pipe = Pipeline(cfg)
    results = [pipe.process(cam.frame_at(seq)) for seq in range(3)]
    assert all(t.n_views == 1 for t in results[0].targets)
    last = results[2].targets
    assert len(last) >= 5
    assert np.mean([t.n_views == 3 for t in last]) >= 0.5
    assert "fuse" in results[2].timings_ms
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
        assert len(log) >= 3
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
