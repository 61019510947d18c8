"""``URArm``: a Universal Robots arm over RTDE with ur_rtde (config ``arm: {type: ur}``).

It drives a UR (CB3 or e-Series) through SDU Robotics' ur_rtde: ``RTDEReceiveInterface``
streams the state (TCP pose, joints, TCP speed, robot / safety mode, the controller's
``timestamp``) and ``RTDEControlInterface`` uploads ur_rtde's URScript control program
and sends it commands; ``DashboardClient`` tells the PolyScope version, the serial
number and whether the robot is in remote control. :meth:`move_linear` sends an
asynchronous ``moveL`` and follows it (ur_rtde's async operation register, the TCP pose
and speed, the safety mode) until the arm is at rest: True when it stands at the target,
False when :meth:`stop` (from any thread; a ``stopL``) or the controller (a protective
stop, the program stopped from the pendant) stopped it. A non-finite or non-rigid pose,
or a speed or acceleration beyond this driver's own caps (``max_speed_mps``,
``max_accel_mps2``, a second envelope under the arm client's), is refused with
``DriverError`` before anything is sent. Units: metres, radians, m/s, m/s^2; poses are
``T_base_tool`` :class:`~drivers.types.Pose` in the API and UR's ``[x, y, z, rx, ry,
rz]`` (rotation vector) on the wire and in config; ``ArmState.stamp_ns`` is the
controller's ``timestamp`` (seconds since the controller started) in ns. ur_rtde is
imported only in :meth:`open`. Its constructors hold the GIL while they wait and its
TCP connects have no timeout of their own, so :meth:`open` first checks with a plain,
bounded socket connect that the controller's ports answer at all.
:meth:`open_read_only` (``harvestd devices``) starts only the state stream: no control
script, no tool settings, no stop on close, and :meth:`move_linear` is refused. Every
ur_rtde command runs under one lock taken with a bound, in a helper thread the caller
waits for with a bound (ur_rtde's own wait is 300 s), and only through a stream that
still delivers; :meth:`stop` raises ``DriverError`` unless a newer state shows the arm
at rest, and :meth:`close` is bounded to a few seconds.
"""

from __future__ import annotations

import math
import socket
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, DriverError, FrameTimeout
from drivers.interfaces import Arm, ArmState
from drivers.types import Pose

RTDE_PORT = 30004
DASHBOARD_PORT = 29999
#: the controller's own limits on a tool move (ur_rtde refuses values beyond them)
UR_TOOL_SPEED_MAX_MPS = 3.0
UR_TOOL_ACCEL_MAX_MPS2 = 150.0
#: the RTDE rates a controller streams at most (and ur_rtde asks for when the rate is
#: left to it, from the controller's major version): CB3 125 Hz, e-Series 500 Hz
MAX_FREQUENCY_HZ = 500.0
CB3_FREQUENCY_HZ = 125.0
CB3_MAJOR_VERSION = 3
#: what ur_rtde's constructors take for "choose the rate from the controller version"
UR_RTDE_AUTO_FREQUENCY = -1.0
#: what the receive interface streams (ur_rtde's getters read these)
RTDE_VARIABLES = [
    "timestamp",
    "actual_TCP_pose",
    "actual_q",
    "actual_TCP_speed",
    "robot_mode",
    "safety_mode",
    "runtime_state",
    "robot_status_bits",
    "safety_status_bits",
]
ROBOT_MODE_RUNNING = 7
#: robot_status_bits: a program is running
ROBOT_STATUS_PROGRAM_RUNNING = 1 << 1
ROBOT_MODES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
    8: "UPDATING_FIRMWARE",
}
#: safety modes in which the arm may move
SAFETY_MODES_OK = (1, 2)  # NORMAL, REDUCED
SAFETY_PROTECTIVE_STOP = 3
#: how long a stopped program waits for a newer package's safety mode (the control and
#: receive interfaces each read their own stream)
SAFETY_RECHECK_S = 0.25
#: safety mode -> (name, what to do)
SAFETY_ADVICE = {
    3: ("PROTECTIVE_STOP", "find and remove the cause, then unlock the protective stop on the teach pendant"),
    4: ("RECOVERY", "move the arm back within its safety limits in freedrive on the teach pendant"),
    5: ("SAFEGUARD_STOP", "close the safeguard (fence, light curtain) and resume"),
    6: ("SYSTEM_EMERGENCY_STOP", "release the system emergency stop, then reset on the teach pendant"),
    7: ("ROBOT_EMERGENCY_STOP", "release the emergency stop button, then reset on the teach pendant"),
    8: ("VIOLATION", "a safety limit was violated: check the safety configuration and restart safety"),
    9: ("FAULT", "a safety fault: read the log on the teach pendant and restart safety"),
    12: ("AUTOMATIC_MODE_SAFEGUARD_STOP", "close the automatic-mode safeguard and resume"),
    13: ("SYSTEM_THREE_POSITION_ENABLING_STOP", "hold the three-position enabling device"),
}


def _safety_stop_reason(safety: int) -> str | None:
    """Why a move stops in safety mode ``safety`` (``protective_stop``, ...); None when
    the arm may move."""
    if safety in SAFETY_MODES_OK:
        return None
    return SAFETY_ADVICE.get(safety, (f"safety mode {safety}", ""))[0].lower()


#: a TCP slower than this (m/s, rad/s) is at rest
REST_SPEED_MPS = 1e-4
REST_SPEED_RADPS = 1e-3
#: a rotation counts as the path of a point this far from the TCP when estimating how
#: long a move takes (the controller blends position and orientation the same way)
ROTATION_RADIUS_M = 0.1
#: how long a move may take beyond its trapezoidal-profile time before it is given up
MOVE_MARGIN_S = 5.0
#: how long the async operation may take to show up in the state stream, s
ASYNC_START_S = 0.5
#: a stream that brings no newer state within this is stale: no command goes out
#: through it (ur_rtde would wait up to its 300 s UR_EXECUTION_TIMEOUT for the answer), s
STALE_S = 0.5
#: how long stop() waits for another command's handshake to finish (ur_rtde takes
#: one command at a time), and for the controller to take its stopl (a real one answers
#: within a few cycles), s
STOP_LOCK_S = 1.0
STOP_ANSWER_S = 1.0
#: beyond its braking time (TCP speed / deceleration), how long a stop may take to
#: show the arm at rest in a state newer than the stopl's answer, s
STOP_REST_MARGIN_S = 1.0
#: the same bounds for the other commands (moveL, setTcp, setPayload, reuploadScript), s
COMMAND_LOCK_S = 2.0
COMMAND_ANSWER_S = 2.0
#: close(): its stopl and stopScript together, s (ur_rtde's destructors add about 1 s)
CLOSE_S = 2.5
#: close(): how long it waits for a disconnect left to a helper thread (a stale stream), s
DISCONNECT_S = 1.5


def _positive(value: Any, field: str, upper: float | None = None) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(field, f"expected a number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ConfigError(field, f"must be a positive number, got {value!r}")
    if upper is not None and v > upper:
        raise ConfigError(field, f"must be at most {upper}, got {value!r}")
    return v


def move_duration_s(length_m: float, speed_mps: float, accel_mps2: float) -> float:
    """Time of a rest-to-rest move of ``length_m`` with a trapezoidal speed profile (a
    triangle when it is too short to reach ``speed_mps``), seconds."""
    if length_m <= 0:
        return 0.0
    v_peak = min(speed_mps, math.sqrt(length_m * accel_mps2))
    return 2.0 * v_peak / accel_mps2 + (length_m - v_peak * v_peak / accel_mps2) / v_peak


class URArm(Arm):
    """A Universal Robots arm over RTDE (see the module docstring).

    Args:
        name: device name, the config section (``arm``); used in error messages.
        host: the controller's IP address or host name (required).
        frequency_hz: RTDE rate (Hz, at most 500); None (the default) lets ur_rtde pick
            the controller's own rate: 500 for an e-Series, 125 for a CB3. A rate above
            the controller's is refused on open.
        connect_timeout_s: bound on each connection check in :meth:`open`, seconds.
        tcp_offset: optional TCP offset from the tool flange, UR ``[x, y, z, rx, ry, rz]``
            (m, rad), set with ``setTcp`` on open; None keeps the robot's installation.
        payload_kg: optional payload mass (kg), set with ``setPayload`` on open.
        max_speed_mps: hard cap on a move's tool speed, m/s.
        max_accel_mps2: hard cap on a move's tool acceleration, m/s^2.
        reach_tolerance_m: a move counts as reached when the TCP stands this close to the
            target (and within ``reach_tolerance_m / 0.1`` rad of its orientation).
    """

    type_name = "ur"

    def __init__(
        self,
        name: str = "arm",
        host: str | None = None,
        frequency_hz: float | None = None,
        connect_timeout_s: float = 2.0,
        tcp_offset: Any = None,
        payload_kg: float | None = None,
        max_speed_mps: float = 0.5,
        max_accel_mps2: float = 1.5,
        reach_tolerance_m: float = 5e-4,
    ) -> None:
        super().__init__(name)
        if not isinstance(host, str) or not host.strip():
            raise ConfigError(f"{name}.host", f"missing: the robot's IP address or host name (got {host!r})")
        self.host = host.strip()
        #: the configured rate (None: the controller's own, chosen by ur_rtde)
        self.frequency_hz = (
            None
            if frequency_hz is None
            else _positive(frequency_hz, f"{name}.frequency_hz", MAX_FREQUENCY_HZ)
        )
        #: the rate the stream runs at once open (Hz): paces the driver's polling
        self._rate_hz = self.frequency_hz or CB3_FREQUENCY_HZ
        #: opened with open_read_only(): the state stream only, no control interface
        self._read_only = False
        self.connect_timeout_s = _positive(connect_timeout_s, f"{name}.connect_timeout_s")
        self.tcp_offset = (
            None if tcp_offset is None else Pose.ur_from_config(tcp_offset, f"{name}.tcp_offset")
        )
        if payload_kg is None:
            self.payload_kg = None
        else:
            try:
                self.payload_kg = float(payload_kg)
            except (TypeError, ValueError):
                raise ConfigError(
                    f"{name}.payload_kg", f"expected a mass in kg, got {payload_kg!r}"
                ) from None
            if not (math.isfinite(self.payload_kg) and self.payload_kg >= 0):
                raise ConfigError(f"{name}.payload_kg", f"must be >= 0 kg, got {payload_kg!r}")
        self.max_speed_mps = _positive(max_speed_mps, f"{name}.max_speed_mps", UR_TOOL_SPEED_MAX_MPS)
        self.max_accel_mps2 = _positive(max_accel_mps2, f"{name}.max_accel_mps2", UR_TOOL_ACCEL_MAX_MPS2)
        self.reach_tolerance_m = _positive(reach_tolerance_m, f"{name}.reach_tolerance_m")
        self._rtde_c: Any = None
        self._rtde_r: Any = None
        self._info_cache: dict[str, Any] = {}
        #: serialises commands to the control script (ur_rtde's command handshake is
        #: not made for two threads at once); state reads need no lock. Only ever taken
        #: with a bound (_acquire), and held by the helper thread that runs the command
        #: until ur_rtde returns (_send); replaced on disconnect.
        self._cmd_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._stop_requested = threading.Event()
        #: a move_linear call is under way (from its checks to its end), guarded by _move_lock
        self._move_lock = threading.Lock()
        self._move_active = False
        self._moving = False
        self._last_stamp = -math.inf
        #: why the last move returned False (None after a move that reached its pose)
        self.last_stop_reason: str | None = None

    # -- open / close -----------------------------------------------------------------------

    def _where(self) -> str:
        return f"{self.name}.host: {self.host}"

    def _do_open(self) -> None:
        self._open_session(read_only=False)

    def _do_open_read_only(self) -> None:
        """The connection checks, the dashboard's queries and the state stream only: no
        control script goes up (it would stop the program the robot runs), no TCP or
        payload is set, and a robot in local control, stopped or powered off is reported
        (``info()``, ``status()``), not refused."""
        self._open_session(read_only=True)

    def _open_session(self, read_only: bool) -> None:
        try:
            import dashboard_client
            import rtde_receive

            if not read_only:
                import rtde_control
        except ImportError as e:
            raise ImportError("drivers.ur needs ur_rtde: pip install 'harvestd[ur]'") from e
        self._read_only = read_only
        try:
            self._start_stream(dashboard_client, rtde_receive, refuse_local=not read_only)
            if not read_only:
                self._check_modes("cannot start")
                try:
                    self._rtde_c = rtde_control.RTDEControlInterface(self.host, self._requested_hz())
                except RuntimeError as e:
                    if "remote control" in str(e).lower():
                        raise DriverError(self._remote_advice()) from None
                    self._check_modes("cannot start")
                    raise DriverError(
                        f"{self._where()}: ur_rtde could not start its control script: {e} (is another "
                        "program or an RTDE client using the robot's input registers?)"
                    ) from None
                self._configure_tool()
            self._last_stamp = -math.inf
        except BaseException:
            self._disconnect()
            raise

    def _start_stream(self, dashboard_client: Any, rtde_receive: Any, refuse_local: bool) -> None:
        """Probe the ports, read the dashboard, check the rate, start the receive interface."""
        for port in (DASHBOARD_PORT, RTDE_PORT):
            self._probe(port)
        self._read_dashboard(dashboard_client, refuse_local)
        self._check_rate()
        try:
            self._rtde_r = rtde_receive.RTDEReceiveInterface(self.host, self._requested_hz(), RTDE_VARIABLES)
        except RuntimeError as e:
            raise DeviceNotFound(f"{self._where()}: RTDE (port {RTDE_PORT}) did not answer: {e}") from None

    def _requested_hz(self) -> float:
        return UR_RTDE_AUTO_FREQUENCY if self.frequency_hz is None else self.frequency_hz

    def _check_rate(self) -> None:
        """The stream's rate from the controller's major version, as ur_rtde picks it; a
        configured rate above a CB3's 125 Hz is refused here, by name, rather than left
        to fail inside ur_rtde's handshake."""
        major = self._info_cache.get("major_version")
        controller_hz = (
            CB3_FREQUENCY_HZ if major is not None and major <= CB3_MAJOR_VERSION else MAX_FREQUENCY_HZ
        )
        if self.frequency_hz is None:
            # an unknown version: ur_rtde knows it from RTDE; poll at the lower rate
            self._rate_hz = controller_hz if major is not None else CB3_FREQUENCY_HZ
            return
        if self.frequency_hz > controller_hz:
            raise DriverError(
                f"{self.name}.frequency_hz: {self.frequency_hz:g} Hz is above the {controller_hz:g} Hz this "
                f"controller streams (PolyScope {self._info_cache.get('polyscope_version')}, a CB3): leave "
                f"{self.name}.frequency_hz unset to use the controller's rate"
            )
        self._rate_hz = self.frequency_hz

    def _probe(self, port: int) -> None:
        """A plain connect with a bound: ur_rtde's own connects could hang for minutes."""
        try:
            with socket.create_connection((self.host, port), timeout=self.connect_timeout_s):
                pass
        except socket.gaierror as e:
            raise DeviceNotFound(f"{self._where()}: no such host ({e.strerror})") from None
        except TimeoutError:
            raise DeviceNotFound(
                f"{self._where()}: no UR controller answered on port {port} within "
                f"{self.connect_timeout_s} s (check the address, the network and that the robot is on)"
            ) from None
        except OSError as e:
            raise DeviceNotFound(
                f"{self._where()}: no UR controller on port {port} ({e.strerror or e}; check the address "
                "and that the controller has booted)"
            ) from None

    def _read_dashboard(self, dashboard_client: Any, refuse_local: bool = True) -> None:
        """Version, serial, model and the remote-control switch from the dashboard server
        (queries only); a robot in local control is refused when ``refuse_local``."""
        db = dashboard_client.DashboardClient(self.host)
        try:
            db.connect(int(self.connect_timeout_s * 1000))
        except RuntimeError as e:
            raise DeviceNotFound(f"{self._where()}: dashboard server (port {DASHBOARD_PORT}): {e}") from None
        try:
            version = db.polyscopeVersion()
            info: dict[str, Any] = {"polyscope_version": version}
            parts = [int(p) for p in version.split(".")[:2] if p.isdigit()]
            if parts:
                info["major_version"] = parts[0]
            new_enough = len(parts) == 2 and (parts[0] > 5 or (parts[0] == 5 and parts[1] >= 6))
            if new_enough:  # PolyScope 5.6+ answers these
                info["serial"] = db.getSerialNumber()
                info["model"] = f"UR {db.getRobotModel()}"
                info["remote_control"] = bool(db.isInRemoteControl())
                if refuse_local and not info["remote_control"]:
                    raise DriverError(self._remote_advice())
            self._info_cache = info
        except RuntimeError as e:
            raise DriverError(f"{self._where()}: the dashboard server misbehaved: {e}") from None
        finally:
            db.disconnect()

    def _remote_advice(self) -> str:
        return (
            f"{self._where()}: the robot is in local control: switch it to Remote Control on the teach "
            "pendant (the icon at the top right), then retry"
        )

    def _check_modes(self, doing: str) -> None:
        """``DriverError`` saying what to do when the robot cannot move now."""
        mode = int(self._r.getRobotMode())
        if mode != ROBOT_MODE_RUNNING:
            raise DriverError(
                f"{self._where()}: {doing}: the robot is not running (robot mode "
                f"{ROBOT_MODES.get(mode, mode)}): power it on and release the brakes on the teach pendant"
            )
        safety = int(self._r.getSafetyMode())
        if safety not in SAFETY_MODES_OK:
            what, advice = SAFETY_ADVICE.get(safety, (f"safety mode {safety}", "check the teach pendant"))
            raise DriverError(f"{self._where()}: {doing}: the robot is in {what}: {advice}")

    def _configure_tool(self) -> None:
        """``setTcp`` / ``setPayload`` as configured, each a command under the lock."""
        offset, payload = self.tcp_offset, self.payload_kg
        if offset is not None and not self._command("setTcp", lambda c: c.setTcp(offset)):
            raise DriverError(f"{self._where()}: the controller refused the TCP offset {offset}")
        if payload is not None and not self._command("setPayload", lambda c: c.setPayload(payload, [])):
            raise DriverError(f"{self._where()}: the controller refused the payload {payload} kg")

    def _do_close(self) -> None:
        # A UR keeps running its program after the client leaves: stop the arm and the
        # script so the next client starts clean (as the mock arm stops on close). All
        # of it within CLOSE_S: on a stale stream or a controller that does not answer
        # nothing is sent (or waited for) beyond that, and the interfaces go anyway.
        fresh = False
        if self._connection_problem() is None:
            deadline = time.monotonic() + CLOSE_S
            try:
                self._await_fresh("close", min(STALE_S, CLOSE_S))
                fresh = True
            except (DriverError, RuntimeError):
                pass
            if fresh and not self._read_only:
                try:
                    self._stop_by(2.0, deadline)
                except (DriverError, RuntimeError):
                    pass  # stopScript below stops the arm too
                try:
                    lock = self._acquire("stopScript", _left(deadline))
                    self._send(lock, "stopScript", lambda c: c.stopScript(), _left(deadline))
                except (DriverError, RuntimeError):
                    pass
        self._disconnect(stale=not fresh)

    def _disconnect(self, stale: bool = False) -> None:
        """Drop both interfaces. ``stale``: the stream had stalled (or the connection was
        lost), where ur_rtde's disconnect tries to reconnect until the controller delivers
        again (measured with the emulator: it never ends while the stall lasts)."""
        later: list[Any] = []
        for attr in ("_rtde_c", "_rtde_r"):
            iface = getattr(self, attr)
            setattr(self, attr, None)
            if iface is None:
                continue
            # ur_rtde's destructor disconnects (and waits 0.5 s, holding the GIL), so
            # dropping the last reference closes everything now; an explicit
            # disconnect() would only make that wait twice. Where that could hang (a
            # stale stream) or come late (something else still holds the interface: a
            # traceback's frame, a command's helper thread), a helper thread disconnects
            # it instead (disconnect() lets go of the GIL) and drops it, and close()
            # waits for that at most DISCONNECT_S.
            if stale or sys.getrefcount(iface) > 2:  # this local and getrefcount's argument
                later.append(iface)
            del iface
        if later:
            reaper = threading.Thread(
                target=_disconnect_all, args=(later,), name=f"{self.name}-disconnect", daemon=True
            )
            del later  # the helper's list is the last reference
            reaper.start()
            reaper.join(DISCONNECT_S)
        # A command the controller never answered keeps its helper thread, and the lock
        # it holds, until ur_rtde gives up; a later open() must not wait for that.
        self._cmd_lock = threading.Lock()

    def _info(self) -> dict[str, Any]:
        return {
            "model": self._info_cache.get("model", "Universal Robots"),
            "serial": self._info_cache.get("serial"),
            "host": self.host,
            "controller_version": self._info_cache.get("polyscope_version"),
            "frequency_hz": self._rate_hz,
            # None where the dashboard cannot tell (PolyScope before 5.6, a CB3)
            "remote_control": self._info_cache.get("remote_control"),
            "read_only": self._read_only,
        }

    # -- state ----------------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        """The controller's modes as last streamed: ``robot_mode`` and ``safety_mode``
        (names such as ``"RUNNING"``, ``"PROTECTIVE_STOP"``) and ``program_running``
        (ur_rtde's control script); ``DeviceDisconnected`` when the stream is gone."""
        self._require_open()
        try:
            return self._status()
        except RuntimeError as e:
            failure = str(e)
        raise self._failure("status", failure)

    def _status(self) -> dict[str, Any]:
        self._require_connected()
        mode, safety = int(self._r.getRobotMode()), int(self._r.getSafetyMode())
        if self._read_only:  # any program (not only ur_rtde's): robot_status_bits bit 1
            running = bool(int(self._r.getRobotStatus()) & ROBOT_STATUS_PROGRAM_RUNNING)
        else:
            running = bool(self._c.isProgramRunning())
        return {
            "robot_mode": ROBOT_MODES.get(mode, str(mode)),
            "safety_mode": {1: "NORMAL", 2: "REDUCED"}.get(safety)
            or SAFETY_ADVICE.get(safety, (str(safety),))[0],
            "program_running": running,
        }

    # No method keeps ur_rtde's interfaces in a local that is alive when it raises: a
    # traceback kept by a caller would keep them (and their sockets and threads) alive
    # after close(). Each use reads the attribute once (close() from another thread may
    # set it None at any time), through these properties or in _connection_problem.
    @property
    def _c(self) -> Any:
        c = self._rtde_c
        if c is None:
            raise DeviceDisconnected(f"{self._where()}: not connected (closed)")
        return c

    @property
    def _r(self) -> Any:
        r = self._rtde_r
        if r is None:
            raise DeviceDisconnected(f"{self._where()}: not connected (closed)")
        return r

    def _connection_problem(self) -> str | None:
        """Why nothing can be read or sent now, or None. Each interface is read once, and
        the answer is returned, not raised, so no traceback holds them."""
        r, c = self._rtde_r, self._rtde_c
        if r is None or (c is None and not self._read_only):
            return "not connected (closed)"
        try:
            if not r.isConnected():
                return (
                    "lost the RTDE connection to the controller (network, or the robot was switched "
                    "off); close and open again"
                )
            if c is not None and not c.isConnected():
                return "lost the control connection to the controller; close and open again"
        except RuntimeError as e:
            return f"ur_rtde cannot tell whether it is connected: {e}"
        return None

    def _require_connected(self) -> None:
        problem = self._connection_problem()
        if problem is not None:
            raise DeviceDisconnected(f"{self._where()}: {problem}")

    def _failure(self, doing: str, failure: str) -> DriverError:
        """The error for a ``RuntimeError`` from ur_rtde: a disconnect when the connection
        is gone, else a ``DriverError`` saying what failed."""
        problem = self._connection_problem()
        if problem is not None:
            return DeviceDisconnected(f"{self._where()}: {doing}: {problem}")
        return DriverError(f"{self._where()}: {doing}: ur_rtde failed: {failure}")

    def _sample(self) -> tuple[float, list[float], list[float], list[float]]:
        """``(timestamp s, pose, q, tcp speed)`` of one RTDE package: the getters read the
        latest package each, so re-read until the timestamp did not change under them."""
        for _ in range(5):
            ts = self._r.getTimestamp()
            pose, q, speed = self._r.getActualTCPPose(), self._r.getActualQ(), self._r.getActualTCPSpeed()
            if self._r.getTimestamp() == ts:
                break
        return ts, pose, q, speed

    def _read_state(self, timeout_s: float) -> ArmState:
        try:
            return self._read_fresh_state(timeout_s)
        except RuntimeError as e:  # raised below, outside this block: no chained traceback
            failure = str(e)
        raise self._failure("read_state", failure)

    def _read_fresh_state(self, timeout_s: float) -> ArmState:
        deadline = time.monotonic() + max(float(timeout_s), 0.0)
        period = 1.0 / self._rate_hz
        while True:
            self._require_connected()
            ts, pose, q, speed = self._sample()
            with self._state_lock:
                fresh = ts > self._last_stamp
                if fresh:
                    self._last_stamp = ts
            if fresh:
                break
            # ur_rtde keeps returning the last package when the stream stops: a
            # timestamp that does not move is a stale state, never returned as new.
            if time.monotonic() >= deadline:
                raise FrameTimeout(
                    f"{self._where()}: no new state within {timeout_s} s (controller timestamp stuck at "
                    f"{ts:.3f} s)"
                )
            time.sleep(min(period / 2.0, max(deadline - time.monotonic(), 0.0)))
        return ArmState(
            tcp_pose=Pose.from_ur(pose),
            joints_rad=np.asarray(q, dtype=np.float64),
            stamp_ns=int(round(ts * 1e9)),
            host_stamp_ns=time.time_ns(),
            moving=self._moving or not _at_rest(speed),
        )

    def _await_fresh(self, doing: str, timeout_s: float) -> float:
        """The controller timestamp (s) of a state newer than the latest one now, within
        ``timeout_s``: a command goes out only through a stream that still delivers.
        ``DriverError`` (``DeviceDisconnected`` when the connection is gone) otherwise."""
        period = 1.0 / self._rate_hz
        deadline = time.monotonic() + timeout_s
        ts0 = self._r.getTimestamp()
        while True:
            ts = self._r.getTimestamp()
            if ts > ts0:
                return ts
            if time.monotonic() >= deadline:
                self._require_connected()
                raise DriverError(
                    f"{self._where()}: {doing} not sent: no new state from the controller within "
                    f"{timeout_s:g} s (the stream stalls: a hung controller or network), so nothing is "
                    "known to have stopped: the arm may still be moving"
                )
            time.sleep(min(period / 4.0, max(deadline - time.monotonic(), 0.0)))

    # -- commands: ur_rtde's handshake, one at a time, always bounded --------------------

    def _acquire(self, doing: str, timeout_s: float) -> threading.Lock:
        """The command lock within ``timeout_s``; ``DriverError`` when another command's
        handshake (one the controller has not answered) still holds it."""
        lock = self._cmd_lock
        if not lock.acquire(timeout=max(timeout_s, 0.0)):
            raise DriverError(
                f"{self._where()}: {doing} not sent: the controller has not answered the previous "
                f"command for over {timeout_s:g} s (ur_rtde takes one command at a time); the arm may "
                "still be moving"
            )
        return lock

    def _send(self, lock: threading.Lock, doing: str, call: Callable[[Any], Any], answer_s: float) -> Any:
        """Run ``call(control interface)`` (one ur_rtde command) and return its result,
        waiting at most ``answer_s``. ``lock`` is held (acquired by the caller) and
        handed over: a helper thread makes the call and releases it when ur_rtde returns,
        which for a command the controller never answers is ur_rtde's own 300 s later.
        The caller only waits ``answer_s`` and gets a ``DriverError``."""
        box: dict[str, Any] = {}
        done = threading.Event()

        def run() -> None:
            try:
                box["value"] = call(self._c)
            except (RuntimeError, DriverError) as e:
                box["error"] = str(e)
            finally:
                lock.release()
                done.set()

        worker = threading.Thread(target=run, name=f"{self.name}-{doing}", daemon=True)
        try:
            worker.start()
        except BaseException:
            lock.release()
            raise
        if not done.wait(max(answer_s, 0.0)):
            raise DriverError(
                f"{self._where()}: {doing}: the controller did not answer within {answer_s:g} s (the "
                "command may still be carried out; check the teach pendant)"
            )
        worker.join(1.0)
        if "error" in box:
            raise self._failure(doing, box["error"])
        return box.get("value")

    def _command(self, doing: str, call: Callable[[Any], Any]) -> Any:
        """One command through a stream that delivers, under the lock, bounded."""
        self._await_fresh(doing, STALE_S)
        return self._send(self._acquire(doing, COMMAND_LOCK_S), doing, call, COMMAND_ANSWER_S)

    # -- motion ---------------------------------------------------------------------------

    def _stop(self, decel_mps2: float) -> None:
        if self._read_only:
            return  # no control interface, nothing of ours moves: nothing to send
        self._stop_requested.set()
        decel = float(decel_mps2) if math.isfinite(decel_mps2) and decel_mps2 > 0 else 10.0
        try:
            self._stop_by(decel, math.inf)
        except RuntimeError as e:
            failure = str(e)
        else:
            return
        raise self._failure("stopl", failure)

    def _stop_by(self, decel: float, deadline: float) -> None:
        """An asynchronous ``stopL(decel)``, then a state newer than its answer that shows
        the arm at rest; every wait bounded (and all of it by ``deadline``, monotonic s).
        ``DriverError`` when the stop was not sent, not answered or not seen to work."""
        self._stop_requested.set()
        problem = self._connection_problem()
        if problem is not None:
            # ur_rtde would try to reconnect inside stopL, for as long as a TCP connect
            # takes: there is nothing to send the stop through.
            raise DeviceDisconnected(
                f"{self._where()}: stopl not sent: {problem}; the arm may still be moving"
            )
        self._await_fresh("stopl", min(STALE_S, _left(deadline)))
        lock = self._acquire("stopl", min(STOP_LOCK_S, _left(deadline)))
        # asynchronous: ur_rtde returns once the script has taken it, not at rest (a
        # synchronous stopl waits for the arm inside ur_rtde, unbounded by this driver)
        self._send(lock, "stopl", lambda c: c.stopL(decel, True), min(STOP_ANSWER_S, _left(deadline)))
        ts_taken, _, _, speed = self._sample()
        brake_s = max(float(np.linalg.norm(speed[:3])), float(np.linalg.norm(speed[3:])) * ROTATION_RADIUS_M)
        limit_s = min(brake_s / decel + STOP_REST_MARGIN_S, _left(deadline))
        if not self._wait_at_rest(time.monotonic() + limit_s, after_ts=ts_taken):
            self._require_connected()
            raise DriverError(
                f"{self._where()}: stopl sent, but no state within {limit_s:.1f} s shows the arm at rest "
                "(the stream stalled, or the controller did not stop): the arm may still be moving"
            )

    def _ensure_program(self) -> None:
        """Before a move: connected, a moving-capable mode, ur_rtde's program running
        (restarted after a cleared protective stop, which ends it)."""
        self._require_connected()
        self._check_modes("move refused")
        if self._c.isProgramRunning():
            return
        if not self._command("reuploadScript", lambda c: c.reuploadScript()):
            raise DriverError(
                f"{self._where()}: ur_rtde could not upload its control script again (script port 30003): "
                "check the network and the teach pendant, then close and open the arm"
            )
        deadline = time.monotonic() + 5.0
        while not self._c.isProgramRunning():
            if time.monotonic() > deadline:
                raise DriverError(
                    f"{self._where()}: ur_rtde's control script is not running and did not restart within "
                    "5 s: check the teach pendant for a popup or a stopped program"
                )
            time.sleep(0.01)
        self._configure_tool()  # a new program starts from the installation's TCP and payload

    def _move_linear(self, pose: Pose, speed_mps: float, accel_mps2: float) -> bool:
        if self._read_only:
            raise DriverError(
                f"{self.name}: movel refused: opened read-only (open_read_only(), as `harvestd devices` "
                "does): close and open() it to move"
            )
        # Arm.move_linear checked the pose (finite, a rotation) and the numbers (finite).
        if speed_mps > self.max_speed_mps:
            raise DriverError(
                f"{self.name}: movel refused: speed {speed_mps} m/s exceeds {self.name}.max_speed_mps "
                f"{self.max_speed_mps}"
            )
        if accel_mps2 > self.max_accel_mps2:
            raise DriverError(
                f"{self.name}: movel refused: acceleration {accel_mps2} m/s^2 exceeds "
                f"{self.name}.max_accel_mps2 {self.max_accel_mps2}"
            )
        target = pose
        with self._move_lock:
            if self._move_active:
                raise DriverError(f"{self.name}: movel refused: another motion is running")
            self._move_active = True
            # A stop() before this call does not affect it; one from here on does, even
            # while the move is still being prepared (below) and nothing moves yet.
            self._stop_requested.clear()
        try:
            return self._start_and_follow(target, speed_mps, accel_mps2)
        except RuntimeError as e:  # raised below, outside this block: no chained traceback
            failure = str(e)
        finally:
            self._moving = False
            self._move_active = False
        raise self._failure("movel", failure)

    def _start_and_follow(self, target: Pose, speed_mps: float, accel_mps2: float) -> bool:
        self._ensure_program()
        start = Pose.from_ur(self._sample()[1])
        angle = float(np.linalg.norm(Rotation.from_matrix(start.rotation.T @ target.rotation).as_rotvec()))
        length = max(float(np.linalg.norm(target.position - start.position)), angle * ROTATION_RADIUS_M)
        ur_target = target.to_ur()
        self._await_fresh("movel", STALE_S)
        lock = self._acquire("movel", COMMAND_LOCK_S)
        try:
            # stop() sets the flag before it takes this lock: one that came while the move
            # was prepared (its stopL went to an arm at rest) cancels it here, unsent; one
            # that comes later finds the movel sent and stops it.
            if self._stop_requested.is_set():
                self.last_stop_reason = "stop()"
                lock.release()
                return False
            self._moving = True
            op_before = self._c.getAsyncOperationProgressEx().operationId()
        except BaseException:
            lock.release()
            raise
        sent = self._send(
            lock, "movel", lambda c: c.moveL(ur_target, speed_mps, accel_mps2, True), COMMAND_ANSWER_S
        )
        if not sent:
            self._require_connected()
            self._check_modes("move refused")
            raise DriverError(f"{self._where()}: the controller did not accept the movel")
        limit_s = 2.0 * move_duration_s(length, speed_mps, accel_mps2) + MOVE_MARGIN_S
        return self._follow(target, op_before, limit_s)

    def _follow(self, target: Pose, op_before: int, limit_s: float) -> bool:
        """Follow a sent async movel until the arm is at rest; True when at ``target``."""
        period = 1.0 / self._rate_hz
        t0 = time.monotonic()
        reason: str | None = None
        while True:
            self._require_connected()
            reason = _safety_stop_reason(int(self._r.getSafetyMode()))
            if reason is not None:
                break
            if not self._c.isProgramRunning():
                # a protective stop also stops the program, and ur_rtde's control
                # interface may see that a package before the receive interface sees the
                # safety mode: read the safety mode again from a newer package
                reason = self._safety_after_program_stop() or "program stopped on the controller"
                break
            status = self._c.getAsyncOperationProgressEx()
            if not status.isAsyncOperationRunning() and (
                status.operationId() != op_before or time.monotonic() - t0 > ASYNC_START_S
            ):
                break  # finished (or so short it came and went between two looks)
            if time.monotonic() - t0 > limit_s:
                try:
                    self._stop(2.0)
                except DriverError:
                    pass  # the error below says the move failed either way
                raise DriverError(f"{self._where()}: the move did not finish within {limit_s:.1f} s: stopped")
            if not self._stop_requested.wait(period):
                continue
            time.sleep(period)  # stopping: the event stays set, so it no longer paces the loop
        self._wait_at_rest(t0 + limit_s)
        if self._stop_requested.is_set():
            reason = "stop()"
        if reason is None:
            pose = Pose.from_ur(self._sample()[1])
            err_m = float(np.linalg.norm(pose.position - target.position))
            err_rad = float(
                np.linalg.norm(Rotation.from_matrix(target.rotation.T @ pose.rotation).as_rotvec())
            )
            if err_m > self.reach_tolerance_m or err_rad * ROTATION_RADIUS_M > self.reach_tolerance_m:
                reason = f"stopped by the controller {err_m * 1000:.2f} mm from the target"
        self.last_stop_reason = reason
        return reason is None

    def _safety_after_program_stop(self) -> str | None:
        """The safety reason a package newer than the latest one now gives (within
        :data:`SAFETY_RECHECK_S`), None when the safety mode is normal or no newer
        package came."""
        period = 1.0 / self._rate_hz
        ts0 = self._r.getTimestamp()
        deadline = time.monotonic() + SAFETY_RECHECK_S
        while self._r.getTimestamp() <= ts0 and time.monotonic() < deadline:
            time.sleep(period / 4.0)
        return _safety_stop_reason(int(self._r.getSafetyMode()))

    def _wait_at_rest(self, deadline: float, after_ts: float | None = None) -> bool:
        """Until a state newer than ``after_ts`` (default: the latest now) shows the TCP
        at rest (a stop brakes along the path), at most until ``deadline`` (monotonic s);
        whether one did."""
        period = 1.0 / self._rate_hz
        ts0 = self._r.getTimestamp() if after_ts is None else after_ts
        while time.monotonic() < deadline:
            self._require_connected()
            ts, _, _, speed = self._sample()
            if ts > ts0 and _at_rest(speed):
                return True
            time.sleep(period)
        return False


def _at_rest(speed: Any) -> bool:
    """Whether a TCP speed ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s) is a standstill."""
    return (
        float(np.linalg.norm(speed[:3])) < REST_SPEED_MPS
        and float(np.linalg.norm(speed[3:])) < REST_SPEED_RADPS
    )


def _disconnect_all(ifaces: list[Any]) -> None:
    """Disconnect and drop ur_rtde interfaces (a helper thread of close())."""
    while ifaces:
        iface = ifaces.pop()
        try:
            iface.disconnect()
        except RuntimeError:
            pass
        del iface  # the destructor, once nothing else holds it


def _left(deadline: float) -> float:
    """Seconds to ``deadline`` (monotonic; math.inf for none), never negative."""
    return max(deadline - time.monotonic(), 0.0)
