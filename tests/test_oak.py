"""The OAK-D driver (``drivers.oak``) on depthai v3: with the real ``depthai`` (no device
here) and against ``sim_drivers.fake_depthai``, a stand-in for the device side that
reuses the installed package's host classes (``ImgFrame``, ``MessageQueue``,
``CalibrationHandler``) and streams the simulator's frames.

Every frame is checked against an independent ``SimCamera`` with the same config:
colour and depth exactly, intrinsics to float32, stamps to the microsecond, seq.
"""

from __future__ import annotations

import re
import sys
import threading
import time

import numpy as np
import pytest

from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.oak import OakCamera
from drivers.registry import create
from sim_drivers.camera import SimCamera

dai = pytest.importorskip("depthai", reason="the OAK tests need depthai v3 (pip install 'harvestd[oak]')")
from sim_drivers import fake_depthai  # noqa: E402 -- it imports depthai itself

SIM = {"profile": "tea", "seed": 0, "sensor": "oakd"}
W, H, FPS = 640, 400, 30
#: a read that must give a frame: generous, as the CI machine is shared (2 cores, 600 tests)
READ_S = 3.0


@pytest.fixture
def fake(monkeypatch):
    """The fake as ``depthai``, with an empty bus; afterwards every device thread is gone."""
    fake_depthai.reset()
    monkeypatch.setitem(sys.modules, "depthai", fake_depthai)
    yield fake_depthai
    fake_depthai.reset()
    assert not [t for t in threading.enumerate() if t.name == "fake-oak"], "a device thread was left running"


@pytest.fixture
def cameras():
    made: list[OakCamera] = []
    yield made
    for cam in made:
        cam.close()


@pytest.fixture(scope="module")
def truth() -> SimCamera:
    return SimCamera(name="truth", **SIM, width=W, height=H, fps=float(FPS), realtime=False)


def oak(cameras, **config) -> OakCamera:
    # the fake sends a frame only when the driver's queues have room (drop_when_full=False),
    # so a test thread that the shared CPUs stall loses no frame and seq lists are exact
    cam = create("camera", {"type": "oak", "width": W, "height": H, "fps": FPS, "queue_size": 16, **config})
    assert isinstance(cam, OakCamera)
    cameras.append(cam)
    return cam


def plug(fake, device_id: str = "14442C10D13EABCE00", sim=SIM, **faults):
    return fake.plug(device_id, sim, color_size=(W, H), **faults)


def assert_is_sim_frame(frame, truth: SimCamera) -> None:
    """``frame`` is the simulator's frame of the same seq, colour and depth alike."""
    want = truth.frame_at(frame.seq)
    np.testing.assert_array_equal(frame.color, want.color)
    np.testing.assert_array_equal(frame.depth, want.depth)
    # depthai's Python API gives device timestamps as timedelta: whole microseconds
    assert frame.stamp_ns == round(want.stamp_ns / 1000) * 1000


def test_real_depthai_finds_no_device_here():
    assert sys.modules["depthai"] is dai and not hasattr(dai, "plug")  # the installed package
    t0 = time.monotonic()
    with pytest.raises(DeviceNotFound, match=r"^camera\.device_id: no OAK device found$"):
        create("camera", {"type": "oak"}).open()
    with pytest.raises(DeviceNotFound, match=r"^camera\.device_id: no OAK device found$"):
        create("camera", {"type": "oak", "device_id": "14442C10D13EABCE00"}).open()
    # the driver searches (about 0.5 s) instead of letting dai.Device() wait ~10 s
    assert time.monotonic() - t0 < 5.0


def test_missing_depthai_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)
    with pytest.raises(ImportError, match=r"harvestd\[oak\]"):
        create("camera", {"type": "oak"}).open()


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"width": 650}, "camera.width"),  # not a multiple of 16
        ({"width": "640"}, "camera.width"),
        ({"height": 0}, "camera.height"),
        ({"fps": 0}, "camera.fps"),
        ({"preset": "FASTEST"}, "camera.preset"),
        ({"device_id": ""}, "camera.device_id"),
        ({"subpixel": 1}, "camera.subpixel"),
        ({"queue_size": 0}, "camera.queue_size"),
    ],
)
def test_bad_config_names_the_field(config, field):
    with pytest.raises(ConfigError) as e:
        create("camera", {"type": "oak", **config})
    assert str(e.value).startswith(field + ":")


def test_frames_are_the_simulators_frames(fake, cameras, truth):
    vo = plug(fake)
    cam = oak(cameras, device_id="14442C10D13EABCE00")
    cam.open()
    frames = [cam.read(READ_S) for _ in range(5)]
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)) and seqs[0] == 0  # in order, none twice
    for f in frames:
        assert_is_sim_frame(f, truth)
        assert f.depth_scale == 1e-3 and f.frame_id == "oak_rgb_camera_optical_frame"
    k, want = frames[0].intrinsics, truth.intrinsics
    assert (k.width, k.height, k.model) == (W, H, "none")
    # from the EEPROM at 960x600 through depthai's own scaling (float32)
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [want.fx, want.fy, want.cx, want.cy], atol=1e-3)
    # what the driver asked the device for
    s = vo.stream
    assert s["size"] == (W, H) and s["fps"] == FPS and s["undistort"] is True
    assert s["type"] == dai.ImgFrame.Type.BGR888i
    assert s["preset"] == dai.node.StereoDepth.PresetMode.DEFAULT
    assert s["lr_check"] and s["subpixel"] and s["extended_disparity"]
    assert s["align"] == "inputAlignTo"  # depth aligned to the colour output itself
    assert cam.info()["serial"] == "14442C10D13EABCE00" and cam.info()["platform"] == "RVC2"
    assert cam.info()["intrinsics_source"] == "frame"


def test_device_is_chosen_by_id_or_usb_name_and_a_wrong_id_names_those_found(fake, cameras):
    plug(fake, "A1", name="1.1")
    plug(fake, "B2", sim={**SIM, "seed": 1}, name="1.2")
    other = SimCamera(name="truth1", **{**SIM, "seed": 1}, width=W, height=H, fps=float(FPS), realtime=False)
    cam = oak(cameras, device_id="B2")
    cam.open()
    assert_is_sim_frame(cam.read(READ_S), other)
    cam.close()
    by_port = oak(cameras, device_id="1.2")
    by_port.open()
    assert by_port.info()["serial"] == "B2"
    by_port.close()
    with pytest.raises(DeviceNotFound, match=r"^camera\.device_id: no OAK with id C3 \(found: A1, B2\)$"):
        oak(cameras, device_id="C3").open()


def test_colour_and_depth_pair_by_sequence_number_never_mismatched(fake, cameras, truth):
    plug(fake, drop_depth_at=[2], drop_color_at=[4])
    cam = oak(cameras)
    cam.open()
    frames = [cam.read(READ_S) for _ in range(4)]
    assert [f.seq for f in frames] == [0, 1, 3, 5]
    for f in frames:
        assert_is_sim_frame(f, truth)
    assert cam.unpaired == 2  # colour 2 and depth 4 had no partner


def test_a_stalled_host_loses_no_frame_from_the_default_fake(fake, cameras, truth):
    # queues of 2 and a stall of 12 frame periods: a device sending on its own clock would
    # drop frames 3.. here (see the next test); the default fake waits for room instead
    vo = plug(fake)
    cam = oak(cameras, queue_size=2)
    cam.open()
    assert cam.read(READ_S).seq == 0
    time.sleep(12 / FPS)
    frames = [cam.read(READ_S) for _ in range(6)]
    assert [f.seq for f in frames] == [1, 2, 3, 4, 5, 6]
    for f in frames:
        assert_is_sim_frame(f, truth)
    # handed out + at most 2 * queue_size pending in the driver + queue_size queued: held back
    assert cam.unpaired == 0 and vo.delivered <= 7 + 2 * 2 + 2


def test_a_real_time_device_and_a_slow_reader_get_newer_frames_never_stale_or_twice(fake, cameras, truth):
    # a real OAK: it sends on its clock, and a full non-blocking queue drops its oldest.
    # No exact seq list (what is dropped depends on timing); what must hold whatever the load:
    vo = plug(fake, drop_when_full=True)
    cam = oak(cameras, queue_size=2)
    cam.open()
    first = cam.read(READ_S)
    # the reader stalls until the device has sent 20 frames more than it read
    deadline = time.monotonic() + 20.0
    while vo.delivered < first.seq + 21 and time.monotonic() < deadline:
        time.sleep(0.01)
    sent = vo.delivered
    assert sent >= first.seq + 21, f"the fake device sent only {sent} frames in 20 s"
    after = [cam.read(READ_S) for _ in range(3)]
    frames = [first, *after]
    seqs = [f.seq for f in frames]
    assert seqs == sorted(set(seqs)), seqs  # in order, none twice
    for f in frames:
        assert_is_sim_frame(f, truth)  # colour and depth of the same frame, never mixed
    # each queue kept only its newest 2 (seq >= sent - 2), and at most 2 older pairs the
    # driver had taken before the stall are handed out first: the third read is new
    assert after[-1].seq >= sent - 2 > seqs[0] + 3, (seqs, sent)


def test_truncated_depth_is_rejected_and_the_stream_goes_on(fake, cameras, truth):
    plug(fake, corrupt_at=[1])
    cam = oak(cameras)
    cam.open()
    assert cam.read(READ_S).seq == 0
    with pytest.raises(FrameRejected, match="frame 1 rejected: .*enough data"):
        cam.read(READ_S)
    after = cam.read(READ_S)
    assert after.seq == 2 and cam.is_open
    assert_is_sim_frame(after, truth)


def test_no_pair_within_the_timeout_is_a_frame_timeout(fake, cameras):
    plug(fake, drop_depth_at=range(10_000))
    cam = oak(cameras)
    cam.open()
    t0 = time.monotonic()
    with pytest.raises(FrameTimeout, match="no colour and depth pair within 0.3 s"):
        cam.read(0.3)
    # the upper bound only catches a read that ignores its timeout (loaded CI: generous)
    assert 0.3 <= time.monotonic() - t0 < 3.5


def test_device_lost_mid_stream_is_a_disconnect_and_it_comes_back_rebooted(fake, cameras, truth):
    plug(fake, "D4", lose_after=3)
    cam = oak(cameras)
    cam.open()
    assert [cam.read(READ_S).seq for _ in range(3)] == [0, 1, 2]
    with pytest.raises(DeviceDisconnected, match="OAK D4"):
        cam.read(READ_S)
    cam.close()
    with pytest.raises(DeviceNotFound, match=r"^camera\.device_id: no OAK device found$"):
        cam.open()
    fake.replug("D4")
    cam.open()
    again = cam.read(READ_S)
    assert again.seq == 0  # a reconnected OAK boots again: its counter starts over
    assert_is_sim_frame(again, truth)


def test_intrinsics_are_the_delivered_frames_not_the_calibrations(fake, cameras, truth):
    # the Camera node's crop sits 6 px right, 4 px up of the centred one the calibration assumes
    vo = plug(fake, crop_offset=(6.0, -4.0))
    cam = oak(cameras)
    cam.open()
    frame = cam.read(READ_S)
    assert_is_sim_frame(frame, truth)
    k, want = frame.intrinsics, truth.intrinsics
    np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [want.fx, want.fy, want.cx, want.cy], atol=1e-3)
    info = cam.info()
    assert info["intrinsics_source"] == "frame"
    calib = info["intrinsics_calibration"]
    np.testing.assert_allclose([calib["cx"], calib["cy"]], [want.cx + 6.0, want.cy - 4.0], atol=1e-3)
    assert vo.stream["align"] == "inputAlignTo"
    assert cam.read(READ_S).intrinsics == k  # taken once, from the first frame


def test_without_a_frame_transformation_the_calibration_is_used_and_info_says_so(fake, cameras, truth):
    plug(fake, crop_offset=(6.0, -4.0), transformations=False)
    cam = oak(cameras)
    cam.open()
    frames = [cam.read(READ_S) for _ in range(2)]  # depthai cannot tell alignment: not rejected
    for f in frames:
        assert_is_sim_frame(f, truth)
    k, want = frames[0].intrinsics, truth.intrinsics
    np.testing.assert_allclose([k.cx, k.cy], [want.cx + 6.0, want.cy - 4.0], atol=1e-3)
    assert cam.info()["intrinsics_source"] == "calibration"


def test_depth_not_aligned_to_its_colour_frame_is_rejected(fake, cameras, truth):
    plug(fake, misalign_depth_at=[1])
    cam = oak(cameras)
    cam.open()
    assert cam.read(READ_S).seq == 0
    with pytest.raises(FrameRejected, match="frame 1 rejected: depth not aligned to the colour frame"):
        cam.read(READ_S)
    after = cam.read(READ_S)
    assert after.seq == 2 and cam.is_open
    assert_is_sim_frame(after, truth)


def test_offset_sequence_counters_show_in_the_frame_timeout(fake, cameras):
    # depth counts from 1000: nothing ever pairs; the message must say why
    plug(fake, depth_seq_offset=1000)
    cam = oak(cameras, queue_size=2)  # keeps 4 per stream pending: the rest count as unpaired
    cam.open()
    with pytest.raises(FrameTimeout) as e:
        cam.read(0.5)
    m = re.search(r"\((\d+) unpaired so far; last colour seq (\d+), last depth seq (\d+)\)$", str(e.value))
    assert m, str(e.value)
    unpaired, colour, depth = (int(v) for v in m.groups())
    assert unpaired == cam.unpaired > 0
    assert 999 <= depth - colour <= 1001  # the offset, give or take the frame in flight
