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


def serve_example(
    name: str,
    camera: dict[str, Any],
    listener: Any,
    subscriber: Any,
    timeout_s: float,
    stop_timeout_s: float = 2.0,
) -> tuple[Any, Any, list[dict[str, Any]], dict[str, Any]]:
    """Run the perception service of ``deploy/examples/<name>`` (its camera updated with
    ``camera``, a smaller frame say) on the loopback Zenoh endpoint ``listener`` until two
    target messages with targets have arrived or ``timeout_s`` has passed. Returns ``(the
    parsed config, the pipeline, those messages, the service's summary after it stopped)``
    (``subscriber``: the ``plain_subscriber`` fixture)."""
    from pathlib import Path

    import yaml

    import drivers
    from pipeline.core import Pipeline
    from service.bus import Bus
    from service.config import parse
    from service.runner import PerceptionService, node_name

    path = Path(__file__).resolve().parents[1] / "deploy" / "examples" / name
    raw = yaml.safe_load(path.read_text())
    raw["camera"].update(camera)
    raw["service"] = {"read_timeout_s": 0.2, "status_period_s": 0.1, "max_frame_age_s": 5.0}
    cfg = parse(raw, str(path)).model_copy(update={"zenoh": listener})
    sub = subscriber(listener.listen, f"harvestd/{cfg.robot}/**")
    cam = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    pipeline = Pipeline(cfg.pipeline)
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, cam, pipeline)
        service.start()
        try:
            sub.wait_for(
                lambda ms: sum(1 for m in ms if m["targets"]) >= 2, timeout_s=timeout_s, key_suffix="/targets"
            )
        finally:
            service.stop(timeout_s=stop_timeout_s)
    return cfg, pipeline, [m for m in sub.messages("/targets") if m["targets"]], service.summary()
