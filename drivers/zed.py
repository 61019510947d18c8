"""``ZedCamera``: the Stereolabs ZED 2 / ZED 2i driver (config ``camera: {type: zed}``), live or SVO.

It opens a camera by serial number (or the first one found) or plays an ``.svo`` /
``.svo2`` recording through the ZED SDK's Python API, ``pyzed.sl``, which is imported
lazily in :meth:`ZedCamera.open` with ``importlib.import_module("pyzed.sl")`` -- so
importing this module needs no SDK, and a test can put a stand-in for the SDK in
``sys.modules["pyzed.sl"]`` (``sim_drivers.fake_pyzed``). The SDK is opened with
``coordinate_units = METER`` and ``coordinate_system = IMAGE`` (x right, y down, z
forward: the optical frame of :mod:`drivers.types`). Each read is one ``grab()``: the
rectified left image (``VIEW.LEFT``, BGRA, returned as RGB) and the depth measure
(``MEASURE.DEPTH``, float32 metres aligned to the left image) of the same grab. Depth
becomes ``uint16`` in units of ``depth_scale`` metres (default 1e-4 m, so 0.1 mm steps
up to 6.5535 m); NaN (no match), -inf (too close), +inf (too far), values <= 0 and
values beyond the ``uint16`` range read 0 ("no measurement"). Intrinsics are the left
eye's rectified ones (no distortion). ``stamp_ns`` is the SDK's image timestamp
(``TIME_REFERENCE.IMAGE``, ns since the epoch, taken at exposure); ``seq`` is the SVO
frame index in playback, and live the count of frames since open including those the
SDK dropped (``get_frame_dropped_count``), so a gap means a dropped frame; it goes on
counting across a reconnect.
"""

from __future__ import annotations

import importlib
import math
import os
import time
from typing import Any

import numpy as np

from drivers.errors import (
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DriverError,
    FrameRejected,
)
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame

#: image size and frame rates of each ZED 2 / 2i resolution
RESOLUTIONS: dict[str, tuple[int, int, tuple[int, ...]]] = {
    "HD2K": (2208, 1242, (15,)),
    "HD1080": (1920, 1080, (15, 30)),
    "HD720": (1280, 720, (15, 30, 60)),
    "VGA": (672, 376, (15, 30, 60, 100)),
}
#: depth modes of SDK 4/5 (``ULTRA``/``QUALITY`` are deprecated in SDK 5 but still there)
DEPTH_MODES = ("PERFORMANCE", "QUALITY", "ULTRA", "NEURAL_LIGHT", "NEURAL", "NEURAL_PLUS")
SVO_SUFFIXES = (".svo", ".svo2")

_INSTALL_HINT = (
    "drivers.zed needs the ZED SDK's Python API (pyzed), which is not on PyPI: install the "
    "ZED SDK from Stereolabs (it needs an NVIDIA GPU and CUDA), then run its get_python_api.py "
    "with this environment's python"
)


def _import_sl():
    """The SDK module ``pyzed.sl`` (or whatever a test put in ``sys.modules`` under that name)."""
    try:
        return importlib.import_module("pyzed.sl")
    except ImportError as e:
        raise ImportError(_INSTALL_HINT) from e


def depth_to_units(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """ZED depth ``(H, W)`` float32 metres (NaN, ±inf for no measurement) as ``(H, W)``
    uint16 in units of ``depth_scale`` metres; 0 wherever the value is not finite, not
    positive, or beyond ``65535 * depth_scale`` (an unknown beats a clipped distance)."""
    units = np.rint(depth_m.astype(np.float64) / depth_scale)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(units) & (units > 0) & (units <= 65535)
    return np.where(ok, units, 0).astype(np.uint16)


def _check_positive(field: str, value: Any, hi: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(field, f"expected a number, got {value!r}")
    if not 0 < value <= hi:
        raise ConfigError(field, f"must be in (0, {hi}], got {value}")
    return float(value)


class ZedCamera(RGBDCamera):
    """A ZED 2 / 2i camera (or SVO recording) as an :class:`RGBDCamera`.

    Config (a bad value raises ``ConfigError("camera.<key>", ...)``):
        serial: serial number of the camera to open; None: the first one found.
        svo: path of an ``.svo``/``.svo2`` recording to play instead of a live camera
            (exclusive with ``serial``).
        svo_real_time: play the SVO at its recorded rate, skipping frames not read in
            time (True), or one frame per read as fast as read (False, the default).
        resolution: ``HD2K``, ``HD1080``, ``HD720`` (default) or ``VGA``.
        fps: frame rate, one the resolution has (HD2K 15; HD1080 15, 30; HD720 15, 30,
            60; VGA 15, 30, 60, 100); default 30 (15 for HD2K).
        depth_mode: one of :data:`DEPTH_MODES` (default ``NEURAL``).
        depth_scale: metres per depth unit of the returned frames (default 1e-4; the
            range is ``65535 * depth_scale``; 1e-3 reaches 65 m in 1 mm steps).
        min_depth_m, max_depth_m: the SDK's ``depth_minimum_distance`` and
            ``depth_maximum_distance``; None: the SDK's defaults (``max_depth_m`` never
            beyond the ``uint16`` range).
        frame_id: the optical frame of the left eye (default
            ``zed_left_camera_optical_frame``).
    """

    type_name = "zed"

    def __init__(
        self,
        name: str = "camera",
        serial: int | None = None,
        svo: str | None = None,
        svo_real_time: bool = False,
        resolution: str = "HD720",
        fps: int | None = None,
        depth_mode: str = "NEURAL",
        depth_scale: float = 1e-4,
        min_depth_m: float | None = None,
        max_depth_m: float | None = None,
        frame_id: str = "zed_left_camera_optical_frame",
    ) -> None:
        super().__init__(name=name)
        if serial is not None and (isinstance(serial, bool) or not isinstance(serial, int) or serial <= 0):
            raise ConfigError("camera.serial", f"expected a positive integer serial number, got {serial!r}")
        if svo is not None:
            if not isinstance(svo, (str, os.PathLike)) or not str(svo):
                raise ConfigError("camera.svo", f"expected a file path, got {svo!r}")
            svo = os.fspath(svo)
            if not svo.lower().endswith(SVO_SUFFIXES):
                raise ConfigError("camera.svo", f"expected a .svo or .svo2 file, got {svo!r}")
            if serial is not None:
                raise ConfigError("camera.svo", "give either serial (a live camera) or svo (a recording)")
        if not isinstance(svo_real_time, bool):
            raise ConfigError("camera.svo_real_time", f"expected true or false, got {svo_real_time!r}")
        if resolution not in RESOLUTIONS:
            raise ConfigError(
                "camera.resolution", f"unknown resolution {resolution!r} (one of {', '.join(RESOLUTIONS)})"
            )
        rates = RESOLUTIONS[resolution][2]
        if fps is None:
            fps = 30 if 30 in rates else rates[-1]
        if isinstance(fps, bool) or not isinstance(fps, int) or fps not in rates:
            raise ConfigError(
                "camera.fps", f"{resolution} runs at {', '.join(map(str, rates))} fps, got {fps!r}"
            )
        if depth_mode not in DEPTH_MODES:
            raise ConfigError(
                "camera.depth_mode", f"unknown depth mode {depth_mode!r} (one of {', '.join(DEPTH_MODES)})"
            )
        self.depth_scale = _check_positive("camera.depth_scale", depth_scale, 0.01)
        range_m = 65535 * self.depth_scale
        self.min_depth_m = (
            None if min_depth_m is None else _check_positive("camera.min_depth_m", min_depth_m, 40.0)
        )
        self.max_depth_m = (
            None if max_depth_m is None else _check_positive("camera.max_depth_m", max_depth_m, range_m)
        )
        if (
            self.min_depth_m is not None
            and self.max_depth_m is not None
            and self.min_depth_m >= self.max_depth_m
        ):
            raise ConfigError("camera.max_depth_m", f"must be above min_depth_m ({self.min_depth_m})")
        if not isinstance(frame_id, str) or not frame_id:
            raise ConfigError("camera.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.serial = serial
        self.svo = svo
        self.svo_real_time = svo_real_time
        self.resolution = resolution
        self.fps = fps
        self.depth_mode = depth_mode
        self.frame_id = frame_id
        self._sl: Any = None
        self._cam: Any = None
        self._runtime: Any = None
        self._image: Any = None
        self._depth: Any = None
        self._intrinsics: Intrinsics | None = None
        self._device: dict[str, Any] = {}
        self._grabs = 0  # live: good grabs since open
        self._seq_base = 0  # live: seq of the first frame of this session
        self._last_seq = -1
        self._last_svo_index = -1  # SVO: the last frame index handed out (kept across reopen)
        self._last_stamp_ns = -1

    @property
    def made_on_read(self) -> bool:
        """An SVO played frame by frame is decoded as it is read: reading it ahead of
        its consumer would only skip frames. A live camera streams: False."""
        return self.svo is not None and not self.svo_real_time

    # ------------------------------------------------------------------ open / close

    def _do_open(self) -> None:
        sl = _import_sl()
        if self.svo is not None and not os.path.isfile(self.svo):
            raise DeviceNotFound(f"camera.svo: no such file {self.svo!r}")
        init = sl.InitParameters()
        init.camera_resolution = getattr(sl.RESOLUTION, self.resolution)
        init.camera_fps = self.fps
        mode = getattr(sl.DEPTH_MODE, self.depth_mode, None)
        if mode is None:
            raise ConfigError("camera.depth_mode", f"this ZED SDK has no depth mode {self.depth_mode}")
        init.depth_mode = mode
        init.coordinate_units = sl.UNIT.METER
        init.coordinate_system = sl.COORDINATE_SYSTEM.IMAGE
        if self.min_depth_m is not None:
            init.depth_minimum_distance = float(self.min_depth_m)
        # never let the SDK measure further than a uint16 frame can hold
        init.depth_maximum_distance = float(
            self.max_depth_m if self.max_depth_m is not None else 65535 * self.depth_scale
        )
        if self.svo is not None:
            init.set_from_svo_file(self.svo)
            init.svo_real_time_mode = self.svo_real_time
        elif self.serial is not None:
            init.set_from_serial_number(self.serial)
        cam = sl.Camera()
        err = cam.open(init)
        # the SDK orders its codes: warnings below SUCCESS (e.g. CONFIGURATION_FALLBACK,
        # POTENTIAL_CALIBRATION_ISSUE) come with an open camera, only codes above it failed
        if err > sl.ERROR_CODE.SUCCESS:
            cam.close()
            raise self._open_error(sl, err)
        try:
            self._setup(sl, cam)
        except BaseException:
            cam.close()
            raise
        if err != sl.ERROR_CODE.SUCCESS:
            self._device["open_warning"] = str(err)
        self._sl, self._cam = sl, cam

    def _open_error(self, sl, err) -> DriverError:
        if self.svo is not None:
            if err in (sl.ERROR_CODE.INVALID_SVO_FILE, sl.ERROR_CODE.SVO_UNSUPPORTED_COMPRESSION):
                return DeviceNotFound(
                    f"camera.svo: cannot play {self.svo!r}: {err} (not a readable SVO file)"
                )
            return DriverError(f"camera.svo: cannot play {self.svo!r}: {err}")
        if err in (sl.ERROR_CODE.CAMERA_NOT_DETECTED, sl.ERROR_CODE.CAMERA_DETECTION_ISSUE):
            found = [str(d.serial_number) for d in sl.Camera.get_device_list()]
            listed = ", ".join(found) if found else "none"
            if self.serial is not None:
                return DeviceNotFound(f"camera.serial: no ZED with serial {self.serial} (found: {listed})")
            return DeviceNotFound(f"camera.serial: no ZED camera found ({err}; found: {listed})")
        what = f"serial {self.serial}" if self.serial is not None else "the first ZED"
        return DriverError(f"{self.name}: cannot open {what}: {err}")

    def _setup(self, sl, cam) -> None:
        info = cam.get_camera_information()
        config = info.camera_configuration
        left = config.calibration_parameters.left_cam
        width, height = int(config.resolution.width), int(config.resolution.height)
        disto = [float(c) for c in np.asarray(left.disto, dtype=np.float64).ravel()]
        # the SDK rectifies the images it hands out, so the left eye has no distortion;
        # an uncommon calibration that still carries some is passed on as Brown-Conrady
        if any(disto):
            model, coeffs = "brown_conrady", tuple(disto[:5])
        else:
            model, coeffs = "none", ()
        self._intrinsics = Intrinsics(
            width, height, float(left.fx), float(left.fy), float(left.cx), float(left.cy), model, coeffs
        )
        self._device = {
            "model": str(info.camera_model),
            "serial": str(info.serial_number),
            "firmware": str(config.firmware_version),
            "sdk": str(sl.Camera.get_sdk_version()),
            "input": "svo" if self.svo is not None else "live",
        }
        self._runtime = sl.RuntimeParameters()
        self._image = sl.Mat()
        self._depth = sl.Mat()
        self._grabs = 0
        if self.svo is not None:
            self._device["svo_frames"] = int(cam.get_svo_number_of_frames())
            # a reopen resumes after the last frame handed out, never from the start again
            if self._last_svo_index >= 0:
                cam.set_svo_position(self._last_svo_index + 1)
        else:
            # the SDK's counters start again with each open; ours go on, so that a
            # reconnect never hands out a seq again; the host-synced image clock may
            # have been stepped meanwhile, so only this session's stamps are compared
            self._seq_base = self._last_seq + 1
            self._last_stamp_ns = -1

    def _do_close(self) -> None:
        cam, self._cam = self._cam, None
        self._image = self._depth = None
        if cam is not None:
            cam.close()

    def _info(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": "ZED",
            "resolution": self.resolution,
            "fps": self.fps,
            "depth_mode": self.depth_mode,
            "depth_scale": self.depth_scale,
            "frame_id": self.frame_id,
            **self._device,
        }
        if self.svo is not None:
            out["svo"] = self.svo
        if self._intrinsics is not None:
            out["intrinsics"] = self._intrinsics.to_dict()
        return out

    # ------------------------------------------------------------------ read

    def _read(self, timeout_s: float) -> RGBDFrame:
        # grab() blocks until the next frame and cannot be interrupted, so timeout_s is not
        # enforced here: the SDK bounds the wait itself, returning CAMERA_NOT_DETECTED once
        # it gives the camera up (as open() is bounded by InitParameters.open_timeout_sec).
        sl, cam = self._sl, self._cam
        err = cam.grab(self._runtime)
        if err == sl.ERROR_CODE.CORRUPTED_FRAME:
            self._note_taken()
            raise FrameRejected(f"{self.name}: frame {self._where()} rejected: {err} (corrupted image)")
        if err == sl.ERROR_CODE.END_OF_SVOFILE_REACHED:
            n = self._device.get("svo_frames", "?")
            raise DeviceDisconnected(f"camera.svo: end of SVO file {self.svo!r} ({n} frames played)")
        if err in (sl.ERROR_CODE.CAMERA_NOT_DETECTED, sl.ERROR_CODE.CAMERA_REBOOTING):
            raise DeviceDisconnected(f"{self.name}: ZED {self._device.get('serial', '?')} lost: {err}")
        if err > sl.ERROR_CODE.SUCCESS:
            raise DriverError(f"{self.name}: grab failed: {err}")
        # a warning below SUCCESS (e.g. POTENTIAL_CALIBRATION_ISSUE) still gives a frame
        host_ns = time.time_ns()
        if self.svo is not None:
            seq = int(cam.get_svo_position())
            self._last_svo_index = seq
        else:
            seq = self._seq_base + self._grabs + int(cam.get_frame_dropped_count())
            self._grabs += 1
        self._last_seq = seq
        stamp_ns = int(cam.get_timestamp(sl.TIME_REFERENCE.IMAGE).get_nanoseconds())
        err_image = cam.retrieve_image(self._image, sl.VIEW.LEFT)
        err_depth = cam.retrieve_measure(self._depth, sl.MEASURE.DEPTH)
        if err_image > sl.ERROR_CODE.SUCCESS or err_depth > sl.ERROR_CODE.SUCCESS:
            raise FrameRejected(f"{self.name}: frame {seq}: retrieve failed ({err_image}, {err_depth})")
        k = self._intrinsics
        assert k is not None
        bgra = self._image.get_data()
        depth_m = self._depth.get_data()
        if bgra.shape != (k.height, k.width, 4) or depth_m.shape != (k.height, k.width):
            raise FrameRejected(
                f"{self.name}: frame {seq}: image {bgra.shape} / depth {depth_m.shape} "
                f"is not {k.width}x{k.height}"
            )
        if stamp_ns <= self._last_stamp_ns:
            # the interface never hands out a frame twice, nor one older than the last
            raise FrameRejected(f"{self.name}: frame {seq}: timestamp {stamp_ns} not after the last one")
        self._last_stamp_ns = stamp_ns
        # get_data() is a view of the SDK's buffer, refilled by the next grab: copy out
        color = np.ascontiguousarray(bgra[..., 2::-1])
        depth = depth_to_units(depth_m, self.depth_scale)
        return RGBDFrame(
            color=color,
            depth=depth,
            depth_scale=self.depth_scale,
            intrinsics=k,
            stamp_ns=stamp_ns,
            host_stamp_ns=host_ns,
            seq=seq,
            frame_id=self.frame_id,
        )

    def _note_taken(self) -> None:
        """A rejected SVO frame is taken: a reopen resumes after it. (Live, the SDK counts
        a frame that never became a good grab among the dropped ones.)"""
        if self.svo is not None:
            self._last_svo_index = int(self._cam.get_svo_position())

    def _where(self) -> str:
        if self.svo is not None:
            return str(self._cam.get_svo_position())
        return f"after {self._grabs} grabs"
