"""``harvestd eval replay``: a session recorded by the service (frames, the targets it
published, its config) run through a pipeline again and compared with what was
published; the same config gives the same targets, a changed one says what changed."""

from __future__ import annotations

import json
import subprocess
import time

import numpy as np
import pytest
import yaml
from conftest import pick_free_port

import drivers
from drivers.recording import open_recording
from pipeline.core import Pipeline
from service import eval_replay
from service.bus import Bus
from service.config import load, parse
from service.runner import PerceptionService, node_name


def _t(point, axis, cls="tea_I"):
    return {"action_point": list(point), "axis": list(axis), "class": cls}


def test_targets_are_matched_nearest_first_within_the_distance():
    recorded = [_t((0, 0, 0.3), (0, 1, 0)), _t((0.05, 0, 0.3), (1, 0, 0)), _t((0.2, 0, 0.3), (0, 0, 1))]
    now = [
        _t((0.003, 0.004, 0.3), (0, -1, 0)),  # 5 mm off, the axis the other way round: the same line
        _t((0.05, 0, 0.3), (0.9848077530, 0.1736481777, 0)),  # in place, turned 10 deg
        _t((0.3, 0, 0.3), (0, 0, 1)),  # 100 mm from any: new
    ]
    pairs, gone, new = eval_replay.match_targets(recorded, now, 0.02)
    got = {(i, j): (round(s * 1e3, 6), round(a, 4)) for i, j, s, a in pairs}
    assert got == {(0, 0): (5.0, 0.0), (1, 1): (0.0, 10.0)}
    assert gone == [2] and new == [2]
    # a target between two is taken by the nearer one, once
    pairs, gone, new = eval_replay.match_targets([_t((0, 0, 0.3), (0, 0, 1))], now[:2], 0.1)
    assert [(i, j) for i, j, _, _ in pairs] == [(0, 0)] and gone == [] and new == [1]
    assert eval_replay.match_targets([], now, 0.02) == ([], [], [0, 1, 2])


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """A session the service recorded: 4 frames of a simulated tea row through the
    embedded default's pipeline (the bundled model), every frame kept."""
    root = tmp_path_factory.mktemp("rec")
    cfg = parse(
        {
            "robot": "replaybot",
            "camera": {"name": "cam0", "type": "sim", "profile": "tea", "seed": 2, "realtime": False},
            "service": {
                "read_timeout_s": 0.5,
                "status_period_s": 0.2,
                "record": {"dir": str(root), "every_s": 0},
            },
            "zenoh": {"listen": [f"tcp/127.0.0.1:{pick_free_port()}"], "multicast": False},
        }
    )
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, Pipeline(cfg.pipeline))
        service.start()
        deadline = time.monotonic() + 60
        while service.counters["frames_processed"] < 4 and time.monotonic() < deadline:
            time.sleep(0.05)
        service.stop()
    assert service.counters["frames_recorded"] >= 4
    (path,) = list(root.iterdir())
    return path


def test_the_session_keeps_its_config_and_the_targets_it_published(session):
    rec = open_recording(session)
    cfg = load(session / "config.yaml")
    assert cfg.robot == "replaybot" and cfg.camera.type == "sim"
    assert set(rec.targets) == {e.seq for e in rec.entries}  # one message beside each frame
    msg = rec.targets[rec.entries[0].seq]
    assert msg["schema"] == "harvestd.targets/1" and msg["camera"] == "cam0" and msg["targets"]


def test_the_same_config_gives_the_same_targets(session):
    r = eval_replay.run(str(session))
    assert "the session's" in r["config"]
    assert r["frames_compared"] == r["frames"] >= 4 and r["frames_rejected"] == 0
    assert r["targets_recorded"] == r["targets_now"] == r["matched"] > 10
    assert r["gone"] == r["new"] == r["class_changed"] == 0
    assert r["action_point_shift"]["max_mm"] == 0.0 and r["axis_turn"]["max_deg"] == 0.0


def test_a_changed_pipeline_says_what_it_changes(session, tmp_path):
    data = yaml.safe_load((session / "config.yaml").read_text())
    data["pipeline"]["estimator"] = "lsq"  # the seed's baseline instead of ours
    changed = tmp_path / "lsq.yaml"
    changed.write_text(yaml.safe_dump(data))
    r = eval_replay.run(str(session), str(changed), out=str(tmp_path / "pics"), pictures=2)
    assert r["config"] == str(changed)
    assert r["matched"] + r["gone"] == r["targets_recorded"]
    assert r["matched"] + r["new"] == r["targets_now"]
    assert r["axis_turn"]["median_deg"] > 3.0  # lsq's lines are tens of degrees off ours
    text = eval_replay.format_report(r)
    assert "pose axis turned" in text and "frames that differ most" in text
    # pictures of the two frames that differ most: red and blue marks on the dimmed frame
    import cv2

    assert len(r["pictures"]) == 2 and "recorded red, now blue" in text
    rec = open_recording(session)
    for path in r["pictures"]:
        img = cv2.imread(path)
        seq = int(path.rsplit("seq", 1)[1].removesuffix(".png"))
        frame = rec.load(next(e for e in rec.entries if e.seq == seq))
        assert img.shape == frame.color.shape
        marked = np.any(img != (frame.color[..., ::-1].astype(np.float32) * 0.6).astype(np.uint8), axis=2)
        red = np.all(img == eval_replay.RECORDED_BGR, axis=2)
        blue = np.all(img == eval_replay.NOW_BGR, axis=2)
        assert red.sum() > 50 and blue.sum() > 50 and marked.sum() < 0.05 * marked.size


def test_a_damaged_frame_is_counted_and_the_rest_compared(session, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(session, copy)
    first = open_recording(copy).entries[0]
    (copy / first.color).write_bytes(b"not a png")
    r = eval_replay.run(str(copy))
    assert r["frames_rejected"] == 1 and r["frames_compared"] == r["frames"] - 1
    assert r["frames_detail"][0]["rejected"].endswith("is missing or not an image")


def test_a_session_whose_model_is_not_here_is_one_config_line(harvestd_exe, session, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(session, copy)
    data = yaml.safe_load((copy / "config.yaml").read_text())
    data["pipeline"]["segmenter"]["model"] = "/opt/harvestd/models/field.onnx"  # the robot's own
    (copy / "config.yaml").write_text(yaml.safe_dump(data))
    proc = subprocess.run(
        [harvestd_exe, "eval", "replay", str(copy)], capture_output=True, text=True, timeout=60
    )
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("harvestd: config error: pipeline:") and "field.onnx" in lines[0]
    assert "--config FILE runs another" in lines[0]


def test_the_command_prints_a_report_or_one_line_for_what_is_no_session(harvestd_exe, session, tmp_path):
    proc = subprocess.run(
        [harvestd_exe, "eval", "replay", str(session), "--json"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["matched"] == report["targets_recorded"] > 0
    proc = subprocess.run(
        [harvestd_exe, "eval", "replay", str(tmp_path / "nowhere")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2 and proc.stderr.strip().endswith("no such folder"), proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
