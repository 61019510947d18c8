"""``OakCamera``: the Luxonis OAK-D driver on depthai v3 (config ``camera: {type: oak}``).

It builds the on-device pipeline of an RVC2 OAK (OAK-D, OAK-D Pro, OAK-D Lite, OAK-D
S2): the colour camera (``CAM_A``) with one undistorted output of ``width`` x
``height`` (``BGR888i``, returned as RGB), the two mono cameras (``CAM_B``, ``CAM_C``,
640x400) into a ``StereoDepth`` node whose depth is aligned to that colour output (it is
linked to ``StereoDepth.inputAlignTo``, so depth follows the output's own crop, scale and
undistortion) at the colour size, and one non-blocking output queue for each of colour
and depth. ``depthai`` is imported lazily in :meth:`OakCamera.open` with
``importlib.import_module("depthai")`` (a test can put a stand-in in
``sys.modules["depthai"]``: ``sim_drivers.fake_depthai``). A device is chosen by
``device_id`` (its mxid, or a USB port / IP name, as ``dai.DeviceInfo`` takes) among
``dai.Device.getAllAvailableDevices()``, or the first one found. Depth is ``uint16``
millimetres (``depth_scale`` 1e-3, StereoDepth's default unit), 0 = no measurement.
Intrinsics are those of the frames as delivered: the first colour frame's
``getTransformation().getIntrinsicMatrix()`` (the sensor mode, crop, scale and
undistortion the Camera node actually applied); only if the frame carries no valid
transformation, the device calibration's ``CAM_A`` matrix at the output size
(``readCalibration().getCameraIntrinsics``); ``info()["intrinsics_source"]`` says which.
No distortion: the colour output is undistorted on the device. A depth frame whose
transformation is not aligned to its colour frame's (``ImgTransformation.isAlignedTo``)
is rejected. ``stamp_ns`` is
the colour frame's ``getTimestampDevice()`` (the device's monotonic clock; the Python
API gives microseconds), ``seq`` its ``getSequenceNum()``; a read pairs colour and
depth frames with the same sequence number, never a mismatched pair and never one
twice, and drops a frame whose partner never came.
"""

from __future__ import annotations

import importlib
import time
from datetime import timedelta
from typing import Any

import numpy as np

from drivers.errors import (
    ConfigError,
    DeviceDisconnected,
    DeviceNotFound,
    DriverError,
    FrameRejected,
    FrameTimeout,
)
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame

#: StereoDepth presets of depthai v3
PRESETS = (
    "FAST_ACCURACY",
    "FAST_DENSITY",
    "DEFAULT",
    "FACE",
    "HIGH_DETAIL",
    "ROBOTICS",
    "DENSITY",
    "ACCURACY",
)
#: the mono cameras' output into StereoDepth (OV9282 binned)
MONO_SIZE = (640, 400)
#: StereoDepth's depth unit, metres
DEPTH_SCALE = 1e-3
#: the longest a blocking wait on one queue lasts before the other is looked at again, s
_POLL_S = 0.02

_INSTALL_HINT = "drivers.oak needs depthai v3: pip install 'harvestd[oak]'"


def _import_dai():
    """The ``depthai`` module (or whatever a test put in ``sys.modules`` under that name)."""
    try:
        return importlib.import_module("depthai")
    except ImportError as e:
        raise ImportError(_INSTALL_HINT) from e


def timedelta_ns(td: timedelta) -> int:
    """A ``timedelta`` as integer nanoseconds, exactly (no float on the way)."""
    return ((td.days * 86_400 + td.seconds) * 1_000_000 + td.microseconds) * 1_000


def _check_int(field: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ConfigError(field, f"expected an integer in {lo}..{hi}, got {value!r}")
    return value


def _check_bool(field: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(field, f"expected true or false, got {value!r}")
    return value


class OakCamera(RGBDCamera):
    """A Luxonis OAK-D (RVC2) as an :class:`RGBDCamera`.

    Config (a bad value raises ``ConfigError("camera.<key>", ...)``):
        device_id: mxid (e.g. ``"14442C10D13EABCE00"``), USB port name or IP of the
            device; None: the first one found.
        width, height: colour (and aligned depth) size; width a multiple of 16 (the
            alignment's constraint); default 1280x720.
        fps: frame rate of all three cameras, 1..60 (default 30).
        preset: StereoDepth preset, one of :data:`PRESETS` (default ``DEFAULT``).
        lr_check, subpixel, extended_disparity: StereoDepth switches (default true:
            left-right check against occlusion errors, sub-pixel disparity, and the
            extended range that measures down to ~0.2 m, which close-range picking needs).
        queue_size: messages each output queue keeps (default 4; the oldest is dropped).
        frame_id: the colour optical frame (default ``oak_rgb_camera_optical_frame``).
    """

    type_name = "oak"

    def __init__(
        self,
        name: str = "camera",
        device_id: str | None = None,
        width: int = 1280,
        height: int = 720,
        fps: int = 30,
        preset: str = "DEFAULT",
        lr_check: bool = True,
        subpixel: bool = True,
        extended_disparity: bool = True,
        queue_size: int = 4,
        frame_id: str = "oak_rgb_camera_optical_frame",
    ) -> None:
        super().__init__(name=name)
        if device_id is not None and (not isinstance(device_id, str) or not device_id.strip()):
            raise ConfigError("camera.device_id", f"expected a device id string (mxid), got {device_id!r}")
        self.width = _check_int("camera.width", width, 16, 4032)
        if self.width % 16:
            raise ConfigError("camera.width", f"must be a multiple of 16 for depth alignment, got {width}")
        self.height = _check_int("camera.height", height, 8, 3040)
        self.fps = _check_int("camera.fps", fps, 1, 60)
        if preset not in PRESETS:
            raise ConfigError("camera.preset", f"unknown preset {preset!r} (one of {', '.join(PRESETS)})")
        self.preset = preset
        self.lr_check = _check_bool("camera.lr_check", lr_check)
        self.subpixel = _check_bool("camera.subpixel", subpixel)
        self.extended_disparity = _check_bool("camera.extended_disparity", extended_disparity)
        self.queue_size = _check_int("camera.queue_size", queue_size, 1, 64)
        if not isinstance(frame_id, str) or not frame_id:
            raise ConfigError("camera.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.frame_id = frame_id
        self.device_id = device_id.strip() if device_id is not None else None
        self._dai: Any = None
        self._device: Any = None
        self._pipeline: Any = None
        self._q_color: Any = None
        self._q_depth: Any = None
        self._intrinsics: Intrinsics | None = None
        self._calib_intrinsics: Intrinsics | None = None
        #: where ``_intrinsics`` came from: "calibration" until the first frame, then
        #: "frame" (its ImgTransformation) or still "calibration" (the frame had none)
        self._k_source = "calibration"
        self._k_settled = False
        self._about: dict[str, Any] = {}
        self._colors: dict[int, Any] = {}  # seq -> colour ImgFrame waiting for its depth
        self._depths: dict[int, Any] = {}  # seq -> depth ImgFrame waiting for its colour
        self._last_seq = -1
        # the newest seq seen on each stream, for a FrameTimeout to show an offset
        self._seen: dict[str, int | None] = {"colour": None, "depth": None}
        #: colour or depth frames dropped because their partner never came
        self.unpaired = 0

    # ------------------------------------------------------------------ open / close

    def _do_open(self) -> None:
        dai = _import_dai()
        found = list(dai.Device.getAllAvailableDevices())
        if not found:
            raise DeviceNotFound("camera.device_id: no OAK device found")
        if self.device_id is None:
            info = found[0]
        else:
            match = [d for d in found if self.device_id in (d.getDeviceId(), d.name)]
            if not match:
                listed = ", ".join(d.getDeviceId() for d in found)
                raise DeviceNotFound(f"camera.device_id: no OAK with id {self.device_id} (found: {listed})")
            info = match[0]
        try:
            device = dai.Device(info)
        except RuntimeError as e:  # gone, or taken by another process, since the search
            raise DeviceNotFound(
                f"camera.device_id: cannot connect to OAK {info.getDeviceId()}: {e}"
            ) from None
        try:
            self._start(dai, device)
        except BaseException:
            self._stop(device)
            raise
        self._dai, self._device = dai, device

    def _start(self, dai, device) -> None:
        calib = device.readCalibration()
        try:
            K = calib.getCameraIntrinsics(dai.CameraBoardSocket.CAM_A, self.width, self.height)
        except RuntimeError as e:
            raise DriverError(f"{self.name}: the device has no colour calibration: {e}") from None
        # a fallback and what info() shows until the first frame says what the output really is
        self._calib_intrinsics = _intrinsics_of(K, self.width, self.height)
        self._intrinsics, self._k_source, self._k_settled = self._calib_intrinsics, "calibration", False
        pipeline = dai.Pipeline(device)
        self._pipeline = pipeline
        color = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_A)
        left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
        right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
        stereo = pipeline.create(dai.node.StereoDepth)
        preset = getattr(dai.node.StereoDepth.PresetMode, self.preset, None)
        if preset is None:
            raise ConfigError("camera.preset", f"this depthai has no StereoDepth preset {self.preset}")
        stereo.setDefaultProfilePreset(preset)
        stereo.setLeftRightCheck(self.lr_check)
        stereo.setSubpixel(self.subpixel)
        stereo.setExtendedDisparity(self.extended_disparity)
        stereo.setOutputSize(self.width, self.height)
        color_out = color.requestOutput(
            (self.width, self.height), type=dai.ImgFrame.Type.BGR888i, fps=self.fps, enableUndistortion=True
        )
        # align depth to the colour output itself, not to CAM_A's calibration (setDepthAlign):
        # the output's sensor mode, crop and undistortion are what its pixels follow
        color_out.link(stereo.inputAlignTo)
        left.requestOutput(MONO_SIZE, fps=self.fps).link(stereo.left)
        right.requestOutput(MONO_SIZE, fps=self.fps).link(stereo.right)
        # non-blocking: when nobody reads, the device drops the oldest, never stalls
        self._q_color = color_out.createOutputQueue(maxSize=self.queue_size, blocking=False)
        self._q_depth = stereo.depth.createOutputQueue(maxSize=self.queue_size, blocking=False)
        pipeline.start()
        self._about = {
            "model": str(device.getProductName() or "OAK"),
            "serial": str(device.getDeviceId()),
            "usb_name": _info_name(device),
            "platform": str(device.getPlatform()).rsplit(".", 1)[-1],
            "depthai": str(getattr(dai, "__version__", "?")),
        }
        # a reopened device was rebooted: its sequence numbers start again
        self._colors.clear()
        self._depths.clear()
        self._last_seq = -1
        self._seen = {"colour": None, "depth": None}

    def _stop(self, device) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            try:
                pipeline.stop()
            except RuntimeError:
                pass  # a device that is already gone cannot be stopped
        device.close()

    def _do_close(self) -> None:
        device, self._device = self._device, None
        self._q_color = self._q_depth = None
        self._colors.clear()
        self._depths.clear()
        if device is not None:
            self._stop(device)

    def _info(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": "OAK",
            "width": self.width,
            "height": self.height,
            "fps": self.fps,
            "preset": self.preset,
            "depth_scale": DEPTH_SCALE,
            "frame_id": self.frame_id,
            "unpaired": self.unpaired,
            **self._about,
        }
        if self._intrinsics is not None:
            out["intrinsics"] = self._intrinsics.to_dict()
            out["intrinsics_source"] = self._k_source
        if self._calib_intrinsics is not None and self._calib_intrinsics != self._intrinsics:
            out["intrinsics_calibration"] = self._calib_intrinsics.to_dict()
        return out

    # ------------------------------------------------------------------ read

    def _take(self, queue: Any, pending: dict[int, Any], wait_s: float, stream: str) -> bool:
        """Move what ``queue`` holds into ``pending`` (by seq); wait up to ``wait_s`` for
        the first message. True if anything came. A closed queue (the device is gone)
        raises ``DeviceDisconnected``."""
        QueueException = self._dai.MessageQueue.QueueException  # noqa: N806
        try:
            msg = queue.get(timedelta(seconds=wait_s)) if wait_s > 0 else queue.tryGet()
            got = msg is not None
            while msg is not None:
                seq = int(msg.getSequenceNum())
                pending[seq] = msg
                self._seen[stream] = seq
                msg = queue.tryGet()
        except QueueException:
            raise DeviceDisconnected(
                f"{self.name}: OAK {self._about.get('serial', '?')} lost (its queues closed)"
            ) from None
        except RuntimeError as e:  # an XLink error on the way
            raise DeviceDisconnected(f"{self.name}: OAK {self._about.get('serial', '?')} lost: {e}") from None
        # keep only what can still pair up
        limit = 2 * self.queue_size
        while len(pending) > limit:
            del pending[min(pending)]
            self.unpaired += 1
        return got

    def _pair(self) -> tuple[int, Any, Any] | None:
        """The oldest colour/depth pair with the same seq; frames older than it whose
        partner never came are dropped (each stream arrives in order)."""
        common = self._colors.keys() & self._depths.keys()
        while common:
            seq = min(common)
            color, depth = self._colors.pop(seq), self._depths.pop(seq)
            for pending in (self._colors, self._depths):
                for old in [s for s in pending if s < seq]:
                    del pending[old]
                    self.unpaired += 1
            if seq > self._last_seq:
                return seq, color, depth
            common = self._colors.keys() & self._depths.keys()  # an old pair: never twice
        return None

    def _read(self, timeout_s: float) -> RGBDFrame:
        deadline = time.monotonic() + timeout_s
        while True:
            if self._pipeline is not None and not self._pipeline.isRunning():
                raise DeviceDisconnected(
                    f"{self.name}: OAK {self._about.get('serial', '?')} stopped streaming"
                )
            self._take(self._q_color, self._colors, 0.0, "colour")
            self._take(self._q_depth, self._depths, 0.0, "depth")
            pair = self._pair()
            if pair is not None:
                return self._frame(*pair)
            left = deadline - time.monotonic()
            if left <= 0:
                # with offset counters nothing ever pairs: the seq numbers show it
                c, d = (self._seen[s] if self._seen[s] is not None else "none" for s in ("colour", "depth"))
                raise FrameTimeout(
                    f"{self.name}: no colour and depth pair within {timeout_s} s ({self.unpaired} "
                    f"unpaired so far; last colour seq {c}, last depth seq {d})"
                )
            # wait on the stream that is behind; the other is looked at again soon after
            newest_c = max(self._colors, default=-1)
            newest_d = max(self._depths, default=-1)
            if newest_c <= newest_d:
                self._take(self._q_color, self._colors, min(left, _POLL_S), "colour")
            else:
                self._take(self._q_depth, self._depths, min(left, _POLL_S), "depth")

    def _frame(self, seq: int, color_msg: Any, depth_msg: Any) -> RGBDFrame:
        host_ns = time.time_ns()
        self._last_seq = seq  # taken, usable or not
        color_tf, depth_tf = _transformation(color_msg), _transformation(depth_msg)
        if not self._k_settled:
            self._settle_intrinsics(color_tf)
        k = self._intrinsics
        assert k is not None
        if color_tf is not None and depth_tf is not None and not depth_tf.isAlignedTo(color_tf):
            raise FrameRejected(
                f"{self.name}: frame {seq} rejected: depth not aligned to the colour frame (size, "
                f"camera matrix or distortion differ; depth {_k_text(depth_tf)}, colour {_k_text(color_tf)})"
            )
        try:
            bgr = color_msg.getCvFrame()
            depth = depth_msg.getFrame()
        except RuntimeError as e:  # e.g. a truncated transfer: fewer bytes than the size says
            raise FrameRejected(f"{self.name}: frame {seq} rejected: {e}") from None
        if bgr.shape != (k.height, k.width, 3) or bgr.dtype != np.uint8:
            raise FrameRejected(f"{self.name}: frame {seq} rejected: colour {bgr.shape} {bgr.dtype}")
        if depth.shape != (k.height, k.width) or depth.dtype != np.uint16:
            raise FrameRejected(f"{self.name}: frame {seq} rejected: depth {depth.shape} {depth.dtype}")
        return RGBDFrame(
            color=np.ascontiguousarray(bgr[..., ::-1]),
            depth=np.array(depth, dtype=np.uint16, copy=True),
            depth_scale=DEPTH_SCALE,
            intrinsics=k,
            stamp_ns=timedelta_ns(color_msg.getTimestampDevice()),
            host_stamp_ns=host_ns,
            seq=seq,
            frame_id=self.frame_id,
        )

    def _settle_intrinsics(self, color_tf: Any) -> None:
        """Take K from the first colour frame's transformation, the camera matrix of the
        pixels as delivered; keep the calibration's when the frame has none."""
        if color_tf is None:
            self._k_settled = True  # depthai cannot tell: the calibration it is
            return
        w, h = (int(v) for v in color_tf.getSize())
        if (w, h) != (self.width, self.height):
            return  # not a transformation of this output's size: look again at the next frame
        self._intrinsics = _intrinsics_of(color_tf.getIntrinsicMatrix(), w, h)
        self._k_source, self._k_settled = "frame", True


def _intrinsics_of(K: Any, width: int, height: int) -> Intrinsics:
    """A 3x3 camera matrix (nested lists, pixels) as undistorted :class:`Intrinsics`."""
    return Intrinsics(width, height, float(K[0][0]), float(K[1][1]), float(K[0][2]), float(K[1][2]))


def _transformation(msg: Any) -> Any:
    """The message's ``ImgTransformation``, or None where depthai cannot tell (none set,
    or a depthai without ``getTransformation``)."""
    get = getattr(msg, "getTransformation", None)
    if get is None:
        return None
    tf = get()
    return tf if tf.isValid() else None


def _k_text(tf: Any) -> str:
    K = tf.getIntrinsicMatrix()
    w, h = tf.getSize()
    disto = sum(1 for c in tf.getDistortionCoefficients() if c)
    k = f"fx={K[0][0]:.2f} fy={K[1][1]:.2f} cx={K[0][2]:.2f} cy={K[1][2]:.2f}"
    return f"{w}x{h} {k}, {disto} distortion coeffs"


def _info_name(device: Any) -> str:
    """The USB port / IP name the device was found under, or ``""``."""
    try:
        return str(device.getDeviceInfo().name)
    except (AttributeError, RuntimeError):
        return ""
