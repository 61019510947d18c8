"""``harvestd devices``: the model list and the bring-up check of a config's devices.

The check runs on the simulator's camera and LiDAR and the mock arm here (the real
drivers' own tests run it against their emulators and recordings); what it reports is
compared with what the devices say of themselves, and it never moves the arm.
"""

from __future__ import annotations

import importlib
import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from service import devices
from service.cli import main
from sim_drivers.camera import SimCamera
from sim_drivers.mock_arm import DEFAULT_HOME, MockArm

ROBOT_EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "examples" / "robot.yaml"
SMALL_CORN = {"n_rows": 1, "rows_behind": 1, "row_length_m": 1.2}


def write_config(tmp_path, **sections) -> str:
    path = tmp_path / "devices.yaml"
    path.write_text(yaml.safe_dump(sections))
    return str(path)


def run_json(capsys, *argv: str) -> tuple[int, dict]:
    rc = main(["devices", *argv, "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_the_list_names_every_built_in_driver_and_whether_its_library_imports(capsys):
    rc, out = run_json(capsys)
    assert rc == 0
    rows = {kind: {r["type"]: r for r in rs} for kind, rs in out["models"].items()}
    assert {"realsense", "zed", "oak", "sim"} <= set(rows["camera"])
    assert {"hokuyo", "sim"} <= set(rows["lidar"]) and {"ur", "mock"} <= set(rows["arm"])
    assert rows["camera"]["sim"]["source"] == "entry point sim_drivers.camera"
    for kind, type_name in [("camera", "realsense"), ("camera", "zed"), ("lidar", "hokuyo"), ("arm", "ur")]:
        row = rows[kind][type_name]
        module, hint = devices.SDKS[row["source"]]
        try:
            importlib.import_module(module)
            imports = True
        except Exception:
            imports = False
        assert row["sdk"].startswith(module), row
        assert ("missing" in row["sdk"]) is not imports, row
        if not imports:
            assert hint in row["sdk"]


def test_a_config_check_reports_what_the_camera_lidar_and_arm_delivered(tmp_path, capsys):
    camera = {"name": "d405", "type": "sim", "profile": "corn", "seed": 3, "realtime": False}
    camera["scene"] = SMALL_CORN
    lidar = {"type": "sim", "profile": "corn", "seed": 3, "scene": SMALL_CORN, "realtime": False}
    config = write_config(tmp_path, camera=camera, lidar=lidar, arm={"name": "arm", "type": "mock"})
    rc, out = run_json(capsys, "--config", config, "--frames", "3")
    assert rc == 0, out
    by_kind = {d["kind"]: d for d in out["devices"]}
    assert set(by_kind) == {"camera", "lidar", "arm"}
    assert all(d["ok"] and d["error"] is None for d in by_kind.values())

    cam = by_kind["camera"]
    with SimCamera(name="d405", **{k: v for k, v in camera.items() if k not in ("name", "type")}) as own:
        truth = own.info()["intrinsics"]
        first = own.read(2.0)
    k = cam["figures"]["intrinsics"]
    assert (k["fx"], k["fy"], k["cx"], k["cy"]) == (truth["fx"], truth["fy"], truth["cx"], truth["cy"])
    assert cam["figures"]["frames"] == 3 and cam["figures"]["seq_repeats"] == 0
    assert cam["figures"]["size"] == f"{truth['width']}x{truth['height']}"
    assert cam["figures"]["depth_scale_m"] == first.depth_scale
    assert cam["figures"]["stamps_increasing"] is True

    scan = by_kind["lidar"]["figures"]
    assert scan["scans"] == 3 and scan["beams"] == 1081
    assert scan["angle_min_deg"] == pytest.approx(-135.0) and scan["angle_max_deg"] == pytest.approx(135.0)
    assert scan["angle_increment_deg"] == pytest.approx(0.25)
    assert 0 < scan["returns_median"] <= 1 and scan["range_min_m"] >= 0.023

    arm = by_kind["arm"]["figures"]
    assert arm["tcp_pose_ur"] == pytest.approx(list(DEFAULT_HOME), abs=1e-5)
    assert arm["moving"] is False


def test_the_arm_check_reads_states_and_never_commands_a_motion():
    arm = MockArm(name="arm")
    check = devices.check_arm(arm, states=3, timeout_s=1.0)
    assert check.ok and check.figures["states"] == 3 and check.figures["stamps_increasing"]
    assert arm.commands == []
    assert not arm.is_open


def test_a_camera_that_goes_away_fails_the_check_with_its_error_and_status_1(tmp_path, capsys):
    camera = {"name": "d405", "type": "sim", "realtime": False}
    camera["faults"] = {"disconnect": {"at": [1], "down_s": 5.0}}
    config = write_config(tmp_path, camera=camera)
    rc = main(["devices", "--config", config, "--frames", "3", "--only", "camera"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "camera 'd405' (type sim): FAILED" in out
    assert "error: DeviceDisconnected" in out


def test_a_camera_that_sees_nothing_in_range_is_warned_about(tmp_path, capsys):
    # 2 m above the canopy is far beyond the D405's 0.5 m: almost no pixel measures.
    camera = {"name": "d405", "type": "sim", "realtime": False, "camera_height_m": 2.0}
    rc, out = run_json(capsys, "--config", write_config(tmp_path, camera=camera), "--frames", "2")
    cam = out["devices"][0]
    assert rc == 0 and cam["ok"]
    assert cam["figures"]["depth_coverage_median"] < devices.MIN_DEPTH_COVERAGE
    assert any("of the depth image has a measurement" in w for w in cam["warnings"])


@pytest.mark.parametrize(
    "argv, field",
    [
        (["--only", "camera,gripper"], "--only"),
        (["--frames", "0"], "--frames"),
        (["--timeout", "0"], "--timeout"),
    ],
)
def test_bad_options_are_config_errors(argv, field, capsys):
    assert main(["devices", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"harvestd: config error: {field}")


def test_the_check_runs_the_hokuyo_driver_against_a_scip_device_on_a_pty(tmp_path, capsys):
    from sim_drivers.lidar import SimLidar
    from sim_drivers.scip_emulator import ScipEmulator

    source = SimLidar(name="lidar", profile="corn", seed=5, scene=SMALL_CORN, realtime=False)
    emu = ScipEmulator(source, max_scans=200).start()
    try:
        config = write_config(tmp_path, lidar={"type": "hokuyo", "port": emu.slave_path})
        rc, out = run_json(capsys, "--config", config, "--only", "lidar", "--frames", "4")
    finally:
        emu.close()
    check = out["devices"][0]
    assert rc == 0 and check["ok"], check
    assert check["info"]["model"] == "UTM-30LX" and check["info"]["protocol"] == "SCIP 2.0"
    f = check["figures"]
    assert f["beams"] == 1081 and f["angle_min_deg"] == pytest.approx(-135.0)
    # The emulator stamps its scans 25 ms apart (SCAN 2400 rpm): the device clock's rate.
    assert f["scan_rate_hz"] == pytest.approx(40.0, rel=0.02)
    truth = source.scan_at(0).ranges_m
    assert f["returns_median"] == pytest.approx(float(np.mean(np.isfinite(truth))), abs=0.02)


def test_the_check_reads_a_ur_controller_over_rtde_and_sends_it_nothing(tmp_path, capsys):
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed")
    from sim_drivers.ur_emulator import URControllerEmulator

    config = write_config(tmp_path, arm={"name": "arm", "type": "ur", "host": "127.0.0.1"})
    with URControllerEmulator() as emu:
        rc, out = run_json(capsys, "--config", config, "--only", "arm", "--frames", "3")
        truth = emu.state()
        sent = emu.commands()
        dashboard = set(emu.dashboard_commands())
    check = out["devices"][0]
    assert rc == 0 and check["ok"], check
    assert check["info"]["read_only"] is True
    assert check["figures"]["tcp_pose_ur"] == pytest.approx(list(truth.pose.to_ur()), abs=1e-5)
    assert check["figures"]["stamps_increasing"] is True and check["figures"]["moving"] is False
    # Opened read-only: no control script uploaded, no command, only questions to the dashboard.
    assert sent == [] and truth.script_uploads == 0
    assert dashboard <= {"PolyscopeVersion", "get serial number", "get robot model", "is in remote control"}


def test_the_robot_example_builds_its_real_drivers_and_names_the_camera_that_is_not_there(capsys):
    pytest.importorskip("pyrealsense2", reason="pyrealsense2 is not installed")
    import drivers
    from service import config

    example = ROBOT_EXAMPLE
    cfg = config.load(example)
    built = {
        kind: drivers.create(kind, section.params(), name=section.name)
        for kind, section in [("camera", cfg.camera), ("lidar", cfg.lidar), ("arm", cfg.arm)]
    }
    assert [type(d).__name__ for d in built.values()] == ["RealSenseCamera", "HokuyoLidar", "URArm"]
    assert not any(d.is_open for d in built.values())
    # No RealSense is attached to this machine: the real librealsense says so.
    rc = main(["devices", "--config", str(example), "--only", "camera", "--frames", "1"])
    out = capsys.readouterr().out
    assert rc == 1
    assert "camera 'd405' (type realsense): FAILED" in out
    assert "error: DeviceNotFound: camera.serial: no RealSense" in out


def test_a_camera_whose_library_is_missing_fails_its_check_and_the_others_still_run(tmp_path, capsys):
    try:
        importlib.import_module("pyzed.sl")
        pytest.skip("the ZED SDK is installed here")
    except ImportError:
        pass
    config = write_config(
        tmp_path, camera={"name": "zed2i", "type": "zed"}, arm={"name": "arm", "type": "mock"}
    )
    rc, out = run_json(capsys, "--config", config, "--frames", "1")
    camera, arm = out["devices"]
    assert rc == 1
    assert not camera["ok"] and camera["error"].startswith("ImportError: ") and "ZED SDK" in camera["error"]
    assert arm["ok"] and arm["figures"]["states"] == 1
