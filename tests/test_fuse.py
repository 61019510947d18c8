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


def test_window_registration_pulls_a_misplaced_view_onto_its_track():
    rng = np.random.default_rng(7)
    canopy = bumpy_surface(rng)
    shoot = blob(rng, (0.0, 0.0, 0.315), n=300, radius=0.004)
    icp = IcpConfig(enabled=True)
    window = FusionWindow(FuseConfig(views=2, icp=icp))
    window.add_view([shoot], np.eye(4), patches_camera=[np.vstack([canopy, shoot])])
    error = pose((0.5, 0.7, -0.4), (0.002, 0.003, -0.001))  # the reported pose is off by this
    T_inv = np.linalg.inv(error)
    second_shoot = blob(rng, (0.0, 0.0, 0.315), n=300, radius=0.004)
    patch = np.vstack([bumpy_surface(rng), second_shoot])
    tid = window.add_view([to_world(second_shoot, T_inv)], error, patches_camera=[to_world(patch, T_inv)])[0]
    assert window.icp_log[-1]["accepted"]
    fused = window.track(tid).pieces[-1].points
    assert np.linalg.norm(fused.mean(axis=0) - second_shoot.mean(axis=0)) < 0.001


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


@pytest.mark.parametrize("method", ["point_to_plane", "colored"])
def test_pipeline_registers_patches_when_the_reported_poses_are_noisy(method):
    from sim_drivers.camera import SimCamera

    path = {"type": "arc", "n_views": 2, "span_deg": 40.0, "pose_noise_m": 0.002, "pose_noise_deg": 0.5}
    cam = SimCamera(seed=32, realtime=False, path=path)
    icp = IcpConfig(enabled=True, method=method)
    cfg = PipelineConfig(segmenter=ColorSegmenterConfig(), fuse=FuseConfig(views=2, icp=icp))
    pipe = Pipeline(cfg)
    results = [pipe.process(cam.frame_at(seq)) for seq in range(2)]
    log = pipe.window.icp_log
    accepted = [e for e in log if e["accepted"]]
    assert len(log) >= 3 and accepted and any(t.n_views == 2 for t in results[1].targets)
    assert all(
        e["moved_m"] <= icp.max_correction_m and e["angle_deg"] <= icp.max_correction_deg for e in accepted
    )
    if method == "point_to_plane":  # coloured ICP turns many of these patches 5-10 deg: refused
        assert len(accepted) >= 0.8 * len(log)
