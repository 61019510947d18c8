"""Write simulated frames to a RealSense recording that real librealsense plays back.

:func:`record` reads ``n_frames`` frames from :class:`~sim_drivers.camera.SimCamera`
and writes them with ``pyrealsense2``'s own ``rs.software_device`` (a depth sensor and
a colour sensor whose streams carry the simulated camera's intrinsics, the depth
sensor's ``depth_units`` option set to the sensor model's ``depth_scale``, identity
depth-to-colour extrinsics because the simulator's depth is already aligned to its
colour) and ``rs.recorder``. librealsense 2.59 writes rosbag2 only, so the path ends
with ``.db3``. Each frame keeps the simulator's device clock and counter: the frame
timestamp is ``stamp_ns / 1e6`` ms in the ``hardware_clock`` domain and the frame
number is ``seq``; colour is ``rgb8`` and depth ``z16`` in units of ``depth_scale``
metres, pixel for pixel what the simulator made. The recorder stamps every message
with the host time it arrived, and real-time playback is paced by those stamps, so
frames are handed to the recorder at the camera's frame rate (``pace=True``): real-time
playback then runs at the recorded ``fps``, like the camera. The recording is what
:class:`drivers.realsense.RealSenseCamera` (``playback: FILE``) reads in tests and
demos; poses (``T_world_camera``) and ground truth are not in it.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from drivers.errors import DeviceDisconnected, FrameRejected, FrameTimeout
from drivers.types import Intrinsics

#: the simulated camera a recording is made of, unless the caller says otherwise
DEFAULT_CAMERA: dict[str, Any] = {"profile": "tea", "seed": 0, "sensor": "d405", "fps": 30}

#: reads in a row that may fail (rejected frames, timeouts) before a recording gives up
_MAX_FAILED_READS = 1000


@dataclass(frozen=True)
class RecordSummary:
    """What :func:`record` wrote.

    Attributes:
        path: the ``.db3`` file.
        n_frames: frames written (fewer than asked when the camera ended early).
        seqs: the simulator's ``seq`` of each frame written (the recording's frame numbers).
        stamps_ns: the device timestamp of each frame written, ns.
        width, height, fps: the streams' mode (colour and depth alike).
        depth_scale: metres per depth unit (the depth sensor's ``depth_units``).
        intrinsics: of both streams (the simulator's colour intrinsics).
        serial: the serial number the recorded device reports.
        rejected: frames the simulator rejected (corrupt depth) and so not written.
        ended: why recording stopped before ``n_frames`` (the camera's error), or None.
        bytes: size of the file.
        seconds: wall time of the recording.
    """

    path: str
    n_frames: int
    seqs: tuple[int, ...]
    stamps_ns: tuple[int, ...]
    width: int
    height: int
    fps: int
    depth_scale: float
    intrinsics: Intrinsics
    serial: str
    rejected: int
    ended: str | None
    bytes: int
    seconds: float

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["intrinsics"] = self.intrinsics.to_dict()
        return d


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise ImportError(
            "sim_drivers.rs_recording needs pyrealsense2: pip install 'harvestd[realsense]' "
            f"(and the system's libusb-1.0: apt-get install libusb-1.0-0) ({e})"
        ) from e
    return rs


def _rs_intrinsics(rs, k: Intrinsics):
    """Our intrinsics as librealsense's (its fields are float32; ours survive the trip to
    the nearest float32, which the driver reads back as the shortest decimal)."""
    models = {
        "none": rs.distortion.none,
        "brown_conrady": rs.distortion.brown_conrady,
        "inverse_brown_conrady": rs.distortion.inverse_brown_conrady,
        "kannala_brandt4": rs.distortion.kannala_brandt4,
    }
    if k.model not in models:
        raise ValueError(f"intrinsics: distortion model {k.model!r} has no librealsense equivalent")
    if len(k.coeffs) > 5:
        raise ValueError(f"intrinsics: librealsense holds 5 distortion coefficients, got {len(k.coeffs)}")
    out = rs.intrinsics()
    out.width, out.height = k.width, k.height
    out.fx, out.fy, out.ppx, out.ppy = k.fx, k.fy, k.cx, k.cy
    out.model = models[k.model]
    out.coeffs = [float(c) for c in k.coeffs] + [0.0] * (5 - len(k.coeffs))
    return out


def _video_stream(rs, kind, uid: int, fmt, bpp: int, k: Intrinsics, fps: int):
    vs = rs.video_stream()
    vs.type, vs.index, vs.uid = kind, 0, uid
    vs.width, vs.height, vs.fps = k.width, k.height, fps
    vs.bpp, vs.fmt = bpp, fmt
    vs.intrinsics = _rs_intrinsics(rs, k)
    return vs


def _software_frame(rs, pixels: np.ndarray, bpp: int, stamp_ns: int, seq: int, profile, depth_units=None):
    f = rs.software_video_frame()
    f.pixels = np.ascontiguousarray(pixels)
    f.stride = pixels.shape[1] * bpp
    f.bpp = bpp
    f.timestamp = stamp_ns / 1e6  # librealsense frame timestamps are milliseconds
    f.domain = rs.timestamp_domain.hardware_clock
    f.frame_number = seq
    f.profile = profile
    if depth_units is not None:
        f.depth_units = depth_units
    return f


def record(
    path: str | os.PathLike,
    camera_config: dict[str, Any] | None = None,
    n_frames: int = 30,
    progress: bool | TextIO = False,
    overwrite: bool = False,
    pace: bool = True,
    cancel: Callable[[], bool] | None = None,
    color_frame_offset: int = 0,
) -> RecordSummary:
    """Record ``n_frames`` frames of a simulated camera to the rosbag2 file ``path``.

    Args:
        path: output file; must end with ``.db3`` (what librealsense 2.59 writes).
        camera_config: :class:`~sim_drivers.camera.SimCamera` config (no ``type``), over
            :data:`DEFAULT_CAMERA` (tea, seed 0, d405 at 848x480, 30 fps). ``realtime``
            and ``n_frames`` are the recording's business and are refused; ``fps`` must
            be a whole number (librealsense streams have integer rates).
        n_frames: frames to write, at least 1.
        progress: a progress bar on stderr (True), on a given stream, or none (False).
        overwrite: replace an existing file (else ``FileExistsError``).
        pace: hand frames to the recorder at ``fps`` so that real-time playback runs at
            the camera's rate (False: as fast as they render; real-time playback of such a
            file is faster than the camera, non-real-time playback is the same).
        cancel: asked before each frame; True stops the recording there (``ended``
            says so) and the file holds the frames written so far.
        color_frame_offset: added to the colour frames' numbers (depth keeps ``seq``), as
            from a D435/D455, whose colour sensor counts its frames apart from the depth
            sensor; 0 (a D405: one sensor, one counter) by default.

    Frames the simulator rejects (a ``corrupt`` fault) are left out and counted; the
    simulator's stream faults leave ``seq`` gaps, as a real recording would; a
    ``DeviceDisconnected`` (a ``disconnect`` fault) ends the recording early (``ended``).
    ``ConfigError`` (naming ``camera.<key>``) for a bad camera config, ``ValueError``
    for a bad argument.
    """
    from sim_drivers.camera import SimCamera

    out = Path(path)
    if out.suffix != ".db3":
        raise ValueError(f"path: {out} must end with .db3 (librealsense 2.59 writes rosbag2 only)")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
        raise ValueError(f"n_frames: must be an integer >= 1, got {n_frames!r}")
    if (
        isinstance(color_frame_offset, bool)
        or not isinstance(color_frame_offset, int)
        or color_frame_offset < 0
    ):
        raise ValueError(f"color_frame_offset: must be an integer >= 0, got {color_frame_offset!r}")
    if not out.parent.is_dir():
        raise ValueError(f"path: {out.parent} is not a directory")
    config = {**DEFAULT_CAMERA, **(camera_config or {})}
    for key in ("realtime", "n_frames", "type"):
        if key in config:
            raise ValueError(f"camera_config.{key}: set by the recording, not by the camera config")
    fps = config["fps"]
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or fps <= 0 or float(fps) != int(fps):
        raise ValueError(f"camera_config.fps: librealsense streams need a whole frame rate, got {fps!r}")
    fps = int(fps)
    camera = SimCamera(name="camera", realtime=False, **config)  # ConfigError names camera.<key>
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists (pass overwrite=True to replace it)")
        out.unlink()
    rs = _rs()

    k = camera.intrinsics
    depth_scale = float(camera.sensor.depth_scale)
    serial = camera.info()["serial"]
    dev = rs.software_device()
    depth_sensor = dev.add_sensor("Depth")
    color_sensor = dev.add_sensor("Color")
    depth_profile = depth_sensor.add_video_stream(
        _video_stream(rs, rs.stream.depth, 0, rs.format.z16, 2, k, fps)
    ).as_video_stream_profile()
    color_profile = color_sensor.add_video_stream(
        _video_stream(rs, rs.stream.color, 1, rs.format.rgb8, 3, k, fps)
    ).as_video_stream_profile()
    depth_sensor.add_read_only_option(rs.option.depth_units, depth_scale)
    identity = rs.extrinsics()
    identity.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    identity.translation = [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    dev.register_info(rs.camera_info.name, f"harvestd simulator ({camera.sensor.model})")
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.firmware_version, "0.0.0.0")
    dev.register_info(rs.camera_info.product_line, "D400")
    # the pipeline's syncer pairs depth and colour of the same frame number on playback
    dev.create_matcher(rs.matchers.dlr_c)

    bar = None
    if progress:
        from sim_drivers.export import ProgressBar

        stream = None if progress is True else progress
        bar = ProgressBar(n_frames, f"record {config['profile']}", stream)  # type: ignore[arg-type]
        bar.update(0)

    seqs: list[int] = []
    stamps: list[int] = []
    rejected = 0
    ended: str | None = None
    first_at: float | None = None  # monotonic time the first frame went to the recorder
    started = time.monotonic()
    recorder = rs.recorder(str(out), dev, True)  # True: compress the frames
    try:
        # frames reach the file only through the recorder's wrapped sensors
        rec_depth, rec_color = recorder.query_sensors()
        rec_depth.open(rec_depth.get_stream_profiles()[0])
        rec_color.open(rec_color.get_stream_profiles()[0])
        rec_depth.start(lambda f: None)
        rec_color.start(lambda f: None)
        try:
            camera.open()
            failed = 0
            while len(seqs) < n_frames:
                if cancel is not None and cancel():
                    ended = "cancelled"
                    break
                try:
                    frame = camera.read(1.0)
                except (FrameRejected, FrameTimeout) as e:
                    rejected += isinstance(e, FrameRejected)
                    failed += 1
                    if failed >= _MAX_FAILED_READS:
                        ended = f"{failed} reads in a row failed: {e}"
                        break
                    continue
                except DeviceDisconnected as e:
                    ended = str(e)
                    break
                failed = 0
                if pace:  # frame i goes to the recorder i / fps after the first
                    now = time.monotonic()
                    first_at = now if first_at is None else first_at
                    wait = first_at + len(seqs) / fps - now
                    if wait > 0:
                        time.sleep(wait)
                depth_sensor.on_video_frame(
                    _software_frame(rs, frame.depth, 2, frame.stamp_ns, frame.seq, depth_profile, depth_scale)
                )
                color_sensor.on_video_frame(
                    _software_frame(
                        rs, frame.color, 3, frame.stamp_ns, frame.seq + color_frame_offset, color_profile
                    )
                )
                seqs.append(frame.seq)
                stamps.append(frame.stamp_ns)
                if bar:
                    bar.update(len(seqs))
        finally:
            camera.close()
            rec_depth.stop()
            rec_color.stop()
            rec_depth.close()
            rec_color.close()
            del rec_depth, rec_color
    finally:
        # the file is complete only once the recorder is gone
        del recorder
        if bar:
            bar.close()
    return RecordSummary(
        path=str(out),
        n_frames=len(seqs),
        seqs=tuple(seqs),
        stamps_ns=tuple(stamps),
        width=k.width,
        height=k.height,
        fps=fps,
        depth_scale=depth_scale,
        intrinsics=k,
        serial=serial,
        rejected=rejected,
        ended=ended,
        bytes=out.stat().st_size if out.exists() else 0,
        seconds=time.monotonic() - started,
    )
