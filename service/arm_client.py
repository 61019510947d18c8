"""The arm client: targets from the bus in, checked linear moves of the arm out.

``ArmClient`` subscribes to ``harvestd/<robot>/<camera>/targets``, drops malformed,
stale and unusable messages with a counted reason, transforms the targets into the
robot ``base`` frame, chooses one, plans pre-approach -> approach -> retreat
(:mod:`service.planning`), checks every pose and segment against the configured
workspace box and the speed / acceleration limits, and commands the
:class:`~drivers.interfaces.Arm`. It publishes ``harvestd.arm_event/1`` on
``harvestd/<robot>/arm/events`` and ``harvestd.arm_state/1`` on
``harvestd/<robot>/arm/state``, and stops the arm on shutdown and when its inputs go
stale while it moves. Whatever it is sent, it never commands a pose outside its box:
the only call of ``arm.move_linear`` re-checks the pose and the segment from the
arm's current position just before it.

Every message received is counted exactly once under one of :data:`MESSAGE_OUTCOMES`
(so ``received`` is their sum). Rejections publish a ``rejected`` event, except
``empty`` (a frame with nothing to pick is normal), ``superseded`` (a newer message
replaced it before the worker took it) and ``shutdown``; ``busy`` publishes at most
one event per executed target, so a 15 Hz camera does not flood the event key while
the arm moves, and counts the rest.

Threads: Zenoh's callback thread does only the cheap checks and hands the newest
usable message to one worker thread (a one-slot mailbox, newest wins), which plans
and executes; a monitor thread publishes the arm state every ``state_period_s`` and
runs the input watchdog.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, DriverError
from drivers.interfaces import Arm, ArmState
from drivers.types import Pose
from service import planning
from service.bus import Bus, Publisher, arm_events_key, arm_state_key, targets_key
from service.config import Config
from service.messages import MessageError

log = logging.getLogger(__name__)

EVENT_SCHEMA = "harvestd.arm_event/1"
STATE_SCHEMA = "harvestd.arm_state/1"
TARGETS_SCHEMA = "harvestd.targets/1"

#: each received message ends in exactly one of these counters
MESSAGE_OUTCOMES = (
    "malformed",  # not JSON, not the schema, or inconsistent (robot, camera, transform)
    "stale",  # older than max_age_s by the host clock
    "clock_skew",  # stamped more than max_age_s in the future: the clocks disagree
    "empty",  # no targets (counted, no event)
    "busy",  # arrived while a target was being planned or executed
    "superseded",  # replaced in the mailbox by a newer message (counted, no event)
    "shutdown",  # arrived while the client was stopping (counted, no event)
    planning.LIMITS,  # configured speed / acceleration beyond their limits
    planning.NO_TRANSFORM,  # no way to put the message's frame in base
    planning.OUT_OF_WORKSPACE,  # every target's plan leaves the workspace
    planning.STEM_UNSEEN,  # every other target is a tea shoot whose stem was not seen
    planning.STEM_CONTINUED,  # every other target's C was continued past its stem seen further than allowed
    planning.MASKS_DISAGREE,  # every other target's views disagreed on its mask
    planning.VIEWS_DISAGREE,  # every other target's fused pose is far from its views' own
    planning.POSE_RISK,  # every other target is a one-view pose its own figures say is likely wrong
    planning.LOW_SCORE,  # every other target's detection score is below min_score
    planning.JUST_PICKED,  # every other target is where the arm picked after its frame was taken
    planning.TRIED_HERE,  # every other target is where the arm has picked max_tries_per_place times
    planning.INVALID_TARGET,  # every target has broken geometry (zero approach, NaN)
    planning.ARM_OUTSIDE_WORKSPACE,  # the arm itself is outside the box: no move is safe
    "arm_error",  # the arm's state could not be read
    "internal_error",  # a bug; logged with its traceback
    "accepted",  # a target was chosen and its execution started
    "look_again",  # every target refused for its stem, the camera sent to look at one again
)
#: what became of accepted targets, and other activity
OTHER_COUNTERS = (
    "executed",
    "looked",  # a look again reached its pose and held it
    "observe",  # the arm went back to arm_client.observe_pose
    "aborted",
    "inputs_stale",  # watchdog trips
    "moves",  # move_linear calls
    "state_published",
    "state_errors",
)
_SILENT = {"empty", "superseded", "shutdown"}
#: a place looked at again (its target's action point in base) is not looked at again
#: while it is among the last ``LOOKED_KEEP`` looks, within this distance
LOOKED_RADIUS_M = 0.01
LOOKED_KEEP = 32


class ArmClient:
    """Consumes targets from the bus and drives ``arm`` (see the module docstring).

    Args:
        cfg: the service config; ``cfg.arm_client`` holds everything used here.
        bus: the node's bus; opened by :meth:`start` (and closed by :meth:`stop`)
            only when it is not open yet.
        arm: the arm model, not necessarily open.
        clock_ns: the host clock (epoch ns) used for message ages and event stamps.
    """

    def __init__(self, cfg: Config, bus: Bus, arm: Arm, clock_ns: Callable[[], int] = time.time_ns) -> None:
        self.cfg = cfg
        self.section = cfg.arm_client
        self.bus = bus
        self.arm = arm
        self.clock_ns = clock_ns
        ws = self.section.workspace
        self.box = planning.Box(np.array(ws.min), np.array(ws.max))
        self._T_base_camera = _matrix(self.section.T_base_camera)
        self._T_tool_camera = _matrix(self.section.T_tool_camera)

        self._lock = threading.Lock()
        self._wake = threading.Condition(self._lock)
        self._counters = dict.fromkeys(("received", *MESSAGE_OUTCOMES, *OTHER_COUNTERS), 0)
        self._pending: dict[str, Any] | None = None
        self._executing = False
        self._busy_event_sent = False
        self._abort_reason: str | None = None
        self._last_input = time.monotonic()
        self._last_event: dict[str, Any] | None = None
        self._history: deque[tuple[int, Pose]] = deque()
        self._looked: deque[np.ndarray] = deque(maxlen=LOOKED_KEEP)
        #: the action points (base) of the last executed targets and when they were done
        self._picked: deque[tuple[np.ndarray, int]] = deque(maxlen=LOOKED_KEEP)
        op = self.section.observe_pose
        self._observe = None if op is None else Pose.from_ur(op)
        self._last_move = time.monotonic()  # when the arm last finished a move
        self._at_observe = False  # known to stand at the observe pose (no move since)
        self._warned: set[str] = set()

        self._state = "new"  # new -> running -> stopping -> stopped
        self._stopping = threading.Event()
        self._opened_bus = False
        self._events: Publisher | None = None
        self._arm_state: Publisher | None = None
        self._threads: list[threading.Thread] = []
        self.keys: list[str] = []

    # -- public API -----------------------------------------------------------------

    @property
    def counters(self) -> dict[str, int]:
        """A snapshot of every counter (see :data:`MESSAGE_OUTCOMES`)."""
        with self._lock:
            return dict(self._counters)

    def summary(self) -> dict[str, Any]:
        """State, counters, the last event and the arm's info, JSON-ready."""
        with self._lock:
            return {
                "robot": self.cfg.robot,
                "state": "executing" if self._executing and self._state == "running" else self._state,
                "keys": list(self.keys),
                "counters": dict(self._counters),
                "last_event": None if self._last_event is None else dict(self._last_event),
                "workspace": {"min": self.box.lo.tolist(), "max": self.box.hi.tolist()},
                "arm": self.arm.info(),
            }

    def start(self) -> None:
        """Open the arm (and the bus if needed), declare publishers and subscribers,
        start the worker and the monitor. ``ConfigError`` for limits beyond their
        maxima; the arm's ``DriverError`` when it cannot be opened."""
        if self._state != "new":
            raise RuntimeError(f"arm client already {self._state}; make a new one to restart")
        s = self.section
        if planning.check_limits(s.speed_mps, s.accel_mps2, s.max_speed_mps, s.max_accel_mps2):
            raise ConfigError(
                "arm_client.speed_mps",
                f"speed {s.speed_mps} m/s / accel {s.accel_mps2} m/s^2 must be positive and "
                f"within max_speed_mps {s.max_speed_mps} / max_accel_mps2 {s.max_accel_mps2}",
            )
        self.arm.open()
        robot = self.cfg.robot
        try:
            try:
                self.bus.session  # noqa: B018 - raises when the bus is not open
            except RuntimeError:
                self.bus.open()
                self._opened_bus = True
            self._events = self.bus.publisher(arm_events_key(robot))
            self._arm_state = self.bus.publisher(arm_state_key(robot))
            self._sample_state()
        except BaseException:
            self.arm.close()
            raise
        self._last_input = time.monotonic()
        self._state = "running"
        for target, name in ((self._work, "worker"), (self._monitor, "monitor")):
            t = threading.Thread(target=target, name=f"arm-client-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        cameras = sorted(set(s.cameras))
        self.keys = [targets_key(robot, "*")] if "*" in cameras else [targets_key(robot, c) for c in cameras]
        for key in self.keys:
            self.bus.subscribe(
                key, self._guarded(self._on_targets), self._guarded(self._on_invalid), TARGETS_SCHEMA
            )
        log.info(
            "arm client: listening on %s, workspace %s..%s", ", ".join(self.keys), self.box.lo, self.box.hi
        )

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop the arm, publish ``stopped``, join the threads, close the arm (and the
        bus if :meth:`start` opened it). Safe to call twice and before ``start``."""
        with self._lock:
            if self._state in ("stopping", "stopped"):
                return
            started = self._state == "running"
            self._state = "stopping"
            self._abort_reason = self._abort_reason or "shutdown"
            self._stopping.set()
            self._wake.notify_all()
        self._stop_arm()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(0.05)
            # Keep commanding stops until the worker is out: a move it was about to start
            # when the first stop went out is stopped too.
            while t.is_alive() and time.monotonic() < deadline:
                self._stop_arm()
                t.join(0.05)
            if t.is_alive():
                log.error("arm client: %s did not finish within %.1f s", t.name, timeout_s)
        if started:
            self._event("stopped", "shutdown", None)
        self.arm.close()
        if self._opened_bus:
            self.bus.close()
        with self._lock:
            self._state = "stopped"

    def __enter__(self) -> ArmClient:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- bus callbacks (Zenoh's threads) --------------------------------------------

    def _guarded(self, fn: Callable[..., None]) -> Callable[..., None]:
        def call(*args: Any) -> None:
            try:
                fn(*args)
            except Exception:  # a bug must not kill Zenoh's callback thread silently
                log.exception("arm client: error handling a message")
                self._count("internal_error")

        return call

    def _on_invalid(self, error: MessageError, sample: Any) -> None:
        self._count("received")
        if self._stopping.is_set():
            self._count("shutdown")
            return
        self._warn_once("malformed", f"{sample.key_expr}: {error}")
        self._reject("malformed", {"camera": _camera_of(str(sample.key_expr))})

    def _on_targets(self, msg: dict[str, Any], sample: Any) -> None:
        self._count("received")
        if self._stopping.is_set():
            self._count("shutdown")
            return
        camera = _camera_of(str(sample.key_expr))
        ref = {"camera": camera, "seq": msg["seq"]}
        problem = self._inconsistency(msg, camera)
        if problem:
            self._warn_once("malformed", f"{sample.key_expr}: {problem}")
            self._reject("malformed", ref)
            return
        age_s = (self.clock_ns() - msg["host_stamp_ns"]) * 1e-9
        if age_s > self.section.max_age_s:
            self._reject("stale", {**ref, "age_s": round(age_s, 3)})
            return
        if age_s < -self.section.max_age_s:
            self._reject("clock_skew", {**ref, "age_s": round(age_s, 3)})
            return
        with self._lock:
            # A fresh, valid message feeds the watchdog even when it cannot be used now:
            # perception is alive. Stale ones do not: the arm would act on old news.
            self._last_input = time.monotonic()
        if not msg["targets"]:
            self._count("empty")
            return
        busy_event = False
        with self._lock:
            if self._executing:
                self._counters["busy"] += 1
                busy_event = not self._busy_event_sent
                self._busy_event_sent = True
            else:
                if self._pending is not None:
                    self._counters["superseded"] += 1
                self._pending = msg
                self._wake.notify()
        if busy_event:
            self._event("rejected", "busy", ref)

    def _inconsistency(self, msg: dict[str, Any], camera: str) -> str | None:
        """What makes a schema-valid message unusable, or None."""
        if msg["robot"] != self.cfg.robot:
            return f"robot {msg['robot']!r} on robot {self.cfg.robot!r}'s key"
        if msg["camera"] != camera:
            return f"camera {msg['camera']!r} on camera {camera!r}'s key"
        ids = [t["id"] for t in msg["targets"]]
        if len(set(ids)) != len(ids):
            return f"target ids are not unique: {ids}"
        if msg["T_base_frame"] is not None:
            try:
                planning.rigid_transform(msg["T_base_frame"], "T_base_frame")
            except planning.PlanningError as e:
                return e.detail
        return None

    # -- the worker -----------------------------------------------------------------

    def _observe_in_s(self) -> float | None:
        """Seconds until the arm is due back at its observe pose (<= 0: now), or None."""
        if self._observe is None or self._at_observe:
            return None
        return self._last_move + self.section.observe_idle_s - time.monotonic()

    def _work(self) -> None:
        while True:
            with self._wake:
                observe = False
                while self._pending is None and not self._stopping.is_set():
                    due = self._observe_in_s()
                    if due is not None and due <= 0:
                        observe = True
                        break
                    self._wake.wait(0.5 if due is None else min(0.5, due))
                if self._stopping.is_set():
                    if self._pending is not None:
                        self._counters["shutdown"] += 1
                        self._pending = None
                    return
                due = self._observe_in_s()
                observe = observe or (due is not None and due <= 0)
                msg = None
                if not observe:  # a message waiting when the return is due waits for it
                    msg, self._pending = self._pending, None
                self._executing = True
                self._busy_event_sent = False
                self._abort_reason = None
            try:
                if msg is None:
                    self._go_observe()
                else:
                    self._handle(msg)
            finally:
                with self._lock:
                    self._executing = False

    def _go_observe(self) -> None:
        """Back to ``arm_client.observe_pose`` (events ``observe``, or ``aborted`` at it)."""
        assert self._observe is not None
        try:
            here = self._sample_state().tcp_pose
        except DriverError as e:
            self._warn_once("arm_error", f"reading the arm state: {e}")
            self._last_move = time.monotonic()  # try again after another idle spell
            return
        turn = np.degrees(
            np.linalg.norm(Rotation.from_matrix(here.rotation.T @ self._observe.rotation).as_rotvec())
        )
        if np.linalg.norm(here.position - self._observe.position) < 1e-3 and turn < 0.5:
            self._at_observe = True  # there already
            return
        self._count("observe")
        self._event("observe", None, None, [planning.pose_dict("observe", self._observe)])
        reached = False
        try:
            reached = self._move(self._observe, {}, "observe")
        except Exception:
            log.exception("arm client: going back to the observe pose")
            self._stop_arm()
        finally:
            self._at_observe = reached
            if not reached:  # refused or stopped short: try again after another idle spell
                self._last_move = time.monotonic()

    def _handle(self, msg: dict[str, Any]) -> None:
        ref: dict[str, Any] = {"camera": msg["camera"], "seq": msg["seq"]}
        progress = {"accepted": False}
        try:
            self._plan_and_execute(msg, ref, progress)
        except Exception:
            log.exception("arm client: error executing camera %s seq %s", msg["camera"], msg["seq"])
            self._stop_arm()  # whatever went wrong, do not leave a move running
            if progress["accepted"]:
                self._finish("aborted", "internal_error", ref)
            else:
                self._reject("internal_error", ref)

    def _plan_and_execute(self, msg: dict[str, Any], ref: dict[str, Any], progress: dict[str, bool]) -> None:
        """Plan ``msg`` and execute its chosen target; ``progress["accepted"]`` turns
        True once an ``accepted`` event went out (so a later error reads ``aborted``)."""
        s = self.section
        # It may have waited in the mailbox; the arm must not act on old news.
        age_s = (self.clock_ns() - msg["host_stamp_ns"]) * 1e-9
        if age_s > s.max_age_s:
            self._reject("stale", {**ref, "age_s": round(age_s, 3)})
            return
        if planning.check_limits(s.speed_mps, s.accel_mps2, s.max_speed_mps, s.max_accel_mps2):
            self._reject(planning.LIMITS, ref)
            return
        try:
            state = self._sample_state()
        except DriverError as e:
            self._warn_once("arm_error", f"reading the arm state: {e}")
            self._reject("arm_error", ref)
            return
        try:
            T_base_frame, source = planning.frame_in_base(
                msg, self._T_base_camera, self._T_tool_camera, self._pose_at(msg["host_stamp_ns"])
            )
        except planning.PlanningError as e:
            self._warn_once(e.reason, f"camera {msg['camera']}: {e.detail}")
            self._reject(e.reason, ref)
            return
        plan, refused = planning.plan_message(
            msg,
            T_base_frame,
            state.tcp_pose.position,
            self.box,
            s.pre_approach_m,
            s.retreat_m,
            s.require_stem_seen,
            s.min_mask_agreement,
            s.max_stem_continued_mm,
            s.max_view_spread_deg,
            s.max_pose_risk,
            s.min_score,
            [p for p, done_ns in self._picked if done_ns > msg["host_stamp_ns"]],
            [p for p, _ in self._picked],
            s.max_tries_per_place,
        )
        if plan is None:
            if s.look_again and self._look_again(msg, ref, T_base_frame, refused, progress):
                return
            reason = planning.summarise_refusals(refused)
            self._reject(reason, {**ref, "refused": {str(k): v for k, v in refused.items()}})
            return
        target = next(t for t in msg["targets"] if t["id"] == plan.target_id)
        ref = {**ref, "id": plan.target_id, "class": target["class"], "score": target["score"]}
        self._count("accepted")
        progress["accepted"] = True
        self._event(
            "accepted",
            None,
            {**ref, "frame_source": source},
            [planning.pose_dict(n, p) for n, p in plan.poses],
        )
        for name, pose in plan.poses:
            if not self._move(pose, ref, name):
                return
        self._picked.append((np.array(plan.action_point, dtype=np.float64), int(self.clock_ns())))
        self._finish("executed", None, ref)
        return

    def _move(self, pose: Pose, ref: dict[str, Any], at: str) -> bool:
        """One move of an accepted target (or a look again) to ``pose``, named ``at``:
        True when the arm got there; else its ``aborted`` event is out (an abort asked
        for, a pose the checks refuse, a driver error, the arm stopped short)."""
        with self._lock:
            reason = self._abort_reason
        if reason is not None:
            self._finish("aborted", reason, {**ref, "at": at})
            return False
        try:
            reached = self._command(pose)
        except planning.PlanningError as e:
            self._finish("aborted", e.reason, {**ref, "at": at})
            return False
        except DriverError as e:
            self._warn_once("arm_error", f"moving to {at}: {e}")
            self._stop_arm()
            self._finish("aborted", "arm_error", {**ref, "at": at})
            return False
        if not reached:
            with self._lock:
                reason = self._abort_reason or "arm_stopped"
            self._finish("aborted", reason, {**ref, "at": at})
            return False
        return True

    def _look_again(
        self,
        msg: dict[str, Any],
        ref: dict[str, Any],
        T_base_frame: np.ndarray,
        refused: dict[int, str],
        progress: dict[str, bool],
    ) -> bool:
        """``arm_client.look_again``: move the camera to the ``look_again`` pose of the
        best target refused for its stem (not seen, or continued too far) whose place
        was not looked at yet, and hold it there; True when a look was started (its
        events and counters are then out), False to reject the message as usual."""
        assert self._T_tool_camera is not None  # the config asks for it
        stem = (planning.STEM_UNSEEN, planning.STEM_CONTINUED)
        for t in msg["targets"]:  # best score first, as published
            if refused.get(int(t["id"])) not in stem or "look_again" not in t:
                continue
            place = T_base_frame[:3, :3] @ np.asarray(t["action_point"], float) + T_base_frame[:3, 3]
            if any(np.linalg.norm(place - k) < LOOKED_RADIUS_M for k in self._looked):
                continue  # looked at already: what is seen from there is what there is
            try:
                view = np.eye(4)
                view[:3, :3] = planning.rotation_from_quaternion(t["look_again"]["quaternion_xyzw"])
                view[:3, 3] = t["look_again"]["position"]
                pose = Pose.from_matrix(T_base_frame @ view @ np.linalg.inv(self._T_tool_camera))
            except ValueError:  # a zero or non-finite quaternion (a PlanningError), a non-finite position
                continue
            if not self.box.contains(pose.position):
                continue
            self._looked.append(place)
            ref = {**ref, "id": int(t["id"]), "class": t["class"], "score": t["score"]}
            self._count("look_again")
            progress["accepted"] = True
            self._event("look_again", None, ref, [planning.pose_dict("look_again", pose)])
            if not self._move(pose, ref, "look_again"):
                return True
            self._stopping.wait(self.section.look_again_dwell_s)  # still, while the camera looks
            self._last_move = time.monotonic()  # the idle spell before going back starts now
            with self._lock:
                reason = self._abort_reason or ("shutdown" if self._stopping.is_set() else None)
            if reason is not None:
                self._finish("aborted", reason, {**ref, "at": "look_again"})
                return True
            self._finish("looked", None, ref)
            return True
        return False

    def _command(self, pose: Pose) -> bool:
        """The one place that moves the arm: the pose and the straight segment from
        where the arm is now must be inside the box, speed and accel within limits."""
        s = self.section
        if not self.box.contains(pose.position):
            raise planning.PlanningError(planning.OUT_OF_WORKSPACE, f"pose {pose.position}")
        here = self._sample_state().tcp_pose.position
        if not self.box.contains_segment(here, pose.position):
            raise planning.PlanningError(planning.OUT_OF_WORKSPACE, f"segment {here} -> {pose.position}")
        if planning.check_limits(s.speed_mps, s.accel_mps2, s.max_speed_mps, s.max_accel_mps2):
            raise planning.PlanningError(planning.LIMITS, "speed or acceleration beyond limits")
        self._count("moves")
        self._at_observe = False
        try:
            return self.arm.move_linear(pose, s.speed_mps, s.accel_mps2)
        finally:
            self._last_move = time.monotonic()

    # -- the monitor: arm state and watchdog ----------------------------------------

    def _monitor(self) -> None:
        s = self.section
        tick = min(s.state_period_s, s.input_timeout_s / 5.0)
        next_state = time.monotonic()
        while not self._stopping.wait(tick):
            # The watchdog goes first: a slow state read must not delay a stop.
            try:
                self._watchdog()
            except Exception:  # the watchdog thread must outlive any one failure
                log.exception("arm client: watchdog")
            if time.monotonic() >= next_state:
                next_state = time.monotonic() + s.state_period_s
                try:
                    self._publish_state()
                except Exception:
                    log.exception("arm client: publishing the arm state")
                    self._count("state_errors")

    def _watchdog(self) -> None:
        now = time.monotonic()
        with self._lock:
            executing = self._executing
            silent_s = now - self._last_input
            if executing and self._abort_reason is None and silent_s > self.section.input_timeout_s:
                self._abort_reason = "inputs_stale"
                self._counters["inputs_stale"] += 1
                log.warning(
                    "arm client: no fresh targets for %.1f s while moving: stopping the arm", silent_s
                )
            stop_now = executing and self._abort_reason is not None
        if stop_now:
            # Repeated each tick until the worker has seen it: a move started just
            # after an earlier stop is stopped too.
            self._stop_arm()

    def _publish_state(self) -> None:
        try:
            st = self._sample_state()
        except DriverError as e:
            self._count("state_errors")
            self._warn_once("state_errors", f"reading the arm state: {e}")
            return
        msg = {
            "schema": STATE_SCHEMA,
            "robot": self.cfg.robot,
            "stamp_ns": max(int(st.stamp_ns), 0),
            "host_stamp_ns": max(int(st.host_stamp_ns), 0),
            "tcp_pose": {
                "position": [float(v) for v in st.tcp_pose.position],
                "quaternion_xyzw": [float(v) for v in st.tcp_pose.quaternion_xyzw()],
            },
            "joints_rad": [float(v) for v in st.joints_rad],
            "moving": bool(st.moving),
        }
        if self._put(self._arm_state, msg):
            self._count("state_published")

    def _sample_state(self) -> ArmState:
        """Read the arm state and remember the TCP pose for eye-in-hand look-ups."""
        st = self.arm.read_state()
        horizon_ns = int((self.section.max_age_s + 1.0) * 1e9)
        with self._lock:
            if not self._history or st.host_stamp_ns > self._history[-1][0]:
                self._history.append((st.host_stamp_ns, st.tcp_pose))
            while self._history and self._history[0][0] < st.host_stamp_ns - horizon_ns:
                self._history.popleft()
        return st

    def _pose_at(self, host_stamp_ns: int) -> Pose | None:
        """``T_base_tool`` when a frame was captured, from the sampled arm states."""
        max_gap_ns = int(max(3.0 * self.section.state_period_s, 0.05) * 1e9)
        with self._lock:
            samples = list(self._history)
        return planning.interpolate_pose(samples, host_stamp_ns, max_gap_ns)

    def _stop_arm(self) -> None:
        """Command a stop; a driver that fails at it is logged, never a reason to skip
        the rest of a shutdown or an abort."""
        try:
            self.arm.stop()
        except DriverError as e:
            self._warn_once("stop_failed", f"arm.stop(): {e}")

    # -- events and counters --------------------------------------------------------

    def _count(self, name: str) -> None:
        with self._lock:
            self._counters[name] = self._counters.get(name, 0) + 1

    def _reject(self, reason: str, target: dict[str, Any] | None) -> None:
        self._count(reason)
        if reason not in _SILENT:
            self._event("rejected", reason, target)

    def _finish(self, event: str, reason: str | None, target: dict[str, Any]) -> None:
        self._count(event)
        if event == "aborted":
            what = f"camera {target['camera']} seq {target['seq']}" if "camera" in target else "move"
            log.warning("arm client: aborted %s at %s: %s", what, target.get("at", "-"), reason)
        self._event(event, reason, target)

    def _event(
        self,
        event: str,
        reason: str | None,
        target: dict[str, Any] | None,
        poses: list[dict[str, Any]] | None = None,
    ) -> None:
        msg: dict[str, Any] = {
            "schema": EVENT_SCHEMA,
            "robot": self.cfg.robot,
            "stamp_ns": max(int(self.clock_ns()), 0),
            "event": event,
            "reason": reason,
            "target": target,
            "counters": self.counters,
        }
        if poses is not None:
            msg["poses"] = poses
        with self._lock:
            self._last_event = {"event": event, "reason": reason, "target": target}
        log.debug("arm client: %s %s %s", event, reason or "", target or "")
        self._put(self._events, msg)

    def _put(self, pub: Publisher | None, msg: dict[str, Any]) -> bool:
        if pub is None:
            return False
        try:
            pub.put(msg)
        except MessageError:
            log.exception("arm client: built an invalid %s message", msg["schema"])
            return False
        except Exception as e:  # a closing session; the event is lost, the arm is not
            log.debug("arm client: publish failed: %s", e)
            return False
        return True

    def _warn_once(self, kind: str, text: str) -> None:
        """First occurrence of each kind at WARNING, the rest at DEBUG: a broken
        producer at 15 Hz must not flood the journal."""
        with self._lock:
            first = kind not in self._warned
            self._warned.add(kind)
        log.log(logging.WARNING if first else logging.DEBUG, "arm client: %s: %s", kind, text)


def _camera_of(key: str) -> str:
    """The camera segment of ``harvestd/<robot>/<camera>/targets``."""
    parts = key.split("/")
    return parts[2] if len(parts) >= 4 else key


def _matrix(values: list[float] | None) -> np.ndarray | None:
    return None if values is None else np.asarray(values, dtype=np.float64).reshape(4, 4)
