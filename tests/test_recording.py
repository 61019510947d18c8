"""Recording and replay: ``service.record`` writes the frames the pipeline is given, the
``replay`` camera plays them back bit for bit, and what goes wrong on either side is
said or counted, never a crash (drivers/recording.py, sim_drivers/replay.py)."""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

import drivers
from drivers.errors import ConfigError, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.recording import INDEX, RecordingWriter, open_recording, session_dir
from pipeline.target import FrameResult
from service.bus import Bus
from service.config import parse
from service.runner import PerceptionService, node_name
from sim_drivers.camera import SimCamera
from sim_drivers.replay import ReplayCamera

SIM = {"profile": "tea", "seed": 5, "width": 424, "height": 240, "realtime": False}


def sim_frames(n: int, **over):
    cam = SimCamera(**{**SIM, **over})
    return [cam.frame_at(k) for k in range(n)]


def write_session(tmp_path: Path, frames, **kw) -> Path:
    w = RecordingWriter(tmp_path / "session", {"name": "d405", "type": "sim"}, **kw)
    for f in frames:
        assert w.write(f)
    w.close()
    return w.path


def assert_same_frame(a, b) -> None:
    assert np.array_equal(a.color, b.color) and a.color.dtype == b.color.dtype
    assert np.array_equal(a.depth, b.depth) and a.depth.dtype == b.depth.dtype
    assert a.intrinsics == b.intrinsics and a.depth_scale == b.depth_scale
    assert (a.seq, a.stamp_ns, a.frame_id) == (b.seq, b.stamp_ns, b.frame_id)
    if a.T_world_camera is None:
        assert b.T_world_camera is None
    else:
        assert np.array_equal(a.T_world_camera, b.T_world_camera)  # every bit of the pose


def test_a_replayed_frame_is_the_recorded_frame_bit_for_bit(tmp_path):
    frames = sim_frames(3)
    assert frames[0].T_world_camera is not None  # the simulator poses its frames
    path = write_session(tmp_path, frames)
    cam = ReplayCamera(path=str(path))
    assert cam.made_on_read  # not in real time: read on demand, every frame processed
    with cam:
        before = time.time_ns()
        got = [cam.read(1.0) for _ in frames]
        info = cam.info()
    for f, g in zip(frames, got, strict=True):
        assert_same_frame(f, g)
        assert g.host_stamp_ns >= before  # received now, as a live camera's frames are
    assert info["frames"] == 3 and info["lines_skipped"] == 0 and info["recorded"]["type"] == "sim"
    assert info["intrinsics"] == frames[0].intrinsics.to_dict()


def test_after_the_last_frame_a_read_says_the_recording_has_ended(tmp_path):
    path = write_session(tmp_path, sim_frames(2))
    with ReplayCamera(path=str(path)) as cam:
        cam.read(1.0), cam.read(1.0)
        t0 = time.monotonic()
        with pytest.raises(FrameTimeout, match="end of recording .*2 frames played"):
            cam.read(0.05)
        assert time.monotonic() - t0 >= 0.04  # it waits its timeout, as a silent device does


def test_a_looped_recording_goes_on_with_later_stamps_and_numbers(tmp_path):
    frames = sim_frames(3)
    path = write_session(tmp_path, frames)
    with ReplayCamera(path=str(path), loop=True) as cam:
        got = [cam.read(1.0) for _ in range(7)]
    stamps = [g.stamp_ns for g in got]
    seqs = [g.seq for g in got]
    assert stamps == sorted(set(stamps)) and seqs == sorted(set(seqs))  # never a frame twice
    assert seqs == [0, 1, 2, 3, 4, 5, 6]
    for k, g in enumerate(got):
        assert np.array_equal(g.color, frames[k % 3].color)


def test_start_and_n_frames_choose_the_frames_played(tmp_path):
    frames = sim_frames(4)
    path = write_session(tmp_path, frames)
    with ReplayCamera(path=str(path), start=1, n_frames=2) as cam:
        got = [cam.read(1.0).seq for _ in range(2)]
        with pytest.raises(FrameTimeout):
            cam.read(0.01)
    assert got == [1, 2]
    with pytest.raises(DeviceNotFound, match="start 4 is past its 4 frames"):
        ReplayCamera(path=str(path), start=4).open()


def test_real_time_replay_keeps_the_recorded_pace_and_skips_what_was_not_read(tmp_path):
    frames = [f for f in sim_frames(4)]
    # stamps 0, 60, 120, 180 ms apart on the device clock
    import dataclasses

    frames = [dataclasses.replace(f, stamp_ns=k * 60_000_000) for k, f in enumerate(frames)]
    path = write_session(tmp_path, frames)
    cam = ReplayCamera(path=str(path), realtime=True)
    assert not cam.made_on_read  # streams like a device
    with cam:
        t0 = time.monotonic()
        assert cam.read(1.0).seq == 0
        assert cam.read(1.0).seq == 1
        assert time.monotonic() - t0 >= 0.055  # the second frame was due 60 ms in
        time.sleep(0.13)  # frame 2 (120 ms) and 3 (180 ms) come due while nobody reads
        assert cam.read(1.0).seq == 3
        assert cam.frames_skipped == 1
        with pytest.raises(FrameTimeout, match="end of recording"):
            cam.read(0.01)
        assert cam.frames_skipped == 1 and cam.frames_played == 3


def test_a_damaged_image_is_one_rejected_frame_and_the_next_plays(tmp_path):
    frames = sim_frames(3)
    path = write_session(tmp_path, frames)
    (path / "000001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (path / "000002_depth.png").unlink()
    with ReplayCamera(path=str(path)) as cam:
        assert_same_frame(frames[0], cam.read(1.0))
        with pytest.raises(FrameRejected, match="frame 1 .*000001.png is missing or not an image"):
            cam.read(1.0)
        with pytest.raises(FrameRejected, match="000002_depth.png"):
            cam.read(1.0)
        with pytest.raises(FrameTimeout, match="end of recording"):
            cam.read(0.01)


def test_an_image_of_the_wrong_size_is_rejected_not_handed_on(tmp_path):
    frames = sim_frames(2)
    path = write_session(tmp_path, frames)
    shutil.copy(path / "000000.png", path / "000001_depth.png")  # an 8-bit colour image as depth
    with ReplayCamera(path=str(path)) as cam:
        cam.read(1.0)
        with pytest.raises(FrameRejected, match="do not fit the recorded 424x240"):
            cam.read(1.0)


def test_a_session_cut_off_mid_line_plays_every_whole_frame(tmp_path):
    frames = sim_frames(3)
    path = write_session(tmp_path, frames)
    index = path / INDEX
    text = index.read_text()
    index.write_text(text[: len(text) - 40])  # the last line cut short, as a power cut leaves it
    rec = open_recording(path)
    assert len(rec.entries) == 2 and rec.skipped == 1 and "line 3" in rec.problems[0]
    with ReplayCamera(path=str(path)) as cam:
        assert cam.info()["lines_skipped"] == 1
        assert [cam.read(1.0).seq for _ in range(2)] == [0, 1]


def test_lines_that_are_not_frames_are_skipped_with_the_reason(tmp_path):
    frames = sim_frames(2)
    path = write_session(tmp_path, frames)
    lines = (path / INDEX).read_text().splitlines()
    bad = json.loads(lines[1])
    bad["T_world_camera"] = [0.0] * 15
    evil = json.loads(lines[1])
    evil["color"] = "../../etc/passwd"
    (path / INDEX).write_text("\n".join([lines[0], json.dumps(bad), json.dumps(evil), "[1, 2]"]) + "\n")
    rec = open_recording(path)
    assert len(rec.entries) == 1 and rec.skipped == 3
    assert "16 finite numbers" in rec.problems[0] and "a file name in the session folder" in rec.problems[1]


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p / "nowhere", "no such folder"),
        (lambda p: p, "not a harvestd recording"),
        (lambda p: _header(p, {"schema": "other/1"}), "schema 'other/1', expected 'harvestd.recording/1'"),
        (lambda p: _header(p, None, index=""), "no frame in frames.jsonl"),
    ],
    ids=["missing", "not a recording", "another schema", "no frames"],
)
def test_a_path_that_is_no_recording_is_device_not_found_saying_why(tmp_path, make, message):
    path = make(tmp_path)
    with pytest.raises(DeviceNotFound, match=message):
        ReplayCamera(path=str(path)).open()


def _header(p: Path, header, index: str | None = None) -> Path:
    s = p / "s"
    s.mkdir()
    (s / "recording.json").write_text(json.dumps(header or {"schema": "harvestd.recording/1"}))
    if index is not None:
        (s / INDEX).write_text(index)
    return s


def test_the_folder_above_the_sessions_names_them(tmp_path):
    frames = sim_frames(1)
    for _ in range(2):
        w = RecordingWriter(session_dir(tmp_path, "d405", now=1.8e9), {"name": "d405"})
        w.write(frames[0])
        w.close()
    names = sorted(p.name for p in tmp_path.iterdir())
    assert len(names) == 2 and names[1] == names[0] + "-2"  # the same second: a second folder
    with pytest.raises(DeviceNotFound, match="a folder of 2 recording"):
        ReplayCamera(path=str(tmp_path)).open()


def test_the_replay_model_is_in_the_registry_and_wants_a_path():
    assert drivers.registry.origin("camera", "replay") == "entry point sim_drivers.replay"
    with pytest.raises(ConfigError, match="camera.path"):
        drivers.create("camera", {"type": "replay"})
    with pytest.raises(ConfigError, match="camera.loop"):
        drivers.create("camera", {"type": "replay", "path": "x", "loop": "yes"})


def test_a_session_stops_at_its_frame_and_byte_limits(tmp_path):
    frames = sim_frames(3)
    w = RecordingWriter(tmp_path / "a", {}, max_frames=2)
    assert w.write(frames[0]) and w.write(frames[1])
    assert w.full == "2 frames (max_frames)" and not w.write(frames[2])
    w.close()
    assert len(open_recording(tmp_path / "a").entries) == 2
    w = RecordingWriter(tmp_path / "b", {}, max_bytes=1)
    assert w.write(frames[0]) and not w.write(frames[1])  # the frame that crosses it is kept whole
    assert w.full == f"{w.bytes / 1e6:.0f} MB (max_mb)"
    w.close()


def test_a_session_leaves_its_disk_the_room_it_is_told_to(tmp_path):
    import shutil

    frames = sim_frames(1)
    free = shutil.disk_usage(tmp_path).free
    w = RecordingWriter(tmp_path / "a", {}, min_free_bytes=free + 10**12)
    assert not w.write(frames[0]) and "MB left on its disk (min_free_mb" in w.full
    w.close()
    w = RecordingWriter(tmp_path / "b", {}, min_free_bytes=1)
    assert w.write(frames[0]) and w.full is None
    w.close()


# -- the service ----------------------------------------------------------------------


class FastPipeline:
    """The real ``process`` signature, no work: the service's recording is under test."""

    def __init__(self) -> None:
        self.seen: list[int] = []
        self.forgot = 0

    def forget_views(self) -> None:  # as the real pipeline's: the service calls it on a pick
        self.forgot += 1

    def process(self, frame):
        self.seen.append(frame.seq)
        return FrameResult.empty_for(frame, "tea")


def service_cfg(zenoh, record: dict, camera: dict | None = None):
    base = {
        "robot": "recbot",
        "camera": camera or {"name": "cam0", "type": "sim", **SIM, "fps": 30.0},
        "service": {"read_timeout_s": 0.2, "status_period_s": 0.1, "record": record},
    }
    return parse(base).model_copy(update={"zenoh": zenoh})


def run_service(cfg, pipeline, until, timeout_s: float = 20.0):
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            deadline = time.monotonic() + timeout_s
            while not until(service) and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            service.stop()
    return service


def test_the_service_records_the_frames_its_pipeline_is_given(zenoh_pair, tmp_path):
    listener, _ = zenoh_pair
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0})
    pipeline = FastPipeline()
    service = run_service(cfg, pipeline, lambda s: s.counters["frames_recorded"] >= 6)
    c = service.counters
    (session,) = list(tmp_path.iterdir())
    assert session.name.endswith("-cam0")
    rec = open_recording(session)
    assert c["frames_recorded"] == len(rec.entries) >= 6 and c["record_errors"] == 0
    # frames given to the pipeline, in its order (the last ones queued at the stop too); those
    # the disk could not keep up with are counted
    seen = iter(pipeline.seen)
    assert all(any(e.seq == s for s in seen) for e in rec.entries)
    assert len(rec.entries) + c["record_dropped"] == len(pipeline.seen)
    sim = SimCamera(**SIM, fps=30.0)
    for e in rec.entries[:3]:
        assert_same_frame(sim.frame_at(e.seq), rec.load(e))
    assert rec.header["camera"]["type"] == "sim" and rec.header["camera"]["name"] == "cam0"


def test_every_s_keeps_at_most_one_frame_in_that_time(zenoh_pair, tmp_path):
    listener, _ = zenoh_pair
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0.25})
    pipeline = FastPipeline()
    t0 = time.monotonic()
    service = run_service(cfg, pipeline, lambda s: s.counters["frames_recorded"] >= 3)
    elapsed = time.monotonic() - t0
    n = service.counters["frames_recorded"]
    assert len(pipeline.seen) > 2 * n  # most frames processed were not recorded
    assert n <= elapsed / 0.25 + 1


def test_a_record_folder_that_cannot_be_made_stops_the_start_with_a_config_error(zenoh_pair, tmp_path):
    listener, _ = zenoh_pair
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    cfg = service_cfg(listener, {"dir": str(blocker / "rec")})
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, FastPipeline())
        with pytest.raises(ConfigError, match="service.record.dir: .*cannot start a recording"):
            service.start()
        assert service.state == "stopped" and not camera.is_open


def test_a_write_that_fails_ends_the_recording_not_the_service(zenoh_pair, tmp_path):
    listener, _ = zenoh_pair
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0})
    pipeline = FastPipeline()
    state: dict = {}

    def until(s):
        if "gone" in state and s.counters["record_errors"]:
            state["ended_while_running"] = s._recorder is None  # not only at the stop
        if "gone" not in state and s.counters["frames_recorded"] >= 2:
            (session,) = list(tmp_path.iterdir())
            # the folder vanishes (a card pulled out)
            session.rename(tmp_path.parent / f"{tmp_path.name}-gone")
            state["gone"] = len(pipeline.seen)
        return "gone" in state and len(pipeline.seen) >= state["gone"] + 10

    service = run_service(cfg, pipeline, until)
    c = service.counters
    assert c["record_errors"] == 1  # one failed write, then no more tries
    assert c["frames_processed"] >= state["gone"] + 10 and c["pipeline_errors"] == 0
    assert state["ended_while_running"]


def test_a_disk_that_falls_behind_costs_recorded_frames_not_processed_ones(zenoh_pair, tmp_path, monkeypatch):
    listener, _ = zenoh_pair
    slow = RecordingWriter.write

    def write(self, frame):
        time.sleep(0.15)
        return slow(self, frame)

    monkeypatch.setattr(RecordingWriter, "write", write)
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0})
    pipeline = FastPipeline()
    service = run_service(cfg, pipeline, lambda s: s.counters["record_dropped"] >= 5)
    c = service.counters
    assert c["record_dropped"] >= 5
    assert c["frames_recorded"] + c["record_dropped"] == len(pipeline.seen) == c["frames_processed"]


def test_a_full_session_ends_the_recording_and_the_service_runs_on(zenoh_pair, tmp_path):
    listener, _ = zenoh_pair
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0, "max_frames": 3})
    pipeline = FastPipeline()
    service = run_service(cfg, pipeline, lambda s: s.counters["frames_processed"] >= 12)
    assert service.counters["frames_recorded"] == 3 and service.counters["record_errors"] == 0
    assert len(open_recording(next(tmp_path.iterdir())).entries) == 3


def test_the_pipeline_gives_a_replayed_session_the_targets_it_gave_live(tmp_path):
    from pipeline.core import Pipeline
    from service.config import load

    frames = sim_frames(2)
    path = write_session(tmp_path, frames)
    pcfg = load(None).pipeline

    def messages(source):
        p = Pipeline(pcfg)
        out = []
        for f in source:
            m = p.process(f).to_message("r", "c", 0)
            out.append({k: v for k, v in m.items() if k not in ("host_stamp_ns", "timings_ms")})
        return out

    live = messages(frames)
    with ReplayCamera(path=str(path)) as cam:
        replayed = messages([cam.read(1.0) for _ in frames])
    assert sum(len(m["targets"]) for m in live) > 5
    assert replayed == live


def _event(event: str, robot: str = "recbot", seq: int = 1) -> dict:
    from helpers_messages import arm_event_message

    return arm_event_message(event, robot, "cam0", seq)


def test_the_arm_clients_events_are_kept_beside_the_frames(zenoh_pair, tmp_path):
    from service.bus import arm_events_key

    listener, connector = zenoh_pair
    cfg = service_cfg(listener, {"dir": str(tmp_path), "every_s": 0})
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    pipeline = FastPipeline()
    with (
        Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus,
        Bus(connector, cfg.robot, "arm-client") as arm_bus,
    ):
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            events = arm_bus.publisher(arm_events_key(cfg.robot))
            assert events.wait_matched(10.0)
            events.put(_event("accepted"))
            events.put(_event("executed", robot="another"))  # another robot's: not ours to keep
            events.put(_event("executed", seq=2))
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                kept = next(tmp_path.iterdir()) / "arm_events.jsonl"
                got = kept.is_file() and len(kept.read_text().splitlines()) >= 2
                if got and service.counters["frames_recorded"] >= 1:
                    break
                time.sleep(0.05)
        finally:
            service.stop()
    rec = open_recording(next(tmp_path.iterdir()))
    assert [(e["event"], e["target"]["seq"]) for e in rec.arm_events] == [("accepted", 1), ("executed", 2)]
    # recording does not turn on forget_views_on_pick
    assert service.counters["views_forgotten"] == 0 and pipeline.forgot == 0
