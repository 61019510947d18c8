"""The simulated camera on the mock arm (``camera.path`` type ``arm``, eye-in-hand): it
renders from where the arm is, remembers each frame's pose, and says so when it is on
no arm."""

from __future__ import annotations

import time

import numpy as np
import pytest

from drivers.errors import ConfigError
from drivers.types import Pose
from sim_drivers.camera import SimCamera
from sim_drivers.mock_arm import MockArm
from sim_drivers.paths import ArmPath, path_from_config

SEED = 31


def _flat(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T).reshape(16)]


def _home_view(arm: MockArm) -> np.ndarray:
    """The hand-eye transform that gives the static camera's view at the arm's home."""
    static = SimCamera(seed=SEED, realtime=False)
    return np.linalg.inv(arm.home.matrix) @ static.path(0)


def _on_arm(arm: MockArm, **path) -> SimCamera:
    cam = SimCamera(
        seed=SEED,
        realtime=False,
        path={"type": "arm", "T_tool_camera": _flat(_home_view(arm)), **path},
    )
    cam.mount(lambda: arm.pose_now().matrix)
    return cam


@pytest.mark.parametrize(
    "path, field, words",
    [
        ({"type": "arm"}, "camera.path.T_tool_camera", "required"),
        ({"type": "arm", "T_tool_camera": [1.0] * 16}, "camera.path.T_tool_camera", "rigid"),
        ({"type": "arm", "T_tool_camera": [1.0, 2.0]}, "camera.path.T_tool_camera", "16 numbers"),
        (
            {"type": "arm", "T_tool_camera": _flat(np.eye(4)), "T_world_base": _flat(2 * np.eye(4))},
            "camera.path.T_world_base",
            "rigid",
        ),
        (
            {"type": "arm", "T_tool_camera": _flat(np.eye(4)), "target": [0, 0, 0]},
            "camera.path.target",
            "no target",
        ),
        ({"type": "arm", "T_tool_camera": _flat(np.eye(4)), "radius_m": 0.3}, "camera.path.radius_m", ""),
    ],
)
def test_an_arm_path_config_is_checked_field_by_field(path, field, words):
    with pytest.raises(ConfigError) as e:
        path_from_config(path, "camera.path", seed=0, fps=15.0, height_m=0.3, tilt_deg=20.0)
    assert e.value.field == field and words in str(e.value)


def test_a_camera_on_no_arm_will_not_open_and_only_an_arm_path_is_mounted():
    cam = SimCamera(seed=SEED, realtime=False, path={"type": "arm", "T_tool_camera": _flat(np.eye(4))})
    with pytest.raises(ConfigError) as e:
        cam.open()
    assert e.value.field == "camera.path.type" and "not mounted" in str(e.value)
    with pytest.raises(RuntimeError, match="not mounted"):
        cam.frame_at(0)
    with pytest.raises(ConfigError) as e:
        SimCamera(seed=SEED, realtime=False).mount(lambda: np.eye(4))
    assert e.value.field == "camera.path.type" and "static" in str(e.value)
    with pytest.raises(TypeError):
        cam.mount("not callable")


def test_at_home_the_camera_on_the_arm_sees_what_the_static_camera_sees():
    arm = MockArm(time_scale=0.0)
    cam = _on_arm(arm)
    static = SimCamera(seed=SEED, realtime=False)
    cam.open()
    frame = cam.read(2.0)
    ref = static.frame_at(frame.seq)
    assert cam.info()["path"] == "arm"
    np.testing.assert_allclose(frame.T_world_camera, ref.T_world_camera, atol=1e-12)
    same = frame.depth == ref.depth
    assert same.mean() > 0.999, same.mean()  # the same view, the same sensor noise
    cam.close()


def test_the_camera_goes_where_the_arm_goes_and_each_frame_keeps_its_own_pose():
    arm = MockArm(time_scale=0.0)  # instant moves
    arm.open()
    cam = _on_arm(arm, pose_noise_m=0.002, pose_noise_deg=0.5)
    cam.open()
    before = time.time_ns()
    f0 = cam.read(2.0)
    after = time.time_ns()
    T0 = cam.ground_truth(f0.seq).T_world_camera
    # the frame is stamped when its pose was taken, before it was rendered
    assert before <= f0.host_stamp_ns <= after

    home = arm.home
    assert arm.move_linear(Pose(home.position + np.array([0.05, -0.02, 0.03]), home.rotation), 0.25, 0.5)
    f1 = cam.read(2.0)
    t1 = cam.ground_truth(f1.seq)
    np.testing.assert_allclose(t1.T_world_camera[:3, 3] - T0[:3, 3], [0.05, -0.02, 0.03], atol=1e-12)
    np.testing.assert_allclose(t1.T_world_camera[:3, :3], T0[:3, :3], atol=1e-12)
    # the frame carries the reported pose: the true one with the path's pose noise
    assert 0 < np.linalg.norm(f1.T_world_camera[:3, 3] - t1.T_world_camera[:3, 3]) < 0.02
    np.testing.assert_array_equal(f1.T_world_camera, t1.T_world_camera_reported)
    assert not np.array_equal(f1.depth, f0.depth)

    # an earlier frame is that frame again, not a render from where the arm is now
    np.testing.assert_array_equal(cam.ground_truth(f0.seq).T_world_camera, T0)
    np.testing.assert_array_equal(cam.frame_at(f0.seq).depth, f0.depth)
    cam.close()
    arm.close()


def test_the_base_may_stand_anywhere_in_the_scene():
    arm = MockArm(time_scale=0.0)
    shift = np.eye(4)
    shift[:3, 3] = (0.0, -0.10, 0.0)
    path = path_from_config(
        {"type": "arm", "T_tool_camera": _flat(np.eye(4)), "T_world_base": _flat(shift)},
        "camera.path",
        seed=0,
        fps=15.0,
        height_m=0.3,
        tilt_deg=20.0,
    )
    assert isinstance(path, ArmPath) and not path.mounted
    path.mount(lambda: arm.pose_now().matrix)
    assert path.mounted
    np.testing.assert_allclose(path(0), shift @ arm.home.matrix, atol=1e-15)
