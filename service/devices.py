"""``harvestd devices``: list the device models and check the configured devices.

Bringing a robot up, the first question is whether the camera, the LiDAR and the arm
are there and sane, before any perception runs. Without ``--config`` this lists every
model the registry knows (built-in, registered, from entry points) and whether the
vendor library it needs imports here. With ``--config`` it opens the config's camera,
its ``lidar`` section (if any) and its arm, one after the other, reads a few frames,
scans and states, and says what it saw: the device's own description, the intrinsics,
the frame rate from the device's clock, how much of each depth image has a
measurement, sequence gaps and repeats, and the arm's tool pose. It never commands a
motion. The exit status is 0 when every device opened and delivered, 1 when one did
not, 2 for a config error.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.errors import ConfigError, DriverError, FrameRejected, FrameTimeout

#: the vendor library each built-in real driver needs, and how to get it
SDKS: dict[str, tuple[str, str]] = {
    "drivers.realsense": ("pyrealsense2", "pip install 'harvestd[realsense]'"),
    "drivers.zed": ("pyzed.sl", "the ZED SDK's installer, then its pyzed wheel (deploy/jetson.md)"),
    "drivers.oak": ("depthai", "pip install 'harvestd[oak]'"),
    "drivers.hokuyo": ("serial", "pip install 'harvestd[lidar]'"),
    "drivers.ur": ("rtde_control", "pip install 'harvestd[ur]'"),
}

#: below this fraction of pixels with a depth measurement a camera check warns
MIN_DEPTH_COVERAGE = 0.2
#: below this fraction of beams with a return a LiDAR check warns
MIN_LIDAR_RETURNS = 0.1


@dataclass
class Check:
    """What one device did when it was opened and read."""

    kind: str
    name: str
    type: str
    ok: bool = False
    error: str | None = None
    info: dict[str, Any] = field(default_factory=dict)
    figures: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "name": self.name,
            "type": self.type,
            "ok": self.ok,
            "error": self.error,
            "info": _jsonable(self.info),
            "figures": self.figures,
            "warnings": self.warnings,
        }


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    if isinstance(v, np.generic):
        return v.item()
    return str(v)


def list_models() -> dict[str, list[dict[str, str]]]:
    """Every model per kind: where it comes from and whether its library imports here."""
    from drivers import registry

    out: dict[str, list[dict[str, str]]] = {}
    for kind in registry.KINDS:
        rows = []
        for type_name in registry.available(kind):
            source = registry.origin(kind, type_name)
            sdk = SDKS.get(source)
            rows.append({"type": type_name, "source": source, "sdk": _sdk_state(*sdk) if sdk else ""})
        out[kind] = rows
    return out


def _sdk_state(module: str, hint: str) -> str:
    if module == "depthai":
        # depthai logs a warning about USB in containers to the process's stdout when it
        # is imported, which would land in the middle of the list (or its JSON).
        os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        m = importlib.import_module(module)
    except Exception as e:  # an SDK can fail to import for reasons other than absence
        return f"{module} missing ({type(e).__name__}): {hint}"
    version = getattr(m, "__version__", None) or getattr(m, "VERSION", None)
    return f"{module} {version}" if version else f"{module} ok"


def _open_and_read(device, n: int, timeout_s: float, c: Check, what: str) -> list[Any]:
    """Open ``device``, read up to ``n`` frames or scans, close it; counts and errors
    go into ``c`` (``c.figures`` gets ``<what>s``, ``timeouts``, ``rejected``)."""
    got: list[Any] = []
    timeouts = rejected = 0
    try:
        device.open()
        c.info = device.info()
        # Bounded: at most n good reads, and no longer than a timeout per read.
        t_end = time.monotonic() + n * timeout_s
        while len(got) < n and time.monotonic() < t_end:
            try:
                got.append(device.read(timeout_s))
            except FrameTimeout:
                timeouts += 1
            except FrameRejected as e:
                rejected += 1
                c.warnings.append(f"{what} rejected: {e}")
    except Exception as e:  # a missing vendor library (ImportError) too: the next device still runs
        c.error = f"{type(e).__name__}: {e}"
    finally:
        _close(device, c)
    c.figures = {f"{what}s": len(got), "timeouts": timeouts, "rejected": rejected}
    return got


def check_camera(camera, frames: int, timeout_s: float) -> Check:
    """Open ``camera``, read ``frames`` frames and describe them; closes it again."""
    c = Check("camera", camera.name, camera.type_name)
    got = _open_and_read(camera, frames, timeout_s, c, "frame")
    if got:
        c.figures.update(_frame_figures(got))
        cov = c.figures["depth_coverage_median"]
        if cov < MIN_DEPTH_COVERAGE:
            c.warnings.append(
                f"only {cov:.0%} of the depth image has a measurement: is the scene inside the "
                "sensor's range, the lens clean, the depth stream aligned?"
            )
        if c.figures["seq_repeats"]:
            c.warnings.append(f"{c.figures['seq_repeats']} frame(s) came twice (same sequence number)")
        if not c.figures["stamps_increasing"]:
            c.warnings.append("device timestamps did not increase frame to frame")
    c.ok = c.error is None and len(got) == frames
    if c.error is None and len(got) < frames:
        c.error = f"{len(got)} of {frames} frames within {frames * timeout_s:.1f} s"
    return c


def _frame_figures(got: list[Any]) -> dict[str, Any]:
    f0 = got[0]
    k = f0.intrinsics
    coverage = [float(np.count_nonzero(f.depth)) / f.depth.size for f in got]
    metres = [float(np.median(f.depth[f.depth > 0])) * f.depth_scale for f in got if np.any(f.depth > 0)]
    seqs = np.array([f.seq for f in got])
    stamps = np.array([f.stamp_ns for f in got], dtype=np.int64)
    out: dict[str, Any] = {
        "size": f"{k.width}x{k.height}",
        "intrinsics": {
            "fx": k.fx,
            "fy": k.fy,
            "cx": k.cx,
            "cy": k.cy,
            "model": k.model,
            "coeffs": list(k.coeffs),
        },
        "depth_scale_m": f0.depth_scale,
        "frame_id": f0.frame_id,
        "posed": all(f.T_world_camera is not None for f in got),
        "depth_coverage_median": round(float(np.median(coverage)), 4),
        "depth_median_m": round(float(np.median(metres)), 4) if metres else None,
        "color_mean": round(float(np.mean([f.color.mean() for f in got])), 1),
        "seq_first": int(seqs[0]),
        "seq_gaps": int(np.sum(np.diff(seqs) - 1, where=np.diff(seqs) > 1)) if len(seqs) > 1 else 0,
        "seq_repeats": int(len(seqs) - len(np.unique(seqs))),
        "stamps_increasing": bool(np.all(np.diff(stamps) > 0)),
    }
    span_s = (stamps[-1] - stamps[0]) * 1e-9
    out["device_fps"] = round((len(got) - 1) / span_s, 2) if len(got) > 1 and span_s > 0 else None
    return out


def check_lidar(lidar, scans: int, timeout_s: float) -> Check:
    """Open ``lidar``, read ``scans`` scans and describe them; closes it again."""
    c = Check("lidar", lidar.name, lidar.type_name)
    got = _open_and_read(lidar, scans, timeout_s, c, "scan")
    if got:
        s0 = got[0]
        returns = [float(np.mean(np.isfinite(s.ranges_m))) for s in got]
        finite = np.concatenate([s.ranges_m[np.isfinite(s.ranges_m)] for s in got])
        stamps = np.array([s.stamp_ns for s in got], dtype=np.int64)
        span_s = (stamps[-1] - stamps[0]) * 1e-9
        c.figures.update(
            {
                "beams": len(s0.ranges_m),
                "angle_min_deg": round(math.degrees(s0.angle_min), 3),
                "angle_max_deg": round(math.degrees(s0.angles[-1]), 3) if len(s0.ranges_m) else None,
                "angle_increment_deg": round(math.degrees(s0.angle_increment), 4),
                "returns_median": round(float(np.median(returns)), 4),
                "range_min_m": round(float(finite.min()), 3) if finite.size else None,
                "range_median_m": round(float(np.median(finite)), 3) if finite.size else None,
                "scan_rate_hz": round((len(got) - 1) / span_s, 2) if len(got) > 1 and span_s > 0 else None,
                "frame_id": s0.frame_id,
            }
        )
        if c.figures["returns_median"] < MIN_LIDAR_RETURNS:
            c.warnings.append(
                f"only {c.figures['returns_median']:.0%} of the beams return: is the window clean, "
                "anything in range?"
            )
    c.ok = c.error is None and len(got) == scans
    if c.error is None and len(got) < scans:
        c.error = f"{len(got)} of {scans} scans within {scans * timeout_s:.1f} s"
    return c


def check_arm(arm, states: int, timeout_s: float) -> Check:
    """Open ``arm`` and read its state ``states`` times; never commands a motion."""
    c = Check("arm", arm.name, arm.type_name)
    got: list[Any] = []
    try:
        arm.open_read_only()
        c.info = arm.info()
        for _ in range(states):
            got.append(arm.read_state(timeout_s))
            time.sleep(0.02)
    except Exception as e:  # a missing vendor library (ImportError) too: the next device still runs
        c.error = f"{type(e).__name__}: {e}"
    finally:
        _close(arm, c)
    if got:
        last = got[-1]
        stamps = np.array([s.stamp_ns for s in got], dtype=np.int64)
        c.figures = {
            "states": len(got),
            "tcp_pose_ur": [round(float(x), 5) for x in last.tcp_pose.to_ur()],
            "joints_deg": [round(math.degrees(float(q)), 2) for q in last.joints_rad],
            "moving": bool(last.moving),
            "stamps_increasing": bool(np.all(np.diff(stamps) > 0)) if len(got) > 1 else None,
        }
        if len(got) > 1 and not c.figures["stamps_increasing"]:
            c.warnings.append("the controller's state timestamps did not advance: is it still streaming?")
    else:
        c.figures = {"states": 0}
    c.ok = c.error is None and len(got) == states
    return c


def _close(device, c: Check) -> None:
    try:
        device.close()
    except DriverError as e:
        c.warnings.append(f"close: {e}")


def add_parser(sub: Any, common: argparse.ArgumentParser | None = None) -> None:
    p = sub.add_parser(
        "devices",
        help="list device models; with --config, open and check the configured devices",
        description="Without --config: every camera, LiDAR and arm model and whether its vendor "
        "library imports here. With --config: open the config's camera, lidar (if the config has "
        "that section) and arm in turn, read a few frames, scans and states, and report what "
        "they delivered. It never moves the arm. Exit 0: all delivered; 1: one did not.",
    )
    p.add_argument("--config", metavar="FILE", help="the service config whose devices to check")
    p.add_argument("--frames", type=int, default=10, metavar="N", help="frames and scans to read (10)")
    p.add_argument(
        "--timeout", type=float, default=2.0, metavar="S", help="read timeout per frame, seconds (2)"
    )
    p.add_argument(
        "--only",
        default="camera,lidar,arm",
        metavar="K,K",
        help="which of camera, lidar, arm to check (all three)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of lines")


def cmd_devices(args: argparse.Namespace) -> int:
    from drivers import registry
    from service.config import load

    if args.frames < 1:
        raise ConfigError("--frames", f"must be at least 1, got {args.frames}")
    if not args.timeout > 0:
        raise ConfigError("--timeout", f"must be a positive number of seconds, got {args.timeout}")
    only = [k.strip() for k in args.only.split(",") if k.strip()]
    bad = [k for k in only if k not in registry.KINDS]
    if bad or not only:
        raise ConfigError("--only", f"unknown kind {bad[0] if bad else args.only!r} (camera, lidar, arm)")
    if args.config is None:
        models = list_models()
        if args.json:
            print(json.dumps({"models": models}))
        else:
            for kind, rows in models.items():
                print(f"{kind}:")
                for r in rows:
                    extra = f"  [{r['sdk']}]" if r["sdk"] else ""
                    print(f"  {r['type']:<10} {r['source']}{extra}")
        return 0

    cfg = load(args.config)
    checks: list[Check] = []
    sections = {"camera": cfg.camera, "lidar": cfg.lidar, "arm": cfg.arm}
    for kind in only:
        section = sections[kind]
        if section is None:
            continue
        device = registry.create(kind, section.params(), name=section.name)
        if kind == "camera":
            checks.append(check_camera(device, args.frames, args.timeout))
        elif kind == "lidar":
            checks.append(check_lidar(device, args.frames, args.timeout))
        else:
            checks.append(check_arm(device, min(args.frames, 5), args.timeout))
    if args.json:
        print(json.dumps({"config": str(args.config), "devices": [c.to_dict() for c in checks]}))
    else:
        for c in checks:
            _print_check(c)
    return 0 if all(c.ok for c in checks) else 1


def _print_check(c: Check) -> None:
    verdict = "ok" if c.ok else "FAILED"
    print(f"{c.kind} {c.name!r} (type {c.type}): {verdict}")
    if c.error:
        print(f"  error: {c.error}")
    shown = {k: v for k, v in c.info.items() if k not in ("type", "name")}
    if shown:
        print("  device: " + ", ".join(f"{k}={v}" for k, v in shown.items()))
    f = c.figures
    if c.kind == "camera" and f.get("frames"):
        k = f["intrinsics"]
        print(
            f"  {f['frames']} frames {f['size']}, {f['device_fps']} fps (device clock), "
            f"{f['timeouts']} timeouts, {f['rejected']} rejected, seq from {f['seq_first']}, "
            f"{f['seq_gaps']} skipped, {f['seq_repeats']} repeated"
        )
        print(
            f"  intrinsics fx={k['fx']:.3f} fy={k['fy']:.3f} cx={k['cx']:.3f} cy={k['cy']:.3f} "
            f"{k['model']}; depth {f['depth_scale_m']} m/unit, {f['depth_coverage_median']:.0%} of "
            f"pixels measured, median {f['depth_median_m']} m; posed: {f['posed']}"
        )
    elif c.kind == "lidar" and f.get("scans"):
        print(
            f"  {f['scans']} scans at {f['scan_rate_hz']} Hz, {f['beams']} beams "
            f"{f['angle_min_deg']}..{f['angle_max_deg']} deg, {f['returns_median']:.0%} return, "
            f"nearest {f['range_min_m']} m, median {f['range_median_m']} m"
        )
    elif c.kind == "arm" and f.get("states"):
        print(f"  tool pose (UR) {f['tcp_pose_ur']}, joints {f['joints_deg']} deg, moving {f['moving']}")
    for w in c.warnings:
        print(f"  warning: {w}")
