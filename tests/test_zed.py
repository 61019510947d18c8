"""The ZED 2/2i driver (``drivers.zed``) against ``sim_drivers.fake_pyzed``, a stand-in for
the ZED SDK's ``pyzed.sl`` that mirrors its API and streams the simulator's frames.

The ZED SDK cannot be installed here (it needs an NVIDIA GPU), so the fake is put in
``sys.modules["pyzed.sl"]``, where the driver's lazy ``importlib.import_module`` finds
it. Every frame is checked against an independent ``SimCamera`` with the same config:
colour exactly, depth to the driver's 0.1 mm units, intrinsics, stamps and seq.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, FrameRejected
from drivers.registry import create
from drivers.zed import ZedCamera, depth_to_units
from sim_drivers import fake_pyzed
from sim_drivers.camera import SimCamera

SIM = {"profile": "tea", "seed": 0, "sensor": "zed2i", "realtime": False}
FPS = 30
#: VGA is 672x376 on a ZED 2i
W, H = 672, 376


@pytest.fixture
def sl(monkeypatch):
    """The fake SDK as ``pyzed.sl``, with an empty bus; unplugs everything afterwards."""
    fake_pyzed.reset()
    monkeypatch.setitem(sys.modules, "pyzed.sl", fake_pyzed)
    yield fake_pyzed
    fake_pyzed.reset()


@pytest.fixture
def cameras():
    """Cameras a test made; each is closed at teardown."""
    made: list[ZedCamera] = []
    yield made
    for cam in made:
        cam.close()


@pytest.fixture(scope="module")
def truth() -> SimCamera:
    """An independent simulator with the config the virtual camera streams."""
    return SimCamera(name="truth", **SIM, width=W, height=H, fps=float(FPS))


def zed(cameras, **config) -> ZedCamera:
    cam = create("camera", {"type": "zed", "resolution": "VGA", "fps": FPS, **config})
    assert isinstance(cam, ZedCamera)
    cameras.append(cam)
    return cam


def assert_is_sim_frame(frame, truth: SimCamera, sim_seq: int) -> None:
    """``frame`` is the simulator's frame ``sim_seq``: colour exact, depth in 1e-4 m units."""
    want = truth.frame_at(sim_seq)
    np.testing.assert_array_equal(frame.color, want.color)
    # the sim's depth is whole millimetres; 1 mm is 10 units of 1e-4 m
    np.testing.assert_array_equal(frame.depth.astype(np.int64), want.depth.astype(np.int64) * 10)
    assert frame.stamp_ns == fake_pyzed.EPOCH_BASE_NS + want.stamp_ns


def test_importing_the_driver_needs_no_sdk_and_open_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyzed.sl", None)  # "import pyzed.sl" fails, as here
    cam = create("camera", {"type": "zed"})
    with pytest.raises(ImportError, match="ZED SDK"):
        cam.open()
    assert not cam.is_open


@pytest.mark.parametrize(
    ("config", "field"),
    [
        ({"resolution": "HD4K"}, "camera.resolution"),
        ({"resolution": "HD2K", "fps": 30}, "camera.fps"),
        ({"fps": 45}, "camera.fps"),
        ({"svo": "recording.mp4"}, "camera.svo"),
        ({"svo": "a.svo2", "serial": 12}, "camera.svo"),
        ({"serial": "12"}, "camera.serial"),
        ({"depth_mode": "MAGIC"}, "camera.depth_mode"),
        ({"depth_scale": 0}, "camera.depth_scale"),
        ({"max_depth_m": 7.0}, "camera.max_depth_m"),  # beyond 65535 * 1e-4 m
        ({"min_depth_m": 2.0, "max_depth_m": 1.0}, "camera.max_depth_m"),
        ({"svo_real_time": "yes"}, "camera.svo_real_time"),
    ],
)
def test_bad_config_names_the_field(config, field):
    with pytest.raises(ConfigError) as e:
        create("camera", {"type": "zed", **config})
    assert str(e.value).startswith(field + ":")


def test_depth_conversion_from_metres_to_units():
    depth_m = np.array(
        [[0.5, np.nan, np.inf, -np.inf, -0.1], [0.0, 6.5535, 6.6, 0.00004, 0.12345]], dtype=np.float32
    )
    units = depth_to_units(depth_m, 1e-4)
    assert units.dtype == np.uint16
    # by hand: 0.5 m = 5000 units; no measurement, negatives, zero, beyond 65535 and
    # values that round to 0 all read 0; 0.12345 m (float32) rounds to 1235 units (0.1 mm)
    np.testing.assert_array_equal(units, [[5000, 0, 0, 0, 0], [0, 65535, 0, 0, 1235]])


def test_live_frames_are_the_simulators_frames(sl, cameras, truth):
    sl.plug(30123456, SIM)
    cam = zed(cameras, serial=30123456)
    cam.open()
    frames = [cam.read(1.0) for _ in range(4)]
    assert [f.seq for f in frames] == [0, 1, 2, 3]
    for f in frames:
        assert_is_sim_frame(f, truth, f.seq)
        assert f.color.shape == (H, W, 3) and f.depth_scale == 1e-4
        assert f.frame_id == "zed_left_camera_optical_frame"
    # a frame keeps its pixels after later grabs (the driver copies out of the SDK's Mat)
    assert_is_sim_frame(frames[0], truth, 0)
    k = frames[0].intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (W, H, 264.91, 264.84, 335.47, 188.59)
    assert k.model == "none" and k.coeffs == ()
    info = cam.info()
    assert (info["type"], info["serial"], info["model"], info["input"]) == (
        "zed",
        "30123456",
        "ZED 2i",
        "live",
    )


def test_max_depth_reaches_the_sdk_and_beyond_it_reads_no_measurement(sl, cameras, truth):
    sl.plug(7, SIM)
    cam = zed(cameras, max_depth_m=0.4)
    cam.open()
    frame = cam.read(1.0)
    want = truth.frame_at(0).depth.astype(np.int64)
    near = (want > 0) & (want <= 400)
    assert near.any() and (want > 400).any()  # the scene has depths on both sides of 0.4 m
    np.testing.assert_array_equal(frame.depth[near], want[near] * 10)
    assert not frame.depth[~near].any()


def test_no_camera_or_a_wrong_serial_is_device_not_found_naming_what_is_there(sl, cameras):
    with pytest.raises(DeviceNotFound, match=r"^camera\.serial: no ZED camera found .*found: none"):
        zed(cameras).open()
    sl.plug(456, SIM)
    with pytest.raises(DeviceNotFound, match=r"^camera\.serial: no ZED with serial 123 \(found: 456\)$"):
        zed(cameras, serial=123).open()


def test_camera_lost_mid_stream_is_a_disconnect_and_a_reconnect_goes_on(sl, cameras, truth):
    sl.plug(99, SIM, lose_after=3)
    cam = zed(cameras, serial=99)
    cam.open()
    first = [cam.read(1.0) for _ in range(3)]
    with pytest.raises(DeviceDisconnected, match="ZED 99 lost: CAMERA_NOT_DETECTED"):
        cam.read(1.0)
    cam.close()
    with pytest.raises(DeviceNotFound, match=r"camera\.serial: no ZED with serial 99 \(found: none\)"):
        cam.open()
    sl.replug(99)
    cam.open()
    again = cam.read(1.0)
    # the camera's clock went on while it was away; the driver's seq goes on too
    assert again.stamp_ns > first[-1].stamp_ns and again.seq == 3
    assert_is_sim_frame(again, truth, 3)


def test_corrupted_frame_is_rejected_and_the_stream_goes_on(sl, cameras, truth):
    sl.plug(5, SIM, corrupt_at=[2])
    cam = zed(cameras)
    cam.open()
    assert [cam.read(1.0).seq for _ in range(2)] == [0, 1]
    with pytest.raises(FrameRejected, match="CORRUPTED_FRAME"):
        cam.read(1.0)
    assert cam.is_open
    after = cam.read(1.0)
    assert after.seq == 3  # the SDK counts the corrupted frame among the dropped ones
    assert_is_sim_frame(after, truth, 3)


def test_svo_plays_once_and_a_reopen_resumes_after_the_last_frame_taken(sl, cameras, truth, tmp_path):
    path = tmp_path / "rows.svo2"
    sl.write_svo(path, SIM, n_frames=5, resolution="VGA", fps=FPS, corrupt_at=[2])
    cam = zed(cameras, svo=str(path))
    assert cam.made_on_read  # decoded as read: the service reads it on demand
    cam.open()
    assert cam.info()["svo_frames"] == 5 and cam.info()["input"] == "svo"
    got = [cam.read(1.0) for _ in range(2)]
    with pytest.raises(FrameRejected, match="frame 2 rejected"):
        cam.read(1.0)
    cam.close()  # as the service does after an error: the reopen must not replay 0..2
    cam.open()
    got += [cam.read(1.0) for _ in range(2)]
    assert [f.seq for f in got] == [0, 1, 3, 4]
    for f in got:
        assert_is_sim_frame(f, truth, f.seq)
    with pytest.raises(DeviceDisconnected, match=r"camera\.svo: end of SVO file .*5 frames"):
        cam.read(1.0)
    cam.close()
    cam.open()  # the service's reconnect: the recording stays at its end
    with pytest.raises(DeviceDisconnected, match="end of SVO file"):
        cam.read(1.0)


def test_missing_or_unreadable_svo_is_device_not_found(sl, cameras, tmp_path):
    with pytest.raises(DeviceNotFound, match=r"^camera\.svo: no such file"):
        zed(cameras, svo=str(tmp_path / "none.svo")).open()
    bad = tmp_path / "bad.svo"
    bad.write_bytes(b"\x00not an svo")
    with pytest.raises(DeviceNotFound, match=r"^camera\.svo: cannot play .*INVALID_SVO_FILE"):
        zed(cameras, svo=str(bad)).open()


def test_a_warning_from_open_still_opens_the_camera(sl, cameras, truth):
    # the SDK's codes are ordered: below SUCCESS a warning (the camera is open), above it an error
    sl.plug(31, SIM, open_code="CONFIGURATION_FALLBACK")
    cam = zed(cameras, serial=31)
    cam.open()
    assert cam.is_open and cam.info()["open_warning"] == "CONFIGURATION_FALLBACK"
    frame = cam.read(1.0)
    assert frame.seq == 0
    assert_is_sim_frame(frame, truth, 0)
