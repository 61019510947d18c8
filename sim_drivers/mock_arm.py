"""A mock Universal Robots arm: the ``Arm`` interface with no robot behind it.

It behaves the way a UR controller running ``movel`` does, as far as the arm client
can tell: a linear move of the tool centre point at the given tool speed and
acceleration with a trapezoidal speed profile, blocking until the pose is reached;
``stop()`` from another thread decelerates along the path and makes the move return
False; a non-finite or non-rigid target pose is refused with ``DriverError`` before
anything moves. Poses are UR's ``[x, y, z, rx, ry, rz]`` (metres, rotation vector)
in config and ``T_base_tool`` :class:`~drivers.types.Pose` in the API. Every command
is recorded in :attr:`MockArm.commands` so tests can check what the arm was asked to
do. The joint angles are not kinematics, only a fixed linear function of the pose:
the same pose always reports the same joints, and they change while the arm moves.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from drivers.errors import ConfigError, DeviceNotFound, DriverError
from drivers.interfaces import Arm, ArmState
from drivers.types import Pose

#: tool pointing straight down (tool z = -base z) above the middle of the default
#: workspace; UR convention [x, y, z, rx, ry, rz]
DEFAULT_HOME = (0.0, 0.45, 0.35, math.pi, 0.0, 0.0)
#: a UR5e-like "tool down" joint configuration, radians
DEFAULT_JOINTS = (0.0, -math.pi / 2, math.pi / 2, -math.pi / 2, -math.pi / 2, 0.0)
#: a rotation counts as the path length of a point this far from the TCP, so a pure
#: reorientation takes time as it does on a real arm instead of being instant
ROTATION_RADIUS_M = 0.1

# Fixed, well-conditioned map from the pose change since home (dx, dy, dz, drx, dry,
# drz) to the joint change; any invertible matrix keeps "same pose, same joints".
JOINT_MAP = np.array(
    [
        [-2.0, 1.0, 0.0, 0.0, 0.0, 0.2],
        [0.0, -1.5, 2.0, 0.1, 0.0, 0.0],
        [0.0, 2.5, -1.0, 0.0, 0.1, 0.0],
        [0.0, -1.0, -1.0, 1.0, 0.0, 0.0],
        [1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
    ]
)


@dataclass(frozen=True)
class ArmCommand:
    """One command the mock arm received.

    ``kind`` is ``"movel"`` or ``"stop"``; ``pose`` the commanded ``T_base_tool`` (None
    for a stop); ``speed_mps`` the tool speed (None for a stop); ``accel_mps2`` the
    acceleration (the deceleration for a stop); ``host_stamp_ns`` when it arrived.
    ``outcome``: a movel is ``"running"``, then ``"reached"`` or ``"stopped"``; a stop
    is ``"issued"`` when it found a motion to stop and ``"idle"`` when it did not.
    """

    kind: str
    pose: Pose | None
    speed_mps: float | None
    accel_mps2: float
    host_stamp_ns: int
    outcome: str


class Trapezoid:
    """Path length ``s(t)`` of a rest-to-rest move of ``length`` m at speed ``v`` and
    acceleration ``a`` (a triangle when the move is too short to reach ``v``)."""

    def __init__(self, length: float, v: float, a: float) -> None:
        self.length, self.a = length, a
        self.v_peak = min(v, math.sqrt(length * a))
        self.t_acc = self.v_peak / a
        self.t_flat = (length - self.v_peak * self.t_acc) / self.v_peak if self.v_peak > 0 else 0.0
        self.duration = 2.0 * self.t_acc + self.t_flat

    def at(self, t: float) -> tuple[float, float]:
        """``(s, ds/dt)`` at time ``t`` s after the start."""
        if t <= 0:
            return 0.0, 0.0
        if t < self.t_acc:
            return 0.5 * self.a * t * t, self.a * t
        if t < self.t_acc + self.t_flat:
            return 0.5 * self.v_peak * self.t_acc + self.v_peak * (t - self.t_acc), self.v_peak
        if t < self.duration:
            r = self.duration - t
            return self.length - 0.5 * self.a * r * r, self.a * r
        return self.length, 0.0


class MockArm(Arm):
    """A simulated UR arm (model ``type: mock``).

    Args:
        name: device name (used in error messages).
        home: start pose, UR ``[x, y, z, rx, ry, rz]`` in ``base`` (metres, radians).
        time_scale: a move takes its trapezoidal-profile time multiplied by this;
            0 makes every move instant (and so not stoppable).
        joints: the 6 joint angles (radians) reported at ``home``.
        fail_open: ``open()`` raises ``DeviceNotFound`` (to test the caller's handling).
        step_s: interpolation step of a move, seconds of wall time.
    """

    type_name = "mock"

    def __init__(
        self,
        name: str = "arm",
        home: Any = DEFAULT_HOME,
        time_scale: float = 1.0,
        joints: Any = DEFAULT_JOINTS,
        fail_open: bool = False,
        step_s: float = 0.004,
    ) -> None:
        super().__init__(name)
        self._home = Pose.from_ur(Pose.ur_from_config(home, f"{name}.home"))
        j = np.asarray(joints, dtype=np.float64).reshape(-1)
        if j.size != 6 or not np.all(np.isfinite(j)):
            raise ConfigError(f"{name}.joints", f"expected 6 finite angles (rad), got {joints!r}")
        if not (math.isfinite(time_scale) and time_scale >= 0):
            raise ConfigError(f"{name}.time_scale", f"must be >= 0, got {time_scale!r}")
        if not (math.isfinite(step_s) and step_s > 0):
            raise ConfigError(f"{name}.step_s", f"must be > 0, got {step_s!r}")
        self._home_joints = j
        self.time_scale = float(time_scale)
        self.fail_open = bool(fail_open)
        self.step_s = float(step_s)
        self._lock = threading.Lock()
        self._stop_event = threading.Event()
        self._stop_decel: float | None = None
        self._pose = self._home
        self._moving = False
        self._commands: list[ArmCommand] = []

    # -- what tests inspect -------------------------------------------------------

    @property
    def commands(self) -> list[ArmCommand]:
        """A snapshot of every command received so far, oldest first."""
        with self._lock:
            return list(self._commands)

    @property
    def home(self) -> Pose:
        return self._home

    def pose_now(self) -> Pose:
        """Where the tool truly is this instant, open or not (a simulated camera on the
        arm renders from it: ``sim_drivers.paths.ArmPath``); the same matrices while
        the arm stands still."""
        with self._lock:
            return self._pose

    # -- Device / Arm hooks -------------------------------------------------------

    def _do_open(self) -> None:
        if self.fail_open:
            raise DeviceNotFound(f"{self.name}: mock arm set up to fail (fail_open: true)")

    def _do_close(self) -> None:
        # A UR controller stops the arm when its client goes away; so does the mock.
        self._request_stop(2.0)

    def _info(self) -> dict[str, Any]:
        return {
            "model": "mock UR",
            "serial": f"mock-{self.name}",
            "home": self._home.to_ur(),
            "time_scale": self.time_scale,
        }

    def _joints(self, pose: Pose) -> np.ndarray:
        drot = Rotation.from_matrix(self._home.rotation.T @ pose.rotation).as_rotvec()
        delta = np.concatenate([pose.position - self._home.position, drot])
        return self._home_joints + JOINT_MAP @ delta

    def _read_state(self, timeout_s: float) -> ArmState:
        with self._lock:
            pose, moving = self._pose, self._moving
        return ArmState(
            tcp_pose=Pose(pose.position.copy(), pose.rotation.copy()),
            joints_rad=self._joints(pose),
            stamp_ns=time.monotonic_ns(),  # the controller's own clock
            host_stamp_ns=time.time_ns(),
            moving=moving,
        )

    def _stop(self, decel_mps2: float) -> None:
        found = self._request_stop(decel_mps2)
        with self._lock:
            self._commands.append(
                ArmCommand(
                    "stop",
                    None,
                    None,
                    float(decel_mps2),
                    time.time_ns(),
                    "issued" if found else "idle",
                )
            )

    def _request_stop(self, decel_mps2: float) -> bool:
        """Ask a running move to brake; False when nothing was moving (a stop on an
        idle UR does nothing and does not affect the next move)."""
        decel = float(decel_mps2) if decel_mps2 > 0 else math.inf
        with self._lock:
            if not self._moving:
                return False
            self._stop_decel = decel
            self._stop_event.set()
            return True

    def _move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> bool:
        target = pose  # Arm.move_linear checked it and made it a copy of its own
        with self._lock:
            if self._moving:
                raise DriverError(f"{self.name}: movel refused: another motion is running")
            self._moving = True
            self._stop_event.clear()
            self._stop_decel = None
            start = self._pose
            index = len(self._commands)
            self._commands.append(
                ArmCommand("movel", target, float(speed_mps), float(accel_mps2), time.time_ns(), "running")
            )
        reached = False
        try:
            reached = self._run_motion(start, target, speed_mps, accel_mps2)
        finally:
            with self._lock:
                self._moving = False
                self._commands[index] = replace(
                    self._commands[index], outcome="reached" if reached else "stopped"
                )
        return reached

    def _run_motion(self, start: Pose, target: Pose, v: float, a: float) -> bool:
        """Interpolate the TCP from ``start`` to ``target``; True when it got there."""
        dp = target.position - start.position
        angle = float(np.linalg.norm(Rotation.from_matrix(start.rotation.T @ target.rotation).as_rotvec()))
        length = max(float(np.linalg.norm(dp)), angle * ROTATION_RADIUS_M)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start.rotation, target.rotation])))

        def place(s: float) -> None:
            w = 1.0 if length == 0 else min(max(s / length, 0.0), 1.0)
            p = Pose(start.position + w * dp, slerp([w]).as_matrix()[0])
            with self._lock:
                self._pose = p

        if length == 0 or self.time_scale == 0:
            place(length)
            return True
        profile = Trapezoid(length, v, a)
        t0 = time.monotonic()
        braking: tuple[float, float, float, float] | None = None  # t, s, v, decel at stop
        while True:
            t = (time.monotonic() - t0) / self.time_scale
            if braking is None and self._stop_event.is_set():
                with self._lock:
                    decel = self._stop_decel or math.inf
                s_now, v_now = profile.at(t)
                braking = (t, s_now, v_now, decel)
            if braking is None:
                s, _ = profile.at(t)
                done = t >= profile.duration
            else:
                tb, sb, vb, d = braking
                t_brake = 0.0 if math.isinf(d) else vb / d
                tau = min(t - tb, t_brake)
                s = min(sb + vb * tau - 0.5 * (0.0 if math.isinf(d) else d) * tau * tau, length)
                done = t - tb >= t_brake or s >= length
            place(s)
            if done:
                # Braking that happens to end on the target still counts as stopped,
                # as on a UR: the program was interrupted.
                return braking is None
            if braking is None:
                self._stop_event.wait(self.step_s)  # wakes at once when stop() arrives
            else:
                time.sleep(self.step_s)  # the event stays set while braking
