"""Specification of drivers.ur.URArm: the real ur_rtde client against an emulated controller.

Every test runs ur_rtde 1.6.5 (RTDEReceiveInterface, RTDEControlInterface and the
DashboardClient, unchanged) against ``sim_drivers.ur_emulator.URControllerEmulator`` on
127.0.0.1's UR ports (29999, 30003, 30004), one emulator at a time, closed with every
socket and its process at the end of the test. Expectations come from the emulator's own
true state and command log, and from the trapezoidal profile worked out by hand. Wall-clock
upper bounds are at least 3 s: the file runs beside hundreds of others on a loaded 2-core
machine.
"""

from __future__ import annotations

import math
import os
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from helpers_messages import look_down, targets_message
from scipy.spatial.transform import Rotation

import drivers.ur
from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, DriverError, FrameTimeout
from drivers.registry import create
from drivers.types import Pose
from drivers.ur import URArm
from sim_drivers.ur_emulator import (
    ROBOT_MODE_POWER_OFF,
    RTDE_PORT,
    SAFETY_MODE_PROTECTIVE_STOP,
    URControllerEmulator,
    wait_for,
)

pytest.importorskip("rtde_control", reason="ur_rtde is not installed")

HOST = "127.0.0.1"


@pytest.fixture
def emulator() -> Iterator[URControllerEmulator]:
    with URControllerEmulator() as emu:
        yield emu


@pytest.fixture
def arm(emulator: URControllerEmulator) -> Iterator[URArm]:
    a = URArm(name="arm", host=HOST, connect_timeout_s=1.0, tcp_offset=[0, 0, 0.12, 0, 0, 0], payload_kg=0.8)
    a.open()
    yield a
    a.close()


def open_sockets() -> int:
    """How many sockets this process holds open (Linux)."""
    fds = Path("/proc/self/fd")
    return sum(1 for fd in fds.iterdir() if _readlink(fd).startswith("socket:"))


def _readlink(p: Path) -> str:
    try:
        return os.readlink(p)
    except OSError:  # the listing's own fd, gone by now
        return ""


def movels(emu: URControllerEmulator) -> list:
    return [c for c in emu.commands() if c.kind == "movel"]


def run_in_thread(fn, *args) -> tuple[threading.Thread, dict]:
    out: dict = {}

    def body() -> None:
        t0 = time.monotonic()
        try:
            out["result"] = fn(*args)
        except Exception as e:  # handed to the test thread
            out["error"] = e
        out["elapsed_s"] = time.monotonic() - t0

    t = threading.Thread(target=body, daemon=True)
    t.start()
    return t, out


# -- connecting and reading --------------------------------------------------------------


def test_created_through_the_registry_it_reads_the_controllers_true_state(emulator):
    sockets = open_sockets()
    arm = create("arm", {"type": "ur", "host": HOST})
    assert isinstance(arm, URArm) and not arm.is_open
    with arm:
        truth = emulator.state()
        st = arm.read_state()
        # The arm stands still: the pose and joints are the emulator's, to the bit.
        np.testing.assert_allclose(st.tcp_pose.matrix, truth.pose.matrix, atol=1e-12)
        np.testing.assert_allclose(st.joints_rad, truth.joints_rad, atol=1e-12)
        assert not st.moving
        # stamp_ns is the controller's clock (seconds since it started), not the host's
        assert 0 < st.stamp_ns <= int(emulator.state().timestamp * 1e9)
        assert truth.timestamp * 1e9 - st.stamp_ns < 3e9
        assert abs(st.host_stamp_ns - time.time_ns()) < 3e9
        # never the same state twice
        stamps = [arm.read_state().stamp_ns for _ in range(5)]
        assert all(b > a for a, b in zip([st.stamp_ns, *stamps], stamps, strict=False))
        info = arm.info()
        assert info["type"] == "ur" and info["host"] == HOST
        assert info["serial"] == "20235500123" and info["controller_version"] == "5.15.0.12345"
        assert emulator.state().program_running  # ur_rtde uploaded and started its script
        # frequency_hz left unset: ur_rtde asks an e-Series for its 500 Hz (receive and control)
        assert emulator.state().rtde_frequencies == (500.0, 500.0) and info["frequency_hz"] == 500.0
    # closing stops ur_rtde's program and leaves no RTDE session behind
    assert wait_for(lambda: emulator.state().rtde_sessions == 0, 3.0)
    assert not emulator.state().program_running
    assert open_sockets() == sockets


def test_a_busy_port_fails_the_emulator_with_a_clear_error():
    squatter = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        squatter.bind((HOST, 30003))
        squatter.listen(1)
        with pytest.raises(RuntimeError, match="port 30003 on 127.0.0.1 is busy"):
            URControllerEmulator().open()
    finally:
        squatter.close()
    with URControllerEmulator() as emu:  # and nothing of the failed one is left behind
        assert emu.state().rtde_sessions == 0


# -- moving ----------------------------------------------------------------------------------


def test_move_linear_reaches_the_pose_at_the_commanded_speed(emulator, arm):
    # the fixture's tool: set on open, before any move
    assert [(c.kind, c.args) for c in emulator.commands()] == [
        ("set_tcp", (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)),
        ("set_payload", (0.8, 0.0, 0.0, 0.0)),
    ]
    truth = emulator.state()
    assert truth.tcp_offset == (0.0, 0.0, 0.12, 0.0, 0.0, 0.0) and truth.payload_kg == 0.8

    start = arm.read_state().tcp_pose
    # 8 cm in x and -6 cm in z (10 cm), and a 0.2 rad turn about base z (its 0.1 m
    # radius path is 2 cm, less than the translation, so the translation sets the time)
    turn = Rotation.from_rotvec([0.0, 0.0, 0.2]).as_matrix()
    target = Pose(start.position + [0.08, 0.0, -0.06], turn @ start.rotation)
    speed, accel = 0.2, 1.0
    t0 = time.monotonic()
    assert arm.move_linear(target, speed, accel) is True
    elapsed = time.monotonic() - t0
    assert arm.last_stop_reason is None

    truth = emulator.state()
    assert np.linalg.norm(truth.pose.position - target.position) < 1e-4  # within 0.1 mm
    np.testing.assert_allclose(truth.pose.rotation, target.rotation, atol=1e-6)
    assert not truth.moving
    # trapezoid by hand: 0.2 s up to 0.2 m/s (2 cm), 0.2 s down (2 cm), 6 cm at 0.2 m/s
    expected_s = 0.2 + 0.06 / 0.2 + 0.2
    assert expected_s * 0.95 <= elapsed <= expected_s + 3.0, elapsed
    (cmd,) = movels(emulator)
    np.testing.assert_allclose(cmd.args[:6], target.to_ur(), atol=1e-12)
    assert (cmd.speed, cmd.accel, cmd.asynchronous, cmd.outcome) == (speed, accel, True, "reached")
    # what the driver reads back is where the emulator's arm is
    np.testing.assert_allclose(arm.read_state().tcp_pose.position, truth.pose.position, atol=1e-12)


def test_stop_from_another_thread_returns_false_short_of_the_target(emulator, arm):
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.0, 0.25, 0.0], start.rotation)
    mover, out = run_in_thread(arm.move_linear, target, 0.1, 0.5)
    assert wait_for(lambda: emulator.state().pose.position[1] > start.position[1] + 0.03, 3.0)
    assert arm.read_state().moving
    stopper, stop_out = run_in_thread(arm.stop, 1.0)
    stopper.join(5.0)
    mover.join(5.0)
    assert not mover.is_alive() and not stopper.is_alive()
    assert "error" not in stop_out and "error" not in out, (stop_out, out)
    assert out["result"] is False and arm.last_stop_reason == "stop()"

    truth = emulator.state()
    assert not truth.moving and np.linalg.norm(truth.tcp_speed) == 0.0  # move returned at rest
    travelled = truth.pose.position[1] - start.position[1]
    assert 0.03 < travelled < 0.25 - 0.05  # stopped well short of the target
    kinds = [c.kind for c in emulator.commands()]
    assert kinds[-2:] == ["movel", "stopl"]
    assert emulator.commands()[-1].args == (1.0,)  # the deceleration asked for
    # asynchronous: ur_rtde returns once the script took it; the driver waits for rest itself
    assert emulator.commands()[-1].asynchronous is True
    assert movels(emulator)[-1].outcome == "stopped"
    assert not arm.read_state().moving


def test_a_stop_while_the_move_is_being_prepared_cancels_it_before_the_movel(emulator, arm):
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.05, 0.0, 0.0], start.rotation)
    prepare = arm._ensure_program

    def stop_lands_now() -> None:
        # another thread's stop() arrives after move_linear was called, before the movel
        stopper = threading.Thread(target=arm.stop, args=(1.0,))
        stopper.start()
        stopper.join(5.0)
        assert not stopper.is_alive()
        prepare()

    arm._ensure_program = stop_lands_now  # shadows the method on this instance only
    try:
        assert arm.move_linear(target, 0.1, 0.5) is False
    finally:
        del arm._ensure_program
    assert arm.last_stop_reason == "stop()"
    assert movels(emulator) == []  # never sent
    assert [c.kind for c in emulator.commands()][-1] == "stopl"  # the stop went to an arm at rest
    truth = emulator.state()
    assert not truth.moving
    np.testing.assert_allclose(truth.pose.matrix, start.matrix, atol=1e-12)

    # A stop() before a move_linear call (the arm idle) does not cancel that move.
    arm.stop(1.0)
    nearby = Pose(start.position + [0.01, 0.0, 0.0], start.rotation)
    assert arm.move_linear(nearby, 0.1, 0.5) is True and arm.last_stop_reason is None
    assert [c.outcome for c in movels(emulator)] == ["reached"]
    assert np.linalg.norm(emulator.state().pose.position - nearby.position) < 1e-4


def test_a_protective_stop_mid_move_returns_false_and_the_next_move_says_what_to_do(emulator, arm):
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.0, 0.0, -0.2], start.rotation)
    mover, out = run_in_thread(arm.move_linear, target, 0.1, 0.5)
    assert wait_for(lambda: emulator.state().pose.position[2] < start.position[2] - 0.02, 3.0)
    emulator.protective_stop()
    mover.join(5.0)
    assert out.get("result") is False, out
    assert arm.last_stop_reason == "protective_stop"
    truth = emulator.state()
    assert truth.safety_mode == SAFETY_MODE_PROTECTIVE_STOP and not truth.moving
    assert np.linalg.norm(truth.pose.position - target.position) > 0.1

    sent = len(emulator.commands())
    with pytest.raises(DriverError, match="PROTECTIVE_STOP.*unlock the protective stop"):
        arm.move_linear(target, 0.1, 0.5)
    assert len(emulator.commands()) == sent  # nothing was sent

    # Once cleared, the next move restarts ur_rtde's program (a protective stop ends it),
    # sets the tool again and moves.
    assert arm.status() == {
        "robot_mode": "RUNNING",
        "safety_mode": "PROTECTIVE_STOP",
        "program_running": False,
    }
    emulator.unlock_protective_stop()
    assert wait_for(lambda: arm.status()["safety_mode"] == "NORMAL", 3.0)  # the next RTDE package
    assert arm.move_linear(target, 0.25, 1.0) is True
    truth = emulator.state()
    assert truth.script_uploads == 2 and np.linalg.norm(truth.pose.position - target.position) < 1e-4
    assert [c.kind for c in emulator.commands()[sent:]] == ["set_tcp", "set_payload", "movel"]


def test_a_non_finite_or_non_rigid_pose_or_a_speed_over_the_cap_is_refused_before_anything_moves(
    emulator, arm
):
    here = arm.read_state().tcp_pose
    nan_pose = Pose(here.position.copy(), here.rotation.copy())
    nan_pose.position[0] = math.nan  # Pose checks at construction; its arrays stay mutable
    sheared = Pose(here.position.copy(), here.rotation.copy())
    sheared.rotation[0, 1] = 0.3
    before = emulator.commands()
    with pytest.raises(DriverError, match="not finite"):
        arm.move_linear(nan_pose, 0.1, 0.5)
    with pytest.raises(DriverError, match="not a rotation"):
        arm.move_linear(sheared, 0.1, 0.5)
    with pytest.raises(DriverError, match="max_speed_mps"):
        arm.move_linear(here, 0.6, 0.5)  # the driver's cap is 0.5 m/s by default
    with pytest.raises(DriverError, match="max_accel_mps2"):
        arm.move_linear(here, 0.1, 2.0)
    assert emulator.commands() == before
    np.testing.assert_allclose(emulator.state().pose.matrix, here.matrix, atol=1e-12)


# -- read-only (harvestd devices) and the RTDE rate -------------------------------------------

#: what the dashboard may be asked in read-only mode: queries, nothing that acts
DASHBOARD_QUERIES = {"PolyscopeVersion", "get serial number", "get robot model", "is in remote control"}


def test_read_only_streams_the_state_and_sends_the_robot_nothing(emulator):
    sockets = open_sockets()
    arm = URArm(host=HOST, connect_timeout_s=1.0, tcp_offset=[0, 0, 0.12, 0, 0, 0], payload_kg=0.8)
    arm.open_read_only()
    try:
        truth = emulator.state()
        st = arm.read_state()
        np.testing.assert_allclose(st.tcp_pose.matrix, truth.pose.matrix, atol=1e-12)
        np.testing.assert_allclose(st.joints_rad, truth.joints_rad, atol=1e-12)
        assert not st.moving and 0 < st.stamp_ns <= int(emulator.state().timestamp * 1e9)
        assert emulator.state().rtde_sessions == 1  # the receive interface only
        info = arm.info()
        assert info["read_only"] is True and info["remote_control"] is True
        assert info["serial"] == "20235500123" and info["frequency_hz"] == 500.0
        assert arm.status() == {"robot_mode": "RUNNING", "safety_mode": "NORMAL", "program_running": False}
        with pytest.raises(DriverError, match="movel refused: opened read-only"):
            arm.move_linear(Pose(st.tcp_pose.position + [0.01, 0.0, 0.0], st.tcp_pose.rotation), 0.1, 0.5)
        arm.stop(1.0)  # no control interface: nothing to send
    finally:
        arm.close()
    truth = emulator.state()
    # no control script went up, no tool, payload, motion or stop: the robot was left alone
    assert emulator.commands() == [] and truth.script_uploads == 0 and not truth.program_running
    assert truth.tcp_offset == (0.0,) * 6 and truth.payload_kg == 0.0
    assert set(emulator.dashboard_commands()) <= DASHBOARD_QUERIES, emulator.dashboard_commands()
    assert wait_for(lambda: emulator.state().rtde_sessions == 0, 3.0)
    assert open_sockets() == sockets


def test_read_only_reports_a_robot_in_local_control_and_protective_stop_instead_of_refusing_it():
    with URControllerEmulator(remote_control=False, safety_mode=SAFETY_MODE_PROTECTIVE_STOP) as emu:
        arm = URArm(host=HOST, connect_timeout_s=1.0)
        arm.open_read_only()
        try:
            st = arm.read_state()
            np.testing.assert_allclose(st.tcp_pose.matrix, emu.state().pose.matrix, atol=1e-12)
            assert arm.info()["remote_control"] is False
            assert arm.status()["safety_mode"] == "PROTECTIVE_STOP"
        finally:
            arm.close()
        assert emu.commands() == [] and emu.state().script_uploads == 0
        assert set(emu.dashboard_commands()) <= DASHBOARD_QUERIES


def test_on_a_cb3_the_default_rate_is_its_125_hz_and_a_higher_configured_one_is_refused_by_name():
    with URControllerEmulator(version=(3, 15, 7, 106331)) as emu:
        with URArm(host=HOST, connect_timeout_s=1.0) as arm:
            # ur_rtde chose the CB3's rate for both of its RTDE sessions
            assert emu.state().rtde_frequencies == (125.0, 125.0)
            assert arm.info()["frequency_hz"] == 125.0
            first = arm.read_state().stamp_ns
            assert arm.read_state().stamp_ns > first
        uploads = emu.state().script_uploads
        too_fast = URArm(host=HOST, connect_timeout_s=1.0, frequency_hz=500)
        with pytest.raises(DriverError, match=r"^arm\.frequency_hz: 500 Hz is above the 125 Hz"):
            too_fast.open()
        assert not too_fast.is_open
        assert emu.state().script_uploads == uploads  # refused before ur_rtde started anything


# -- faults ----------------------------------------------------------------------------------


def test_a_stalled_stream_is_a_timeout_never_the_old_state(emulator, arm):
    arm.read_state()
    emulator.stall_stream()
    time.sleep(0.05)  # packages already on their way arrive
    try:
        arm.read_state(timeout_s=0.3)  # the last package sent before the stall, if not read yet
    except FrameTimeout:
        pass
    # ur_rtde still says connected and still returns the last values: the driver does not
    t0 = time.monotonic()
    with pytest.raises(FrameTimeout, match=r"arm\.host: 127\.0\.0\.1: no new state within 0\.3 s"):
        arm.read_state(timeout_s=0.3)
    assert 0.3 <= time.monotonic() - t0 < 3.0
    stalled_until = emulator.state().timestamp  # no package sent since the stall began
    emulator.stall_stream(False)
    st = arm.read_state(timeout_s=3.0)
    assert st.stamp_ns / 1e9 > stalled_until  # fresh again: a package sent after the stall


# -- stop() and close() are bounded, and a stop that cannot be confirmed says so -------------


def test_a_stop_on_a_stalled_stream_sends_nothing_and_raises_within_a_bound(emulator, arm):
    arm.read_state()
    emulator.stall_stream()  # the controller hangs: sockets open, no states
    time.sleep(0.05)
    try:
        stopper, out = run_in_thread(arm.stop, 1.0)
        stopper.join(5.0)
        assert not stopper.is_alive(), "stop() still blocked after 5 s"
        # nothing is known to have stopped: an error, not a quiet return
        assert isinstance(out.get("error"), DriverError), out
        assert "stopl not sent: no new state from the controller" in str(out["error"])
        assert out["elapsed_s"] < 3.0
    finally:
        emulator.stall_stream(False)
    assert "stopl" not in [c.kind for c in emulator.commands()]  # nothing went out
    arm.stop(1.0)  # the stream delivers again: the stop goes out and is seen to work
    assert [c.kind for c in emulator.commands()][-1] == "stopl"


def test_close_on_a_stalled_stream_is_bounded_and_leaves_nothing_open(emulator):
    sockets = open_sockets()
    arm = URArm(host=HOST, connect_timeout_s=1.0)
    arm.open()
    arm.read_state()
    emulator.stall_stream()
    try:
        closer, out = run_in_thread(arm.close)
        closer.join(8.0)
        assert not closer.is_alive(), "close() still blocked after 8 s"
        assert "error" not in out, out
        # no command goes out on a stale stream; ur_rtde's disconnect, which retries until
        # the stream delivers, is left to a helper thread: <= 3 s + ur_rtde's ~1 s of destructors
        assert out["elapsed_s"] < 3.0 + 1.0, out
        assert "stopl" not in [c.kind for c in emulator.commands()]
    finally:
        emulator.stall_stream(False)
    assert not arm.is_open
    # once the stream delivers again, that helper finishes: nothing is left behind
    assert wait_for(lambda: not any(t.name == "arm-disconnect" for t in threading.enumerate()), 5.0)
    assert wait_for(lambda: emulator.state().rtde_sessions == 0, 3.0)
    assert wait_for(lambda: open_sockets() == sockets, 3.0)


def test_a_stop_the_controller_does_not_answer_raises_within_a_bound_and_others_do_not_queue(
    emulator, arm, monkeypatch
):
    monkeypatch.setattr(drivers.ur, "STOP_ANSWER_S", 0.3, raising=False)
    monkeypatch.setattr(drivers.ur, "STOP_LOCK_S", 0.3, raising=False)
    arm.read_state()
    emulator.hold_commands()  # the script hangs: the stopl is never answered (ur_rtde: 300 s)
    try:
        first, out1 = run_in_thread(arm.stop, 1.0)
        first.join(5.0)
        assert not first.is_alive(), "stop() still blocked after 5 s"
        assert isinstance(out1.get("error"), DriverError), out1
        assert "stopl: the controller did not answer within 0.3 s" in str(out1["error"])
        assert 0.3 <= out1["elapsed_s"] < 3.0
        # ur_rtde still waits for that answer: a second stop is refused after its bound
        second, out2 = run_in_thread(arm.stop, 1.0)
        second.join(5.0)
        assert not second.is_alive(), "the second stop() queued behind the first"
        assert isinstance(out2.get("error"), DriverError), out2
        assert "stopl not sent: the controller has not answered the previous command" in str(out2["error"])
        assert out2["elapsed_s"] < 3.0
    finally:
        emulator.hold_commands(False)
    # the first stopl is taken now; the second was never sent; the next stop works again
    assert wait_for(lambda: [c.kind for c in emulator.commands()].count("stopl") == 1, 3.0)
    assert wait_for(lambda: not arm._cmd_lock.locked(), 3.0)  # its handshake is over
    arm.stop(1.0)
    stops = [c for c in emulator.commands() if c.kind == "stopl"]
    assert len(stops) == 2 and all(c.asynchronous for c in stops)


def test_a_stop_after_which_no_state_shows_the_arm_at_rest_raises(emulator, arm, monkeypatch):
    monkeypatch.setattr(drivers.ur, "STOP_REST_MARGIN_S", 0.3, raising=False)
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.0, 0.2, 0.0], start.rotation)
    mover, out = run_in_thread(arm.move_linear, target, 0.1, 0.5)
    try:
        assert wait_for(lambda: emulator.state().pose.position[1] > start.position[1] + 0.02, 3.0)
        # the stopl is answered, then the network stops delivering: the arm brakes unseen
        emulator.stall_after_command("stopl")
        stopper, stop_out = run_in_thread(arm.stop, 1.0)
        stopper.join(5.0)
        assert not stopper.is_alive(), "stop() still blocked after 5 s"
        assert isinstance(stop_out.get("error"), DriverError), stop_out
        assert "stopl sent, but no state within" in str(stop_out["error"])
        # braking from 0.1 m/s at 1 m/s^2 takes 0.1 s, + the 0.3 s margin
        assert stop_out["elapsed_s"] < 3.0
        assert emulator.commands()[-1].kind == "stopl"  # it did go out
    finally:
        emulator.stall_stream(False)
    mover.join(5.0)
    assert not mover.is_alive() and out.get("result") is False, out
    assert arm.last_stop_reason == "stop()"
    assert not emulator.state().moving


def test_a_stop_during_the_tool_setup_waits_its_turn_and_never_interleaves_with_it(
    emulator, arm, monkeypatch
):
    monkeypatch.setattr(drivers.ur, "STOP_LOCK_S", 0.3, raising=False)
    sent = len(emulator.commands())
    emulator.hold_commands()  # setTcp stays in ur_rtde's handshake until released
    try:
        setup, setup_out = run_in_thread(arm._configure_tool)  # what a move does after a re-upload
        wait_for(lambda: arm._cmd_lock.locked(), 1.0)  # setTcp is in ur_rtde's handshake
        stopper, stop_out = run_in_thread(arm.stop, 1.0)
        stopper.join(5.0)
        assert not stopper.is_alive(), "stop() still blocked after 5 s"
    finally:
        emulator.hold_commands(False)
    # it waited its turn (at most STOP_LOCK_S) and said so; nothing went out
    assert isinstance(stop_out.get("error"), DriverError), stop_out
    assert "stopl not sent: the controller has not answered the previous command" in str(stop_out["error"])
    setup.join(5.0)
    assert not setup.is_alive() and "error" not in setup_out, setup_out
    # ur_rtde's one command register carried setTcp then setPayload, no stopl in between
    assert [(c.kind, c.args) for c in emulator.commands()[sent:]] == [
        ("set_tcp", (0.0, 0.0, 0.12, 0.0, 0.0, 0.0)),
        ("set_payload", (0.8, 0.0, 0.0, 0.0)),
    ]


class Faulty:
    """A real ur_rtde interface with some methods replaced: failures ur_rtde reports
    (a False return, a RuntimeError) that the emulator cannot provoke on its own."""

    def __init__(self, real, **replaced) -> None:
        self.real = real
        self.replaced = replaced

    def __getattr__(self, name: str):
        return self.replaced[name] if name in self.replaced else getattr(self.real, name)


def _raise(text: str):
    def fn(*_args):
        raise RuntimeError(text)

    return fn


def test_ur_rtde_failures_in_a_move_and_a_read_are_driver_errors(emulator, arm):
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.01, 0.0, 0.0], start.rotation)
    emulator.protective_stop()  # ends ur_rtde's program: the next move uploads it again
    assert wait_for(lambda: not arm.status()["program_running"], 3.0)
    emulator.unlock_protective_stop()
    assert wait_for(lambda: arm.status()["safety_mode"] == "NORMAL", 3.0)

    arm._rtde_c = Faulty(arm._rtde_c, reuploadScript=lambda: False)
    try:
        t0 = time.monotonic()
        with pytest.raises(DriverError, match="could not upload its control script again"):
            arm.move_linear(target, 0.1, 0.5)
        assert time.monotonic() - t0 < 3.0  # said at once, not after waiting 5 s for a program
    finally:
        arm._rtde_c = arm._rtde_c.real
    assert emulator.state().script_uploads == 1

    arm._rtde_c = Faulty(arm._rtde_c, setTcp=_raise("RTDEControlInterface: boom"))
    try:
        with pytest.raises(DriverError, match="setTcp: ur_rtde failed: RTDEControlInterface: boom"):
            arm.move_linear(target, 0.1, 0.5)  # the upload works, the tool setup fails
    finally:
        arm._rtde_c = arm._rtde_c.real
    assert movels(emulator) == []

    arm._rtde_r = Faulty(arm._rtde_r, getTimestamp=_raise("unable to get state data for specified key"))
    try:
        with pytest.raises(DriverError, match="read_state: ur_rtde failed: unable to get state data"):
            arm.read_state()
    finally:
        arm._rtde_r = arm._rtde_r.real
    assert arm.move_linear(target, 0.1, 0.5) is True  # and all is well again


class CloseRacingArm(URArm):
    """A URArm on which another thread's close() lands after the n-th read of its
    ur_rtde interfaces: from then on they read None, as close() leaves them."""

    def __init__(self, **kwargs) -> None:
        self._ifaces: dict = {}
        self._reads_left: int | None = None
        super().__init__(**kwargs)

    def close_after_reads(self, n: int | None) -> None:
        self._reads_left = n

    def _read(self, name: str):
        if self._reads_left is not None:
            if self._reads_left <= 0:
                return None
            self._reads_left -= 1
        return self._ifaces.get(name)

    _rtde_c = property(
        lambda self: self._read("_rtde_c"), lambda self, v: self._ifaces.__setitem__("_rtde_c", v)
    )
    _rtde_r = property(
        lambda self: self._read("_rtde_r"), lambda self, v: self._ifaces.__setitem__("_rtde_r", v)
    )


def test_a_close_from_another_thread_between_two_reads_is_a_disconnect_never_an_attribute_error(emulator):
    arm = CloseRacingArm(host=HOST, connect_timeout_s=1.0)
    arm.open()
    try:
        ops = {"read_state": lambda: arm.read_state(0.5), "stop": lambda: arm.stop(1.0), "status": arm.status}
        for what, op in ops.items():
            raced = 0
            for n in range(6):
                arm.close_after_reads(n)
                try:
                    op()
                except DeviceDisconnected as e:  # an AttributeError fails the test
                    assert str(e).startswith("arm.host: 127.0.0.1: "), (what, n, e)
                    raced += 1
                finally:
                    arm.close_after_reads(None)
            assert raced >= 2, what  # the close did land inside the call
    finally:
        arm.close_after_reads(None)
        arm.close()


def test_a_dropped_connection_is_device_disconnected_mid_move_and_after(emulator, arm):
    start = arm.read_state().tcp_pose
    target = Pose(start.position + [0.1, 0.0, 0.0], start.rotation)
    mover, out = run_in_thread(arm.move_linear, target, 0.05, 0.5)
    assert wait_for(lambda: emulator.state().moving, 3.0)
    emulator.drop_connections()
    mover.join(5.0)
    assert isinstance(out.get("error"), DeviceDisconnected), out
    assert "arm.host" in str(out["error"])
    # ur_rtde keeps the last values after the stream ends: they are never returned
    with pytest.raises(DeviceDisconnected):
        arm.read_state(timeout_s=0.5)
    t0 = time.monotonic()
    arm.close()
    assert time.monotonic() - t0 < 3.0
    assert not arm.is_open


def test_nothing_listening_is_device_not_found_naming_arm_host_quickly():
    arm = create("arm", {"type": "ur", "host": HOST, "connect_timeout_s": 0.5})
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFound, match=r"arm\.host: 127\.0\.0\.1.*port 29999"):
        arm.open()
    assert time.monotonic() - t0 < 3.0  # refused at once; bounded by connect_timeout_s at worst
    assert not arm.is_open


def test_a_controller_refusing_rtde_is_device_not_found_naming_the_port():
    with URControllerEmulator(refuse_ports=[RTDE_PORT]):
        arm = URArm(host=HOST, connect_timeout_s=0.5)
        with pytest.raises(DeviceNotFound, match=r"arm\.host: 127\.0\.0\.1.*port 30004"):
            arm.open()


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ({"safety_mode": SAFETY_MODE_PROTECTIVE_STOP}, "PROTECTIVE_STOP: find and remove the cause"),
        ({"robot_mode": ROBOT_MODE_POWER_OFF}, "not running .robot mode POWER_OFF.: power it on"),
        ({"remote_control": False}, "local control: switch it to Remote Control"),
    ],
    ids=["protective_stop", "powered_off", "local_control"],
)
def test_a_robot_that_cannot_move_fails_open_with_what_to_do(setup, message):
    with URControllerEmulator(**setup) as emu:
        arm = URArm(host=HOST, connect_timeout_s=1.0)
        with pytest.raises(DriverError, match=message):
            arm.open()
        assert not arm.is_open
        assert emu.state().script_uploads == 0  # refused before ur_rtde's program went up


def test_bad_config_is_a_config_error_naming_the_field():
    with pytest.raises(ConfigError, match=r"^arm\.host: missing"):
        create("arm", {"type": "ur"})
    assert create("arm", {"type": "ur", "host": HOST}).frequency_hz is None  # the controller's rate
    with pytest.raises(ConfigError, match=r"^arm\.frequency_hz: must be at most 500"):
        create("arm", {"type": "ur", "host": HOST, "frequency_hz": 1000})
    with pytest.raises(ConfigError, match=r"^arm\.tcp_offset: "):
        create("arm", {"type": "ur", "host": HOST, "tcp_offset": [0, 0, 0.1]})
    with pytest.raises(ConfigError, match=r"^arm\.max_speed_mps: must be at most 3.0"):
        create("arm", {"type": "ur", "host": HOST, "max_speed_mps": 5})


# -- the arm client on this driver -------------------------------------------------------


def test_the_arm_client_drives_the_ur_through_pre_approach_approach_retreat(emulator, zenoh_pair):
    from service.arm_client import ArmClient
    from service.bus import Bus, arm_events_key, targets_key
    from service.config import parse

    listener, connector = zenoh_pair
    robot = "ur_test"
    # one target message and no more: the watchdog must not take the real-time moves
    # (about 2.6 s in all) for a camera gone quiet
    section = {"input_timeout_s": 30.0}
    cfg = parse({"robot": robot, "zenoh": listener.model_dump(mode="json"), "arm_client": section})
    arm = URArm(host=HOST, connect_timeout_s=1.0)
    client_bus = Bus(cfg.zenoh, robot, "arm-client")
    client = ArmClient(cfg, client_bus, arm)
    peer = Bus(connector, robot, "perception")
    events: list[dict] = []
    client_bus.open()
    try:
        client.start()
        peer.open()
        peer.subscribe(arm_events_key(robot), lambda msg, _s: events.append(msg))
        pub = peer.publisher(targets_key(robot, "d405"))
        assert pub.wait_matched(5.0)
        # camera 40 cm above the plants looking down, a target 25 cm in front of it
        # (the arm client's own test's geometry): z 0.21, 0.15, 0.23 in base
        pub.put(targets_message(robot=robot, camera="d405", T_base_frame=look_down((0.0, 0.45, 0.40))))
        assert wait_for(lambda: any(e["event"] == "executed" for e in events), 10.0), events
    finally:
        client.stop()
        peer.close()
        client_bus.close()
    moves = movels(emulator)
    expected = [[0.0, 0.45, 0.21], [0.0, 0.45, 0.15], [0.0, 0.45, 0.23]]
    assert [c.outcome for c in moves] == ["reached"] * 3
    for cmd, want in zip(moves, expected, strict=True):
        np.testing.assert_allclose(cmd.pose.position, want, atol=1e-9)
        np.testing.assert_allclose(cmd.pose.rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # tool down
        assert (cmd.speed, cmd.accel) == (cfg.arm_client.speed_mps, cfg.arm_client.accel_mps2)
    np.testing.assert_allclose(emulator.state().pose.position, expected[-1], atol=1e-4)
