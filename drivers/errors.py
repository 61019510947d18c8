"""The one error hierarchy every driver raises.

The service turns these into a published status and a reconnect with back-off (a
rejected frame only into a count); it never crashes on them and never hands on a
stale frame in their place. Messages
say what was wrong, where, and what to do, e.g.
``camera.serial: no RealSense with serial 123 (found: 218622270012)``.
"""


class DriverError(Exception):
    """Base class of every device error; also raised for a device that misbehaves."""


class DeviceNotFound(DriverError):
    """The configured device is not there (wrong serial, unplugged, no such port)."""


class DeviceDisconnected(DriverError):
    """The device was open and went away; reopening may succeed later."""


class FrameTimeout(DriverError):
    """No complete frame (or scan, or state) arrived within the read timeout."""


class FrameRejected(DriverError):
    """The device delivered a frame that cannot be used (corrupt depth, a truncated
    transfer): the frame is taken, the device stays open and the next read goes on.
    The service counts it (``frames_rejected``); it is not a disconnect."""


class ConfigError(ValueError):
    """A configuration value is wrong. ``str()`` is one line naming the field."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")
