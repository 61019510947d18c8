"""The device interfaces: ``RGBDCamera``, ``Lidar2D`` and ``Arm``.

Each is a context manager with ``open()``, ``read(timeout_s)`` (or the arm's
commands), ``close()`` and ``info()``. Subclasses implement the underscored hooks;
the public methods here keep the open/closed bookkeeping in one place so that a
read on a closed device raises the same clear :class:`DriverError` everywhere.

A model is constructed from its config section (a ``dict`` without ``type``) and
must not touch hardware before ``open()``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import DriverError
from drivers.types import LaserScan, Pose, RGBDFrame


class Device(abc.ABC):
    """Open/closed bookkeeping shared by every device model."""

    #: the registry type name of the model (``"sim"``, ``"realsense"``, ...)
    type_name: str = "?"

    def __init__(self, name: str = "device") -> None:
        self.name = name
        self._open = False

    @property
    def is_open(self) -> bool:
        return self._open

    def open(self) -> None:
        """Connect to the device. Raises ``DeviceNotFound`` if it is not there."""
        if not self._open:
            self._do_open()
            self._open = True

    def close(self) -> None:
        """Release the device; safe to call twice and after a disconnect."""
        if self._open:
            self._open = False
            self._do_close()

    def info(self) -> dict[str, Any]:
        """What the device says about itself: ``type``, ``model``, ``serial`` and more."""
        return {"type": self.type_name, "name": self.name, **self._info()}

    def _require_open(self) -> None:
        if not self._open:
            raise DriverError(f"{self.name}: device is not open (call open() first)")

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @abc.abstractmethod
    def _do_open(self) -> None: ...

    @abc.abstractmethod
    def _do_close(self) -> None: ...

    def _info(self) -> dict[str, Any]:
        return {}


class RGBDCamera(Device):
    """An RGB-D camera: every read returns colour and depth of the same instant."""

    @property
    def made_on_read(self) -> bool:
        """True when this camera makes its frames on the host as they are read, and a
        read returns the frame due at that moment (the simulator in real time: it
        renders and adds the sensor's noise in :meth:`read`, and counts the frames it
        skipped as overruns). Reading such a camera ahead of its consumer costs the
        consumer CPU and gains no fresher frame, so the service reads it on demand
        (``service.capture: auto``). A real device streams whether it is read or not:
        False."""
        return False

    def read(self, timeout_s: float = 1.0) -> RGBDFrame:
        """Block until the next frame, at most ``timeout_s`` seconds.

        Raises ``FrameTimeout`` when none arrives in time, ``DeviceDisconnected`` when
        the device went away, ``FrameRejected`` for a frame that arrived unusable (the
        device stays open). Never returns a frame it has returned before.
        """
        self._require_open()
        return self._read(timeout_s)

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> RGBDFrame: ...


class Lidar2D(Device):
    """A planar scanning LiDAR."""

    def read(self, timeout_s: float = 1.0) -> LaserScan:
        """Block until the next complete scan, at most ``timeout_s`` seconds."""
        self._require_open()
        return self._read(timeout_s)

    @abc.abstractmethod
    def _read(self, timeout_s: float) -> LaserScan: ...


@dataclass(frozen=True)
class ArmState:
    """The arm's state at ``stamp_ns``.

    ``tcp_pose`` is ``T_base_tool`` (the tool centre point in the ``base`` frame);
    ``joints_rad`` is ``(n_joints,)`` float64; ``moving`` is True while a motion runs.
    """

    tcp_pose: Pose
    joints_rad: np.ndarray
    stamp_ns: int
    host_stamp_ns: int
    moving: bool = False


class Arm(Device):
    """A robot arm that takes Cartesian linear moves of its tool in the ``base`` frame."""

    def open_read_only(self) -> None:
        """Connect only to read the arm's state: nothing is sent that could change what
        the arm does (no program upload, no tool or payload settings, no stop on close),
        and :meth:`move_linear` is refused until the arm is closed and opened normally.
        ``harvestd devices`` opens arms this way. A model whose :meth:`open` already
        changes nothing on the robot (the mock) needs no override."""
        if not self._open:
            self._do_open_read_only()
            self._open = True

    def _do_open_read_only(self) -> None:
        self._do_open()

    def read_state(self, timeout_s: float = 1.0) -> ArmState:
        self._require_open()
        return self._read_state(timeout_s)

    def move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> bool:
        """Move the tool in a straight line to ``pose`` (``T_base_tool``); blocks.

        Returns True when the pose was reached, False when the motion was stopped
        (by :meth:`stop` from another thread, or by the controller). A non-positive or
        non-finite speed or acceleration, a non-finite pose or a rotation that is not one
        is refused with ``DriverError`` before anything is sent; the model's
        :meth:`_move_linear` gets a checked copy of the pose.
        """
        self._require_open()
        if not (speed_mps > 0 and accel_mps2 > 0):
            raise DriverError(f"{self.name}: speed and acceleration must be positive")
        # Pose's arrays are mutable after construction, so check (and hand on) what is there now.
        p = np.array(pose.position, dtype=np.float64)
        R = np.array(pose.rotation, dtype=np.float64)
        if p.shape != (3,) or R.shape != (3, 3) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise DriverError(f"{self.name}: movel refused: target pose is not finite")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            raise DriverError(f"{self.name}: movel refused: target rotation is not a rotation")
        if not (np.isfinite(speed_mps) and np.isfinite(accel_mps2)):
            raise DriverError(f"{self.name}: movel refused: speed/acceleration not finite")
        return self._move_linear(Pose(p, R), float(speed_mps), float(accel_mps2))

    def stop(self, decel_mps2: float = 1.0) -> None:
        """Decelerate to a standstill; safe to call from any thread, and when idle."""
        if self._open:
            self._stop(decel_mps2)

    @abc.abstractmethod
    def _read_state(self, timeout_s: float) -> ArmState: ...

    @abc.abstractmethod
    def _move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> bool: ...

    @abc.abstractmethod
    def _stop(self, decel_mps2: float) -> None: ...
