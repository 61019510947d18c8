"""The RealSense driver against recordings played by the real librealsense.

Simulated frames are written to a rosbag2 ``.db3`` with librealsense's own software
device and recorder (:mod:`sim_drivers.rs_recording`), then read back through
``RealSenseCamera(playback=...)``: the real ``rs.pipeline``, syncer, playback and (where
asked) ``rs.align``. The expectations come from the simulator itself (a fresh
``SimCamera`` of the same config renders the same frames) and from the recording's
arithmetic (``stamp_ns = round(seq * 1e9 / fps)``). The live path runs too: this
machine has no camera, so opening one is a ``DeviceNotFound`` with the documented text.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrealsense2", reason="the RealSense driver's tests need pyrealsense2")

import drivers  # noqa: E402
import drivers.realsense as realsense  # noqa: E402
from drivers.errors import (  # noqa: E402
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    FrameRejected,
)
from drivers.realsense import RealSenseCamera  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402
from sim_drivers.rs_recording import record  # noqa: E402

W, H, FPS, N = 424, 240, 30, 8
#: a read's timeout: generous, for a loaded 2-core CI machine (a frame normally takes ms)
READ_S = 3.0
#: the colour frame numbers of a D435-like recording start here (depth's at 0)
COLOR_OFFSET = 1000
SIM = {"profile": "tea", "seed": 0, "sensor": "d405", "width": W, "height": H, "fps": FPS}
REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """``(path, summary)`` of N simulated frames recorded once for the module."""
    path = tmp_path_factory.mktemp("rs") / "tea.db3"
    summary = record(path, dict(SIM), N)
    return path, summary


@pytest.fixture(scope="module")
def d435_recording(tmp_path_factory):
    """Path of the same N frames with colour numbered apart from depth, as a D435/D455's
    colour sensor counts its own frames: depth ``seq``, colour ``seq + COLOR_OFFSET``."""
    path = tmp_path_factory.mktemp("rs") / "d435.db3"
    record(path, dict(SIM), N, color_frame_offset=COLOR_OFFSET)
    return path


@pytest.fixture
def as_attached(monkeypatch):
    """``as_attached(path)``: from now on the live path (no ``playback``) finds the
    recording ``path`` as its one attached camera, through real librealsense: each open
    gets a fresh context that holds the recording as a device (``context.load_device``),
    which starts from its first frame, as an unplugged and replugged camera counts its
    frames from 0 again. Only the context is swapped; listing, ``enable_device``,
    ``enable_stream``, ``can_resolve``, start and the reads are the live code's own."""
    import pyrealsense2 as rs

    loaded = []  # the context lists a loaded device only while it is referenced

    def attach(path: Path) -> None:
        def context(_rs):
            ctx = rs.context()
            loaded.append(ctx.load_device(str(path)))
            return ctx

        monkeypatch.setattr(realsense, "_live_context", context)

    yield attach
    loaded.clear()


@pytest.fixture(scope="module")
def sim_frames():
    """The simulator's own frames 0..N-1 of the recorded config, rendered afresh."""
    cam = SimCamera(name="expected", realtime=False, **SIM)
    return [cam.frame_at(seq) for seq in range(N)]


@pytest.fixture
def cameras():
    """Factory for RealSense cameras that are closed after the test, whatever happened."""
    made: list[RealSenseCamera] = []

    def make(**config) -> RealSenseCamera:
        cam = RealSenseCamera(name="cam0", **config)
        made.append(cam)
        return cam

    yield make
    for cam in made:
        cam.close()


def read_to_end(cam: RealSenseCamera, limit: int = 100) -> tuple[list, DeviceDisconnected]:
    """Every frame until the recording ends (bounded); the frames and the end's error."""
    frames = []
    for _ in range(limit):
        try:
            frames.append(cam.read(READ_S))
        except DeviceDisconnected as e:
            return frames, e
    raise AssertionError(f"no end of recording after {limit} frames")


def assert_same_image(frame, expected) -> None:
    assert frame.color.dtype == np.uint8 and frame.color.shape == (H, W, 3)
    assert frame.depth.dtype == np.uint16 and frame.depth.shape == (H, W)
    assert np.array_equal(frame.color, expected.color), f"colour of seq {frame.seq} differs"
    assert np.array_equal(frame.depth, expected.depth), f"depth of seq {frame.seq} differs"


# -- the recording -------------------------------------------------------------------------


def test_the_recording_holds_the_frames_asked_for(recording):
    path, summary = recording
    assert path.is_file() and path.stat().st_size == summary.bytes > 0
    assert summary.n_frames == N and summary.seqs == tuple(range(N))
    assert summary.stamps_ns == tuple(round(s * 1e9 / FPS) for s in range(N))
    assert (summary.width, summary.height, summary.fps) == (W, H, FPS)
    assert summary.depth_scale == 1e-4 and summary.serial == "SIM-tea-000000"
    assert summary.ended is None and summary.rejected == 0
    # paced at the frame rate, so that real-time playback runs at 30 fps
    assert summary.seconds >= (N - 1) / FPS


def test_record_refuses_bad_arguments(tmp_path, recording):
    with pytest.raises(ValueError, match=r"^path: .*must end with \.db3"):
        record(tmp_path / "x.bag", dict(SIM), 2)
    with pytest.raises(ValueError, match=r"^n_frames: "):
        record(tmp_path / "x.db3", dict(SIM), 0)
    with pytest.raises(ValueError, match=r"^camera_config\.realtime: "):
        record(tmp_path / "x.db3", {**SIM, "realtime": True}, 2)
    with pytest.raises(ValueError, match=r"^camera_config\.fps: .*whole frame rate"):
        record(tmp_path / "x.db3", {**SIM, "fps": 29.97}, 2)
    with pytest.raises(ConfigError, match=r"^camera\.width: d405 has no 100x100 mode"):
        record(tmp_path / "x.db3", {**SIM, "width": 100, "height": 100}, 2)
    with pytest.raises(FileExistsError):
        record(recording[0], dict(SIM), 2)
    assert not (tmp_path / "x.db3").exists()


# -- playback ------------------------------------------------------------------------------


def test_playback_gives_the_simulators_frames_pixel_for_pixel(cameras, recording, sim_frames):
    path, summary = recording
    cam = cameras(playback=str(path), realtime=False)
    cam.open()
    before = time.time_ns()
    frames, end = read_to_end(cam)
    after = time.time_ns()
    assert [f.seq for f in frames] == list(range(N)), f"every frame once, in order ({cam.counts})"
    for f, expected in zip(frames, sim_frames, strict=True):
        assert_same_image(f, expected)
        assert f.intrinsics == expected.intrinsics  # fx, fy, cx, cy exact; model none
        assert f.intrinsics.model == "none" and f.intrinsics.coeffs == ()
        assert f.depth_scale == expected.depth_scale == 1e-4
        assert f.stamp_ns == expected.stamp_ns == round(f.seq * 1e9 / FPS)
        assert before <= f.host_stamp_ns <= after
        assert f.frame_id == "d405_color_optical_frame" and f.T_world_camera is None
    assert [f.stamp_ns for f in frames] == list(summary.stamps_ns)
    assert str(end) == f"camera.playback: end of recording {path} ({N} frames; camera.loop is false)"
    # the end is final for this camera: reads keep saying so, a reopen says why it cannot
    with pytest.raises(DeviceDisconnected, match="end of recording"):
        cam.read(0.5)
    cam.close()
    with pytest.raises(DeviceNotFound, match=r"^camera\.playback: .* was played to its end \(8 frames"):
        cam.open()
    assert not cam.is_open
    assert cam.counts["delivered"] == N


def test_non_real_time_playback_is_read_on_demand_and_real_time_is_not(cameras, recording):
    path, _ = recording
    assert cameras(playback=str(path), realtime=False).made_on_read is True
    assert cameras(playback=str(path), realtime=True).made_on_read is False
    assert cameras().made_on_read is False


def test_real_time_playback_is_paced_at_the_recorded_rate(cameras, recording, sim_frames):
    path, _ = recording
    cam = cameras(playback=str(path))  # realtime is the default
    cam.open()
    frames, _ = read_to_end(cam)
    seqs = [f.seq for f in frames]
    assert len(frames) >= 2 and seqs == sorted(set(seqs)) and set(seqs) <= set(range(N))
    for f in frames:
        assert_same_image(f, sim_frames[f.seq])
    # paced, the frames reach the host about as far apart as their device stamps say (a
    # late first frame makes it less, so half is asked for; unpaced, 8 frames take ~30 ms)
    host_span = frames[-1].host_stamp_ns - frames[0].host_stamp_ns
    device_span = frames[-1].stamp_ns - frames[0].stamp_ns
    assert host_span >= 0.5 * device_span > 0


def test_a_looping_recording_goes_on_with_increasing_seq_and_stamps(cameras, recording, sim_frames):
    path, summary = recording
    cam = cameras(playback=str(path), realtime=False, loop=True)
    cam.open()
    frames = [cam.read(READ_S) for _ in range(2 * N + 3)]
    cam.close()
    # a reopen of a looping recording starts it again as a new pass: the rest of the pass
    # it was in is a seq gap (frames not delivered), and numbering goes on upwards
    cam.open()
    frames += [cam.read(READ_S) for _ in range(2)]
    assert [f.seq for f in frames] == [*range(2 * N + 3), 3 * N, 3 * N + 1], cam.counts
    span = summary.stamps_ns[-1] - summary.stamps_ns[0] + round(1e9 / FPS)  # one pass, ns
    for f in frames:
        n_pass, i = divmod(f.seq, N)
        assert_same_image(f, sim_frames[i])
        assert f.stamp_ns == summary.stamps_ns[i] + n_pass * span
    stamps = [f.stamp_ns for f in frames]
    assert all(b > a for a, b in zip(stamps[:-1], stamps[1:], strict=True))


@pytest.mark.parametrize("realtime", [False, True])
def test_a_reopen_mid_recording_never_hands_out_a_frame_twice(cameras, recording, sim_frames, realtime):
    path, _ = recording
    cam = cameras(playback=str(path), realtime=realtime)
    cam.open()
    first = [cam.read(READ_S) for _ in range(3)]
    cam.close()
    cam.open()
    rest, _ = read_to_end(cam)
    seqs = [f.seq for f in first + rest]
    assert seqs == sorted(set(seqs)), f"a frame came twice or out of order: {seqs}"
    if not realtime:  # every frame, and the replayed start was skipped
        assert seqs == list(range(N)), cam.counts
        assert cam.counts["repeated"] >= 3
    for f in first + rest:
        assert_same_image(f, sim_frames[f.seq])


def test_align_always_runs_rs_align_and_auto_skips_it_for_registered_streams(cameras, recording, sim_frames):
    path, _ = recording
    auto = cameras(playback=str(path), realtime=False)
    auto.open()
    assert auto.info()["aligned_by"] == "registered streams (no rs.align)"
    cam = cameras(playback=str(path), realtime=False, align="always")
    cam.open()
    assert cam.info()["aligned_by"] == "rs.align"
    f = cam.read(READ_S)
    expected = sim_frames[f.seq]
    assert np.array_equal(f.color, expected.color)
    # rs.align maps each depth pixel's footprint onto colour pixels: with identity
    # extrinsics a value lands on its own pixel or a neighbour, never anywhere else
    padded = np.pad(expected.depth, 1)
    near = np.zeros((H, W), dtype=bool)
    for dy in range(3):
        for dx in range(3):
            near |= padded[dy : dy + H, dx : dx + W] == f.depth
    assert np.all(near | (f.depth == 0))
    assert np.mean(f.depth == expected.depth) > 0.5


def test_created_through_the_registry_with_info_from_the_recording(recording, sim_frames):
    path, _ = recording
    cam = drivers.create(
        "camera", {"type": "realsense", "playback": str(path), "realtime": False}, name="cam0"
    )
    assert isinstance(cam, RealSenseCamera) and cam.name == "cam0" and not cam.is_open
    with cam:
        f = cam.read(READ_S)
        info = cam.info()
    assert not cam.is_open
    assert_same_image(f, sim_frames[0])
    assert info["type"] == "realsense" and info["name"] == "cam0"
    assert info["model"] == "harvestd simulator (sim-d405)" and info["serial"] == "SIM-tea-000000"
    assert info["firmware"] == "0.0.0.0" and info["product_line"] == "D400"
    assert info["recording"] == str(path) and info["realtime"] is False and info["loop"] is False
    assert info["streams"] == [f"depth {W}x{H} z16 @ {FPS} fps", f"color {W}x{H} rgb8 @ {FPS} fps"]
    assert info["timestamp_domain"] == "hardware_clock"
    assert info["depth_scale"] == 1e-4
    assert info["intrinsics"] == sim_frames[0].intrinsics.to_dict()


def test_the_configured_mode_must_match_the_recording(cameras, recording):
    path, _ = recording
    with pytest.raises(DeviceNotFound, match=r"^camera\.playback: .*colour is 424x240, not .* 848x480"):
        cameras(playback=str(path), width=848, height=480).open()
    with pytest.raises(
        DeviceNotFound, match=r"^camera\.playback: .*colour runs at 30 fps, not camera\.fps 15"
    ):
        cameras(playback=str(path), fps=15).open()
    cam = cameras(playback=str(path), width=W, height=H, fps=FPS, realtime=False)
    cam.open()
    assert cam.read(READ_S).seq == 0


def index_of(frame) -> int:
    """The recorded frame a live frame came from, by its device stamp (a live camera's
    ``stamp_ns`` is the device's own, recorded as ``round(i * 1e9 / FPS)``)."""
    i = round(frame.stamp_ns * FPS / 1e9)
    assert frame.stamp_ns == round(i * 1e9 / FPS)
    return i


def read_live_to_last(cam: RealSenseCamera) -> list:
    """A live camera's frames up to the recording's last (bounded). The "camera" plays
    in real time and its pipeline keeps only the newest frameset, so a slow reader
    misses frames, but never the last one."""
    frames = []
    for _ in range(N):
        frames.append(cam.read(READ_S))
        if index_of(frames[-1]) == N - 1:
            return frames
    raise AssertionError(f"the last recorded frame did not come in {N} reads")


def test_a_live_camera_reopened_after_its_counter_restarted_gives_frames(
    cameras, recording, as_attached, sim_frames
):
    path, _ = recording
    as_attached(path)
    cam = cameras(width=W, height=H, fps=FPS)  # live: no playback
    cam.open()
    assert cam.info()["serial"] == "SIM-tea-000000" and cam.info()["recording"] is None
    first = read_live_to_last(cam)  # up to frame number N - 1
    cam.close()
    cam.open()  # the "camera" counts from frame 0 again, like one after a USB reset
    # whatever it sends now has a number at most N - 1: handed out all the same, not
    # dropped as repeats of the first session's numbers (FrameTimeout, before the fix)
    second = read_live_to_last(cam)
    frames = first + second
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)), seqs
    assert second[0].seq == first[-1].seq + 1  # seq goes on upwards across the reconnect
    for f in frames:
        assert_same_image(f, sim_frames[index_of(f)])
    # within a session seq is the device's frame number (here: the recorded index) plus
    # one offset per session
    assert {f.seq - index_of(f) for f in first} == {0}
    assert {f.seq - index_of(f) for f in second} == {first[-1].seq + 1 - index_of(second[0])}
    assert cam.counts["repeated"] == 0 and cam.counts["delivered"] == len(frames)


def test_a_camera_whose_colour_has_its_own_frame_counter_gives_frames(
    cameras, d435_recording, as_attached, sim_frames
):
    # live: depth and colour numbers never match (as on a D435/D455); the syncer's
    # pairs are taken and seq is the colour frame number
    as_attached(d435_recording)
    live = cameras(width=W, height=H, fps=FPS)
    live.open()
    frames = read_live_to_last(live)
    live.close()
    # real-time playback of such a recording, likewise
    played = cameras(playback=str(d435_recording))
    played.open()
    played_frames, _ = read_to_end(played)
    assert len(played_frames) >= 2
    for f in frames + played_frames:
        i = f.seq - COLOR_OFFSET
        assert 0 <= i < N and f.stamp_ns == round(i * 1e9 / FPS)
        assert_same_image(f, sim_frames[i])
    for group in (frames, played_frames):
        seqs = [f.seq for f in group]
        assert seqs == sorted(set(seqs))
    assert live.counts["unpaired"] == 0 and played.counts["unpaired"] == 0


def test_a_visual_preset_the_camera_does_not_offer_is_a_config_error_at_open(cameras, recording, as_attached):
    path, _ = recording
    as_attached(path)  # its depth sensor has no visual_preset option
    cam = cameras(visual_preset="hand", width=W, height=H, fps=FPS)
    with pytest.raises(ConfigError) as e:
        cam.open()
    assert e.value.field == "camera.visual_preset"
    assert str(e.value) == (
        "camera.visual_preset: RealSense SIM-tea-000000 has no preset 'hand' (it offers: none)"
    )
    assert not cam.is_open


def test_a_visual_preset_is_set_by_the_devices_own_list(cameras):
    # a real librealsense sensor offering three presets (values 0..2, no descriptions:
    # librealsense's names for them are used)
    import pyrealsense2 as rs

    dev = rs.software_device()
    sensor = dev.add_sensor("Depth")
    sensor.add_option(rs.option.visual_preset, rs.option_range(0, 2, 1, 1), True)
    assert realsense._visual_presets(rs, sensor) == {"custom": 0.0, "default": 1.0, "hand": 2.0}
    cameras(visual_preset="hand")._set_visual_preset(rs, sensor, "123")
    assert sensor.get_option(rs.option.visual_preset) == 2.0
    with pytest.raises(ConfigError) as e:
        cameras(visual_preset="high_accuracy")._set_visual_preset(rs, sensor, "123")
    assert str(e.value) == (
        "camera.visual_preset: RealSense 123 has no preset 'high_accuracy' (it offers: custom, default, hand)"
    )


class _FailingAlign:
    """Stands in for ``rs.align`` where librealsense fails on one frameset."""

    def process(self, fs):
        raise RuntimeError("Error occured during execution of the processing block! Reason: out of memory")


def test_a_frameset_librealsense_fails_on_is_rejected_and_the_camera_stays_open(
    cameras, recording, sim_frames
):
    path, _ = recording
    cam = cameras(playback=str(path), realtime=False, align="always")
    cam.open()
    real_align, cam._align = cam._align, _FailingAlign()
    with pytest.raises(FrameRejected) as e:
        cam.read(READ_S)
    assert str(e.value) == "cam0: frame 0: librealsense failed on it: out of memory"
    assert cam.is_open
    cam._align = real_align
    f = cam.read(READ_S)  # the next frameset; the rejected one is not handed out later
    assert f.seq == 1 and np.array_equal(f.color, sim_frames[1].color)


def test_the_frame_filter_keeps_live_sessions_apart_and_recordings_together():
    live = realsense.FrameFilter(carry=False)
    live.new_session(paired=False, period_ns=33_333_333)
    assert [live.take(c, c - 500, c * 10) for c in (900, 901)] == [(900, 9000), (901, 9010)]
    assert live.take(901, 401, 9010) == "repeated"
    assert live.take(902, 401, 9020) == "unpaired"  # a new colour beside the same depth
    # reopened: each session starts afresh, even where only one counter went back
    live.new_session(paired=False, period_ns=33_333_333)
    assert live.take(950, 2, 30) == (950, 30)
    live.new_session(paired=False, period_ns=33_333_333)  # replugged: counts from 3
    assert live.take(3, 7, 40) == (951, 40) and live.take(4, 8, 50) == (952, 50)
    assert live.take(4, 8, 50) == "repeated"
    assert live.take(0, 0, 5) == (953, 5)  # the counter started again without a reopen
    played = realsense.FrameFilter(carry=True)
    played.new_session(paired=True, period_ns=10)
    assert played.take(0, 1, 0) == "unpaired"
    assert played.take(0, 0, 0) == (0, 0) and played.take(1, 1, 10) == (1, 10)
    played.new_session(paired=True, period_ns=10)  # a reopened recording plays its start again
    assert played.take(0, 0, 0) == "repeated" and played.take(2, 2, 20) == (2, 20)


def test_a_live_depth_counter_starting_again_alone_is_a_restart_not_endless_unpaired():
    # a D435/D455: depth and colour sensors count apart; here only depth starts again
    # (colour 1000.., depth 0..). Before the fix every frameset was "unpaired" until depth
    # passed 401 again: hundreds of frames of FrameTimeout.
    live = realsense.FrameFilter(carry=False)
    live.new_session(paired=False, period_ns=33_333_333)
    assert live.take(1000, 400, 10_000) == (1000, 10_000)
    assert live.take(1001, 401, 10_010) == (1001, 10_010)
    assert live.take(1002, 0, 10_020) == (1002, 10_020)  # depth started again: new
    assert live.take(1003, 1, 10_030) == (1003, 10_030)
    assert live.take(1003, 1, 10_030) == "repeated"
    assert live.take(1004, 1, 10_040) == "unpaired"  # a new colour beside the same depth
    assert live.take(1005, 2, 10_050) == (1005, 10_050)
    # both counters start again: seq goes on upwards past the last one
    assert live.take(3, 0, 30) == (1006, 30)
    # playback keeps its memory across sessions: a lower depth number there is a frame
    # already handed out (or not yet matched), never a restart
    played = realsense.FrameFilter(carry=True)
    played.new_session(paired=False, period_ns=10)
    assert played.take(1000, 5, 0) == (1000, 0)
    assert played.take(1001, 4, 10) == "unpaired"


# -- errors ----------------------------------------------------------------------------------


def _no_camera_attached() -> bool:
    import pyrealsense2 as rs

    return len(rs.context().query_devices()) == 0


@pytest.mark.skipif(not _no_camera_attached(), reason="a RealSense camera is attached to this machine")
def test_the_live_path_without_a_camera_is_device_not_found(cameras):
    cam = cameras()
    with pytest.raises(DeviceNotFound) as e:
        cam.open()
    assert str(e.value).startswith("camera.serial: no RealSense camera attached (found: none)")
    assert not cam.is_open
    with pytest.raises(DeviceNotFound) as e:
        cameras(serial=123).open()
    assert str(e.value) == "camera.serial: no RealSense with serial 123 (found: none)"


def _write_corrupt(tmp_path: Path, kind: str, good: Path) -> Path:
    path = tmp_path / f"{kind}.db3"
    if kind == "garbage":
        path.write_bytes(np.random.default_rng(0).integers(0, 256, 100_000, dtype=np.uint8).tobytes())
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "truncated":
        path.write_bytes(good.read_bytes()[:200_000])
    elif kind == "directory":
        path.mkdir()
    elif kind == "missing":
        pass
    return path


@pytest.mark.parametrize(
    "kind, reason",
    [
        ("missing", "no such file"),
        ("directory", "is a directory"),
        ("garbage", "not a database"),
        ("empty", "SQL"),
        ("truncated", "malformed"),
    ],
)
def test_a_missing_or_corrupt_recording_is_device_not_found_naming_camera_playback(
    tmp_path, cameras, recording, kind, reason
):
    path = _write_corrupt(tmp_path, kind, recording[0])
    cam = cameras(playback=str(path))
    with pytest.raises(DeviceNotFound) as e:
        cam.open()
    text = str(e.value)
    assert text.startswith(f"camera.playback: cannot play {path}: ") and reason in text
    assert "\n" not in text and not cam.is_open


def test_a_recording_that_is_not_db3_is_refused(tmp_path, cameras):
    path = tmp_path / "old.bag"
    path.write_bytes(b"#ROSBAG V2.0\n")
    with pytest.raises(DeviceNotFound, match=r"^camera\.playback: cannot play .*old\.bag: not a \.db3 file"):
        cameras(playback=str(path)).open()


@pytest.mark.parametrize(
    "config, field",
    [
        ({"serial": ""}, "camera.serial"),
        ({"serial": True}, "camera.serial"),
        ({"width": 0, "height": 480}, "camera.width"),
        ({"width": 848}, "camera.width"),
        ({"fps": 29.97}, "camera.fps"),
        ({"playback": ""}, "camera.playback"),
        ({"playback": "a.db3", "serial": "123"}, "camera.serial"),
        ({"playback": "a.db3", "visual_preset": "hand"}, "camera.visual_preset"),
        ({"realtime": "yes"}, "camera.realtime"),
        ({"loop": 1}, "camera.loop"),
        ({"align": "never"}, "camera.align"),
        ({"visual_preset": "sharp"}, "camera.visual_preset"),
        ({"frame_id": ""}, "camera.frame_id"),
    ],
)
def test_bad_config_is_a_one_line_config_error_naming_the_field(config, field):
    with pytest.raises(ConfigError) as e:
        drivers.create("camera", {"type": "realsense", **config})
    assert e.value.field == field and str(e.value).startswith(f"{field}: ") and "\n" not in str(e.value)


def test_the_driver_imports_without_the_sdk_and_says_how_to_install_it(tmp_path):
    code = (
        "import sys\n"
        "import drivers.realsense as m\n"
        "assert 'pyrealsense2' not in sys.modules, 'imported at module load'\n"
        "cam = m.RealSenseCamera(playback='x.db3')\n"
        "sys.modules['pyrealsense2'] = None  # as if it were not installed\n"
        "try:\n"
        "    cam.open()\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, check=True
    )
    assert "drivers.realsense needs pyrealsense2: pip install 'harvestd[realsense]'" in out.stdout


# -- the command line --------------------------------------------------------------------------


def test_harvestd_sim_record_writes_a_file_that_plays_back(tmp_path, cameras, capsys):
    from service.cli import main

    out = tmp_path / "cli.db3"
    argv = ["sim", "record", str(out), "--frames", "3", "--seed", "1", "--width", str(W), "--height", str(H)]
    assert main([*argv, "--quiet"]) == 0
    printed = capsys.readouterr()
    assert printed.out.startswith(f"harvestd sim record: 3 frames {W}x{H} @ 30 fps of tea seed 1")
    assert printed.out.rstrip().endswith(f"-> {out}") and printed.err == ""
    cam = cameras(playback=str(out), realtime=False)
    cam.open()
    frames, _ = read_to_end(cam)
    expected = SimCamera(name="expected", realtime=False, **{**SIM, "seed": 1})
    assert [f.seq for f in frames] == [0, 1, 2]
    for f in frames:
        assert_same_image(f, expected.frame_at(f.seq))
    # an existing file is kept unless --overwrite; a wrong suffix is refused
    assert main([*argv, "--quiet"]) == 2
    assert "config error: OUT: " in capsys.readouterr().err
    assert main(["sim", "record", str(tmp_path / "x.bag"), "--quiet"]) == 2
    assert "OUT: " in capsys.readouterr().err and not (tmp_path / "x.bag").exists()
    assert main(["sim", "record", str(tmp_path / "y.db3"), "--frames", "0"]) == 2
    assert "--frames: must be at least 1" in capsys.readouterr().err


def test_harvestd_sim_record_shows_progress_on_stderr(tmp_path, capsys):
    from service.cli import main

    out = tmp_path / "p.db3"
    assert main(["sim", "record", str(out), "--frames", "2", "--width", str(W), "--height", str(H)]) == 0
    err = capsys.readouterr().err
    assert "record tea [" in err and "2/2" in err and out.is_file()


# -- the perception service ---------------------------------------------------------------------


def test_the_perception_service_publishes_targets_from_every_recorded_frame(
    zenoh_pair, plain_subscriber, recording
):
    from pipeline.core import Pipeline
    from service.bus import Bus
    from service.config import parse
    from service.runner import PerceptionService, node_name

    path, _ = recording
    listener, _ = zenoh_pair
    cfg = parse(
        {
            "robot": "testbot",
            "camera": {"name": "cam0", "type": "realsense", "playback": str(path), "realtime": False},
            "service": {
                "read_timeout_s": 0.5,
                "status_period_s": 0.1,
                "max_frame_age_s": 5.0,
                "reconnect": {"initial_s": 0.05, "max_s": 0.2, "factor": 2.0},
            },
        }
    ).model_copy(update={"zenoh": listener})
    sub = plain_subscriber(listener.listen, "harvestd/testbot/**")
    camera = drivers.create("camera", cfg.camera.params(), name=cfg.camera.name)
    pipeline = Pipeline(cfg.pipeline)

    def ended(msgs) -> bool:
        return any(m.get("error") and "played to its end" in m["error"] for m in msgs)

    with Bus(cfg.zenoh, cfg.robot, node_name(cfg.camera.name)) as bus:
        service = PerceptionService(cfg, bus, camera, pipeline)
        service.start()
        try:
            assert sub.wait_for(ended, timeout_s=20.0, key_suffix="/status"), service.summary()
        finally:
            service.stop()
    summary = service.summary()
    targets = sub.messages("/targets")
    # non-real-time playback is read on demand: every recorded frame is processed once
    assert summary["device"]["capture"] == "on_demand"
    assert [m["seq"] for m in targets] == list(range(N))
    assert [m["stamp_ns"] for m in targets] == [round(s * 1e9 / FPS) for s in range(N)]
    for m in targets:
        assert m["targets"], f"no targets in frame {m['seq']}"
        for t in m["targets"]:
            assert t["class"].startswith("tea_")
            assert 0.07 <= t["action_point"][2] <= 0.5  # within the D405's range, metres
    c = summary["counters"]
    assert c["frames_processed"] == N and c["frames_repeated"] == 0
    # the end of the recording is one disconnect, then refused reopens with back-off
    assert c["disconnects"] == 1 and c["open_failures"] >= 1
    statuses = sub.messages("/status")
    assert any(s["error"] and "end of recording" in s["error"] for s in statuses)
