"""The perception service: camera → pipeline → Zenoh, with a newest-frame policy.

Two threads do the work. The *capture* thread reads the camera continuously into a
one-slot mailbox that always holds the newest frame; a frame overwritten before it
was processed is counted ``frames_dropped_stale``. (With ``service.capture:
on_demand``, and by default for a camera whose frames are made on the host as they
are read — the simulator in real time — it reads one frame each time the process
thread is ready for one instead: reading ahead would only take CPU from the
pipeline.) The *process* thread takes the
newest frame, drops it if it is already older than ``service.max_frame_age_s`` by the
host clock (``frames_dropped_old``), runs the pipeline and publishes one
``harvestd.targets/1`` message per processed frame, even when it found nothing, on
``harvestd/<robot>/<camera>/targets``. A third thread publishes ``harvestd.status/1``
on ``.../status`` every ``service.status_period_s`` and on every change of state.

With ``service.camera_pose: arm`` the service also subscribes to the arm's state
(``harvestd/<robot>/arm/state``) and gives each frame its pose before the pipeline
sees it: the tool pose interpolated at the frame's host stamp times the hand-eye
``arm_client.T_tool_camera`` (``fixed``: ``arm_client.T_base_camera``; ``driver``:
the frame as the driver made it). A frame with no arm state close enough around it
is processed unposed and counted ``frames_unposed``.

Device errors never end the service: a ``FrameTimeout`` is counted and reading goes
on; any other driver error closes the camera and reopens it with exponential
back-off (``service.reconnect``) while the status says ``reconnecting``. A pipeline
exception costs one frame (``pipeline_errors``) and is reported in the status.

With ``service.record.dir`` set, a fourth thread writes the frames the pipeline is
given, as it is given them (posed), at most one every ``service.record.every_s``, into
a new session folder (drivers/recording.py) that the ``replay`` camera plays back,
with the targets message published for each (``targets.jsonl``), the arm client's
events heard meanwhile (``arm_events.jsonl``) and the config (``config.yaml``):
``frames_recorded``; ``record_dropped`` when the disk falls behind (the pipeline never
waits for it); a write that fails (``record_errors``) or a full session
(``service.record.max_frames`` / ``max_mb``, or its disk down to ``min_free_mb``) ends
the recording, not the service.

The status ``error`` is the most recent problem (``camera <name>: ...``, ``pipeline:
frame seq <n>: ...``); every error appears in at least one status, and while the
service runs it is cleared after a status period without a new one.

Once the service is stopped its counters add up::

    frames_captured == frames_processed + frames_dropped_stale + frames_dropped_old
                       + pipeline_errors + publish_errors
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import queue
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from drivers.errors import ConfigError, DriverError, FrameRejected, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.recording import CONFIG, RecordingError, RecordingWriter, session_dir
from drivers.types import Pose, RGBDFrame
from service import planning
from service.bus import Bus, arm_events_key, arm_state_key, status_key, targets_key
from service.config import Config, dump_text

if TYPE_CHECKING:
    from pipeline.target import FrameResult

log = logging.getLogger(__name__)

STATUS_SCHEMA = "harvestd.status/1"

#: counters every status message carries, in this order
COUNTERS = (
    "frames_captured",
    "frames_processed",
    "frames_dropped_stale",
    "frames_dropped_old",
    "frames_repeated",
    "frames_unposed",
    "views_forgotten",
    "masks_duplicate",
    "poses_rejected",
    "arm_states_invalid",
    "read_timeouts",
    "frames_rejected",
    "disconnects",
    "open_failures",
    "reconnects",
    "pipeline_errors",
    "publish_errors",
    "targets_published",
    "frames_recorded",
    "record_dropped",
    "record_errors",
)

#: frames waiting for the recording's writer; a frame that finds this many is not recorded
_RECORD_QUEUE = 8

#: how many recent frames the latency percentiles and rates are computed over
_WINDOW = 300
_RATE_WINDOW_S = 2.0


class FramePipeline(Protocol):
    """What the service needs of :class:`pipeline.core.Pipeline`."""

    def process(self, frame: RGBDFrame) -> FrameResult: ...


def node_name(camera: str) -> str:
    """The liveliness node name of the perception service of ``camera``."""
    return f"{camera}-perception"


class NewestFrame:
    """A one-slot mailbox: :meth:`put` replaces, :meth:`take` waits for a frame.

    Holding only the newest frame bounds latency when the pipeline is slower than
    the camera: the process thread never works through a backlog of old frames.
    """

    def __init__(self) -> None:
        self._frame: RGBDFrame | None = None
        self._cond = threading.Condition()

    def put(self, frame: RGBDFrame) -> bool:
        """Store ``frame``; True when it overwrote one that was never taken."""
        with self._cond:
            overwrote = self._frame is not None
            self._frame = frame
            self._cond.notify()
        return overwrote

    def take(self, timeout_s: float) -> RGBDFrame | None:
        """The newest frame, or None when none arrived within ``timeout_s``."""
        with self._cond:
            if self._frame is None:
                self._cond.wait(timeout_s)
            frame, self._frame = self._frame, None
        return frame

    def clear(self) -> bool:
        """Discard the frame held, if any; True when there was one."""
        with self._cond:
            had, self._frame = self._frame is not None, None
        return had


class _Rate:
    """Events per second over the last ``_RATE_WINDOW_S`` seconds (monotonic clock)."""

    def __init__(self) -> None:
        self._t: deque[tuple[float, int]] = deque(maxlen=_WINDOW)

    def tick(self, now: float, n: int = 1) -> None:
        self._t.append((now, n))

    def hz(self, now: float) -> float:
        start = now - _RATE_WINDOW_S
        return sum(n for t, n in self._t if t >= start) / _RATE_WINDOW_S


def _percentiles(values: deque[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    p50, p95 = np.percentile(np.fromiter(values, dtype=np.float64), [50, 95])
    return round(float(p50), 3), round(float(p95), 3)


class PerceptionService:
    """Runs one camera through the pipeline and publishes its targets and status.

    ``bus`` must be open; the service declares its publishers on :meth:`start` and
    never closes the bus (its owner does, after :meth:`stop`). ``camera`` must be
    closed: the service opens it in its capture thread, so a camera that is not
    there at start-up is retried like one that went away.
    """

    def __init__(self, cfg: Config, bus: Bus, camera: RGBDCamera, pipeline: FramePipeline) -> None:
        self.cfg = cfg
        self.bus = bus
        self.camera = camera
        self.pipeline = pipeline
        self.camera_name = cfg.camera.name
        self.node = node_name(cfg.camera.name)
        self.counters: dict[str, int] = dict.fromkeys(COUNTERS, 0)
        self._lock = threading.Lock()
        self._status_lock = threading.Lock()
        self._stop = threading.Event()
        self._state_changed = threading.Event()
        self._mailbox = NewestFrame()
        self._want = threading.Event()  # on demand: the process thread is ready for a frame
        self._processing_over = threading.Event()  # the process thread has returned
        self._on_demand = False
        self._state = "stopped"
        self._error: str | None = None
        self._error_reported = True
        self._device: dict[str, Any] = {}
        self._latency_ms: deque[float] = deque(maxlen=_WINDOW)
        self._pipeline_ms: deque[float] = deque(maxlen=_WINDOW)
        self._rates = {"capture": _Rate(), "process": _Rate(), "targets": _Rate()}
        self._threads: list[threading.Thread] = []
        self._started_at = 0.0
        self._targets_pub = None
        self._status_pub = None
        # camera_pose: arm -- the arm's states in stamp order: (host_stamp_ns, T_base_tool, moving)
        self._arm_poses: deque[tuple[int, Pose, bool]] = deque()
        self._arm_cond = threading.Condition()
        self._forget = threading.Event()  # service.forget_views_on_pick: a pick happened
        ac = cfg.arm_client
        self._T_base_camera = None if ac.T_base_camera is None else np.reshape(ac.T_base_camera, (4, 4))
        self._T_tool_camera = None if ac.T_tool_camera is None else np.reshape(ac.T_tool_camera, (4, 4))
        # service.record: the session's writer (None: not recording) and its queue
        self._recorder: RecordingWriter | None = None
        self._record_path: str | None = None  # this start's session folder
        # ("frame", RGBDFrame) or ("targets", message), in the order they happened
        self._record_queue: queue.Queue[tuple[str, Any]] = queue.Queue(4 * _RECORD_QUEUE)
        self._record_last = -math.inf  # monotonic time of the last frame queued
        self._record_until = math.inf  # stopping: frames still queued after this are let go

    # -- lifecycle -----------------------------------------------------------------

    def start(self) -> None:
        """Declare the publishers and start the capture, process and status threads."""
        if self._threads:
            raise RuntimeError("PerceptionService.start: already started")
        robot = self.cfg.robot
        self._targets_pub = self.bus.publisher(targets_key(robot, self.camera_name))
        self._status_pub = self.bus.publisher(status_key(robot, self.camera_name))
        if self.cfg.service.camera_pose == "arm":
            self.bus.subscribe(
                arm_state_key(robot), self._on_arm_state, self._on_bad_arm_state, "harvestd.arm_state/1"
            )
        if self.cfg.service.forget_views_on_pick or self.cfg.service.record.dir is not None:
            self.bus.subscribe(arm_events_key(robot), self._on_arm_event, None, "harvestd.arm_event/1")
        self._stop.clear()
        self._want.clear()
        self._processing_over.clear()
        mode = self.cfg.service.capture
        self._on_demand = mode == "on_demand" or (mode == "auto" and bool(self.camera.made_on_read))
        self._started_at = time.monotonic()
        self._record_until = math.inf
        loops = [
            ("capture", self._capture_loop),
            ("process", self._process_loop),
            ("status", self._status_loop),
        ]
        rec = self.cfg.service.record
        if rec.dir is not None:
            self._recorder = self._start_recording(rec.dir)
            self._record_path = str(self._recorder.path)
            loops.append(("record", self._record_loop))
        self._set_state("starting")
        for name, target in loops:
            t = threading.Thread(target=target, name=f"{self.node}-{name}", daemon=True)
            self._threads.append(t)
            t.start()
        log.info("%s: started (robot %s)", self.node, robot)

    def stop(self, timeout_s: float | None = None) -> None:
        """Stop the threads, close the camera and publish a final ``stopped`` status.

        ``timeout_s`` bounds the wait for the threads (default: the read timeout plus a
        margin, the longest a camera read should block, but at most 1.5 s so that a
        SIGTERM is done within 2 s even with a driver that ignores its timeout; such a
        thread is left behind as a daemon and the camera is closed when it returns).
        """
        if not self._threads:
            return
        self._set_state("stopping")
        wait = timeout_s if timeout_s is not None else min(self.cfg.service.read_timeout_s + 0.5, 1.5)
        deadline = time.monotonic() + wait
        self._record_until = deadline - 0.2  # the writer's last frame must end before the deadline
        self._stop.set()
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                log.warning("%s: thread %s did not stop within %.1f s", self.node, t.name, wait)
        self._threads.clear()
        while True:  # queued for the recording after its writer had finished
            try:
                kind, _ = self._record_queue.get_nowait()
            except queue.Empty:
                break
            if kind == "frame":
                self._count("record_dropped")
        # A frame captured but never processed is stale by now: count it so that the
        # counters add up.
        if self._mailbox.clear():
            self._count("frames_dropped_stale")
        self._set_state("stopped")
        log.info("%s: stopped %s", self.node, self._counters_text())

    @property
    def state(self) -> str:
        return self._state

    def wait_matched(self, timeout_s: float) -> bool:
        """True once a remote subscriber of the targets key is known (after start)."""
        if self._targets_pub is None:
            return False
        return self._targets_pub.wait_matched(timeout_s)

    def summary(self) -> dict[str, Any]:
        """State, last error, counters, rates and latency: the body of a status message."""
        now = time.monotonic()
        with self._lock:  # the deques are appended to by the worker threads
            counters = dict(self.counters)
            lat50, lat95 = _percentiles(self._latency_ms)
            pipe50, pipe95 = _percentiles(self._pipeline_ms)
            rates = {k: round(r.hz(now), 3) for k, r in self._rates.items()}
        return {
            "state": self._state,
            "error": self._error,
            "recording": self._record_path,
            "uptime_s": round(now - self._started_at, 3) if self._started_at else 0.0,
            "device": dict(self._device),
            "counters": counters,
            "rates_hz": rates,
            "latency_ms": {
                "capture_to_publish_p50": lat50,
                "capture_to_publish_p95": lat95,
                "pipeline_p50": pipe50,
                "pipeline_p95": pipe95,
            },
        }

    def status_message(self) -> dict[str, Any]:
        """The ``harvestd.status/1`` message of this moment."""
        s = self.summary()
        return {
            "schema": STATUS_SCHEMA,
            "robot": self.cfg.robot,
            "node": self.node,
            "camera": self.camera_name,
            "stamp_ns": time.time_ns(),
            "state": s["state"],
            "error": s["error"],
            "device": s["device"],
            "counters": s["counters"],
            "rates_hz": s["rates_hz"],
            "latency_ms": s["latency_ms"],
        }

    # -- bookkeeping ---------------------------------------------------------------

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def _counters_text(self) -> str:
        with self._lock:
            return " ".join(f"{k}={v}" for k, v in self.counters.items() if v)

    def _set_error(self, text: str) -> None:
        self._error = text
        self._error_reported = False

    def _set_state(self, state: str) -> None:
        # Once stopping, only "stopped" may follow: a late reopen must not say "running".
        if state == self._state or (self._state == "stopping" and state != "stopped"):
            return
        self._state = state
        self._publish_status()

    def _publish_status(self) -> None:
        if self._status_pub is None:
            return
        # One at a time, so that the final "stopped" is also the last one sent.
        with self._status_lock:
            # An error is reported at least once; while running it is cleared after a
            # status period without a new one, so "error" means "recent".
            if self._error_reported and self._state == "running":
                self._error = None
            self._error_reported = True
            msg = self.status_message()
            try:
                self._status_pub.put(msg)
            except Exception as e:  # a dying session must not take the service with it
                log.warning("%s: status not published: %s", self.node, e)

    # -- threads -------------------------------------------------------------------

    def _status_loop(self) -> None:
        period = self.cfg.service.status_period_s
        while not self._stop.wait(period):
            self._publish_status()

    def _backoff_s(self, attempt: int) -> float:
        b = self.cfg.service.reconnect
        return min(b.initial_s * b.factor**attempt, b.max_s)

    def _capture_loop(self) -> None:
        timeout = self.cfg.service.read_timeout_s
        attempt = 0  # failed opens since the last good one: the back-off exponent
        opened_before = False
        last: tuple[int, int] | None = None  # (stamp_ns, seq) of the last frame taken
        session_stamp = -1  # newest device stamp since the camera was (re)opened
        try:
            while not self._stop.is_set():
                if not self.camera.is_open:
                    try:
                        self.camera.open()
                    except Exception as e:
                        self._count("open_failures")
                        delay = self._backoff_s(attempt)
                        attempt += 1
                        self._device_failed(f"cannot open: {_describe(e)}", delay, e)
                        self._stop.wait(delay)
                        continue
                    attempt = 0
                    self._device = self._device_info()
                    self._device["capture"] = "on_demand" if self._on_demand else "continuous"
                    if opened_before:
                        self._count("reconnects")
                        log.info("%s: camera %s reopened", self.node, self.camera_name)
                    else:
                        log.info(
                            "%s: camera %s open (%s %s)",
                            self.node,
                            self.camera_name,
                            self._device.get("model", self._device.get("type", "?")),
                            self._device.get("serial", ""),
                        )
                    opened_before = True
                    self._set_state("running")
                    # A new session may restart the device clock: only an exact repeat
                    # of the last frame is refused across a reopen.
                    session_stamp = -1
                if self._on_demand and not self._want.wait(0.05):
                    continue  # the pipeline is busy: nothing to read for yet
                try:
                    frame = self.camera.read(timeout)
                except FrameTimeout as e:
                    self._count("read_timeouts")
                    self._set_error(f"camera {self.camera_name}: {_describe(e)}")
                    continue
                except FrameRejected as e:  # one bad frame, not a bad device
                    self._count("frames_rejected")
                    self._set_error(f"camera {self.camera_name}: {_describe(e)}")
                    log.info("%s: %s", self.node, e)
                    continue
                except Exception as e:
                    self._count("disconnects")
                    delay = self._backoff_s(0)
                    attempt = 1  # a reopen that fails next waits one step longer
                    self._device_failed(_describe(e), delay, e)
                    self._close_camera()
                    self._stop.wait(delay)
                    continue
                key = (frame.stamp_ns, frame.seq)
                if key == last or frame.stamp_ns <= session_stamp:
                    # The interface promises never to return a frame twice; a driver
                    # that does must not make the service publish a stale result.
                    self._count("frames_repeated")
                    continue
                last, session_stamp = key, frame.stamp_ns
                with self._lock:
                    self.counters["frames_captured"] += 1
                    self._rates["capture"].tick(time.monotonic())
                self._want.clear()
                if self._mailbox.put(frame):
                    self._count("frames_dropped_stale")
        finally:
            self._close_camera()

    def _device_failed(self, text: str, delay_s: float, e: BaseException) -> None:
        self._set_error(f"camera {self.camera_name}: {text}")
        if self._state != "reconnecting":
            log.warning(
                "%s: camera %s: %s; reconnecting (next try in %.2f s)",
                self.node,
                self.camera_name,
                text,
                delay_s,
                exc_info=not isinstance(e, DriverError),
            )
        self._set_state("reconnecting")

    def _close_camera(self) -> None:
        try:
            self.camera.close()
        except Exception as e:  # closing a device that went away may fail too
            log.debug("%s: camera close: %s", self.node, e)

    def _device_info(self) -> dict[str, Any]:
        try:
            info = self.camera.info()
        except Exception as e:
            return {"error": f"info() failed: {_describe(e)}"}
        # info() is free-form; the status is JSON, so keep only what serialises.
        kept = {}
        for k, v in info.items():
            try:
                json.dumps(v, allow_nan=False)
            except (TypeError, ValueError):
                continue
            kept[str(k)] = v
        return kept

    # -- camera poses ----------------------------------------------------------------

    def _on_arm_state(self, msg: dict[str, Any], sample: Any) -> None:
        if msg["robot"] != self.cfg.robot:
            return
        try:
            rotation = planning.rotation_from_quaternion(msg["tcp_pose"]["quaternion_xyzw"], "tcp_pose")
            pose = Pose(msg["tcp_pose"]["position"], rotation)
        except (ValueError, planning.PlanningError) as e:
            self._on_bad_arm_state(e, sample)
            return
        t = int(msg["host_stamp_ns"])
        sv = self.cfg.service
        horizon_ns = int((sv.max_frame_age_s + 2.0 * sv.camera_pose_max_gap_s) * 1e9)
        with self._arm_cond:
            if not self._arm_poses or t > self._arm_poses[-1][0]:
                self._arm_poses.append((t, pose, bool(msg["moving"])))
            while self._arm_poses and self._arm_poses[0][0] < t - horizon_ns:
                self._arm_poses.popleft()
            self._arm_cond.notify_all()

    def _on_arm_event(self, msg: dict[str, Any], sample: Any) -> None:
        if msg["robot"] != self.cfg.robot:
            return
        if self._recorder is not None:
            try:
                self._record_queue.put_nowait(("event", msg))
            except queue.Full:
                log.debug("%s: recording: arm event %s not kept (queue full)", self.node, msg["event"])
        if msg["event"] == "executed" and self.cfg.service.forget_views_on_pick:
            self._forget.set()  # the process thread forgets before its next frame

    def _on_bad_arm_state(self, e: BaseException, _sample: Any) -> None:
        self._count("arm_states_invalid")
        self._set_error(f"arm state: {_describe(e)}")

    def _posed(self, frame: RGBDFrame) -> RGBDFrame:
        """``frame`` with its pose from ``service.camera_pose`` (see the config)."""
        source = self.cfg.service.camera_pose
        if source == "driver":
            return frame
        if source == "fixed":
            return dataclasses.replace(frame, T_world_camera=self._T_base_camera)
        gap_ns = int(self.cfg.service.camera_pose_max_gap_s * 1e9)
        t = frame.host_stamp_ns
        with self._arm_cond:  # wait for the arm state after the frame, to interpolate
            self._arm_cond.wait_for(
                lambda: self._stop.is_set() or (self._arm_poses and self._arm_poses[-1][0] >= t),
                gap_ns / 1e9,
            )
            samples = list(self._arm_poses)
        tool = None
        if samples and samples[0][0] <= t <= samples[-1][0]:  # between two states: interpolate
            tool = planning.interpolate_pose([(ts, pose) for ts, pose, _ in samples], t, gap_ns)
        elif samples:  # before the first or after the last: only an arm standing still holds
            ts, pose, moving = samples[0] if t < samples[0][0] else samples[-1]
            tool = pose if abs(t - ts) <= gap_ns and not moving else None
        if tool is None:
            self._count("frames_unposed")
            self._set_error(
                f"camera {self.camera_name}: frame seq {frame.seq} unposed: no arm state within "
                f"{self.cfg.service.camera_pose_max_gap_s} s of it on {arm_state_key(self.cfg.robot)}"
            )
            return dataclasses.replace(frame, T_world_camera=None)
        return dataclasses.replace(frame, T_world_camera=tool.matrix @ self._T_tool_camera)

    def _process_loop(self) -> None:
        try:
            self._process_frames()
        finally:
            self._processing_over.set()

    def _process_frames(self) -> None:
        max_age_ns = int(self.cfg.service.max_frame_age_s * 1e9)
        robot = self.cfg.robot
        while not self._stop.is_set():
            self._want.set()  # on demand: read me one (set again each time round: no lost wake-up)
            frame = self._mailbox.take(0.05)
            if frame is None:
                continue
            if time.time_ns() - frame.host_stamp_ns > max_age_ns:
                self._count("frames_dropped_old")
                continue
            if self._forget.is_set():
                self._forget.clear()
                forget = getattr(self.pipeline, "forget_views", None)
                if forget is not None:
                    forget()
                    self._count("views_forgotten")
            t0 = time.perf_counter()
            try:
                frame = self._posed(frame)
                recorded = self._record(frame)
                result = self.pipeline.process(frame)
                msg = result.to_message(robot, self.camera_name, 0)
            except Exception as e:
                self._count("pipeline_errors")
                self._set_error(f"pipeline: frame seq {frame.seq}: {_describe(e)}")
                log.warning("%s: pipeline failed on frame seq %d", self.node, frame.seq, exc_info=True)
                continue
            pipeline_ms = (time.perf_counter() - t0) * 1e3
            msg["publish_stamp_ns"] = stamp = time.time_ns()
            try:
                self._targets_pub.put(msg)
            except Exception as e:  # includes a message that fails its schema
                self._count("publish_errors")
                self._set_error(f"publish: frame seq {frame.seq}: {_describe(e)}")
                log.warning("%s: targets of frame seq %d not published: %s", self.node, frame.seq, e)
                continue
            if recorded:
                self._record_targets(msg)
            n = len(msg["targets"])
            now = time.monotonic()
            # the segmenter's masks dropped as another's duplicate (pipeline.segmenter.mask_nms_iou)
            dup = getattr(getattr(self.pipeline, "segmenter", None), "duplicates_dropped", None)
            # instances the pipeline gave no target (the flower profile's, pipeline.core)
            rejected = getattr(self.pipeline, "poses_rejected", None)
            with self._lock:
                if isinstance(dup, int):
                    self.counters["masks_duplicate"] = dup
                if isinstance(rejected, int):
                    self.counters["poses_rejected"] = rejected
                self.counters["frames_processed"] += 1
                self.counters["targets_published"] += n
                self._latency_ms.append((stamp - frame.host_stamp_ns) / 1e6)
                self._pipeline_ms.append(pipeline_ms)
                self._rates["process"].tick(now)
                self._rates["targets"].tick(now, n)

    # -- recording ---------------------------------------------------------------

    def _start_recording(self, parent: Any) -> RecordingWriter:
        rec = self.cfg.service.record
        camera = {"name": self.camera_name, **self.cfg.camera.params()}
        try:
            writer = RecordingWriter(
                session_dir(parent, self.camera_name),
                camera,
                rec.max_frames,
                int(rec.max_mb * 1e6),
                int(rec.min_free_mb * 1e6),
            )
        except RecordingError as e:
            raise ConfigError("service.record.dir", str(e)) from None
        try:
            writer.write_text(CONFIG, dump_text(self.cfg))
        except RecordingError as e:
            writer.close()
            raise ConfigError("service.record.dir", str(e)) from None
        log.info("%s: recording frames to %s (one every %g s at most)", self.node, writer.path, rec.every_s)
        return writer

    def _record(self, frame: RGBDFrame) -> bool:
        """Queue ``frame`` for the recording if it is due (``service.record.every_s``);
        True when it was queued."""
        writer = self._recorder
        if writer is None or writer.full:
            return False
        now = time.monotonic()
        if now - self._record_last < self.cfg.service.record.every_s:
            return False
        self._record_last = now
        if self._record_queue.qsize() >= 2 * _RECORD_QUEUE:  # the disk is behind (a frame, its targets)
            self._count("record_dropped")
            return False
        self._record_queue.put_nowait(("frame", frame))  # room left: only this thread adds frames
        return True

    def _record_targets(self, msg: dict[str, Any]) -> None:
        """Queue the targets message published for a queued frame (small: always room)."""
        try:
            self._record_queue.put_nowait(("targets", msg))
        except queue.Full:
            log.debug("%s: recording: targets of frame seq %s not kept (queue full)", self.node, msg["seq"])

    def _record_loop(self) -> None:
        """Write the queued frames; after the stop, those still queued, as long as the
        stop's deadline allows (the rest are ``record_dropped``); then close the session."""
        try:
            self._write_queued()
        finally:
            writer, self._recorder = self._recorder, None
            if writer is not None:
                writer.close()
                log.info("%s: recorded %d frame(s) in %s", self.node, writer.frames, writer.path)

    def _write_queued(self) -> None:
        full_said = False
        while True:
            try:
                kind, item = self._record_queue.get(timeout=0.05)
            except queue.Empty:
                # stopping: done once the frame in the pipeline has queued its targets too
                if self._stop.is_set() and (
                    self._processing_over.is_set() or time.monotonic() > self._record_until
                ):
                    return
                continue
            writer = self._recorder
            if writer is None:
                continue  # the recording ended: what is queued is let go
            try:
                if kind == "targets":
                    writer.write_targets(item)  # only for a frame it wrote
                    continue
                if kind == "event":
                    writer.write_event(item)
                    continue
                if time.monotonic() > self._record_until:
                    self._count("record_dropped")  # stopping, and no time left to write it
                    continue
                written = writer.write(item)
            except RecordingError as e:
                self._count("record_errors")
                self._set_error(f"record: {e}")
                log.warning("%s: recording stopped: %s", self.node, e)
                writer.close()
                self._recorder = None
                continue
            if written:
                self._count("frames_recorded")
            elif not full_said:  # full: no more frames, the targets of those written still go in
                full_said = True
                log.warning(
                    "%s: recording full at %s (service.record): no more frames are recorded in %s "
                    "(%d frames, %.0f MB)",
                    self.node,
                    writer.full,
                    writer.path,
                    writer.frames,
                    writer.bytes / 1e6,
                )


def _describe(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
