"""The ``harvestd`` console script, run as a subprocess exactly as systemd or a user runs it.

Config errors are one line and exit status 2; SIGTERM and SIGINT stop ``harvestd run``
within 2 s with status 0 after a final ``stopped`` status on the bus; ``harvestd echo``
prints what a Zenoh publisher sends; ``harvestd demo`` gets targets to the arm client.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import time
from pathlib import Path

import pytest

CONFIG_ERROR = 2
REPO = Path(__file__).resolve().parents[1]


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def run_cli(exe: str, *args: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess:
    return subprocess.run([exe, *args], capture_output=True, text=True, timeout=timeout_s)


def assert_one_config_error_line(proc: subprocess.CompletedProcess, *fragments: str) -> None:
    lines = proc.stderr.splitlines()
    assert proc.returncode == CONFIG_ERROR, proc.stderr
    assert len(lines) == 1, f"expected one line, got:\n{proc.stderr}"
    assert lines[0].startswith("harvestd: config error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert "Traceback" not in proc.stderr


def test_version_is_printed(harvestd_exe):
    proc = run_cli(harvestd_exe, "--version")
    assert proc.returncode == 0 and proc.stdout.startswith("harvestd ")


def test_run_with_a_wrong_field_prints_one_line_naming_it_and_exits_2(harvestd_exe, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("robot: r1\nservice:\n  read_timout_s: 1.0\n")
    proc = run_cli(harvestd_exe, "run", "--config", str(bad))
    assert_one_config_error_line(proc, "service.read_timout_s", "unknown field")


def test_run_with_a_bad_value_names_the_field(harvestd_exe, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("service:\n  max_frame_age_s: -2\n")
    proc = run_cli(harvestd_exe, "run", "--config", str(bad))
    assert_one_config_error_line(proc, "service.max_frame_age_s", "greater than 0")


def test_run_with_a_missing_file_or_bad_yaml_is_one_line_and_exit_2(harvestd_exe, tmp_path):
    missing = tmp_path / "missing.yaml"
    assert_one_config_error_line(
        run_cli(harvestd_exe, "run", "--config", str(missing)), str(missing), "no such file"
    )
    broken = tmp_path / "broken.yaml"
    broken.write_text("camera:\n  name: d405\n   type: sim\n")
    assert_one_config_error_line(
        run_cli(harvestd_exe, "run", "--config", str(broken)), str(broken), "not valid YAML"
    )


def test_an_unknown_camera_model_names_the_choices(harvestd_exe, tmp_path):
    cfg = tmp_path / "cam.yaml"
    cfg.write_text("camera:\n  name: d405\n  type: nosuchcam\n")
    proc = run_cli(harvestd_exe, "run", "--config", str(cfg))
    assert_one_config_error_line(proc, "camera.type", "nosuchcam", "available:")


def test_a_bad_zenoh_option_is_one_line_and_exit_2(harvestd_exe, tmp_path):
    proc = run_cli(harvestd_exe, "run", "--listen", "notanendpoint")
    assert_one_config_error_line(proc, "zenoh.listen", "notanendpoint")
    proc = run_cli(harvestd_exe, "echo", "--zenoh-config", str(tmp_path / "none.json5"), "--timeout", "1")
    assert_one_config_error_line(proc, "zenoh.config_file")


def start_run(exe: str, port: int) -> subprocess.Popen:
    return subprocess.Popen(
        [exe, "run", "--listen", endpoint(port), "--log-level", "warning"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_run_within_2_s_with_exit_0_after_a_final_stopped_status(
    harvestd_exe, free_port, plain_subscriber, sig
):
    port = free_port()
    proc = start_run(harvestd_exe, port)
    try:
        sub = plain_subscriber([endpoint(port)], "harvestd/robot1/d405/status")
        running = sub.wait_for(lambda ms: any(m["state"] == "running" for m in ms), 60.0)
        assert running, f"no running status; stderr:\n{proc.stderr.read() if proc.poll() else ''}"
        t0 = time.monotonic()
        proc.send_signal(sig)
        rc = proc.wait(timeout=10)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    assert rc == 0, stderr
    assert stop_s < 2.0, f"took {stop_s:.2f} s to stop"
    assert sub.wait_for(lambda ms: ms and ms[-1]["state"] == "stopped", 2.0), sub.messages()
    assert "Traceback" not in stderr


def test_echo_prints_each_message_as_a_json_line_and_ends_after_count(
    harvestd_exe, free_port, plain_session
):
    port = free_port()
    pub = plain_session(listen=[endpoint(port)]).declare_publisher("harvestd/r9/cam/status")
    proc = subprocess.Popen(
        [harvestd_exe, "echo", "harvestd/r9/**", "--connect", endpoint(port)]
        + ["--count", "3", "--timeout", "20"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # Puts before the subscriber is matched are lost: keep publishing until echo has
    # taken its three and ended by itself.
    n = 0
    deadline = time.monotonic() + 25
    while proc.poll() is None and time.monotonic() < deadline:
        pub.put(json.dumps({"schema": "test/1", "n": n}))
        n += 1
        time.sleep(0.05)
    out, err = proc.communicate(timeout=5)
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert len(lines) == 3
    got = [json.loads(line) for line in lines]
    assert all(m["schema"] == "test/1" for m in got)
    ns = [m["n"] for m in got]
    assert ns == sorted(ns) and len(set(ns)) == 3


def test_echo_with_nothing_to_print_ends_at_its_timeout_with_status_1(harvestd_exe, free_port):
    t0 = time.monotonic()
    proc = run_cli(
        harvestd_exe, "echo", "--connect", endpoint(free_port()), "--count", "1", "--timeout", "1"
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout == ""
    assert time.monotonic() - t0 < 15


def test_demo_gets_targets_to_the_arm_client_and_prints_a_final_report(harvestd_exe):
    proc = run_cli(harvestd_exe, "demo", "--duration", "8", "--seed", "2", timeout_s=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "first targets after" in out
    assert "harvestd demo finished" in out
    # the simulated camera is read once per frame the pipeline takes
    assert "frames captured (on_demand)" in out
    live = [line for line in out.splitlines() if line.startswith("[")]
    assert len(live) >= 2 and "fps" in live[-1] and "arm accepted" in live[-1]


def test_the_eye_in_hand_demo_rides_the_camera_on_the_arm_and_grades_its_picks(harvestd_exe):
    config = str(REPO / "deploy" / "examples" / "sim-eye-in-hand.yaml")
    proc = run_cli(harvestd_exe, "demo", "--config", config, "--duration", "14", timeout_s=90)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    (posed,) = [line for line in out.splitlines() if line.startswith("  posed:")]
    n_posed, n_frames = (int(v) for v in re.findall(r"(\d+) of (\d+) frames", posed)[0])
    assert n_frames > 10 and n_posed >= n_frames - 2, posed  # the first may come before the arm's state
    (picks,) = [line for line in out.splitlines() if line.startswith("  picks:")]
    assert int(re.search(r"(\d+) executed", picks).group(1)) >= 1, out
    assert "(median)" in picks and "simulator truth" in picks
    (harvest,) = [line for line in out.splitlines() if line.startswith("  harvest:")]
    counts = re.findall(r"(\d+) shoot\(s\) cut .* (\d+) pick\(s\) cut nothing", harvest)
    cut, missed = (int(v) for v in counts[0])
    (events,) = [line for line in out.splitlines() if line.startswith("  arm:")]
    assert cut + missed == int(re.search(r'"executed": (\d+)', events).group(1))  # every pick graded


def test_run_refuses_a_simulated_camera_on_an_arm_it_does_not_have(harvestd_exe):
    config = str(REPO / "deploy" / "examples" / "sim-eye-in-hand.yaml")
    proc = run_cli(harvestd_exe, "run", "--config", config, timeout_s=30)
    assert_one_config_error_line(proc, "camera.path.type", "harvestd demo --config")


def test_sigterm_stops_the_arm_client_with_a_stopped_event_and_exit_0(
    harvestd_exe, free_port, plain_session
):
    port = free_port()
    session = plain_session(listen=[endpoint(port)])
    seen: list[dict] = []
    session.declare_subscriber(
        "harvestd/robot1/arm/**", lambda s: seen.append(json.loads(s.payload.to_bytes()))
    )
    proc = subprocess.Popen(
        [harvestd_exe, "arm", "--connect", endpoint(port), "--log-level", "warning"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 30
        while not any(m["schema"] == "harvestd.arm_state/1" for m in seen):
            assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
            time.sleep(0.05)
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=10)
        stop_s = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 0, proc.stderr.read()
    assert stop_s < 2.0
    deadline = time.monotonic() + 2
    while not any(m.get("event") == "stopped" for m in seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any(m.get("event") == "stopped" for m in seen), seen[-3:]


def test_the_demo_report_says_why_the_arm_did_not_move_when_targets_arrive_stale():
    from service.cli import _demo_report, _DemoMonitor

    counters = dict.fromkeys(
        ("frames_captured", "frames_dropped_stale", "frames_dropped_old", "read_timeouts", "frames_rejected",
         "disconnects", "frames_processed", "pipeline_errors", "targets_published"), 1
    )
    latency = {"capture_to_publish_p50": 540.0, "capture_to_publish_p95": 640.0, "pipeline_p50": 518.0}
    monitor = _DemoMonitor(0.0, lambda line: None)
    summary = {"counters": counters, "latency_ms": latency}
    slow = _demo_report(20.0, summary, monitor, {"counters": {"received": 36, "stale": 30}}, 0.5)
    (note,) = [line for line in slow if "note:" in line]
    assert "30 of 36" in note and "max_age_s (0.5 s)" in note and "518" in note
    fast = _demo_report(20.0, summary, monitor, {"counters": {"received": 36, "stale": 3}}, 0.5)
    assert not any("note:" in line for line in fast)


def test_a_recorded_demo_replays_every_recorded_frame_through_the_pipeline(harvestd_exe, tmp_path):
    record = tmp_path / "record.yaml"
    record.write_text(f"service:\n  record:\n    dir: {tmp_path / 'rec'}\n    every_s: 0.5\n")
    proc = run_cli(harvestd_exe, "demo", "--duration", "5", "--config", str(record), timeout_s=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (session,) = list((tmp_path / "rec").iterdir())
    n = len((session / "frames.jsonl").read_text().splitlines())
    assert n >= 3
    assert f"recording: {n} frames in {session} (0 dropped, 0 errors)" in proc.stdout, proc.stdout
    replay = tmp_path / "replay.yaml"
    replay.write_text(f"camera:\n  name: d405\n  type: replay\n  path: {session}\n")
    proc = run_cli(harvestd_exe, "demo", "--duration", "10", "--config", str(replay), timeout_s=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    out = proc.stdout
    assert "(replay tea)" in out
    # read on demand: every recorded frame is processed once, none dropped, and no more
    assert f"{n} frames captured (on_demand), 0 dropped" in out, out
    assert f"pipeline: {n} frames processed, 0 errors" in out, out
