"""``harvestd calibrate hand-eye`` end to end on the simulator: a simulated D405 on the
mock arm (and on the real ur_rtde client against the UR controller emulator) over the
simulator's ChArUco board, with the real OpenCV detector, against the simulator's
truth (where the camera truly is: ``camera.path.T_tool_camera`` / ``T_base_camera``).
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from drivers.types import Pose
from pipeline.calibration import BoardSpec, CalibrationError
from service.calibrate import HandEye, Interrupted, pivot_poses
from service.cli import main
from service.config import load
from sim_drivers.camera import SimCamera
from sim_drivers.mock_arm import MockArm

EXAMPLES = Path(__file__).resolve().parents[1] / "deploy" / "examples"
IN_HAND = EXAMPLES / "calibrate-sim.yaml"
FIXED = EXAMPLES / "calibrate-sim-fixed.yaml"


def matrix(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(4, 4)


def off(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    """(mm, deg) between two poses."""
    turn = np.degrees(np.linalg.norm(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec()))
    return 1e3 * float(np.linalg.norm(A[:3, 3] - B[:3, 3])), float(turn)


def fast_copy(src: Path, tmp_path: Path, **changes) -> tuple[Path, dict]:
    """The example config with instant moves, and ``changes`` merged in per section."""
    doc = yaml.safe_load(src.read_text())
    doc["arm"]["time_scale"] = 0.0
    for section, update in changes.items():
        doc.setdefault(section, {}).update(update)
    out = tmp_path / src.name
    out.write_text(yaml.safe_dump(doc))
    return out, doc


def run_json(capsys, *args: str) -> tuple[int, dict | None, str]:
    rc = main(["calibrate", "hand-eye", *args, "--json"])
    out, err = capsys.readouterr()
    return rc, (json.loads(out.strip().splitlines()[-1]) if out.strip() else None), err


def test_eye_in_hand_finds_where_the_camera_truly_is_on_the_tool_and_writes_it(tmp_path, capsys):
    cfg_path, doc = fast_copy(IN_HAND, tmp_path)
    out = tmp_path / "hand-eye.yaml"
    rc, rep, err = run_json(capsys, "--config", str(cfg_path), "--settle-s", "0", "--out", str(out))
    assert rc == 0, err
    truth = matrix(doc["camera"]["path"]["T_tool_camera"])
    mm, deg = off(matrix(rep["matrix"]), truth)
    # measured: 0.40 mm / 0.08 deg (sigma 0.26 mm / 0.05 deg); the renderer has no anti-aliasing
    assert mm < 1.0 and deg < 0.2
    assert rep["accepted"] and rep["views_used"] >= 15 and rep["views_without_board"] == 0
    assert rep["rms_px"] < 0.5 and rep["sigma_mm"] < 1.0
    assert mm < 4 * rep["sigma_mm"]  # the reported uncertainty is of the right size
    # the config had the drawing's mount, 4.2 mm / 1.5 deg from the truth
    assert abs(rep["configured_differs_mm"] - off(truth, matrix(doc["arm_client"]["T_tool_camera"]))[0]) < 1.0
    # the file is a config snippet the loader takes, with this very matrix
    snippet = yaml.safe_load(out.read_text())
    merged = dict(doc)
    merged["arm_client"] = {**doc["arm_client"], **snippet["arm_client"]}
    (tmp_path / "merged.yaml").write_text(yaml.safe_dump(merged))
    cfg = load(str(tmp_path / "merged.yaml"))
    assert np.allclose(matrix(cfg.arm_client.T_tool_camera), matrix(rep["matrix"]), atol=1e-6)
    assert "corners" in out.read_text().splitlines()[2]


def test_eye_to_hand_finds_the_fixed_camera_in_the_base_frame(tmp_path, capsys):
    cfg_path, doc = fast_copy(FIXED, tmp_path)
    rc, rep, err = run_json(capsys, "--config", str(cfg_path), "--mode", "eye_to_hand", "--settle-s", "0")
    assert rc == 0, err
    assert rep["field"] == "arm_client.T_base_camera"
    mm, deg = off(matrix(rep["matrix"]), matrix(doc["camera"]["path"]["T_base_camera"]))
    # measured: 0.40 mm / 0.07 deg (sigma 0.93 mm / 0.27 deg) at 0.48 m from the board
    assert mm < 2.0 and deg < 0.3
    # the board's pose on the tool comes out too
    mm_b, deg_b = off(matrix(rep["board_pose"]), matrix(doc["camera"]["path"]["T_tool_board"]))
    assert mm_b < 2.0 and deg_b < 0.3


def tight_setup(tmp_path, **arm_client):
    cfg_path, _ = fast_copy(IN_HAND, tmp_path, arm_client=arm_client)
    cfg = load(str(cfg_path))
    extra = cfg.camera.model_extra
    camera = SimCamera(
        name="d405",
        profile="board",
        seed=0,
        realtime=False,
        scene=extra["scene"],
        path=extra["path"],
    )
    arm = MockArm(time_scale=0.0)
    camera.mount(lambda: arm.pose_now().matrix)
    board = BoardSpec()
    return cfg, camera, arm, board


def test_no_commanded_pose_leaves_the_workspace_and_the_arm_ends_where_it_started(tmp_path):
    # a workspace 10 cm either side of the start: the views that swing wider are skipped
    cfg, camera, arm, board = tight_setup(
        tmp_path, workspace={"min": [-0.10, 0.15, -0.10], "max": [0.10, 0.75, 0.45]}
    )
    lo, hi = np.array(cfg.arm_client.workspace.min), np.array(cfg.arm_client.workspace.max)
    with camera, arm:
        start = arm.read_state().tcp_pose
        h = HandEye(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0)
        res = h.run_auto(12, 25.0, 40.0)
        end = arm.read_state().tcp_pose
        commands = list(arm.commands)
    assert h.skipped and all("outside arm_client.workspace" in s for s in h.skipped)
    moves = [c.pose.position for c in commands if c.kind == "movel"]
    assert len(moves) == 6 + 12 - len(h.skipped) + 1  # bootstrap, views, back
    assert all(np.all(p >= lo) and np.all(p <= hi) for p in moves)
    assert np.allclose(end.position, start.position, atol=1e-9) and np.allclose(end.rotation, start.rotation)
    assert res.n_views >= 10


def test_a_turn_limit_skips_the_poses_that_turn_the_tool_further(tmp_path):
    cfg, camera, arm, board = tight_setup(tmp_path)
    with camera, arm:
        h = HandEye(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0)
        with pytest.raises(CalibrationError, match="only 0 of the 12 views round the board were taken"):
            h.run_auto(12, 25.0, 12.0)  # the bootstrap (<= 10 deg) passes, the 15-25 deg views do not
    assert len(h.skipped) >= 6 and all("--max-turn-deg 12" in s for s in h.skipped)


def test_a_board_out_of_sight_at_the_start_is_refused_before_the_arm_moves(tmp_path, capsys):
    cfg_path, doc = fast_copy(IN_HAND, tmp_path)
    doc["camera"]["scene"]["center_xy"] = [0.6, 1.5]  # the board is not where the camera looks
    cfg_path.write_text(yaml.safe_dump(doc))
    rc, rep, err = run_json(capsys, "--config", str(cfg_path), "--settle-s", "0")
    assert rc == 1 and rep is None
    assert "does not see the board from the start pose" in err and "point it at the board" in err


def test_manual_views_with_the_arm_read_only(tmp_path):
    cfg, camera, arm, board = tight_setup(tmp_path)
    with camera:
        arm.open_read_only()
        try:
            T0 = arm.read_state().tcp_pose.matrix
            centre = np.array([0.0, 0.45, 0.0])
            eye = (T0 @ matrix(cfg.arm_client.T_tool_camera))[:3, 3]
            poses = iter([T for _, T in pivot_poses(T0, centre, eye, 8, 20.0)])

            moved = []

            def ask(prompt: str) -> str:
                # the person at the pendant moves the arm between views (here: the mock
                # itself, so the test can count that every motion was the person's)
                T = next(poses, None)
                if T is None:
                    return "q"
                assert arm.move_linear(Pose.from_matrix(T), 0.25, 0.5)
                moved.append(T)
                return ""

            h = HandEye(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0)
            res = h.run_manual(20, ask)
        finally:
            arm.close()
    truth = matrix(cfg.camera.model_extra["path"]["T_tool_camera"])
    mm, deg = off(res.X, truth)
    assert res.n_views == 8 and mm < 1.5 and deg < 0.3
    assert len(arm.commands) == len(moved) == 8  # the calibration itself sent the arm nothing


def test_a_calibration_worse_than_the_limits_is_reported_and_not_written(tmp_path, capsys):
    cfg_path, _ = fast_copy(IN_HAND, tmp_path)
    out = tmp_path / "never.yaml"
    rc, rep, err = run_json(
        capsys, "--config", str(cfg_path), "--settle-s", "0", "--max-rms-px", "0.05", "--out", str(out)
    )
    assert rc == 1 and rep["accepted"] is False
    assert "not accepted: corners px" in err and "nothing written" in err
    assert not out.exists()
    rc, rep, err = run_json(capsys, "--config", str(cfg_path), "--settle-s", "0", "--max-sigma-mm", "0.01")
    assert rc == 1 and rep["beyond_limits"] == [f"sigma mm {rep['sigma_mm']:.2f} (limit 0.01)"]


@pytest.mark.parametrize(
    "args, field",
    [
        (["--views", "2"], "--views"),
        (["--manual", "--views", "4"], "--views"),
        (["--max-turn-deg", "0"], "--max-turn-deg"),
        (["--board", "7by5"], "--board"),
        (["--square-mm", "20", "--marker-mm", "25"], "--board"),
        (["--tilt-deg", "75"], "--tilt-deg"),
        (["--arm-sigma-mm", "0.3"], "--arm-sigma-deg"),
        (["--arm-sigma-deg", "0.03"], "--arm-sigma-mm"),
        (["--arm-sigma-mm", "-0.3", "--arm-sigma-deg", "0.03"], "--arm-sigma-mm"),
        (["--arm-sigma-mm", "0.3", "--arm-sigma-deg", "nan"], "--arm-sigma-deg"),
    ],
)
def test_bad_options_are_config_errors_naming_the_option(tmp_path, capsys, args, field):
    cfg_path, _ = fast_copy(IN_HAND, tmp_path)
    rc = main(["calibrate", "hand-eye", "--config", str(cfg_path), *args])
    err = capsys.readouterr().err
    assert rc == 2 and f"config error: {field}" in err


def test_on_a_ur_arm_through_ur_rtde_against_the_controller_emulator(tmp_path, capsys):
    pytest.importorskip("rtde_control", reason="ur_rtde is not installed")
    from sim_drivers.ur_emulator import URControllerEmulator

    doc = yaml.safe_load(IN_HAND.read_text())
    doc["arm"] = {"name": "arm", "type": "ur", "host": "127.0.0.1", "connect_timeout_s": 2.0}
    doc["arm_client"].update({"speed_mps": 0.5, "accel_mps2": 1.5})
    cfg_path = tmp_path / "ur.yaml"
    cfg_path.write_text(yaml.safe_dump(doc))
    with URControllerEmulator() as emu:
        rc, rep, err = run_json(capsys, "--config", str(cfg_path), "--settle-s", "0.1", "--views", "8")
        movels = [c for c in emu.commands() if c.kind == "movel"]
    assert rc == 0, err
    mm, deg = off(matrix(rep["matrix"]), matrix(doc["camera"]["path"]["T_tool_camera"]))
    assert mm < 1.5 and deg < 0.3
    assert len(movels) == 6 + 8 + 1


def test_a_stop_request_stops_the_arm_mid_move_and_it_stays_where_it_is(tmp_path):
    cfg, camera, arm, board = tight_setup(tmp_path)
    arm.time_scale = 1.0  # moves take their real time, so the stop lands during one
    stop = threading.Event()
    with camera, arm:
        start = arm.read_state().tcp_pose
        h = HandEye(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0, stop_event=stop)

        def stop_mid_move() -> None:  # what the command's watcher does on SIGINT
            deadline = time.monotonic() + 60.0
            while time.monotonic() < deadline:  # the first move of the views round the board
                if any(c.kind == "movel" and c.outcome == "running" for c in arm.commands[6:]):
                    break
                time.sleep(0.005)
            stop.set()
            arm.stop()

        t = threading.Thread(target=stop_mid_move)
        t.start()
        with pytest.raises(Interrupted, match="stays where it is"):
            h.run_auto(12, 25.0, 40.0)
        t.join()
        end = arm.read_state().tcp_pose
        commands = list(arm.commands)
    moves = [c for c in commands if c.kind == "movel"]
    stops = [c for c in commands if c.kind == "stop"]
    assert stops and stops[0].outcome == "issued"  # it found a motion to stop
    assert moves[-1].outcome == "stopped" and len(moves) == 7  # six bootstrap turns, one view cut short
    # nothing after the stop: no way back to the start, the arm short of the view's pose
    assert not np.allclose(end.position, moves[-1].pose.position, atol=1e-4)
    assert not (np.allclose(end.position, start.position) and np.allclose(end.rotation, start.rotation))


def test_a_start_pose_outside_the_workspace_is_refused_by_name_and_nothing_moves(tmp_path):
    cfg, camera, arm, board = tight_setup(
        tmp_path, workspace={"min": [-0.40, 0.15, -0.10], "max": [0.40, 0.75, 0.34]}
    )  # the arm's home is 0.35 m up
    with camera, arm:
        h = HandEye(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0)
        with pytest.raises(
            CalibrationError, match=r"the start pose \[0.0, 0.45, 0.35\] is outside arm_client"
        ):
            h.run_auto(12, 25.0, 40.0)
        assert arm.commands == []


def test_an_out_file_that_cannot_be_written_is_refused_before_the_arm_moves(tmp_path, capsys):
    cfg_path, _ = fast_copy(IN_HAND, tmp_path)
    rc = main(
        ["calibrate", "hand-eye", "--config", str(cfg_path), "--out", str(tmp_path / "no" / "such.yaml")]
    )
    err = capsys.readouterr().err
    assert rc == 2 and "config error: --out" in err and "cannot write" in err
    rc = main(["calibrate", "hand-eye", "--config", str(cfg_path), "--out", str(tmp_path)])
    assert rc == 2 and "config error: --out" in capsys.readouterr().err


def test_the_command_stops_the_arm_on_a_signal_and_says_nothing_was_calibrated(tmp_path, capsys):
    from service.calibrate import cmd_calibrate
    from service.cli import _Shutdown, build_parser

    cfg_path, _ = fast_copy(IN_HAND, tmp_path)
    doc = yaml.safe_load(cfg_path.read_text())
    doc["arm"]["time_scale"] = 1.0
    cfg_path.write_text(yaml.safe_dump(doc))
    args = build_parser().parse_args(["calibrate", "hand-eye", "--config", str(cfg_path), "--settle-s", "0"])
    shutdown = _Shutdown()  # what SIGINT sets (not installed: the test sets it itself)
    timer = threading.Timer(1.0, shutdown.event.set)
    timer.start()
    t0 = time.monotonic()
    rc = cmd_calibrate(args, shutdown)
    took = time.monotonic() - t0
    timer.join()
    err = capsys.readouterr().err
    assert rc == 1 and "stopped on request" in err and took < 6.0


def test_the_board_to_print_is_opencvs_at_its_printed_size(tmp_path, capsys):
    import struct

    import cv2

    out = tmp_path / "board.png"
    rc = main(["calibrate", "board", "--out", str(out), "--dpi", "300", "--board", "9x6", "--square-mm", "20",
               "--marker-mm", "15", "--dictionary", "DICT_5X5_100"])  # fmt: skip
    said = capsys.readouterr().out
    assert rc == 0 and "squares print 19.98 mm" in said  # 236 whole pixels at 300 dpi
    data = out.read_bytes()
    # the PNG says its resolution (pixels per metre), so it prints at 300 dpi, not 72
    i = data.index(b"pHYs")
    ppm_x, ppm_y, unit = struct.unpack(">IIB", data[i + 4 : i + 13])
    assert (ppm_x, ppm_y, unit) == (11811, 11811, 1)
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    board = BoardSpec(9, 6, 0.020, 0.015, "DICT_5X5_100")
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board.cv_board).detectBoard(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == list(range(board.n_corners))
    c = corners.reshape(-1, 2)[np.argsort(ids.ravel())]
    assert abs(np.linalg.norm(c[1] - c[0]) - 236.0) < 0.5  # one square, in pixels
    rc = main(["calibrate", "board", "--out", str(out), "--dpi", "10"])
    assert rc == 2 and "config error: --dpi" in capsys.readouterr().err


def test_a_camera_that_is_not_there_ends_the_run_before_the_robot_is_touched(capsys, monkeypatch):
    pytest.importorskip("pyrealsense2", reason="librealsense is not installed")
    import drivers.ur

    opened = []
    monkeypatch.setattr(drivers.ur.URArm, "_do_open", lambda self: opened.append("open"))
    monkeypatch.setattr(drivers.ur.URArm, "_do_open_read_only", lambda self: opened.append("read-only"))
    rc = main(["calibrate", "hand-eye", "--config", str(EXAMPLES / "robot.yaml")])
    err = capsys.readouterr().err
    assert rc == 1 and "no RealSense camera attached" in err
    assert opened == []


class QueuedCamera:
    """A camera that exposes frames at ``fps`` into a queue of ``depth`` (the oldest
    dropped when full: an OAK's non-blocking output queue) and hands them out oldest
    first, each with the true pose it was exposed from. Drivers stamp a frame when it
    is read, so nothing in a frame says it waited in the queue."""

    def __init__(self, camera: SimCamera, fps: float = 10.0, depth: int = 4) -> None:
        import collections

        self.camera, self.period, self.name = camera, 1.0 / fps, "queued"
        self.queue: collections.deque = collections.deque(maxlen=depth)
        self.cond = threading.Condition()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._expose, daemon=True)

    def _expose(self) -> None:
        seq = 0
        while not self.stop.is_set():
            t0 = time.monotonic()
            frame = self.camera.frame_at(seq)
            truth = self.camera.ground_truth(seq).targets[0].T_camera_board
            with self.cond:
                self.queue.append((frame, truth))
                self.cond.notify_all()
            seq += 1
            self.stop.wait(max(0.0, self.period - (time.monotonic() - t0)))

    def read(self, timeout_s: float = 1.0):
        with self.cond:
            if not self.cond.wait_for(lambda: self.queue, timeout_s):
                raise AssertionError("no frame")
            frame, truth = self.queue.popleft()
        self.last_truth = truth
        return frame

    def __enter__(self):
        self.camera.open()
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.thread.join(5.0)
        self.camera.close()


def test_a_view_is_never_a_frame_the_camera_queued_while_the_arm_moved(tmp_path):
    cfg, camera, arm, board = tight_setup(tmp_path)
    arm.time_scale = 1.0
    X = matrix(cfg.camera.model_extra["path"]["T_tool_camera"])
    with arm, QueuedCamera(camera) as queued:
        T_world_board = camera.ground_truth(0).targets[0].T_world_board

        def seen_from(T_base_tool: np.ndarray) -> np.ndarray:  # the board from the camera at rest there
            return np.linalg.inv(T_base_tool @ X) @ T_world_board

        T0 = arm.read_state().tcp_pose.matrix
        T1 = T0.copy()
        T1[:3, 3] += [0.06, 0.0, 0.0]  # 6 cm along base x: about 0.4 s
        h = HandEye(queued, arm, board, "eye_in_hand", cfg, settle_s=0.3)
        # a single read right after a move gives a frame exposed during it
        assert arm.move_linear(Pose.from_matrix(T1), 0.25, 0.5)
        queued.read()
        assert off(queued.last_truth, seen_from(T1))[0] > 5.0  # mm
        assert arm.move_linear(Pose.from_matrix(T0), 0.25, 0.5)
        sample = h.capture("after the move")
        fresh = queued.last_truth
    # the view's frame was exposed from where the arm stands, and its PnP says so
    assert np.allclose(sample.T_base_tool, T0, atol=1e-9)
    assert off(fresh, seen_from(T0))[0] < 1e-3
    mm, deg = off(sample.view.T_camera_board, fresh)
    assert mm < 1.0 and deg < 0.5


def test_a_board_printed_small_is_seen_said_and_with_fit_board_scale_allowed_for(tmp_path, capsys):
    cfg_path, doc = fast_copy(IN_HAND, tmp_path)
    doc["camera"]["scene"].update({"square_mm": 29.7, "marker_mm": 22.275})  # printed at 99 %
    cfg_path.write_text(yaml.safe_dump(doc))
    truth = matrix(doc["camera"]["path"]["T_tool_camera"])
    given = ["--config", str(cfg_path), "--settle-s", "0", "--square-mm", "30", "--marker-mm", "22.5"]
    rc, rep, err = run_json(capsys, *given)
    assert rc == 0 and rep["board_scale"] == pytest.approx(0.99, abs=0.002)
    assert "the views measure the board 0.99" in err and "--fit-board-scale" in err
    assert off(matrix(rep["matrix"]), truth)[0] > 1.5  # the print's 1 % went into X
    rc, rep, err = run_json(capsys, *given, "--fit-board-scale")
    assert rc == 0 and "measure the board" not in err
    assert off(matrix(rep["matrix"]), truth)[0] < 1.0


def test_a_run_saved_replays_to_the_same_answer_without_a_device(tmp_path, capsys):
    cfg_path, _ = fast_copy(IN_HAND, tmp_path)
    saved = tmp_path / "views"
    rc, live, err = run_json(capsys, "--config", str(cfg_path), "--settle-s", "0", "--save", str(saved))
    assert rc == 0, err
    index = json.loads((saved / "views.json").read_text())
    assert index["schema"] == "harvestd.calibration-views/1" and index["mode"] == "eye_in_hand"
    assert len(index["views"]) == live["views_taken"] == 19
    assert all((saved / v["image"]).is_file() for v in index["views"])
    # no config, no camera, no arm: the images and poses alone
    rc, again, err = run_json(capsys, "--replay", str(saved))
    assert rc == 0, err
    assert np.allclose(again["matrix"], live["matrix"], atol=1e-6)  # PNG is lossless: the same corners
    assert again["views_used"] == live["views_used"]
    assert again["arm_sigma_mm"] == 0.0 and again["tool_correction_mm"] == 0.0
    # the same views with the arm's accuracy given: each tool pose corrected within it
    # (the mock arm's poses are exact, so by little)
    assert (
        main(
            [
                "calibrate",
                "hand-eye",
                "--replay",
                str(saved),
                "--arm-sigma-mm",
                "0.3",
                "--arm-sigma-deg",
                "0.03",
            ]
        )
        == 0
    )
    text = capsys.readouterr().out
    assert "tool poses corrected by" in text and "arm sigma given 0.3 mm / 0.03 deg" in text
    rc, within, err = run_json(
        capsys, "--replay", str(saved), "--arm-sigma-mm", "0.3", "--arm-sigma-deg", "0.03"
    )
    assert rc == 0, err
    assert (within["arm_sigma_mm"], within["arm_sigma_deg"]) == (0.3, 0.03)
    assert 0.0 < within["tool_correction_mm"] < 0.3
    truth = matrix(yaml.safe_load(cfg_path.read_text())["camera"]["path"]["T_tool_camera"])
    # measured: 0.14 mm (sigma 0.13) taken as exact, 0.47 mm (sigma 0.76) corrected: a
    # sigma the poses did not need costs accuracy, and the reported sigma says so
    truth = matrix(yaml.safe_load(cfg_path.read_text())["camera"]["path"]["T_tool_camera"])
    mm = off(matrix(within["matrix"]), truth)[0]
    assert mm < 1.0 and mm < 3.0 * within["sigma_mm"]
    assert within["sigma_mm"] > live["sigma_mm"]
    assert any("the arm is likely better than that" in n for n in within["notes"])  # and says so
    # a run cut short, a folder already used, a missing image: clear errors
    assert main(["calibrate", "hand-eye", "--config", str(cfg_path), "--save", str(saved)]) == 2
    assert "must be a new or empty folder" in capsys.readouterr().err
    (saved / index["views"][3]["image"]).unlink()
    assert main(["calibrate", "hand-eye", "--replay", str(saved)]) == 2
    assert "view_04.png" in capsys.readouterr().err
    assert main(["calibrate", "hand-eye", "--replay", str(tmp_path / "nowhere")]) == 2
    assert "no readable views.json" in capsys.readouterr().err
