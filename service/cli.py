"""The ``harvestd`` command line: ``run``, ``arm``, ``demo``, ``echo``, ``devices``, ``calibrate``,
``sim`` and ``eval``.

``run`` is the perception service (camera → pipeline → targets on Zenoh), ``arm``
the arm client, ``demo`` both in one process on the embedded default config with a
live summary, and ``echo`` a plain Zenoh subscriber that prints every message as
one JSON line. These take Zenoh's usual options (``--zenoh-config``, ``--connect``,
``--listen``, ``--mode``), which override the config's ``zenoh`` section.
``devices`` lists the device models and, with ``--config``, opens the config's
camera, LiDAR and arm and reports what they deliver (service/devices.py).
``calibrate hand-eye`` finds the camera's pose on the arm from views of a ChArUco
board (service/calibrate.py).
``sim export`` writes a YOLO-seg / COCO dataset from the simulator, ``sim
snapshot`` a picture of one simulated frame and ``sim record`` a RealSense
recording of simulated frames; they are the only commands that use ``sim_drivers``
directly (imported inside them), the others reach every device through the driver
registry.

A configuration problem prints one line, ``harvestd: config error: <field>:
<problem>``, and exits with status 2; so does a bad command line (``<prog>: error:
<problem> (see <prog> --help)``). SIGINT and SIGTERM shut down gracefully and exit
with status 0.
"""

from __future__ import annotations

import argparse
import base64
import json
import logging
import os
import queue
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from importlib import metadata
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from pydantic import ValidationError

from drivers.errors import ConfigError, DriverError
from service import calibrate, devices, eval_corn, eval_flower, eval_replay, eval_seg, eval_tea
from service.config import Config, DeviceSection, ZenohSection, load

log = logging.getLogger("harvestd")

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CONFIG = 2

DEFAULT_ECHO_KEY = "harvestd/**"

_LOG_LEVELS = ("debug", "info", "warning", "error")


# -- options ---------------------------------------------------------------------------


def _version() -> str:
    try:
        return metadata.version("harvestd")
    except metadata.PackageNotFoundError:  # running from a source tree, not installed
        return "unknown"


def _common_options() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument(
        "--log-level",
        choices=_LOG_LEVELS,
        default=argparse.SUPPRESS,
        help="log to stderr at this level (default: info for run/arm, warning otherwise)",
    )
    z = p.add_argument_group("Zenoh (override the config's zenoh section)")
    z.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="Zenoh JSON5 config file; it replaces the config's zenoh section "
        "(only --mode/--listen/--connect below override it)",
    )
    z.add_argument(
        "--connect",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    z.add_argument(
        "--listen",
        metavar="ENDPOINT",
        action="append",
        default=None,
        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )
    z.add_argument("--mode", choices=("peer", "client"), default=None, help="Zenoh session mode")
    return p


class _OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr and exit status 2
    (argparse's default prints the whole usage first)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_CONFIG, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``harvestd`` (exposed for tests and documentation)."""
    common = _common_options()
    parser = _OneLineParser(
        prog="harvestd",
        description="Edge perception service for harvesting robots: RGB-D frames to "
        "grasp / plucking targets on Eclipse Zenoh.",
    )
    parser.add_argument("--version", action="version", version=f"harvestd {_version()}")
    parser.add_argument(
        "--log-level", choices=_LOG_LEVELS, default=None, help="log to stderr at this level"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser(
        "run",
        parents=[common],
        help="run the perception service",
        description="Read the camera, run the pipeline, publish targets and status on Zenoh.",
    )
    p.add_argument("--config", metavar="FILE", help="service config (default: the embedded one)")

    p = sub.add_parser(
        "arm",
        parents=[common],
        help="run the arm client",
        description="Consume targets, plan and command the arm inside its workspace. Where "
        "the zenoh section has no connect endpoints, the client connects to its listen "
        "endpoints (those of the perception service) instead of listening on them.",
    )
    p.add_argument("--config", metavar="FILE", help="service config (default: the embedded one)")

    p = sub.add_parser(
        "demo",
        parents=[common],
        help="perception service and arm client in one process, on the embedded default",
        description="Run the simulated camera, the pipeline and the mock arm in one process "
        "(two Zenoh sessions on loopback) and print a live summary every second. With "
        "--config, on that config instead (its listen endpoints are replaced by a free port "
        "unless --listen is given).",
    )
    p.add_argument("--duration", type=float, default=20.0, metavar="S", help="seconds (20)")
    p.add_argument("--seed", type=int, default=None, metavar="N", help="scene seed of the camera")
    p.add_argument(
        "--config",
        metavar="FILE",
        help="another config (default: the embedded one); a simulated camera with path type arm "
        "rides on the mock arm (deploy/examples/sim-eye-in-hand.yaml)",
    )
    p.add_argument(
        "--no-cut",
        action="store_true",
        help="a simulated tea shoot the arm picks stays in the scene (default: it is cut off)",
    )

    p = sub.add_parser(
        "echo",
        parents=[common],
        help="print the messages on a key expression, one JSON line each",
        description="Subscribe to KEYEXPR and print every message as one JSON line. By default "
        "it connects to the embedded default's endpoint (where `harvestd run` listens). Exits "
        "with 0 after --count messages or at --timeout, 1 if --timeout came before --count.",
    )
    p.add_argument("keyexpr", nargs="?", default=DEFAULT_ECHO_KEY, metavar="KEYEXPR")
    p.add_argument("--count", type=int, default=None, metavar="N", help="stop after N messages")
    p.add_argument("--timeout", type=float, default=None, metavar="S", help="stop after S seconds")

    devices.add_parser(sub)
    calibrate.add_parser(sub)
    _add_sim_parser(sub)
    evsub = eval_seg.add_parser(sub)
    eval_tea.add_parser(evsub)
    eval_flower.add_parser(evsub)
    eval_corn.add_parser(evsub)
    eval_replay.add_parser(evsub)
    return parser


def _add_sim_parser(sub: Any) -> None:
    sim = sub.add_parser(
        "sim",
        help="simulator tools: export a dataset, snapshot a frame, record a RealSense .db3",
        description="Tools on the simulator (sim_drivers): `sim export` writes a YOLO-seg and "
        "COCO dataset of fresh simulated scenes, `sim snapshot` a picture of one frame, `sim "
        "record` a RealSense recording (.db3) that the realsense camera plays back.",
    )
    simsub = sim.add_subparsers(dest="sim_command", metavar="SIMCOMMAND", required=True)

    def camera_options(p: argparse.ArgumentParser) -> None:
        p.add_argument("--seed", type=int, default=0, metavar="S", help="scene seed (0)")
        p.add_argument("--sensor", default=None, metavar="NAME", help="sensor model (default d405)")
        p.add_argument("--width", type=int, default=None, metavar="PX", help="image width (848)")
        p.add_argument("--height", type=int, default=None, metavar="PX", help="image height (480)")
        p.add_argument(
            "--scene",
            default=None,
            metavar="FILE",
            help="the profile's scene parameters (sizes of the crop, ...; docs/simulator.md): a YAML "
            "mapping, or a service config's camera.scene",
        )

    p = simsub.add_parser(
        "export",
        help="write a YOLO-seg + COCO dataset of simulated frames",
        description="Render N fresh scenes (image i: scene seed S + i, a camera pose drawn "
        "per image) and write images/, depth/, labels/ (YOLO-seg), annotations/ (COCO), "
        "data.yaml and export.json under DIR. Classes are the global list of "
        "sim_drivers.classes, so exports of several profiles merge. Deterministic for a seed.",
    )
    p.add_argument("--profile", required=True, metavar="P", help="scene profile, or 'all' to mix them")
    p.add_argument("--n", type=int, required=True, metavar="N", help="number of images")
    p.add_argument("--out", required=True, metavar="DIR", help="dataset directory")
    camera_options(p)
    p.add_argument(
        "--split", default="0.8,0.1,0.1", metavar="T,V,T", help="train,val,test fractions (0.8,0.1,0.1)"
    )
    p.add_argument(
        "--formats", default="yolo,coco", metavar="F,F", help="label formats: yolo, coco (both)"
    )
    p.add_argument(
        "--min-instance-px",
        type=int,
        default=None,
        metavar="PX",
        help="smallest visible mask exported as an instance (12)",
    )
    p.add_argument("--workers", type=int, default=1, metavar="K", help="render processes (1)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier export in DIR")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")

    p = simsub.add_parser(
        "snapshot",
        help="write colour | depth | ground-truth overlay of one simulated frame",
        description="Render frame SEQ of a simulated camera and write colour, depth colour "
        "map and ground-truth overlay side by side (3W x H) to FILE (format by suffix).",
    )
    p.add_argument("--profile", required=True, metavar="P", help="scene profile")
    p.add_argument("--out", required=True, metavar="FILE", help="image file, e.g. frame.png")
    camera_options(p)
    p.add_argument("--seq", type=int, default=0, metavar="N", help="frame sequence number (0)")

    p = simsub.add_parser(
        "record",
        help="write a RealSense recording (.db3) of simulated frames",
        description="Record N frames of a simulated camera with librealsense's software device "
        "and recorder to OUT.db3 (rosbag2, what librealsense 2.59 writes). The camera type "
        "realsense plays it back (camera.playback: OUT.db3) through the real librealsense pipeline.",
    )
    p.add_argument("out", metavar="OUT.db3", help="the recording to write")
    p.add_argument("--profile", default="tea", metavar="P", help="scene profile (tea)")
    p.add_argument("--frames", type=int, default=30, metavar="N", help="number of frames (30)")
    p.add_argument("--fps", type=int, default=30, metavar="HZ", help="frame rate of the streams (30)")
    camera_options(p)
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")


def apply_zenoh_options(
    section: ZenohSection,
    zenoh_config: str | None = None,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: str | None = None,
) -> ZenohSection:
    """``section`` with the command-line Zenoh options applied on top.

    ``zenoh_config`` replaces the section (the file is the Zenoh config as written);
    ``connect``, ``listen`` and ``mode`` then override single keys. ``ConfigError``
    names the option that is wrong.
    """
    data: dict[str, Any] = {} if zenoh_config else section.model_dump(exclude_unset=True)
    if zenoh_config:
        data["config_file"] = zenoh_config
    if connect is not None:
        data["connect"] = list(connect)
    if listen is not None:
        data["listen"] = list(listen)
    if mode is not None:
        data["mode"] = mode
    try:
        return ZenohSection.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "zenoh"
        raise ConfigError(f"zenoh.{field}", err["msg"]) from None


def connecting_side(section: ZenohSection) -> ZenohSection:
    """The section a client node (arm client, echo) uses beside the perception service.

    The listen endpoints of a shared config belong to the perception service; a
    second node on the same host cannot listen on them too, so where no connect
    endpoints are given it connects to them instead.
    """
    if section.connect or not section.listen:
        return section
    data = section.model_dump(exclude_unset=True)
    data["connect"], data["listen"] = list(section.listen), []
    return ZenohSection.model_validate(data)


def _zenoh_args(args: argparse.Namespace) -> dict[str, Any]:
    return {
        "zenoh_config": args.zenoh_config,
        "connect": args.connect,
        "listen": args.listen,
        "mode": args.mode,
    }


def _with_zenoh(cfg: Config, section: ZenohSection) -> Config:
    return cfg.model_copy(update={"zenoh": section})


# -- shared plumbing ---------------------------------------------------------------------


class _Shutdown:
    """SIGINT / SIGTERM set an event the commands wait on, instead of raising.

    A signal then never lands in the middle of a Zenoh call or a device close, and
    the commands run their ordinary clean-up path.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: str | None = None
        self._previous: dict[int, Any] = {}

    def install(self) -> None:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signal.Signals(signum).name
        self.event.set()

    def wait(self, timeout_s: float) -> bool:
        """True once a stop was asked for; wakes up in small steps so signals land."""
        deadline = time.monotonic() + timeout_s
        while not self.event.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            self.event.wait(min(left, 0.2))
        return True


def _make_camera(section: DeviceSection):
    import drivers

    return drivers.create("camera", section.params(), name=section.name)  # ConfigError when refused


def _make_arm(section: DeviceSection):
    import drivers

    return drivers.create("arm", section.params(), name=section.name)


def _on_arm(cfg: Config) -> bool:
    """Whether the config's camera is a simulated one riding on the arm (path type arm)."""
    path = (cfg.camera.model_extra or {}).get("path")
    return cfg.camera.type == "sim" and isinstance(path, dict) and path.get("type") == "arm"


def _mount(camera: Any, arm: Any) -> None:
    """Put a simulated camera with an arm path on the (in-process) mock arm."""
    if not hasattr(arm, "pose_now"):
        raise ConfigError(
            "arm.type", f"{arm.type_name}: a simulated camera on the arm needs the mock arm (type: mock)"
        )
    camera.mount(lambda: arm.pose_now().matrix)


def _make_pipeline(cfg: Config):
    from pipeline.core import Pipeline

    try:
        return Pipeline(cfg.pipeline)
    except (ValueError, FileNotFoundError) as e:  # e.g. a model file that is not there
        raise ConfigError("pipeline", str(e)) from None


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (the OS's pick for port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


# -- commands ------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    from service.bus import Bus, zenoh_config
    from service.runner import PerceptionService, node_name

    cfg = load(args.config)
    cfg = _with_zenoh(cfg, apply_zenoh_options(cfg.zenoh, **_zenoh_args(args)))
    zenoh_config(cfg.zenoh)  # a bad Zenoh option is reported before the slow set-up
    if _on_arm(cfg):
        raise ConfigError(
            "camera.path.type",
            "arm: a simulated camera on the arm renders from an arm in its own process; "
            "`harvestd demo --config FILE` runs it with the mock arm",
        )
    camera = _make_camera(cfg.camera)
    pipeline = _make_pipeline(cfg)
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            shutdown.wait(float("inf"))
            log.info("%s: shutting down", shutdown.signal or "stop")
        finally:
            service.stop()
    return EXIT_OK


def cmd_arm(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    from service.arm_client import ArmClient
    from service.bus import Bus, zenoh_config

    cfg = load(args.config)
    section = apply_zenoh_options(connecting_side(cfg.zenoh), **_zenoh_args(args))
    cfg = _with_zenoh(cfg, section)
    zenoh_config(cfg.zenoh)
    arm = _make_arm(cfg.arm)
    with Bus(cfg.zenoh, cfg.robot, f"{cfg.arm.name}-client") as bus:
        client = ArmClient(cfg, bus, arm)
        client.start()
        try:
            shutdown.wait(float("inf"))
            log.info("%s: shutting down", shutdown.signal or "stop")
        finally:
            client.stop(timeout_s=1.5)
        log.info("arm client: %s", client.summary()["counters"])
    return EXIT_OK


def _fmt(v: float | None, unit: str = "") -> str:
    return "-" if v is None else f"{v:.1f}{unit}"


def _first_target_line(msg: dict[str, Any], after_s: float) -> str:
    t = msg["targets"][0]
    x, y, z = t["action_point"]
    return (
        f"first targets after {after_s:.2f} s: frame {msg['seq']}, {len(msg['targets'])} "
        f"target(s); #0 {t['class']} {t['action']} at ({x:+.3f}, {y:+.3f}, {z:+.3f}) m "
        f"in {msg['frame_id']}"
    )


class _DemoMonitor:
    """Watches the bus from the arm client's session: first target, arm events."""

    def __init__(
        self,
        started: float,
        out: Callable[[str], None],
        on_pick: Callable[[list[float]], None] | None = None,
    ) -> None:
        self._started = started
        self._out = out
        self._on_pick = on_pick
        self._lock = threading.Lock()
        self.first_target_s: float | None = None
        self.target_messages = 0
        self.events: dict[str, int] = {}
        self._approach: list[float] | None = None  # the accepted target's approach point, base

    def on_targets(self, msg: dict[str, Any], sample: Any) -> None:
        with self._lock:
            self.target_messages += 1
            if self.first_target_s is not None or not msg["targets"]:
                return
            self.first_target_s = time.monotonic() - self._started
        self._out(_first_target_line(msg, self.first_target_s))

    def on_event(self, msg: dict[str, Any], sample: Any) -> None:
        with self._lock:
            event = msg["event"]
            self.events[event] = self.events.get(event, 0) + 1
            if event == "accepted":
                at = [p["position"] for p in msg.get("poses", []) if p["name"] == "approach"]
                self._approach = list(at[0]) if at else None
            elif event == "executed" and self._approach is not None:
                if self._on_pick is not None:
                    self._on_pick(self._approach)
                self._approach = None


def cmd_demo(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    from service.arm_client import ArmClient
    from service.bus import Bus, arm_events_key, targets_key, zenoh_config
    from service.runner import PerceptionService, node_name

    if not args.duration > 0:
        raise ConfigError("--duration", f"must be a positive number of seconds, got {args.duration}")
    started = time.monotonic()
    cfg = load(args.config)
    if args.seed is not None:
        camera = {**cfg.camera.model_dump(), "seed": args.seed}
        cfg = cfg.model_copy(update={"camera": DeviceSection.model_validate(camera)})
    perception = apply_zenoh_options(cfg.zenoh, **_zenoh_args(args))
    if args.listen is None:
        # Its own free port, so a demo never collides with a service already running.
        data = perception.model_dump(exclude_unset=True)
        data["listen"] = [f"tcp/127.0.0.1:{free_tcp_port()}"]
        perception = ZenohSection.model_validate(data)
    arm_side = ZenohSection.model_validate(
        {
            "mode": "peer",
            "listen": [],
            "connect": list(perception.listen),
            "multicast": False,
        }
    )
    zenoh_config(perception)
    out_lock = threading.Lock()

    def out(line: str) -> None:
        with out_lock:
            print(line, flush=True)

    cam = cfg.camera.name
    # Say what is coming before the slow part (the first import of the simulator and
    # the pipeline), so the terminal is never silent.
    out(
        f"harvestd demo: robot {cfg.robot}, camera {cam} ({cfg.camera.type} "
        f"{cfg.pipeline.profile}), arm {cfg.arm.name} ({cfg.arm.type}), "
        f"perception on {', '.join(perception.listen)}, {args.duration:g} s"
    )
    camera = _make_camera(cfg.camera)
    pipeline = _make_pipeline(cfg)
    arm = _make_arm(cfg.arm)
    if _on_arm(cfg):
        _mount(camera, arm)
    harvest = None
    profile = getattr(getattr(camera, "profile", None), "name", None)
    if profile in ("tea", "flower", "corn") and hasattr(camera, "cut"):
        from sim_drivers.harvest import Harvest  # the simulated row or bench: grade the picks, cut

        harvest = Harvest(camera, cfg.pipeline.pick_offset_m, cut=not args.no_cut)
    monitor = _DemoMonitor(started, out, None if harvest is None else harvest.pick)
    with (
        Bus(perception, cfg.robot, node_name(cam)) as pbus,
        Bus(arm_side, cfg.robot, f"{cfg.arm.name}-client") as abus,
    ):
        client = ArmClient(_with_zenoh(cfg, arm_side), abus, arm)
        abus.subscribe(targets_key(cfg.robot, "*"), monitor.on_targets, expected="harvestd.targets/1")
        abus.subscribe(arm_events_key(cfg.robot), monitor.on_event, expected="harvestd.arm_event/1")
        client.start()
        service = PerceptionService(_with_zenoh(cfg, perception), pbus, camera, pipeline)
        service.start()
        try:
            deadline = started + args.duration
            next_line = time.monotonic() + 1.0
            while not shutdown.event.is_set() and time.monotonic() < deadline:
                if shutdown.wait(max(0.0, min(next_line, deadline) - time.monotonic())):
                    break
                if time.monotonic() >= next_line:
                    out(_demo_line(time.monotonic() - started, service.summary(), monitor))
                    next_line += 1.0
        finally:
            client.stop(timeout_s=1.5)
            service.stop()
        final = service.summary()
        arm_summary = client.summary()
    elapsed = time.monotonic() - started
    for line in _demo_report(elapsed, final, monitor, arm_summary, cfg.arm_client.max_age_s):
        out(line)
    if cfg.service.camera_pose == "arm":
        c = final["counters"]
        out(
            f"  posed:    {c['frames_processed'] - c['frames_unposed']} of {c['frames_processed']} frames "
            f"from the arm's state (service.camera_pose: arm), {c['frames_unposed']} unposed"
        )
    if harvest is not None:
        harvest.close()
        for line in _harvest_lines(harvest.summary()):
            out(line)
    if shutdown.signal is None and monitor.first_target_s is None:
        out("harvestd demo: no targets reached the arm client (see the log above)")
        return EXIT_FAILED
    return EXIT_OK


def _harvest_lines(h: dict[str, Any]) -> list[str]:
    """The report's lines on the executed picks, graded against the simulator's truth."""
    if not h["picks"]:
        return []
    off = h["off_mm"]
    kind = h.get("kind", "shoot")  # shoot (tea), flower or leaf (corn)
    if kind == "leaf":
        return [
            f"  grasps:   {h['picks']} executed on {h['shoots']} leaf(s); the gripper's approach point was "
            f"{off['median']:.1f} mm (median), {off['max']:.1f} mm (max) from the nearest leaf's surface "
            "(simulator truth)",
            f"  on leaf:  {h['on_leaf']} within {h['cut_radius_mm']:g} mm of a leaf's surface, "
            f"{h['on_segment']} of them on a segment of one rolling angle (not a twist)",
        ]
    point = "plucking" if kind == "flower" else "picking"
    lines = [
        f"  picks:    {h['picks']} executed on {h['shoots']} {kind}(s); the cutter's approach point was "
        f"{off['median']:.1f} mm (median), {off['max']:.1f} mm (max) from the nearest {kind}'s true "
        f"{point} point (simulator truth)"
    ]
    if h["cut"] is not None:  # the shoots were cut (not --no-cut)
        lines.append(
            f"  harvest:  {h['cut']} {kind}(s) cut from the scene (a stem within {h['cut_radius_mm']:g} mm "
            "of the cutter), "
            f"{h['missed']} pick(s) cut nothing"
        )
    return lines


def _demo_line(t: float, s: dict[str, Any], m: _DemoMonitor) -> str:
    c, lat, ev = s["counters"], s["latency_ms"], m.events
    return (
        f"[{t:5.1f} s] {s['state']:<12} frames {c['frames_processed']:>4} "
        f"({s['rates_hz']['process']:4.1f} fps)  targets {c['targets_published']:>5}  "
        f"latency p95 {_fmt(lat['capture_to_publish_p95'], ' ms'):>9}  arm accepted "
        f"{ev.get('accepted', 0)} rejected {ev.get('rejected', 0)} executed "
        f"{ev.get('executed', 0)}"
    )


def _demo_report(
    elapsed: float, s: dict[str, Any], m: _DemoMonitor, arm: dict[str, Any], max_age_s: float
) -> list[str]:
    c, lat = s["counters"], s["latency_ms"]
    nonzero = {k: v for k, v in arm.get("counters", {}).items() if v}
    first = "never" if m.first_target_s is None else f"after {m.first_target_s:.2f} s"
    stale, received = nonzero.get("stale", 0), nonzero.get("received", 0)
    hint = []
    if received and stale >= received / 2:
        hint = [
            f"  note:     {stale} of {received} target messages were older than arm_client.max_age_s "
            f"({max_age_s:g} s) when they reached the arm client, which does not move to a stale "
            f"target: this machine runs the pipeline at {_fmt(lat['pipeline_p50'], ' ms')} p50. A GPU "
            "(pipeline.segmenter.providers: [tensorrt, cuda, cpu]), model: bundled-int8 or imgsz: 640 "
            "make it faster; arm_client.max_age_s sets the limit."
        ]
    return [
        f"harvestd demo finished after {elapsed:.1f} s",
        f"  camera:   {c['frames_captured']} frames captured ({s.get('device', {}).get('capture', '?')}), "
        f"{c['frames_dropped_stale']} dropped (newer frame waiting), {c['frames_dropped_old']} too old, "
        f"{c['read_timeouts']} timeouts, {c['frames_rejected']} rejected, "
        f"{c['disconnects']} disconnects",
        f"  pipeline: {c['frames_processed']} frames processed, {c['pipeline_errors']} errors, "
        f"{c['targets_published']} targets published (first {first})",
        f"  latency:  capture -> publish p50 {_fmt(lat['capture_to_publish_p50'], ' ms')}, "
        f"p95 {_fmt(lat['capture_to_publish_p95'], ' ms')}; pipeline p50 "
        f"{_fmt(lat['pipeline_p50'], ' ms')}",
        f"  arm:      events on the bus {json.dumps(m.events, sort_keys=True)}",
        f"  arm client: {arm.get('state')}, counters {json.dumps(nonzero, sort_keys=True)}",
        *(
            [
                f"  recording: {c['frames_recorded']} frames in {s['recording']} "
                f"({c['record_dropped']} dropped, {c['record_errors']} errors)"
            ]
            if s.get("recording")
            else []
        ),
        *hint,
    ]


def _sample_json(sample: Any) -> str:
    """One JSON line for a sample: the message itself when the payload is JSON."""
    raw = sample.payload.to_bytes()
    try:
        return json.dumps(json.loads(raw), separators=(",", ":"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        # Not ours: still one JSON line, so the output stays machine-readable.
        try:
            payload: dict[str, str] = {"payload": raw.decode()}
        except UnicodeDecodeError:
            payload = {"payload_base64": base64.b64encode(raw).decode()}
        return json.dumps({"key": str(sample.key_expr), **payload}, separators=(",", ":"))


def cmd_echo(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    import zenoh

    from service.bus import zenoh_config, zenoh_error_text

    if args.count is not None and args.count < 1:
        raise ConfigError("--count", f"must be at least 1, got {args.count}")
    if args.timeout is not None and not args.timeout > 0:
        raise ConfigError("--timeout", f"must be a positive number of seconds, got {args.timeout}")
    section = apply_zenoh_options(connecting_side(load(None).zenoh), **_zenoh_args(args))
    try:
        key = zenoh.KeyExpr(args.keyexpr)
    except Exception as e:
        raise ConfigError("KEYEXPR", f"{args.keyexpr!r} is not a Zenoh key expression: {e}") from None
    try:
        session = zenoh.open(zenoh_config(section))
    except ConfigError:
        raise
    except Exception as e:
        raise ConfigError("zenoh", f"cannot open a Zenoh session: {zenoh_error_text(e)}") from None
    lines: queue.SimpleQueue[str] = queue.SimpleQueue()
    received = 0
    try:
        sub = session.declare_subscriber(key, lambda s: lines.put(_sample_json(s)))
        deadline = None if args.timeout is None else time.monotonic() + args.timeout
        while not shutdown.event.is_set():
            if args.count is not None and received >= args.count:
                break
            wait = 0.2 if deadline is None else min(0.2, deadline - time.monotonic())
            if wait <= 0:
                break
            try:
                line = lines.get(timeout=wait)
            except queue.Empty:
                continue
            print(line, flush=True)
            received += 1
        sub.undeclare()
    finally:
        session.close()
    if args.count is not None and received < args.count and shutdown.signal is None:
        log.warning("echo: %d of %d message(s) before the timeout", received, args.count)
        return EXIT_FAILED
    return EXIT_OK


# -- sim ---------------------------------------------------------------------------------


#: SimCamera's config fields -> the options of the sim commands that set them
_SIM_OPTION = {
    "camera.profile": "--profile",
    "camera.seed": "--seed",
    "camera.sensor": "--sensor",
    "camera.width": "--width",
    "camera.height": "--height",
    "camera.scene": "--scene",
}


def _sim_config_error(e: ConfigError) -> ConfigError:
    """A SimCamera ``ConfigError`` renamed to the command-line option that set it."""
    _, dot, rest = e.field.partition(".scene.")
    if dot:  # camera.scene.<key>: a parameter of --scene FILE
        return ConfigError(f"--scene.{rest}", e.problem)
    return ConfigError(_SIM_OPTION.get(e.field, e.field), e.problem)


def _sim_camera_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    if (args.width is None) != (args.height is None):
        raise ConfigError("--width", "give --width and --height together")
    kwargs: dict[str, Any] = {}
    if args.sensor is not None:
        kwargs["sensor"] = args.sensor
    if args.width is not None:
        kwargs["width"], kwargs["height"] = args.width, args.height
    if args.seed < 0:
        raise ConfigError("--seed", f"must be an integer >= 0, got {args.seed}")
    if args.scene is not None:
        from sim_drivers.scene import load_scene_file

        kwargs["scene"] = load_scene_file(args.scene)
    return kwargs


def _sim_profiles(allow_all: bool) -> list[str]:
    from sim_drivers.camera import scene_profiles

    names = list(scene_profiles())
    return [*names, "all"] if allow_all else names


def _check_profile(profile: str, allow_all: bool) -> None:
    names = _sim_profiles(allow_all)
    if profile not in names:
        raise ConfigError("--profile", f"unknown profile {profile!r} (available: {', '.join(names)})")


def _parse_list(option: str, text: str, n: int | None = None) -> list[str]:
    items = [t.strip() for t in text.split(",")]
    if any(not t for t in items) or (n is not None and len(items) != n):
        want = f"{n} comma-separated values" if n else "comma-separated values"
        raise ConfigError(option, f"expected {want}, got {text!r}")
    return items


def cmd_sim_export(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    from sim_drivers import export

    _check_profile(args.profile, allow_all=True)
    if args.n < 1:
        raise ConfigError("--n", f"must be at least 1 image, got {args.n}")
    kwargs = _sim_camera_kwargs(args)
    try:
        split = [float(v) for v in _parse_list("--split", args.split, 3)]
    except ValueError:
        raise ConfigError("--split", f"expected three numbers train,val,test, got {args.split!r}") from None
    formats = _parse_list("--formats", args.formats)
    if args.workers < 1:
        raise ConfigError("--workers", f"must be at least 1, got {args.workers}")
    if args.min_instance_px is not None and args.min_instance_px < 1:
        raise ConfigError("--min-instance-px", f"must be at least 1, got {args.min_instance_px}")
    try:
        summary = export.export_dataset(
            args.profile,
            args.n,
            args.out,
            seed=args.seed,
            split=split,
            camera_kwargs=kwargs,
            progress=not args.quiet,
            formats=formats,
            min_instance_px=args.min_instance_px or export.MIN_INSTANCE_PX,
            workers=args.workers,
            overwrite=args.overwrite,
        )
    except ConfigError as e:
        raise _sim_config_error(e) from None
    except FileExistsError:
        raise ConfigError(
            "--out", f"{args.out} already holds an export; choose a new directory or pass --overwrite"
        ) from None
    except ValueError as e:  # export_dataset's "<argument>: <problem>", e.g. the split's sum
        field, _, problem = str(e).partition(": ")
        known = field in ("profile", "n", "seed", "split", "formats", "workers")
        raise ConfigError(f"--{field}" if known else "sim export", problem if known else str(e)) from None
    sizes = ", ".join(f"{k} {v}" for k, v in summary.split_sizes.items() if v)
    classes = ", ".join(f"{k} {v}" for k, v in summary.class_counts.items()) or "none"
    iou = (
        ""
        if summary.polygon_iou_mean is None
        else f"; YOLO polygon IoU mean {summary.polygon_iou_mean:.4f}, min {summary.polygon_iou_min:.4f}"
    )
    print(
        f"harvestd sim export: {summary.n_images} images ({sizes}), {summary.n_instances} instances "
        f"({classes}), {summary.skipped_small} under {args.min_instance_px or export.MIN_INSTANCE_PX} px "
        f"left out{iou}; {summary.seconds:.1f} s, {summary.images_per_s:.2f} images/s -> {summary.out_dir}",
        flush=True,
    )
    return EXIT_OK


def cmd_sim_snapshot(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    import cv2

    from sim_drivers.camera import SimCamera
    from sim_drivers.snapshot import snapshot

    _check_profile(args.profile, allow_all=False)
    kwargs = _sim_camera_kwargs(args)
    if args.seq < 0:
        raise ConfigError("--seq", f"must be an integer >= 0, got {args.seq}")
    out = Path(args.out)
    if not out.parent.is_dir():
        raise ConfigError("--out", f"{out.parent} is not a directory")
    if not cv2.haveImageWriter(str(out)):
        raise ConfigError("--out", f"cannot write images of type {out.suffix or '(no suffix)'!r}; use .png")
    try:
        camera = SimCamera(name="snapshot", profile=args.profile, seed=args.seed, realtime=False, **kwargs)
    except ConfigError as e:
        raise _sim_config_error(e) from None
    try:
        image = snapshot(camera, args.seq, out)
    except OSError as e:
        raise ConfigError("--out", str(e)) from None
    h, w = image.shape[:2]
    print(f"harvestd sim snapshot: {args.profile} seed {args.seed} frame {args.seq}, {w}x{h} -> {out}")
    return EXIT_OK


def cmd_sim_record(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    from sim_drivers import rs_recording

    _check_profile(args.profile, allow_all=False)
    if args.frames < 1:
        raise ConfigError("--frames", f"must be at least 1 frame, got {args.frames}")
    if not 1 <= args.fps <= 1000:
        raise ConfigError("--fps", f"must be a whole frame rate in 1..1000, got {args.fps}")
    out = Path(args.out)
    if out.suffix != ".db3":
        raise ConfigError("OUT", f"{out} must end with .db3 (librealsense 2.59 writes rosbag2 only)")
    if not out.parent.is_dir():
        raise ConfigError("OUT", f"{out.parent} is not a directory")
    kwargs = {"profile": args.profile, "seed": args.seed, "fps": args.fps, **_sim_camera_kwargs(args)}
    try:
        summary = rs_recording.record(
            out,
            kwargs,
            args.frames,
            progress=not args.quiet,
            overwrite=args.overwrite,
            cancel=shutdown.event.is_set,
        )
    except ConfigError as e:
        raise _sim_config_error(e) from None
    except FileExistsError:
        raise ConfigError("OUT", f"{out} exists; choose another file or pass --overwrite") from None
    except (ImportError, ValueError) as e:  # no pyrealsense2; record()'s "<argument>: <problem>"
        raise ConfigError("sim record", str(e)) from None
    k = summary.intrinsics
    ended = f" (stopped early: {summary.ended})" if summary.ended else ""
    print(
        f"harvestd sim record: {summary.n_frames} frames {k.width}x{k.height} @ {summary.fps} fps of "
        f"{args.profile} seed {args.seed}{ended}, depth scale {summary.depth_scale:g} m, serial "
        f"{summary.serial}; {summary.bytes / 1e6:.1f} MB in {summary.seconds:.1f} s -> {summary.path}",
        flush=True,
    )
    return EXIT_OK


_SIM_COMMANDS: dict[str, Callable[[argparse.Namespace, _Shutdown], int]] = {
    "export": cmd_sim_export,
    "snapshot": cmd_sim_snapshot,
    "record": cmd_sim_record,
}


def cmd_sim(args: argparse.Namespace, shutdown: _Shutdown) -> int:
    return _SIM_COMMANDS[args.sim_command](args, shutdown)


_COMMANDS: dict[str, Callable[[argparse.Namespace, _Shutdown], int]] = {
    "run": cmd_run,
    "arm": cmd_arm,
    "demo": cmd_demo,
    "echo": cmd_echo,
    "devices": lambda args, shutdown: devices.cmd_devices(args),
    "calibrate": calibrate.cmd_calibrate,
    "sim": cmd_sim,
    "eval": lambda args, shutdown: {
        "tea": eval_tea.cmd_eval_tea,
        "flower": eval_flower.cmd_eval_flower,
        "corn": eval_corn.cmd_eval_corn,
        "replay": eval_replay.cmd_eval_replay,
    }.get(args.eval_command, eval_seg.cmd_eval)(args),
}


def console_main() -> None:
    """The ``harvestd`` console script: :func:`main`, then exit with its status.

    The process ends with ``os._exit`` after flushing, not through the interpreter's
    shutdown, so that the exit status is the command's own. At static destruction
    Open3D's memory statistics exit with status 1 when a tensor is still allocated,
    and one still is when a daemon thread (a camera read or a Zenoh callback that
    outlived its bounded join) holds a rendered image: the eye-in-hand demo once
    ended with its report printed and status 1 that way.
    """
    rc = main()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing left to flush to
            pass
    os._exit(rc)


def main(argv: Sequence[str] | None = None) -> int:
    """The ``harvestd`` command line; returns the exit status (tests call it in-process)."""
    args = build_parser().parse_args(argv)
    level = getattr(args, "log_level", None) or (
        "info" if args.command in ("run", "arm") else "warning"
    )
    logging.basicConfig(
        level=level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    shutdown = _Shutdown()
    shutdown.install()
    try:
        return _COMMANDS[args.command](args, shutdown)
    except ConfigError as e:
        print(f"harvestd: config error: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_CONFIG
    except DriverError as e:
        # Only the arm client gets here (an arm it cannot open at start-up); the
        # perception service retries its camera instead.
        print(f"harvestd: device error: {' '.join(str(e).split())}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        shutdown.restore()
