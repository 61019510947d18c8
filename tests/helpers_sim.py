"""Test helpers for the simulated camera: read a stream the way a driver's user does."""

from __future__ import annotations

import time
from typing import Any

from drivers.errors import DeviceNotFound, DriverError, FrameTimeout
from sim_drivers.camera import SimCamera


def drain(cam: SimCamera, n_reads: int, timeout_s: float = 0.05, max_s: float = 20.0) -> dict[str, Any]:
    """Open ``cam`` and read ``n_reads`` frames like a driver's user: on a timeout read
    again, on any other error close and reopen until it opens (bounded by ``max_s``).
    Returns ``{"frames": [RGBDFrame, ...], "errors": {error type name: count}}``."""
    frames, errors = [], {}
    deadline = time.monotonic() + max_s
    cam.open()
    while len(frames) < n_reads and time.monotonic() < deadline:
        try:
            frames.append(cam.read(timeout_s))
        except DriverError as e:
            errors[type(e).__name__] = errors.get(type(e).__name__, 0) + 1
            if isinstance(e, FrameTimeout):
                continue
            cam.close()
            while time.monotonic() < deadline:
                try:
                    cam.open()
                    break
                except DeviceNotFound:
                    errors["DeviceNotFound"] = errors.get("DeviceNotFound", 0) + 1
                    time.sleep(0.01)
    cam.close()
    return {"frames": frames, "errors": errors}
