"""Specification of sim_drivers.mock_arm.MockArm: a mock UR arm that moves its TCP
along straight lines, can be stopped from another thread, refuses what a UR
controller refuses, and records every command."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

import drivers
from drivers.errors import ConfigError, DeviceNotFound, DriverError
from drivers.types import Pose
from sim_drivers.mock_arm import DEFAULT_HOME, MockArm


def _down(x: float, y: float, z: float) -> Pose:
    return Pose.from_ur([x, y, z, math.pi, 0.0, 0.0])


def _on_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    ab = b - a
    w = float(np.dot(p - a, ab) / np.dot(ab, ab))
    return -tol <= w <= 1 + tol and np.linalg.norm(a + w * ab - p) < 1e-7


def test_the_registry_builds_it_from_config():
    arm = drivers.create("arm", {"type": "mock", "time_scale": 0}, name="arm")
    assert isinstance(arm, MockArm)
    assert arm.info()["type"] == "mock"


def test_it_starts_at_home_pointing_down():
    with MockArm() as arm:
        st = arm.read_state()
    np.testing.assert_allclose(st.tcp_pose.to_ur(), DEFAULT_HOME, atol=1e-12)
    np.testing.assert_allclose(st.tcp_pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-12)
    assert st.joints_rad.shape == (6,) and not st.moving


def test_a_move_reaches_its_pose_and_is_recorded():
    with MockArm(time_scale=0) as arm:
        target = _down(0.1, 0.5, 0.2)
        assert arm.move_linear(target, 0.25, 0.5) is True
        st = arm.read_state()
        (cmd,) = arm.commands
    np.testing.assert_allclose(st.tcp_pose.matrix, target.matrix, atol=1e-12)
    assert (cmd.kind, cmd.speed_mps, cmd.accel_mps2, cmd.outcome) == ("movel", 0.25, 0.5, "reached")
    np.testing.assert_allclose(cmd.pose.matrix, target.matrix)


def test_joints_are_a_function_of_the_pose():
    with MockArm(time_scale=0, joints=[0.1, -1.5, 1.5, -1.6, -1.5, 0.2]) as arm:
        home_joints = arm.read_state().joints_rad
        arm.move_linear(_down(0.1, 0.5, 0.2), 0.25, 0.5)
        moved = arm.read_state().joints_rad
        arm.move_linear(arm.home, 0.25, 0.5)
        back = arm.read_state().joints_rad
    np.testing.assert_allclose(home_joints, [0.1, -1.5, 1.5, -1.6, -1.5, 0.2])
    assert not np.allclose(moved, home_joints)
    np.testing.assert_allclose(back, home_joints, atol=1e-12)


def test_the_tcp_moves_along_the_straight_line_while_moving():
    with MockArm(time_scale=1.0) as arm:
        a = arm.read_state().tcp_pose.position
        target = _down(0.0, 0.45, 0.30)
        seen: list[tuple[np.ndarray, bool]] = []
        mover = threading.Thread(target=arm.move_linear, args=(target, 0.2, 1.0))
        mover.start()
        while mover.is_alive():
            st = arm.read_state()
            seen.append((st.tcp_pose.position, st.moving))
            time.sleep(0.01)
        mover.join()
    assert any(moving for _, moving in seen)
    assert all(_on_segment(p, a, target.position) for p, _ in seen)
    # strictly between the ends at some point: it interpolates, it does not jump
    assert any(0.0 < np.linalg.norm(p - a) < 0.05 - 1e-6 for p, _ in seen)


def test_a_move_takes_at_least_its_trapezoidal_profile_time():
    # 2 cm at 0.1 m/s and 1 m/s^2: 0.1 s ramps + 0.1 s cruise + 0.1 s ramp = 0.3 s,
    # halved by time_scale. Only the lower bound is a behaviour; the rest is load.
    with MockArm(time_scale=0.5) as arm:
        t0 = time.monotonic()
        arm.move_linear(_down(0.0, 0.45, 0.33), 0.1, 1.0)
        assert time.monotonic() - t0 >= 0.15


def test_stop_from_another_thread_ends_the_move_on_its_line():
    with MockArm(time_scale=1.0) as arm:
        a = arm.read_state().tcp_pose.position
        target = _down(0.0, 0.45, 0.05)  # 30 cm at 0.1 m/s: 3 s unless stopped
        result: list[bool] = []
        mover = threading.Thread(target=lambda: result.append(arm.move_linear(target, 0.1, 1.0)))
        mover.start()
        deadline = time.monotonic() + 2.0
        while not arm.read_state().moving and time.monotonic() < deadline:
            time.sleep(0.005)
        arm.stop(decel_mps2=2.0)
        mover.join(timeout=2.0)
        assert not mover.is_alive()
        st = arm.read_state()
        kinds = [(c.kind, c.outcome) for c in arm.commands]
    assert result == [False]
    assert not st.moving
    assert _on_segment(st.tcp_pose.position, a, target.position)
    assert st.tcp_pose.position[2] > 0.06  # stopped well short of the target
    assert kinds == [("movel", "stopped"), ("stop", "issued")]


def test_a_stop_while_idle_does_not_cancel_the_next_move():
    with MockArm(time_scale=0) as arm:
        arm.stop()
        assert arm.move_linear(_down(0.0, 0.45, 0.30), 0.25, 0.5) is True
        assert [(c.kind, c.outcome) for c in arm.commands] == [("stop", "idle"), ("movel", "reached")]


def test_non_finite_or_non_rigid_poses_are_refused_without_moving():
    with MockArm(time_scale=0) as arm:
        bad = _down(0.0, 0.45, 0.30)
        bad.position[0] = math.nan  # Pose's arrays stay writable; the arm checks again
        with pytest.raises(DriverError, match="not finite"):
            arm.move_linear(bad, 0.25, 0.5)
        skewed = Pose(np.array([0.0, 0.45, 0.3]), np.diag([1.0, 1.0, 2.0]))
        with pytest.raises(DriverError, match="not a rotation"):
            arm.move_linear(skewed, 0.25, 0.5)
        with pytest.raises(DriverError):
            arm.move_linear(_down(0.0, 0.45, 0.30), -1.0, 0.5)
        np.testing.assert_allclose(arm.read_state().tcp_pose.to_ur(), DEFAULT_HOME, atol=1e-12)
        assert arm.commands == []


def test_a_closed_arm_refuses_to_move_and_fail_open_is_not_found():
    arm = MockArm(time_scale=0)
    with pytest.raises(DriverError, match="not open"):
        arm.move_linear(_down(0.0, 0.45, 0.30), 0.25, 0.5)
    with pytest.raises(DeviceNotFound):
        MockArm(fail_open=True).open()


@pytest.mark.parametrize(
    "kwargs",
    [{"home": [0, 0, 0]}, {"home": [0, 0, math.nan, 0, 0, 0]}, {"joints": [0] * 5}, {"time_scale": -1}],
)
def test_bad_parameters_are_config_errors(kwargs):
    with pytest.raises(ConfigError):
        MockArm(**kwargs)
