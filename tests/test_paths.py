"""Camera paths: static, arc and sweep views, the pose an arm reports beside the true
one, their config, and the per-pose render cache they make pay off.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import drivers
from sim_drivers import camera as camera_module
from sim_drivers.camera import SimCamera
from sim_drivers.paths import ArcPath, StaticView, SweepPath, path_from_config

SMALL_SCENE = {"n_shoots": 4, "n_old_leaves": 60, "n_branches": 5}
TARGET = (0.0, 0.45, 0.0)


def small_camera(**kw) -> SimCamera:
    args = {"realtime": False, "width": 424, "height": 240, "scene": SMALL_SCENE, **kw}
    return SimCamera(**args)


def optical_axis(T: np.ndarray) -> np.ndarray:
    return T[:3, 2]


def looks_at(T: np.ndarray, target) -> bool:
    to_target = np.asarray(target) - T[:3, 3]
    return bool(np.allclose(optical_axis(T), to_target / np.linalg.norm(to_target), atol=1e-9))


def is_rigid(T: np.ndarray) -> bool:
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(R), 1.0))


def test_static_view_still_lives_in_camera_py_and_is_the_paths_one():
    assert camera_module.StaticView is StaticView
    T = StaticView(TARGET, 0.3, 20.0)(0)
    assert looks_at(T, TARGET) and T[2, 3] == pytest.approx(0.3)
    assert T[0, 0] == pytest.approx(1.0)  # image x along world +x


def test_arc_views_come_in_order_on_the_arc_and_repeat():
    arc = ArcPath(TARGET, radius_m=0.35, n_views=5, span_deg=80.0, elevation_deg=60.0)
    poses = [arc(k) for k in range(10)]
    azimuths = []
    for T in poses[:5]:
        assert is_rigid(T) and looks_at(T, TARGET)
        offset = T[:3, 3] - TARGET
        assert np.linalg.norm(offset) == pytest.approx(0.35)
        assert math.degrees(math.asin(offset[2] / 0.35)) == pytest.approx(60.0)
        azimuths.append(math.degrees(math.atan2(offset[1], offset[0])))
    assert np.allclose(np.diff(azimuths), 20.0)  # evenly spread, in order
    assert azimuths[0] == pytest.approx(-130.0) and azimuths[-1] == pytest.approx(-50.0)
    for k in range(5):  # the same view again, bit for bit (the render caches key on it)
        assert poses[k + 5].tobytes() == poses[k].tobytes()
    assert len({T.tobytes() for T in poses}) == 5


def test_arc_pingpong_and_frames_per_view():
    arc = ArcPath(TARGET, 0.3, n_views=4, pingpong=True, frames_per_view=2)
    assert [arc.view_index(k) for k in range(14)] == [0, 0, 1, 1, 2, 2, 3, 3, 2, 2, 1, 1, 0, 0]


def test_the_default_arc_is_centred_on_the_static_view():
    kw = {"seed": 0, "fps": 15.0, "height_m": 0.3, "tilt_deg": 20.0}
    static = path_from_config(None, "camera.path", **kw).with_target(TARGET)
    arc = path_from_config({"type": "arc", "n_views": 5}, "camera.path", **kw).with_target(TARGET)
    assert np.allclose(arc(2), static(0), atol=1e-12)


def test_sweep_moves_along_the_row_at_its_speed_and_comes_back():
    sweep = SweepPath(TARGET, height_m=0.3, tilt_deg=20.0, length_m=0.2, speed_mps=0.1, fps=10.0)
    poses = [sweep(k) for k in range(41)]
    x = np.array([T[0, 3] for T in poses])
    assert np.allclose([T[1:3, 3] for T in poses], poses[0][1:3, 3])  # constant height and offset
    assert all(np.array_equal(T[:3, :3], poses[0][:3, :3]) for T in poses)  # constant orientation
    assert np.allclose(np.abs(np.diff(x)), 0.01)  # 0.1 m/s at 10 fps
    assert x.min() == pytest.approx(-0.1) and x.max() == pytest.approx(0.1)
    assert x[20] == pytest.approx(0.1) and x[40] == pytest.approx(-0.1)  # there and back in 4 s
    assert np.allclose(poses[0], StaticView((-0.1, 0.45, 0.0), 0.3, 20.0)(0))


def test_reported_pose_is_noisy_while_the_frame_is_rendered_from_the_true_pose():
    noisy = small_camera(path={"type": "arc", "n_views": 3, "pose_noise_m": 0.004, "pose_noise_deg": 0.6})
    exact = small_camera(path={"type": "arc", "n_views": 3})
    for seq in range(3):
        f, g = noisy.frame_at(seq), exact.frame_at(seq)
        assert f.color.tobytes() == g.color.tobytes() and f.depth.tobytes() == g.depth.tobytes()
        truth = noisy.ground_truth(seq)
        assert np.array_equal(truth.T_world_camera, noisy.path(seq))
        assert np.array_equal(truth.T_world_camera, g.T_world_camera)  # the true pose
        assert np.array_equal(truth.T_world_camera_reported, f.T_world_camera)  # what the frame says
        assert not np.allclose(f.T_world_camera, g.T_world_camera)
        assert is_rigid(f.T_world_camera)
    assert exact.ground_truth(0).T_world_camera_reported.tobytes() == exact.path(0).tobytes()


def test_a_frame_from_a_pose_the_path_does_not_hold_is_rendered_there():
    """look_from: where an arm was sent to look again. From a path pose and seq it is
    that frame; elsewhere a fresh render, its truth at the commanded pose, the frame
    carrying it with the path's pose noise."""
    exact = small_camera(path={"type": "arc", "n_views": 3})
    f, truth = exact.look_from(exact.path(1), 1)
    g = exact.frame_at(1)
    assert f.color.tobytes() == g.color.tobytes() and f.depth.tobytes() == g.depth.tobytes()
    assert np.array_equal(truth.instance_ids, exact.ground_truth(1).instance_ids)
    assert np.array_equal(f.T_world_camera, exact.path(1)) and f.seq == 1
    noisy = small_camera(path={"type": "arc", "n_views": 3, "pose_noise_m": 0.004, "pose_noise_deg": 0.6})
    T = look_at_from_side(noisy)
    f, truth = noisy.look_from(T, 7)
    assert np.array_equal(truth.T_world_camera, T)
    assert np.array_equal(truth.T_world_camera_reported, f.T_world_camera)
    assert not np.allclose(f.T_world_camera, T) and is_rigid(f.T_world_camera)
    assert np.isfinite(f.depth_m()).mean() > 0.5 and truth.labelled()  # it sees the row and shoots
    assert f.color.tobytes() not in {noisy.frame_at(s).color.tobytes() for s in range(3)}
    for bad in (np.full((4, 4), np.nan), np.diag([1.0, 1.0, 2.0, 1.0]), np.diag([1.0, 1.0, -1.0, 1.0])):
        with pytest.raises(ValueError, match="rigid"):
            noisy.look_from(bad, 8)


def look_at_from_side(cam: SimCamera) -> np.ndarray:
    """A view of the scene's look-at point from its +y side, 45 deg up, 0.3 m off."""
    target = cam.scene.look_at
    eye = target + 0.3 * np.array([0.0, math.cos(math.pi / 4), math.sin(math.pi / 4)])
    return camera_module.look_at(eye, target, right=(-1.0, 0.0, 0.0))


def test_pose_noise_has_the_configured_size_and_is_fresh_every_frame():
    arc = ArcPath(TARGET, 0.3, n_views=2, pose_noise_m=0.002, pose_noise_deg=0.5, seed=4)
    d_pos, d_rot = [], []
    for seq in range(400):
        T, R = arc(seq), arc.reported(seq)
        d_pos.append(R[:3, 3] - T[:3, 3])
        d_rot.append(Rotation.from_matrix(T[:3, :3].T @ R[:3, :3]).as_rotvec())
    assert np.std(d_pos, axis=0) == pytest.approx([0.002] * 3, rel=0.15)
    assert np.degrees(np.std(d_rot, axis=0)) == pytest.approx([0.5] * 3, rel=0.15)
    # a pure function of seq: a fresh path of the same seed, asked first, gives what this
    # one gives after 400 other frames
    fresh = ArcPath(TARGET, 0.3, n_views=2, pose_noise_m=0.002, pose_noise_deg=0.5, seed=4)
    assert fresh.reported(7).tobytes() == arc.reported(7).tobytes()
    other = ArcPath(TARGET, 0.3, n_views=2, pose_noise_m=0.002, pose_noise_deg=0.5, seed=5)
    assert other.reported(7).tobytes() != arc.reported(7).tobytes()  # and of the seed
    assert arc.reported(0).tobytes() != arc.reported(2).tobytes()  # same view, new error


def test_each_distinct_pose_is_rendered_once(monkeypatch):
    cam = small_camera(path={"type": "arc", "n_views": 3}, cache_frames=1)
    calls = []
    render = cam.renderer.render
    monkeypatch.setattr(cam.renderer, "render", lambda K, T: calls.append(T.tobytes()) or render(K, T))
    frames = [cam.frame_at(seq) for seq in range(9)]
    assert len(calls) == 3 and len(set(calls)) == 3
    assert frames[0].color.tobytes() != frames[3].color.tobytes()  # fresh sensor noise on a revisit
    assert np.array_equal(frames[0].T_world_camera, frames[3].T_world_camera)


def test_only_paths_that_come_back_to_a_pose_are_worth_a_render_per_pose():
    assert ArcPath(TARGET, 0.3).revisits and StaticView(TARGET, 0.3).revisits
    assert not StaticView(TARGET, 0.3, jitter_m=0.001).revisits
    assert not SweepPath(TARGET, 0.3).revisits and SweepPath(TARGET, 0.3, speed_mps=0.0).revisits


def test_a_sweep_frame_is_rendered_from_its_own_pose_and_its_info_says_so():
    cam = small_camera(path={"type": "sweep", "speed_mps": 0.05}, fps=10.0)
    t0, t1 = cam.ground_truth(0), cam.ground_truth(10)
    assert t1.T_world_camera[0, 3] - t0.T_world_camera[0, 3] == pytest.approx(0.05)
    assert not np.array_equal(t0.instance_ids, t1.instance_ids)  # the view moved over the row
    assert cam.info()["path"] == "sweep"


@pytest.mark.parametrize(
    ("path", "field"),
    [
        ("arc", "camera.path"),
        ({"type": "spiral"}, "camera.path.type"),
        ({"type": "arc", "radius_m": 0}, "camera.path.radius_m"),
        ({"type": "arc", "n_views": 0}, "camera.path.n_views"),
        ({"type": "arc", "pingpong": "yes"}, "camera.path.pingpong"),
        ({"type": "arc", "speed_mps": 0.1}, "camera.path.speed_mps"),  # a sweep key
        ({"type": "sweep", "speed_mps": -1}, "camera.path.speed_mps"),
        ({"type": "static", "pose_noise_deg": 45}, "camera.path.pose_noise_deg"),
        ({"pose_noise_m": "1mm"}, "camera.path.pose_noise_m"),
        ({"target": [0, 0]}, "camera.path.target"),
        ({"target": [0, "a", 0]}, "camera.path.target[1]"),
    ],
)
def test_a_bad_path_raises_config_error_naming_the_field(path, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("camera", {"type": "sim", "path": path})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")
