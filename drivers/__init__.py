"""The hardware abstraction layer of harvestd: sensor data types, device interfaces,
the error hierarchy and the registry that maps a config ``type:`` to a model.

Everything above this package (pipeline, service) sees devices only through these
names; a real driver, a simulator and a replay are interchangeable models of the same
interface.
"""

from drivers.errors import (
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DriverError,
    FrameTimeout,
)
from drivers.interfaces import Arm, ArmState, Lidar2D, RGBDCamera
from drivers.registry import available, create, register
from drivers.types import Intrinsics, LaserScan, Pose, RGBDFrame

__all__ = [
    "Arm",
    "ArmState",
    "ConfigError",
    "DeviceDisconnected",
    "DeviceNotFound",
    "DriverError",
    "FrameTimeout",
    "Intrinsics",
    "LaserScan",
    "Lidar2D",
    "Pose",
    "RGBDCamera",
    "RGBDFrame",
    "available",
    "create",
    "register",
]
