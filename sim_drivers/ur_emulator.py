"""``URControllerEmulator``: an emulated Universal Robots controller on 127.0.0.1.

It speaks enough of a real e-Series controller's network interfaces for ur_rtde 1.6.5's
``RTDEReceiveInterface``, ``RTDEControlInterface`` and ``DashboardClient`` to connect and
work unchanged: RTDE on port 30004 (protocol 2: packages 'V', 'v', 'O', 'I', 'S', 'P',
'U', big-endian; any number of sessions, each with its own output recipe and rate), the
dashboard server on 29999 (one text line a command, one a reply) and the script port
30003, where ur_rtde uploads its URScript control program. It does not run URScript: it
plays the part of ur_rtde's own control script, whose protocol is read from its source
-- the script signals ready (1) / done (2) on ``output_int_register_0``, the client
writes a command number to ``input_int_register_0`` (1 movej, 3 movel, 29 set_tcp, 17
set_payload, 31 protective_stop, 33 stopl, 47 is_steady, 255 stop script) with its
arguments in ``input_double_register_0..`` and ``input_int_register_1`` (async), and
async moves report on ``output_int_register_2`` (bit 15 running, bits 16-23 a write
counter, bits 24-30 the operation id). The arm is the mock arm's: a rest-to-rest linear
move of the tool centre point with a trapezoidal speed profile at the commanded tool
speed (m/s) and acceleration (m/s^2), rotations slerped and counted as the path of a
point ``ROTATION_RADIUS_M`` from the TCP, joints a fixed linear map of the pose
(:mod:`sim_drivers.mock_arm`). Poses are UR's ``[x, y, z, rx, ry, rz]`` (metres,
rotation vector in radians) in ``base``; ``timestamp`` is seconds since the emulator
started. Faults on request: a protective stop (mid-move or not), dropping every
connection (and refusing new ones), a stream that stalls with its connections open
(now, or just after a given command was answered), a script that takes no command,
ports that refuse connections from the start, a robot that is not running, a safety
mode other than normal, local instead of remote control.

ur_rtde's Python constructors keep the GIL while they wait for the controller, so the
controller cannot be a thread of the process that uses ur_rtde: it runs in a child
process (a fresh interpreter running this module) with one select loop at 500 Hz,
and this class talks to it over a pipe. The ports are UR's fixed ones (ur_rtde does not
let them be chosen), so one emulator runs at a time; a busy port fails :meth:`open` with
a clear error, and :meth:`close` closes every socket and joins the process.
"""

from __future__ import annotations

import json
import os
import re
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from drivers.types import Pose
from sim_drivers.mock_arm import DEFAULT_HOME, DEFAULT_JOINTS, JOINT_MAP, ROTATION_RADIUS_M, Trapezoid

_REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

HOST = "127.0.0.1"
RTDE_PORT = 30004
DASHBOARD_PORT = 29999
SCRIPT_PORT = 30003
#: the ports an emulator listens on, in the order it binds them
PORTS = (DASHBOARD_PORT, SCRIPT_PORT, RTDE_PORT)

# RTDE package types (UR's RTDE guide, protocol version 2)
RTDE_REQUEST_PROTOCOL_VERSION = ord("V")
RTDE_GET_URCONTROL_VERSION = ord("v")
RTDE_TEXT_MESSAGE = ord("M")
RTDE_DATA_PACKAGE = ord("U")
RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS = ord("O")
RTDE_CONTROL_PACKAGE_SETUP_INPUTS = ord("I")
RTDE_CONTROL_PACKAGE_START = ord("S")
RTDE_CONTROL_PACKAGE_PAUSE = ord("P")

# robot_mode (RTDE) values
ROBOT_MODE_POWER_OFF = 3
ROBOT_MODE_IDLE = 5
ROBOT_MODE_RUNNING = 7
# safety_mode (RTDE) values
SAFETY_MODE_NORMAL = 1
SAFETY_MODE_PROTECTIVE_STOP = 3
SAFETY_MODE_ROBOT_EMERGENCY_STOP = 7
SAFETY_MODE_FAULT = 9
# runtime_state values
RUNTIME_STOPPED = 1
RUNTIME_PLAYING = 2
# robot_status_bits
STATUS_POWER_ON = 1 << 0
STATUS_PROGRAM_RUNNING = 1 << 1
# safety_status_bits bit per safety mode (bit 0 normal, 1 reduced, 2 protective stop, ...)
SAFETY_BIT = {1: 0, 2: 1, 3: 2, 4: 3, 5: 4, 6: 5, 7: 6, 8: 8, 9: 9}
SAFETY_BIT_STOPPED_DUE_TO_SAFETY = 10

ROBOT_MODE_NAMES = {
    -1: "NO_CONTROLLER",
    0: "DISCONNECTED",
    1: "CONFIRM_SAFETY",
    2: "BOOTING",
    3: "POWER_OFF",
    4: "POWER_ON",
    5: "IDLE",
    6: "BACKDRIVE",
    7: "RUNNING",
}
SAFETY_MODE_NAMES = {
    1: "NORMAL",
    2: "REDUCED",
    3: "PROTECTIVE_STOP",
    4: "RECOVERY",
    5: "SAFEGUARD_STOP",
    6: "SYSTEM_EMERGENCY_STOP",
    7: "ROBOT_EMERGENCY_STOP",
    8: "VIOLATION",
    9: "FAULT",
}

# ur_rtde's control-script command numbers (include/ur_rtde/rtde.h, RobotCommand::Type)
CMD_NO_CMD = 0
CMD_MOVEJ = 1
CMD_MOVEL = 3
CMD_SET_PAYLOAD = 17
CMD_SET_TCP = 29
CMD_PROTECTIVE_STOP = 31
CMD_STOPL = 33
CMD_STOPJ = 34
CMD_IS_STEADY = 47
CMD_STOP_SCRIPT = 255
#: commands the script processes and answers with "ready" at once, every cycle
#: (servo / speed / force mode and other real-time ones): the emulator ignores them
REALTIME_CMDS = frozenset({6, 9, 10, 11, 24, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71})
CMD_NAMES = {
    CMD_MOVEJ: "movej",
    CMD_MOVEL: "movel",
    CMD_SET_PAYLOAD: "set_payload",
    CMD_SET_TCP: "set_tcp",
    CMD_PROTECTIVE_STOP: "protective_stop",
    CMD_STOPL: "stopl",
    CMD_STOPJ: "stopj",
    CMD_IS_STEADY: "is_steady",
    CMD_STOP_SCRIPT: "stop_script",
}
UR_CONTROLLER_RDY_FOR_CMD = 1
UR_CONTROLLER_DONE_WITH_CMD = 2

#: how hard the emulated arm brakes in a protective stop or when its program stops, m/s^2
SAFETY_DECEL_MPS2 = 5.0
#: seconds between the end of a script upload and the program running ("compiling")
SCRIPT_START_DELAY_S = 0.03
#: stall_after_command(): packages still streamed after the command's answer (ur_rtde
#: has to see the answer; what comes after it does not show the command's effect)
STALL_AFTER_PACKAGES = 3

_STRUCT = {
    "DOUBLE": ">d",
    "UINT32": ">I",
    "INT32": ">i",
    "UINT64": ">Q",
    "UINT8": ">B",
    "BOOL": ">?",
    "VECTOR3D": ">3d",
    "VECTOR6D": ">6d",
    "VECTOR6INT32": ">6i",
    "VECTOR6UINT32": ">6I",
}

_V6D = (
    "target_q target_qd target_qdd target_current target_moment actual_q actual_qd actual_current "
    "joint_control_output actual_TCP_pose actual_TCP_speed actual_TCP_force target_TCP_pose target_TCP_speed "
    "joint_temperatures actual_joint_voltage ft_raw_wrench payload_inertia actual_current_window "
    "actual_current_as_torque joint_position_deviation_ratio"
).split()
_DOUBLES = (
    "timestamp actual_execution_time speed_scaling target_speed_fraction actual_momentum actual_main_voltage "
    "actual_robot_voltage actual_robot_current standard_analog_input0 standard_analog_input1 "
    "standard_analog_output0 standard_analog_output1 payload tool_analog_input0 tool_analog_input1 "
    "tool_output_voltage tool_output_current tool_temperature speed_scaling_combined"
).split()
#: every output variable the emulator can stream, name -> RTDE type
OUTPUT_TYPES: dict[str, str] = {
    **dict.fromkeys(_V6D, "VECTOR6D"),
    **dict.fromkeys(_DOUBLES, "DOUBLE"),
    **dict.fromkeys(
        ["actual_tool_accelerometer", "payload_cog", "elbow_position", "elbow_velocity"], "VECTOR3D"
    ),
    "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64",
    "robot_mode": "INT32",
    "safety_mode": "INT32",
    "safety_status": "INT32",
    "joint_mode": "VECTOR6INT32",
    "runtime_state": "UINT32",
    "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32",
    "analog_io_types": "UINT32",
    "io_current": "DOUBLE",
    "tool_mode": "UINT32",
    "output_bit_registers0_to_31": "UINT32",
    "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    **{f"output_int_register_{i}": "INT32" for i in range(48)},
    **{f"output_double_register_{i}": "DOUBLE" for i in range(48)},
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
}
#: every input variable a client may set up, name -> RTDE type
INPUT_TYPES: dict[str, str] = {
    **{f"input_int_register_{i}": "INT32" for i in range(48)},
    **{f"input_double_register_{i}": "DOUBLE" for i in range(48)},
    "input_bit_registers0_to_31": "UINT32",
    "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
    "speed_slider_mask": "UINT32",
    "speed_slider_fraction": "DOUBLE",
    **dict.fromkeys(
        [
            "standard_digital_output_mask",
            "standard_digital_output",
            "configurable_digital_output_mask",
            "configurable_digital_output",
            "tool_digital_output_mask",
            "tool_digital_output",
            "standard_analog_output_mask",
            "standard_analog_output_type",
        ],
        "UINT8",
    ),
    "standard_analog_output_0": "DOUBLE",
    "standard_analog_output_1": "DOUBLE",
}


# -- what the test side sees ------------------------------------------------------------


@dataclass(frozen=True)
class EmulatorState:
    """The emulated controller's true state at controller time ``timestamp`` (s).

    ``tcp_pose`` is UR ``[x, y, z, rx, ry, rz]`` in ``base`` (m, rad); ``joints_rad`` 6
    angles; ``tcp_speed`` ``[vx, vy, vz, wx, wy, wz]`` (m/s, rad/s); ``moving`` True while
    a motion (a move or the braking of a stop) runs. ``script_uploads`` counts the
    URScript programs received on port 30003; ``rtde_frequencies`` is the rate (Hz) each
    open RTDE session asked for in its output setup (a CB3 streams at most 125 Hz, an
    e-Series 500 Hz; the emulator streams at the lower of the two)."""

    timestamp: float
    tcp_pose: tuple[float, ...]
    joints_rad: tuple[float, ...]
    tcp_speed: tuple[float, ...]
    moving: bool
    robot_mode: int
    safety_mode: int
    program_running: bool
    remote_control: bool
    tcp_offset: tuple[float, ...]
    payload_kg: float
    rtde_sessions: int
    script_uploads: int
    rtde_frequencies: tuple[float, ...]

    @property
    def pose(self) -> Pose:
        return Pose.from_ur(self.tcp_pose)


@dataclass(frozen=True)
class EmulatorCommand:
    """One command the emulated control script received.

    ``kind`` is a name from :data:`CMD_NAMES` (or ``"cmd_<n>"``); ``args`` the double
    registers it read (a move: the 6 target values then speed and acceleration; a stopl:
    the deceleration); ``asynchronous`` the async flag; ``timestamp`` controller time (s);
    ``outcome`` for a move ``"running"``, then ``"reached"``, ``"stopped"`` (a stopl, a
    new move or the program's end) or ``"protective_stop"``."""

    kind: str
    args: tuple[float, ...]
    asynchronous: bool
    timestamp: float
    outcome: str = ""

    @property
    def pose(self) -> Pose:
        """The target of a movel as ``T_base_tool``."""
        return Pose.from_ur(self.args[:6])

    @property
    def speed(self) -> float:
        return self.args[6]

    @property
    def accel(self) -> float:
        return self.args[7]


class URControllerEmulator:
    """An emulated UR controller on 127.0.0.1 (see the module docstring).

    Args:
        home: start pose, UR ``[x, y, z, rx, ry, rz]`` (m, rad), the mock arm's by default.
        joints: the 6 joint angles (rad) reported at ``home``.
        version: controller (PolyScope) version ``(major, minor, bugfix, build)``; a major
            above 3 is an e-Series (500 Hz), 3 a CB3 (125 Hz).
        serial: what ``get serial number`` answers.
        robot_mode, safety_mode: RTDE ``robot_mode`` / ``safety_mode`` at start.
        remote_control: what ``is in remote control`` answers.
        refuse_ports: ports that refuse connections (nothing listens on them).
        start_timeout_s: how long :meth:`open` waits for the controller to listen.
    """

    def __init__(
        self,
        home: Sequence[float] = DEFAULT_HOME,
        joints: Sequence[float] = DEFAULT_JOINTS,
        version: tuple[int, int, int, int] = (5, 15, 0, 12345),
        serial: str = "20235500123",
        robot_mode: int = ROBOT_MODE_RUNNING,
        safety_mode: int = SAFETY_MODE_NORMAL,
        remote_control: bool = True,
        refuse_ports: Sequence[int] = (),
        start_timeout_s: float = 10.0,
    ) -> None:
        self._config = {
            "home": [float(v) for v in home],
            "joints": [float(v) for v in joints],
            "version": tuple(int(v) for v in version),
            "serial": str(serial),
            "robot_mode": int(robot_mode),
            "safety_mode": int(safety_mode),
            "remote_control": bool(remote_control),
            "refuse_ports": [int(p) for p in refuse_ports],
        }
        self.start_timeout_s = float(start_timeout_s)
        self._process: subprocess.Popen | None = None
        self._rbuf = b""
        self._lock = threading.Lock()

    # -- life cycle ---------------------------------------------------------------------

    def open(self) -> None:
        """Start the controller; returns once it listens. ``RuntimeError`` when a port is
        busy or it does not come up within ``start_timeout_s``."""
        if self._process is not None:
            return
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_REPO_ROOT, env.get("PYTHONPATH", "")) if p)
        # A fresh interpreter (not fork: the caller may have threads; not multiprocessing's
        # spawn: it re-imports the caller's __main__) running this module.
        self._process = subprocess.Popen(
            [sys.executable, "-m", "sim_drivers.ur_emulator", json.dumps(self._config)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            env=env,
        )
        self._rbuf = b""
        try:
            status, payload = self._read_reply(self.start_timeout_s, "start")
            if status != "ok":
                raise RuntimeError(f"URControllerEmulator: {payload}")
        except BaseException:
            self.close()
            raise

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the controller: every socket closed, the process joined. Safe twice."""
        proc = self._process
        if proc is None:
            return
        try:
            with self._lock:
                proc.stdin.write(b'["shutdown", null]\n')
                proc.stdin.flush()
                proc.stdin.close()
        except (OSError, ValueError):
            pass
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout_s)
        proc.stdout.close()
        self._process = None

    def __enter__(self) -> URControllerEmulator:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- inspection and fault injection ----------------------------------------------------

    def state(self) -> EmulatorState:
        """The controller's true state now."""
        d = self._call("state")
        for k in ("tcp_pose", "joints_rad", "tcp_speed", "tcp_offset", "rtde_frequencies"):
            d[k] = tuple(d[k])
        return EmulatorState(**d)

    def commands(self) -> list[EmulatorCommand]:
        """Every command the control script received, oldest first."""
        return [EmulatorCommand(**{**c, "args": tuple(c["args"])}) for c in self._call("commands")]

    def dashboard_commands(self) -> list[str]:
        """Every line the dashboard server received (e.g. ``"PolyscopeVersion"``,
        ``"stop"``), oldest first: what a client asked or told the robot there."""
        return list(self._call("dashboard_commands"))

    def protective_stop(self) -> None:
        """Trigger a protective stop now: the arm brakes hard, ``safety_mode`` becomes
        PROTECTIVE_STOP and the control program stops (as on a real controller, it has
        to be started again once the stop is cleared)."""
        self._call("protective_stop")

    def unlock_protective_stop(self) -> None:
        """Clear a protective stop (what the pendant's or the dashboard's unlock does)."""
        self._call("unlock_protective_stop")

    def drop_connections(self) -> None:
        """The controller vanishes from the network: every client connection is closed
        and new ones are refused until :meth:`restore_connections`."""
        self._call("drop")

    def stall_stream(self, stalled: bool = True) -> None:
        """Stop (or resume) streaming RTDE data packages with every connection left
        open: a controller that hangs, or a network that stops delivering."""
        self._call("stall", bool(stalled))

    def restore_connections(self) -> None:
        """Listen again after :meth:`drop_connections`."""
        self._call("restore")

    def hold_commands(self, held: bool = True) -> None:
        """The control script takes no new command (or takes them again): a client's
        command stays unanswered, as when the program hangs, while the stream goes on."""
        self._call("hold", bool(held))

    def stall_after_command(self, kind: str | None) -> None:
        """Stall the stream (as :meth:`stall_stream`) a few packages after the control
        script answers the next command of ``kind`` (e.g. ``"stopl"``): the client gets
        the answer, then no state. None cancels it."""
        self._call("stall_after", kind)

    def set_modes(
        self,
        robot_mode: int | None = None,
        safety_mode: int | None = None,
        remote_control: bool | None = None,
    ) -> None:
        """Change the robot mode, the safety mode or the remote-control switch now."""
        self._call(
            "set_modes", {"robot_mode": robot_mode, "safety_mode": safety_mode, "remote": remote_control}
        )

    def _call(self, what: str, arg: Any = None, timeout_s: float = 5.0) -> Any:
        with self._lock:
            proc = self._process
            if proc is None:
                raise RuntimeError("URControllerEmulator: not open")
            try:
                proc.stdin.write(json.dumps([what, arg]).encode() + b"\n")
                proc.stdin.flush()
            except OSError as e:
                raise RuntimeError(f"URControllerEmulator: the controller process is gone ({e})") from None
            status, payload = self._read_reply(timeout_s, what)
        if status != "ok":
            raise RuntimeError(f"URControllerEmulator: {what}: {payload}")
        return payload

    def _read_reply(self, timeout_s: float, what: str) -> tuple[str, Any]:
        """One JSON line from the controller process, within ``timeout_s``."""
        proc = self._process
        fd = proc.stdout.fileno()
        deadline = time.monotonic() + timeout_s
        while b"\n" not in self._rbuf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise RuntimeError(f"URControllerEmulator: no answer to {what!r} within {timeout_s} s")
            chunk = os.read(fd, 65536)
            if not chunk:
                raise RuntimeError(
                    f"URControllerEmulator: the controller process exited (code {proc.poll()}) "
                    f"during {what!r}"
                )
            self._rbuf += chunk
        line, self._rbuf = self._rbuf.split(b"\n", 1)
        status, payload = json.loads(line)
        return status, payload


# -- the controller (runs in the child process) ------------------------------------------


def _child_main(config: dict[str, Any]) -> None:
    """The controller process: replies are JSON lines on stdout, requests on stdin."""
    out = sys.stdout.buffer

    def reply(status: str, payload: Any) -> None:
        out.write(json.dumps([status, payload]).encode() + b"\n")
        out.flush()

    controller = _Controller(config)
    try:
        controller.listen()
    except OSError as e:
        controller.close_all()
        reply("error", str(e))
        return
    reply("ok", None)
    try:
        controller.run(sys.stdin.buffer.raw, reply)
    finally:
        controller.close_all()


def _pack(rtype: str, value: Any) -> bytes:
    fmt = _STRUCT[rtype]
    if rtype.startswith("VECTOR"):
        return struct.pack(fmt, *value)
    return struct.pack(fmt, value)


def _package(ptype: int, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), ptype) + payload


class _RtdeSession:
    """One RTDE client connection: its recipes, its rate and its read buffer."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.buf = b""
        self.outputs: list[tuple[str, str]] = []
        self.period_cycles = 1
        self.started = False
        #: the rate (Hz) the client asked for in its output setup
        self.requested_hz: float | None = None
        self.inputs: dict[int, list[tuple[str, str]]] = {}
        self.next_input_id = 1


class _Motion:
    """A rest-to-rest linear move from ``start`` to ``target`` (or a braking of one)."""

    def __init__(
        self, start: Pose, target: Pose, v: float, a: float, t0: float, log_index: int | None
    ) -> None:
        self.start, self.target, self.t0, self.log_index = start, target, t0, log_index
        self.dp = target.position - start.position
        rot = Rotation.from_matrix(start.rotation.T @ target.rotation).as_rotvec()
        self.angle = float(np.linalg.norm(rot))
        self.axis_base = start.rotation @ (rot / self.angle) if self.angle > 0 else np.zeros(3)
        self.length = max(float(np.linalg.norm(self.dp)), self.angle * ROTATION_RADIUS_M)
        self.slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([start.rotation, target.rotation])))
        self.profile = Trapezoid(self.length, v, a) if self.length > 0 else None
        self.braking: tuple[float, float, float, float] | None = None  # t, s, v, decel
        self.async_op = False

    def at(self, t: float) -> tuple[float, float, bool]:
        """``(s, ds/dt, done)`` at controller time ``t``."""
        if self.profile is None:
            return 0.0, 0.0, True
        if self.braking is None:
            s, v = self.profile.at(t - self.t0)
            return s, v, t - self.t0 >= self.profile.duration
        tb, sb, vb, d = self.braking
        t_brake = vb / d
        tau = min(t - tb, t_brake)
        s = sb + vb * tau - 0.5 * d * tau * tau
        if s >= self.length:
            return self.length, 0.0, True
        return s, max(vb - d * tau, 0.0), t - tb >= t_brake

    def brake(self, t: float, decel: float) -> None:
        if self.braking is not None:
            tb, sb, vb, d = self.braking
            if decel <= d:
                return
        s, v, _ = self.at(t)
        self.braking = (t, s, v, max(decel, 1e-6))

    def place(self, s: float) -> Pose:
        w = 1.0 if self.length == 0 else min(max(s / self.length, 0.0), 1.0)
        return Pose(self.start.position + w * self.dp, self.slerp([w]).as_matrix()[0])

    def speed(self, v: float) -> np.ndarray:
        if self.length == 0:
            return np.zeros(6)
        rate = v / self.length
        return np.concatenate([rate * self.dp, rate * self.angle * self.axis_base])


class _Controller:
    """The emulated controller: sockets, the arm and ur_rtde's control script, stepped
    by one select loop."""

    def __init__(self, config: dict[str, Any]) -> None:
        self.version = tuple(config["version"])
        self.frequency = 500.0 if self.version[0] > 3 else 125.0
        self.serial = config["serial"]
        self.robot_mode = config["robot_mode"]
        self.safety_mode = config["safety_mode"]
        self.remote = config["remote_control"]
        self.refuse = set(config["refuse_ports"])
        self.home = Pose.from_ur(config["home"])
        self.home_joints = np.asarray(config["joints"], dtype=np.float64)
        self.pose = self.home
        self.tcp_speed = np.zeros(6)
        self.motion: _Motion | None = None
        self.t_start = time.monotonic()

        self.listeners: dict[int, socket.socket] = {}
        self.rtde: dict[socket.socket, _RtdeSession] = {}
        self.dashboard: dict[socket.socket, bytes] = {}
        self.script: dict[socket.socket, bytes] = {}
        self.dropped = False
        self.stalled = False
        #: the control script takes no new command (hold_commands())
        self.held = False
        #: stall the stream this many packages after the next command of this kind
        self.stall_after: str | None = None
        self.stall_in: int | None = None

        # controller registers, shared by every RTDE session
        self.in_regs: dict[str, Any] = {}
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.reg_offset = 0
        # ur_rtde's control script
        self.program_running = False
        self.program_start_at: float | None = None
        self.executing_cmd = False
        self.pending_done: str | None = None  # "motion": a synchronous move/stop still running
        self.async_wr_count = 0
        self.async_op_id = 0
        self.tcp_offset = [0.0] * 6
        self.payload_kg = 0.0
        self.log: list[dict[str, Any]] = []
        self.script_uploads = 0
        self.dashboard_log: list[str] = []

    # -- sockets -----------------------------------------------------------------------

    def listen(self) -> None:
        for port in PORTS:
            if port in self.refuse or port in self.listeners:
                continue
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                s.bind((HOST, port))
            except OSError as e:
                s.close()
                raise OSError(
                    f"port {port} on {HOST} is busy ({e.strerror}): is another emulator or a UR "
                    "controller simulator (URSim) running here?"
                ) from None
            s.listen(4)
            s.setblocking(False)
            self.listeners[port] = s

    def close_clients(self) -> None:
        for group in (self.rtde, self.dashboard, self.script):
            for s in list(group):
                s.close()
            group.clear()

    def close_all(self) -> None:
        self.close_clients()
        for s in self.listeners.values():
            s.close()
        self.listeners.clear()

    def now(self) -> float:
        return time.monotonic() - self.t_start

    def run(self, conn: Any, reply: Any) -> None:
        """Serve until a ``shutdown`` request or the end of ``conn`` (the parent went away)."""
        self._reply = reply
        self._rpc_buf = b""
        period = 1.0 / self.frequency
        cycle = 0
        next_cycle = time.monotonic()
        while True:
            timeout = max(next_cycle - time.monotonic(), 0.0)
            readers: list[Any] = [conn, *self.listeners.values(), *self.rtde, *self.dashboard, *self.script]
            ready, _, _ = select.select(readers, [], [], timeout)
            for r in ready:
                if r is conn:
                    if not self.handle_rpc(conn):
                        return
                elif r in self.listeners.values():
                    self.accept(r)
                elif r in self.rtde:
                    self.read_rtde(r)
                elif r in self.dashboard:
                    self.read_dashboard(r)
                elif r in self.script:
                    self.read_script(r)
            if time.monotonic() >= next_cycle:
                self.step()
                cycle += 1
                self.publish(cycle)
                next_cycle += period
                if next_cycle < time.monotonic():  # late (a loaded machine): skip, never burst
                    next_cycle = time.monotonic() + period

    def accept(self, listener: socket.socket) -> None:
        try:
            sock, _ = listener.accept()
        except OSError:
            return
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        port = listener.getsockname()[1]
        if port == RTDE_PORT:
            self.rtde[sock] = _RtdeSession(sock)
        elif port == DASHBOARD_PORT:
            self.dashboard[sock] = b""
            self.send(sock, b"Connected: Universal Robots Dashboard Server\n")
        else:
            self.script[sock] = b""

    def drop(self, sock: socket.socket) -> None:
        sock.close()
        self.rtde.pop(sock, None)
        self.dashboard.pop(sock, None)
        self.script.pop(sock, None)

    def send(self, sock: socket.socket, data: bytes) -> None:
        try:
            sock.sendall(data)
        except OSError:
            self.drop(sock)

    def recv(self, sock: socket.socket) -> bytes | None:
        try:
            data = sock.recv(65536)
        except BlockingIOError:
            return b""
        except OSError:
            data = b""
        if not data:
            self.drop(sock)
            return None
        return data

    # -- RPC from the test process ---------------------------------------------------------

    def handle_rpc(self, conn: Any) -> bool:
        chunk = os.read(conn.fileno(), 65536)
        if not chunk:
            return False
        self._rpc_buf += chunk
        while b"\n" in self._rpc_buf:
            line, self._rpc_buf = self._rpc_buf.split(b"\n", 1)
            what, arg = json.loads(line)
            if what == "shutdown":
                return False
            try:
                result = self.rpc(what, arg)
            except Exception as e:  # the test side gets the error, the controller lives on
                self._reply("error", f"{type(e).__name__}: {e}")
            else:
                self._reply("ok", result)
        return True

    def rpc(self, what: str, arg: Any) -> Any:
        if what == "state":
            return {
                "timestamp": self.now(),
                "tcp_pose": tuple(self.pose.to_ur()),
                "joints_rad": tuple(float(v) for v in self.joints()),
                "tcp_speed": tuple(float(v) for v in self.tcp_speed),
                "moving": self.motion is not None,
                "robot_mode": self.robot_mode,
                "safety_mode": self.safety_mode,
                "program_running": self.program_running,
                "remote_control": self.remote,
                "tcp_offset": tuple(self.tcp_offset),
                "payload_kg": self.payload_kg,
                "rtde_sessions": len(self.rtde),
                "script_uploads": self.script_uploads,
                "rtde_frequencies": tuple(
                    s.requested_hz for s in self.rtde.values() if s.requested_hz is not None
                ),
            }
        if what == "commands":
            return [dict(c) for c in self.log]
        if what == "dashboard_commands":
            return list(self.dashboard_log)
        if what == "protective_stop":
            self.protective_stop()
            return None
        if what == "unlock_protective_stop":
            if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                self.safety_mode = SAFETY_MODE_NORMAL
            return None
        if what == "drop":
            self.dropped = True
            self.close_all()
            return None
        if what == "stall":
            self.stalled = bool(arg)
            return None
        if what == "hold":
            self.held = bool(arg)
            return None
        if what == "stall_after":
            self.stall_after = None if arg is None else str(arg)
            return None
        if what == "restore":
            self.dropped = False
            self.listen()
            return None
        if what == "set_modes":
            if arg["robot_mode"] is not None:
                self.robot_mode = int(arg["robot_mode"])
            if arg["safety_mode"] is not None:
                self.safety_mode = int(arg["safety_mode"])
            if arg["remote"] is not None:
                self.remote = bool(arg["remote"])
            return None
        raise ValueError(f"unknown request {what!r}")

    # -- the arm -----------------------------------------------------------------------------

    def joints(self) -> np.ndarray:
        drot = Rotation.from_matrix(self.home.rotation.T @ self.pose.rotation).as_rotvec()
        delta = np.concatenate([self.pose.position - self.home.position, drot])
        return self.home_joints + JOINT_MAP @ delta

    def pose_of_joints(self, q: Sequence[float]) -> Pose:
        """The pose whose joints (by the fixed map) are ``q``: the inverse of :meth:`joints`."""
        delta = np.linalg.solve(JOINT_MAP, np.asarray(q, dtype=np.float64) - self.home_joints)
        return Pose(
            self.home.position + delta[:3], self.home.rotation @ Rotation.from_rotvec(delta[3:]).as_matrix()
        )

    def start_motion(self, target: Pose, v: float, a: float, log_index: int) -> None:
        self.end_motion("stopped")  # a new move replaces a running one (the script kills its thread)
        self.motion = _Motion(self.pose, target, max(v, 1e-6), max(a, 1e-6), self.now(), log_index)

    def end_motion(self, outcome: str) -> None:
        m = self.motion
        if m is None:
            return
        self.motion = None
        self.tcp_speed = np.zeros(6)
        if m.log_index is not None and self.log[m.log_index]["outcome"] == "running":
            self.log[m.log_index]["outcome"] = outcome
        if m.async_op:
            self.signal_async(-1)

    def step(self) -> None:
        """One controller cycle: the arm, then the control program."""
        t = self.now()
        m = self.motion
        if m is not None:
            s, v, done = m.at(t)
            self.pose = m.place(s)
            self.tcp_speed = m.speed(v)
            if done:
                self.end_motion("stopped" if m.braking is not None else "reached")
                if self.pending_done == "motion":
                    self.pending_done = None
                    self.signal_done()
        if self.program_start_at is not None and t >= self.program_start_at:
            self.program_start_at = None
            self.start_program()
        if self.program_running:
            self.script_cycle()

    def protective_stop(self) -> None:
        self.safety_mode = SAFETY_MODE_PROTECTIVE_STOP
        if self.motion is not None:
            self.motion.brake(self.now(), SAFETY_DECEL_MPS2)
            if self.motion.log_index is not None:
                self.log[self.motion.log_index]["outcome"] = "protective_stop"
        self.stop_program()

    # -- ur_rtde's control script ---------------------------------------------------------

    def start_program(self) -> None:
        if self.robot_mode != ROBOT_MODE_RUNNING or self.safety_mode not in (1, 2):
            return  # a real controller refuses to play a program then
        self.program_running = True
        self.executing_cmd = False
        self.pending_done = None
        self.signal_async(-1)  # reset_async_progress()
        self.signal_ready()

    def stop_program(self) -> None:
        """The program ends (stop script, dashboard stop, protective stop): the arm brakes."""
        self.program_running = False
        self.program_start_at = None
        self.pending_done = None
        m = self.motion
        if m is not None:
            m.brake(self.now(), SAFETY_DECEL_MPS2)
            if m.log_index is not None and self.log[m.log_index]["outcome"] == "running":
                self.log[m.log_index]["outcome"] = "stopped"
            # Without the program nothing writes the registers: the async progress keeps
            # its last value, as on a real controller.
            m.async_op = False

    def reg_int(self, i: int) -> int:
        return int(self.in_regs.get(f"input_int_register_{i + self.reg_offset}", 0))

    def reg_double(self, i: int) -> float:
        return float(self.in_regs.get(f"input_double_register_{i + self.reg_offset}", 0.0))

    def signal_ready(self) -> None:
        self.out_int[self.reg_offset + 0] = UR_CONTROLLER_RDY_FOR_CMD

    def signal_done(self) -> None:
        self.out_int[self.reg_offset + 0] = UR_CONTROLLER_DONE_WITH_CMD

    def signal_async(self, value: int) -> None:
        """The script's write_async_progress_register(value): 0 starts an operation,
        a negative value finishes it, a positive one is its progress."""
        self.async_wr_count = 0 if self.async_wr_count >= 127 else self.async_wr_count + 1
        if value == 0:
            self.async_op_id = 0 if self.async_op_id >= 127 else self.async_op_id + 1
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_int[self.reg_offset + 2] = reg

    def script_cycle(self) -> None:
        if self.pending_done is not None:
            return  # the script is blocked in a synchronous movel / stopl
        if self.held:
            return  # hangs: the command register is not read, nothing is answered
        cmd = self.reg_int(0)
        if cmd in REALTIME_CMDS:
            self.signal_ready()
        elif cmd == CMD_NO_CMD:
            self.executing_cmd = False
            self.signal_ready()
        elif not self.executing_cmd:
            self.executing_cmd = True
            self.process_cmd(cmd)

    def process_cmd(self, cmd: int) -> None:
        kind = CMD_NAMES.get(cmd, f"cmd_{cmd}")
        # only moves and stops read the async flag (input_int_register_1)
        asynchronous = self.reg_int(1) == 1 and cmd in (CMD_MOVEJ, CMD_MOVEL, CMD_STOPL, CMD_STOPJ)
        n_args = {CMD_MOVEJ: 8, CMD_MOVEL: 8, CMD_SET_TCP: 6, CMD_SET_PAYLOAD: 4, CMD_STOPL: 1, CMD_STOPJ: 1}
        args = tuple(self.reg_double(i) for i in range(n_args.get(cmd, 0)))
        entry = {
            "kind": kind,
            "args": args,
            "asynchronous": asynchronous,
            "timestamp": self.now(),
            "outcome": "",
        }
        self.log.append(entry)
        index = len(self.log) - 1
        if self.stall_after == kind:
            self.stall_after = None
            self.stall_in = STALL_AFTER_PACKAGES  # the answer (and a few states) still go out
        if cmd in (CMD_MOVEL, CMD_MOVEJ):
            entry["outcome"] = "running"
            target = Pose.from_ur(args[:6]) if cmd == CMD_MOVEL else self.pose_of_joints(args[:6])
            self.start_motion(target, args[6], args[7], index)
            if asynchronous:
                self.motion.async_op = True
                self.signal_async(0)
            else:
                self.pending_done = "motion"
                return
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            if self.motion is not None:
                decel = args[0] if args[0] > 0 else SAFETY_DECEL_MPS2
                self.motion.brake(self.now(), decel)
                if self.motion.async_op:  # stop_async_move(): the move's operation ends here
                    self.motion.async_op = False
                    self.signal_async(-1)
                if self.motion.log_index is not None:
                    self.log[self.motion.log_index]["outcome"] = "stopped"
                if asynchronous:
                    self.motion.async_op = True
                    self.signal_async(0)
                else:
                    self.pending_done = "motion"
                    return
        elif cmd == CMD_IS_STEADY:
            self.out_int[self.reg_offset + 1] = 0 if self.motion is not None else 1
        elif cmd == CMD_SET_TCP:
            self.tcp_offset = [float(v) for v in args]
        elif cmd == CMD_SET_PAYLOAD:
            self.payload_kg = float(args[0])
        elif cmd == CMD_PROTECTIVE_STOP:
            self.protective_stop()
            return
        elif cmd == CMD_STOP_SCRIPT:
            self.stop_program()
            return
        self.signal_done()

    def read_script(self, sock: socket.socket) -> None:
        data = self.recv(sock)
        if not data:
            return
        buf = self.script[sock] + data
        # A program is "def name():" ... a top-level "end"; ur_rtde sends one per upload.
        while (m := re.search(rb"^def \w+\(\):\n.*?^end[ \t]*(?:\n|$)", buf, re.S | re.M)) is not None:
            program = m.group(0)
            buf = buf[m.end() :]
            off = re.search(rb"reg_offset_int = (\d+)", program)
            self.reg_offset = int(off.group(1)) if off else 0
            self.script_uploads += 1
            if self.program_running:  # a new program replaces the running one
                self.stop_program()
            self.program_start_at = self.now() + SCRIPT_START_DELAY_S
        self.script[sock] = buf[-1_000_000:]

    # -- the dashboard server --------------------------------------------------------------

    def read_dashboard(self, sock: socket.socket) -> None:
        data = self.recv(sock)
        if not data:
            return
        buf = self.dashboard[sock] + data
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            cmd = line.decode("utf-8", "replace").strip()
            self.dashboard_log.append(cmd)
            reply = self.dashboard_reply(cmd)
            if sock not in self.dashboard:
                return
            self.send(sock, reply.encode() + b"\n")
            if reply == "Disconnected":
                self.drop(sock)
                return
        if sock in self.dashboard:
            self.dashboard[sock] = buf

    def dashboard_reply(self, cmd: str) -> str:
        v = ".".join(str(x) for x in self.version)
        low = cmd.lower()
        if low in ("polyscopeversion", "version"):
            return f"URSoftware {v} (Dec 01 2026)"
        if low == "get serial number":
            return self.serial
        if low == "get robot model":
            return "UR5"
        if low == "is in remote control":
            return "true" if self.remote else "false"
        if low == "robotmode":
            return f"Robotmode: {ROBOT_MODE_NAMES.get(self.robot_mode, 'UNKNOWN')}"
        if low in ("safetystatus", "safetymode"):
            return f"{cmd[0].upper()}{low[1:]}: {SAFETY_MODE_NAMES.get(self.safety_mode, 'UNKNOWN')}"
        if low == "programstate":
            return ("PLAYING" if self.program_running else "STOPPED") + " rtde_control"
        if low == "running":
            return f"Program running: {'true' if self.program_running else 'false'}"
        if low == "stop":
            if self.program_running:
                self.stop_program()
            return "Stopped"
        if low == "unlock protective stop":
            if self.safety_mode == SAFETY_MODE_PROTECTIVE_STOP:
                self.safety_mode = SAFETY_MODE_NORMAL
            return "Protective stop releasing"
        if low == "close safety popup":
            return "closing safety popup"
        if low == "quit":
            return "Disconnected"
        return f"could not understand: '{cmd}'"

    # -- RTDE ------------------------------------------------------------------------------

    def read_rtde(self, sock: socket.socket) -> None:
        session = self.rtde[sock]
        data = self.recv(sock)
        if not data:
            return
        session.buf += data
        while len(session.buf) >= 3:
            size, ptype = struct.unpack_from(">HB", session.buf)
            if size < 3:
                self.drop(sock)
                return
            if len(session.buf) < size:
                break
            payload = session.buf[3:size]
            session.buf = session.buf[size:]
            reply = self.rtde_package(session, ptype, payload)
            if reply is not None:
                self.send(sock, reply)
            if sock not in self.rtde:
                return

    def rtde_package(self, session: _RtdeSession, ptype: int, payload: bytes) -> bytes | None:
        if ptype == RTDE_REQUEST_PROTOCOL_VERSION:
            (version,) = struct.unpack(">H", payload[:2])
            return _package(ptype, struct.pack(">B", 1 if version in (1, 2) else 0))
        if ptype == RTDE_GET_URCONTROL_VERSION:
            return _package(ptype, struct.pack(">IIII", *self.version))
        if ptype == RTDE_CONTROL_PACKAGE_SETUP_OUTPUTS:
            (freq,) = struct.unpack(">d", payload[:8])
            session.requested_hz = freq
            names = [n for n in payload[8:].decode().split(",") if n]  # ur_rtde ends with ","
            types = [OUTPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if "NOT_FOUND" not in types:
                session.outputs = list(zip(names, types, strict=True))
                freq = min(max(freq, 1.0), self.frequency)
                session.period_cycles = max(1, round(self.frequency / freq))
            return _package(ptype, struct.pack(">B", 1) + ",".join(types).encode())
        if ptype == RTDE_CONTROL_PACKAGE_SETUP_INPUTS:
            names = [n for n in payload.decode().split(",") if n]
            types = [INPUT_TYPES.get(n, "NOT_FOUND") for n in names]
            if all(t in _STRUCT for t in types):
                rid = session.next_input_id
                session.next_input_id += 1
                session.inputs[rid] = list(zip(names, types, strict=True))
            else:
                rid = 0
            return _package(ptype, struct.pack(">B", rid) + ",".join(types).encode())
        if ptype == RTDE_CONTROL_PACKAGE_START:
            session.started = bool(session.outputs) or bool(session.inputs)
            return _package(ptype, struct.pack(">B", 1 if session.started else 0))
        if ptype == RTDE_CONTROL_PACKAGE_PAUSE:
            session.started = False
            return _package(ptype, struct.pack(">B", 1))
        if ptype == RTDE_DATA_PACKAGE:
            self.rtde_inputs(session, payload)
            return None
        return None  # text messages and anything else: nothing to answer

    def rtde_inputs(self, session: _RtdeSession, payload: bytes) -> None:
        if not payload:
            return
        recipe = session.inputs.get(payload[0])
        if recipe is None:
            return
        offset = 1
        values: dict[str, Any] = {}
        for name, rtype in recipe:
            fmt = _STRUCT[rtype]
            n = struct.calcsize(fmt)
            if offset + n > len(payload):
                return  # a truncated package changes nothing
            v = struct.unpack_from(fmt, payload, offset)
            values[name] = v if rtype.startswith("VECTOR") else v[0]
            offset += n
        self.in_regs.update(values)

    def output_value(self, name: str) -> Any:
        if name == "timestamp":
            return self.now()
        if name in ("actual_TCP_pose", "target_TCP_pose"):
            return self.pose.to_ur()
        if name in ("actual_q", "target_q"):
            return self.joints()
        if name in ("actual_TCP_speed", "target_TCP_speed"):
            return self.tcp_speed
        if name in ("actual_qd", "target_qd"):
            return JOINT_MAP @ self.tcp_speed
        if name == "robot_mode":
            return self.robot_mode
        if name == "safety_mode":
            return self.safety_mode
        if name == "safety_status":
            return self.safety_mode
        if name == "runtime_state":
            return RUNTIME_PLAYING if self.program_running else RUNTIME_STOPPED
        if name == "robot_status_bits":
            bits = STATUS_POWER_ON if self.robot_mode >= 4 else 0
            return bits | (STATUS_PROGRAM_RUNNING if self.program_running else 0)
        if name == "safety_status_bits":
            bits = 1 << SAFETY_BIT.get(self.safety_mode, 0)
            if self.safety_mode not in (1, 2):
                bits |= 1 << SAFETY_BIT_STOPPED_DUE_TO_SAFETY
            return bits
        if name in ("speed_scaling", "target_speed_fraction", "speed_scaling_combined"):
            return 1.0
        if name == "payload":
            return self.payload_kg
        if name == "joint_mode":
            return [253] * 6  # JOINT_RUNNING_MODE
        if name.startswith("output_int_register_"):
            return self.out_int[int(name.rsplit("_", 1)[1])]
        if name.startswith("output_double_register_"):
            return self.out_double[int(name.rsplit("_", 1)[1])]
        if name.startswith("input_"):
            return self.in_regs.get(name, 0)
        rtype = OUTPUT_TYPES[name]
        if rtype.startswith("VECTOR"):
            return [0] * int(rtype[6])
        return 0

    def publish(self, cycle: int) -> None:
        if self.stall_in is not None:
            self.stall_in -= 1
            if self.stall_in < 0:
                self.stall_in = None
                self.stalled = True
        if self.stalled:
            return
        for sock, session in list(self.rtde.items()):
            if not session.started or not session.outputs or cycle % session.period_cycles:
                continue
            body = b"".join(_pack(t, self.output_value(n)) for n, t in session.outputs)
            self.send(sock, _package(RTDE_DATA_PACKAGE, struct.pack(">B", 1) + body))


def wait_for(predicate: Any, timeout_s: float, step_s: float = 0.005) -> Any:
    """Poll ``predicate`` until it returns something truthy or ``timeout_s`` passes;
    returns its last value (a helper for tests that watch the emulator)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value or time.monotonic() >= deadline:
            return value
        time.sleep(step_s)


if __name__ == "__main__":
    _child_main(json.loads(sys.argv[1]))
