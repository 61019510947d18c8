"""A stand-in for the ZED SDK's Python module ``pyzed.sl`` (SDK 4/5), backed by the simulator.

The ZED SDK needs an NVIDIA GPU and Stereolabs' installer, so it cannot run here. This
module mirrors the part of ``pyzed.sl`` that :mod:`drivers.zed` calls -- same class,
method, enum and argument names, same return conventions (``grab()`` and ``open()``
return an :class:`ERROR_CODE`; ``Mat.get_data()`` is a view that the next
``retrieve_*`` overwrites; depth in ``InitParameters.coordinate_units``, NaN where
stereo found no match, ``-inf``/``+inf`` nearer/further than the configured
``depth_minimum_distance``/``depth_maximum_distance``; BGRA images; epoch-nanosecond
timestamps) -- so the driver code the tests run is the code that runs on the robot.
Tests put it in place with ``monkeypatch.setitem(sys.modules, "pyzed.sl", fake_pyzed)``.

Cameras are "plugged in" with :func:`plug` (a serial number, a :class:`SimCamera`
config such as ``{"profile": "tea", "seed": 0, "sensor": "zed2i", "realtime": False}``,
and faults: lost after ``k`` frames, corrupted frames, a warning from ``open()``); an
SVO recording is a small JSON file written by :func:`write_svo` that names the
simulator config it replays (not Stereolabs' format: the real SDK reads real
``.svo``/``.svo2`` files). Frame
``seq`` of the stream is the simulator's frame ``seq``: colour is the sim's RGB as
BGRA, depth is the sim's depth in metres (float32). The ``ERROR_CODE`` values follow
the declaration order of the SDK 5 header (warnings negative, ``SUCCESS`` 0); code
should rely on the members, not on the numbers.
"""

from __future__ import annotations

import enum
import json
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.errors import DeviceDisconnected, FrameRejected, FrameTimeout
from sim_drivers.camera import SimCamera

#: what :meth:`Camera.get_sdk_version` reports
SDK_VERSION = "5.0.0-fake"
#: image timestamps are nanoseconds since the epoch; the simulated clock starts here
EPOCH_BASE_NS = 1_767_225_600_000_000_000  # 2026-01-01T00:00:00Z
#: the format tag of a fake SVO file
SVO_FORMAT = "harvestd-fake-svo/1"
#: how long ``grab()`` waits for a frame before it reports the camera gone, s
GRAB_TIMEOUT_S = 2.0


class _Ordered(enum.Enum):
    """An enum whose members compare by value, as the SDK's ``ERROR_CODE`` does."""

    def __lt__(self, other: Any) -> bool:
        if isinstance(other, type(self)):
            return self.value < other.value
        return NotImplemented

    def __le__(self, other: Any) -> bool:
        if isinstance(other, type(self)):
            return self.value <= other.value
        return NotImplemented

    def __gt__(self, other: Any) -> bool:
        if isinstance(other, type(self)):
            return self.value > other.value
        return NotImplemented

    def __ge__(self, other: Any) -> bool:
        if isinstance(other, type(self)):
            return self.value >= other.value
        return NotImplemented


_ERROR_NAMES = [
    "SENSOR_CONFIGURATION_CHANGED",
    "POTENTIAL_CALIBRATION_ISSUE",
    "CONFIGURATION_FALLBACK",
    "SENSORS_DATA_REQUIRED",
    "CORRUPTED_FRAME",
    "CAMERA_REBOOTING",
    "SUCCESS",
    "FAILURE",
    "NO_GPU_COMPATIBLE",
    "NOT_ENOUGH_GPU_MEMORY",
    "CAMERA_NOT_DETECTED",
    "SENSORS_NOT_INITIALIZED",
    "SENSORS_NOT_AVAILABLE",
    "INVALID_RESOLUTION",
    "LOW_USB_BANDWIDTH",
    "CALIBRATION_FILE_NOT_AVAILABLE",
    "INVALID_CALIBRATION_FILE",
    "INVALID_SVO_FILE",
    "SVO_RECORDING_ERROR",
    "SVO_UNSUPPORTED_COMPRESSION",
    "END_OF_SVOFILE_REACHED",
    "INVALID_COORDINATE_SYSTEM",
    "INVALID_FIRMWARE",
    "INVALID_FUNCTION_PARAMETERS",
    "CUDA_ERROR",
    "CAMERA_NOT_INITIALIZED",
    "NVIDIA_DRIVER_OUT_OF_DATE",
    "INVALID_FUNCTION_CALL",
    "CORRUPTED_SDK_INSTALLATION",
    "INCOMPATIBLE_SDK_VERSION",
    "INVALID_AREA_FILE",
    "INCOMPATIBLE_AREA_FILE",
    "CAMERA_FAILED_TO_SETUP",
    "CAMERA_DETECTION_ISSUE",
    "CANNOT_START_CAMERA_STREAM",
    "NO_GPU_DETECTED",
    "PLANE_NOT_FOUND",
    "MODULE_NOT_COMPATIBLE_WITH_CAMERA",
    "MOTION_SENSORS_REQUIRED",
    "MODULE_NOT_COMPATIBLE_WITH_CUDA_VERSION",
    "DRIVER_FAILURE",
    "CAMERA_EXCEEDS_BANDWIDTH",
    "LAST",
]
_ERROR_TEXT = {
    "CORRUPTED_FRAME": "The image is corrupted with invalid colors.",
    "SUCCESS": "Standard code for successful behavior.",
    "CAMERA_NOT_DETECTED": "No camera was detected.",
    "INVALID_RESOLUTION": "Invalid resolution parameter.",
    "INVALID_SVO_FILE": "The provided SVO file is not valid.",
    "END_OF_SVOFILE_REACHED": "SVO end of file has been reached.",
    "INVALID_FUNCTION_CALL": "The call of the function is not valid in the current context.",
}


class ERROR_CODE(_Ordered):  # noqa: N801 -- the SDK's name
    """Error codes: negative ones are warnings, ``SUCCESS`` is 0, positive ones errors."""

    _ignore_ = ["_i", "_n"]
    for _i, _n in enumerate(_ERROR_NAMES):
        locals()[_n] = _i - 6

    def __str__(self) -> str:
        return self.name

    def __repr__(self) -> str:
        return self.name


def to_verbose(code: ERROR_CODE) -> str:
    """The SDK's ``sl.toVerbose``-like long text of a code."""
    return _ERROR_TEXT.get(code.name, code.name.replace("_", " ").capitalize())


class MODEL(enum.Enum):  # noqa: N801
    ZED = 0
    ZED_M = 1
    ZED2 = 2
    ZED2i = 3
    ZED_X = 4
    ZED_XM = 5

    def __str__(self) -> str:
        return {"ZED2": "ZED 2", "ZED2i": "ZED 2i", "ZED_M": "ZED-M"}.get(self.name, self.name)


class RESOLUTION(enum.Enum):  # noqa: N801
    HD4K = 0
    QHDPLUS = 1
    HD2K = 2
    HD1080 = 3
    HD1200 = 4
    HD1536 = 5
    HD720 = 6
    SVGA = 7
    VGA = 8
    XVGA = 9
    TXGA = 10
    AUTO = 11
    LAST = 12


#: the image size of each resolution (ZED 2/2i sizes where the model has them)
_SIZES = {
    RESOLUTION.HD2K: (2208, 1242),
    RESOLUTION.HD1080: (1920, 1080),
    RESOLUTION.HD1200: (1920, 1200),
    RESOLUTION.HD720: (1280, 720),
    RESOLUTION.SVGA: (960, 600),
    RESOLUTION.VGA: (672, 376),
}
#: camera_fps 0 means the highest rate of the resolution (ZED 2/2i)
_MAX_FPS = {RESOLUTION.HD2K: 15, RESOLUTION.HD1080: 30, RESOLUTION.HD720: 60, RESOLUTION.VGA: 100}


class DEPTH_MODE(enum.Enum):  # noqa: N801
    NONE = 0
    PERFORMANCE = 1
    QUALITY = 2
    ULTRA = 3
    NEURAL_LIGHT = 4
    NEURAL = 5
    NEURAL_PLUS = 6
    CUSTOM = 7
    LAST = 8


class UNIT(enum.Enum):  # noqa: N801
    MILLIMETER = 0
    CENTIMETER = 1
    METER = 2
    INCH = 3
    FOOT = 4
    LAST = 5


_METRES_PER_UNIT = {
    UNIT.MILLIMETER: 1e-3,
    UNIT.CENTIMETER: 1e-2,
    UNIT.METER: 1.0,
    UNIT.INCH: 0.0254,
    UNIT.FOOT: 0.3048,
}


class COORDINATE_SYSTEM(enum.Enum):  # noqa: N801
    IMAGE = 0
    LEFT_HANDED_Y_UP = 1
    RIGHT_HANDED_Y_UP = 2
    RIGHT_HANDED_Z_UP = 3
    LEFT_HANDED_Z_UP = 4
    RIGHT_HANDED_Z_UP_X_FWD = 5
    LAST = 6


class MEASURE(enum.Enum):  # noqa: N801
    DISPARITY = 0
    DEPTH = 1
    CONFIDENCE = 2
    XYZ = 3
    XYZRGBA = 4
    DEPTH_U16_MM = 17


class VIEW(enum.Enum):  # noqa: N801
    LEFT = 0
    RIGHT = 1
    LEFT_GRAY = 2
    RIGHT_GRAY = 3
    DEPTH = 11


class TIME_REFERENCE(enum.Enum):  # noqa: N801
    IMAGE = 0
    CURRENT = 1
    LAST = 2


class MEM(enum.Enum):  # noqa: N801
    CPU = 1
    GPU = 2
    BOTH = 3


class MAT_TYPE(enum.Enum):  # noqa: N801
    F32_C1 = 0
    F32_C2 = 1
    F32_C3 = 2
    F32_C4 = 3
    U8_C1 = 4
    U8_C2 = 5
    U8_C3 = 6
    U8_C4 = 7
    U16_C1 = 8
    S8_C4 = 9


_MAT_LAYOUT = {
    MAT_TYPE.F32_C1: (np.float32, 1),
    MAT_TYPE.F32_C4: (np.float32, 4),
    MAT_TYPE.U8_C1: (np.uint8, 1),
    MAT_TYPE.U8_C4: (np.uint8, 4),
    MAT_TYPE.U16_C1: (np.uint16, 1),
}


class CAMERA_STATE(enum.Enum):  # noqa: N801
    AVAILABLE = 0
    NOT_AVAILABLE = 1
    LAST = 2


class INPUT_TYPE(enum.Enum):  # noqa: N801
    USB = 0
    SVO = 1
    STREAM = 2
    GMSL = 3


class BUS_TYPE(enum.Enum):  # noqa: N801
    USB = 0
    GMSL = 1
    AUTO = 2


# ---------------------------------------------------------------------------------- values


class Resolution:
    """Width and height in pixels."""

    def __init__(self, width: int = 0, height: int = 0) -> None:
        self.width = int(width)
        self.height = int(height)


class Timestamp:
    """A time in nanoseconds (since the epoch for image timestamps)."""

    def __init__(self) -> None:
        self.data_ns = 0

    def get_nanoseconds(self) -> int:
        return self.data_ns

    def get_microseconds(self) -> int:
        return self.data_ns // 1_000

    def get_milliseconds(self) -> int:
        return self.data_ns // 1_000_000

    def get_seconds(self) -> int:
        return self.data_ns // 1_000_000_000

    def set_nanoseconds(self, t_ns: int) -> None:
        self.data_ns = int(t_ns)


class InitParameters:
    """How :meth:`Camera.open` opens a camera or an SVO file (the SDK's defaults)."""

    def __init__(
        self,
        camera_resolution: RESOLUTION = RESOLUTION.AUTO,
        camera_fps: int = 0,
        svo_real_time_mode: bool = False,
        depth_mode: DEPTH_MODE = DEPTH_MODE.NEURAL,
        coordinate_units: UNIT = UNIT.MILLIMETER,
        coordinate_system: COORDINATE_SYSTEM = COORDINATE_SYSTEM.IMAGE,
        sdk_verbose: int = 1,
        sdk_gpu_id: int = -1,
        depth_minimum_distance: float = -1.0,
        depth_maximum_distance: float = -1.0,
        open_timeout_sec: float = 5.0,
        enable_image_validity_check: int = True,
    ) -> None:
        # the SDK's constructor type-checks its arguments the same way
        ok = (
            isinstance(camera_resolution, RESOLUTION)
            and isinstance(camera_fps, int)
            and isinstance(svo_real_time_mode, bool)
            and isinstance(depth_mode, DEPTH_MODE)
            and isinstance(coordinate_units, UNIT)
            and isinstance(coordinate_system, COORDINATE_SYSTEM)
            and isinstance(depth_minimum_distance, float)
            and isinstance(depth_maximum_distance, float)
        )
        if not ok:
            raise TypeError("Argument is not of right type.")
        self.camera_resolution = camera_resolution
        self.camera_fps = camera_fps
        self.svo_real_time_mode = svo_real_time_mode
        self.depth_mode = depth_mode
        self.coordinate_units = coordinate_units
        self.coordinate_system = coordinate_system
        self.sdk_verbose = sdk_verbose
        self.sdk_gpu_id = sdk_gpu_id
        self.depth_minimum_distance = depth_minimum_distance
        self.depth_maximum_distance = depth_maximum_distance
        self.open_timeout_sec = open_timeout_sec
        self.enable_image_validity_check = enable_image_validity_check
        self._serial: int | None = None
        self._svo: str | None = None

    def set_from_serial_number(self, serial_number: int) -> None:
        self._serial, self._svo = int(serial_number), None

    def set_from_svo_file(self, svo_input_filename: str) -> None:
        if not isinstance(svo_input_filename, str):
            raise TypeError("Argument is not of right type.")
        self._svo, self._serial = svo_input_filename, None


class RuntimeParameters:
    """Per-``grab()`` settings."""

    def __init__(
        self,
        enable_depth: bool = True,
        enable_fill_mode: bool = False,
        confidence_threshold: int = 95,
        texture_confidence_threshold: int = 100,
    ) -> None:
        self.enable_depth = enable_depth
        self.enable_fill_mode = enable_fill_mode
        self.confidence_threshold = confidence_threshold
        self.texture_confidence_threshold = texture_confidence_threshold


class Mat:
    """An image or measure buffer; ``retrieve_*`` (re)allocates and fills it in place."""

    def __init__(
        self,
        width: int = 0,
        height: int = 0,
        mat_type: MAT_TYPE = MAT_TYPE.F32_C1,
        memory_type: MEM = MEM.CPU,
    ) -> None:
        self._type = mat_type
        self._mem = memory_type
        self._data: np.ndarray | None = None
        if width > 0 and height > 0:
            self._alloc(width, height, mat_type)

    def _alloc(self, width: int, height: int, mat_type: MAT_TYPE) -> np.ndarray:
        dtype, channels = _MAT_LAYOUT[mat_type]
        shape = (height, width) if channels == 1 else (height, width, channels)
        if self._data is None or self._data.shape != shape or self._data.dtype != dtype:
            self._data = np.zeros(shape, dtype=dtype)
        self._type = mat_type
        return self._data

    def get_data(self, memory_type: MEM = MEM.CPU, deep_copy: bool = False) -> np.ndarray:
        """The pixels: ``(H, W)`` for one channel, ``(H, W, C)`` else. Without
        ``deep_copy`` a view of the Mat's memory, overwritten by the next retrieve."""
        if not isinstance(memory_type, MEM):
            raise TypeError("Argument is not of MEM type.")
        if memory_type is not MEM.CPU:
            raise ValueError("Provided MEM type doesn't match Mat's memory_type.")
        if self._data is None:
            raise RuntimeError("Mat is not initialised")
        return self._data.copy() if deep_copy else self._data

    def get_width(self) -> int:
        return 0 if self._data is None else self._data.shape[1]

    def get_height(self) -> int:
        return 0 if self._data is None else self._data.shape[0]

    def get_channels(self) -> int:
        return _MAT_LAYOUT[self._type][1]

    def get_data_type(self) -> MAT_TYPE:
        return self._type

    def get_memory_type(self) -> MEM:
        return self._mem

    def is_init(self) -> bool:
        return self._data is not None

    def free(self, memory_type: MEM = MEM.CPU) -> None:
        self._data = None


class CameraParameters:
    """Intrinsics of one (rectified) eye, pixels; ``disto`` is
    ``[k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4]`` (zeros after rectification)."""

    def __init__(self) -> None:
        self.fx = self.fy = self.cx = self.cy = 0.0
        self.disto = np.zeros(12)
        self.v_fov = self.h_fov = self.d_fov = 0.0
        self.image_size = Resolution()


class CalibrationParameters:
    def __init__(self, left: CameraParameters, right: CameraParameters, baseline_m: float) -> None:
        self.left_cam = left
        self.right_cam = right
        self._baseline = baseline_m

    def get_camera_baseline(self) -> float:
        return self._baseline


class CameraConfiguration:
    def __init__(
        self, resolution: Resolution, fps: float, calibration: CalibrationParameters, firmware: int
    ) -> None:
        self.resolution = resolution
        self.fps = fps
        self.calibration_parameters = calibration
        self.calibration_parameters_raw = calibration
        self.firmware_version = firmware


class CameraInformation:
    def __init__(
        self, serial: int, model: MODEL, input_type: INPUT_TYPE, configuration: CameraConfiguration
    ) -> None:
        self.serial_number = serial
        self.camera_model = model
        self.input_type = input_type
        self.camera_configuration = configuration


class DeviceProperties:
    def __init__(self, serial: int, model: MODEL, state: CAMERA_STATE, index: int) -> None:
        self.serial_number = serial
        self.camera_model = model
        self.camera_state = state
        self.id = index
        self.path = f"/dev/video{2 * index}"


# ---------------------------------------------------------------------------------- the bus


@dataclass
class VirtualZed:
    """A simulated ZED on the fake USB bus.

    ``sim`` is a :class:`SimCamera` config (``width``/``height``/``fps`` come from the
    ``InitParameters``); ``lose_after``: the camera is unplugged after delivering that
    many frames (``grab()`` then returns ``CAMERA_NOT_DETECTED`` and the camera is off
    the bus until :func:`replug`); ``corrupt_at``: the simulator ``seq`` numbers that
    ``grab()`` reports as ``CORRUPTED_FRAME``; ``open_code``: a warning (a code below
    ``SUCCESS``, e.g. ``CONFIGURATION_FALLBACK``, what the SDK returns when it opened with
    a fallback configuration) that ``open()`` returns although the camera opened."""

    serial: int
    sim: dict[str, Any]
    model: MODEL = MODEL.ZED2i
    lose_after: int | None = None
    corrupt_at: frozenset[int] = frozenset()
    open_code: ERROR_CODE = ERROR_CODE.SUCCESS
    firmware: int = 1523
    connected: bool = True
    delivered: int = 0
    #: the SimCamera it streams from, made at the first open of a mode (width, height,
    #: fps) and kept across close/open, so that its clock and frame numbers go on
    camera: SimCamera | None = field(default=None, repr=False)
    mode: tuple[int, int, float] | None = None


_lock = threading.Lock()
# One process-wide bus, like the machine's USB bus the real SDK enumerates; tests
# reset it in a fixture (reset()) so that no state leaks from one test to the next.
_bus: dict[int, VirtualZed] = {}


def plug(
    serial: int,
    sim: dict[str, Any] | None = None,
    *,
    model: str = "ZED2i",
    lose_after: int | None = None,
    corrupt_at: tuple[int, ...] | list[int] = (),
    open_code: str = "SUCCESS",
) -> VirtualZed:
    """Connect a simulated ZED with ``serial``; returns it (its ``camera`` is the
    :class:`SimCamera` of the current open, for tests to compare frames against).
    ``open_code`` names the warning ``open()`` returns on success (``SUCCESS``: none)."""
    code = ERROR_CODE[open_code]
    if code > ERROR_CODE.SUCCESS:
        raise ValueError(f"open_code must be SUCCESS or a warning (below SUCCESS), got {open_code}")
    vz = VirtualZed(
        serial=int(serial),
        sim=dict(sim or {"profile": "tea", "seed": 0, "sensor": "zed2i", "realtime": False}),
        model=MODEL[model],
        lose_after=lose_after,
        corrupt_at=frozenset(int(s) for s in corrupt_at),
        open_code=code,
    )
    with _lock:
        _bus[vz.serial] = vz
    return vz


def replug(serial: int) -> None:
    """Plug a camera lost by ``lose_after`` back in (it streams without that fault)."""
    with _lock:
        vz = _bus[int(serial)]
        vz.connected, vz.lose_after = True, None


def reset() -> None:
    """Unplug every simulated camera."""
    with _lock:
        _bus.clear()


def write_svo(
    path: str | os.PathLike,
    sim: dict[str, Any],
    n_frames: int,
    *,
    resolution: str = "HD720",
    fps: int = 30,
    serial: int = 30000001,
    corrupt_at: tuple[int, ...] | list[int] = (),
) -> None:
    """Write a fake SVO recording: ``n_frames`` frames of the simulator config ``sim``
    recorded at ``resolution`` and ``fps`` by camera ``serial``."""
    doc = {
        "format": SVO_FORMAT,
        "sim": dict(sim),
        "n_frames": int(n_frames),
        "resolution": resolution,
        "fps": int(fps),
        "serial": int(serial),
        "corrupt_at": [int(s) for s in corrupt_at],
    }
    with open(path, "w", encoding="utf-8") as f:
        json.dump(doc, f)


def _read_svo(path: str) -> dict[str, Any] | None:
    """The fake SVO's content, or None when the file is missing or not one."""
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(doc, dict) or doc.get("format") != SVO_FORMAT:
        return None
    return doc


# ---------------------------------------------------------------------------------- camera


class Camera:
    """One ZED camera or SVO file, opened with :meth:`open` and read with :meth:`grab`."""

    def __init__(self) -> None:
        self._opened = False
        self._init: InitParameters | None = None
        self._device: VirtualZed | None = None
        self._svo: dict[str, Any] | None = None
        self._sim: SimCamera | None = None
        self._size = (0, 0)
        self._fps = 0
        self._frame = None  # the RGBDFrame of the last good grab
        self._position = -1  # SVO: index of the last grabbed frame
        self._next = 0  # SVO: index the next grab reads
        self._grabs = 0
        self._first_seq: int | None = None
        self._t_open = 0.0

    @staticmethod
    def get_sdk_version() -> str:
        return SDK_VERSION

    @staticmethod
    def get_device_list(bus_type: BUS_TYPE = BUS_TYPE.AUTO) -> list[DeviceProperties]:
        with _lock:
            devices = [vz for vz in _bus.values() if vz.connected]
        return [
            DeviceProperties(vz.serial, vz.model, CAMERA_STATE.AVAILABLE, i) for i, vz in enumerate(devices)
        ]

    def is_opened(self) -> bool:
        return self._opened

    def open(self, py_init: InitParameters | None = None) -> ERROR_CODE:
        init = py_init or InitParameters()
        self.close()
        if init._svo is not None:
            svo = _read_svo(init._svo)
            if svo is None:
                return ERROR_CODE.INVALID_SVO_FILE
            resolution = RESOLUTION[svo["resolution"]]
            fps = svo["fps"]
            # frames are decoded by index (frame_at): the simulator's own pacing is off
            sim_cfg = dict(svo["sim"], realtime=False)
            self._svo, self._device = svo, None
        else:
            with _lock:
                present = [vz for vz in _bus.values() if vz.connected]
            if init._serial is not None:
                present = [vz for vz in present if vz.serial == init._serial]
            if not present:
                return ERROR_CODE.CAMERA_NOT_DETECTED
            self._device, self._svo = present[0], None
            resolution = init.camera_resolution
            if resolution is RESOLUTION.AUTO:
                resolution = RESOLUTION.HD720
            fps = init.camera_fps or _MAX_FPS.get(resolution, 30)
            sim_cfg = dict(self._device.sim)
        if resolution not in _SIZES:
            return ERROR_CODE.INVALID_RESOLUTION
        width, height = _SIZES[resolution]
        mode = (width, height, float(fps))
        vz = self._device
        if vz is not None and vz.camera is not None and vz.mode == mode:
            # the camera kept running while closed: its clock and frame counter go on
            sim = vz.camera
        else:
            try:
                sim = SimCamera(
                    name="zed", **{**sim_cfg, "width": width, "height": height, "fps": float(fps)}
                )
            except ValueError:  # the simulated sensor has no such mode (ConfigError)
                return ERROR_CODE.INVALID_RESOLUTION
            if vz is not None:
                vz.camera, vz.mode = sim, mode
        sim.open()
        self._sim, self._init, self._size, self._fps = sim, init, (width, height), int(fps)
        self._frame, self._position, self._next, self._grabs, self._first_seq = None, -1, 0, 0, None
        self._t_open = time.monotonic()
        self._opened = True
        # opened; a warning (below SUCCESS) says how, e.g. with a fallback configuration
        return vz.open_code if vz is not None else ERROR_CODE.SUCCESS

    @property
    def simulator(self) -> SimCamera | None:
        """The :class:`SimCamera` this open streams from (not part of the SDK)."""
        return self._sim

    def close(self) -> None:
        if self._sim is not None:
            self._sim.close()
        self._opened = False
        self._sim = None
        self._frame = None

    def grab(self, py_runtime: RuntimeParameters | None = None) -> ERROR_CODE:
        """Take the next frame (blocking); ``SUCCESS``, a warning (< ``SUCCESS``) or an error."""
        if not self._opened or self._sim is None:
            return ERROR_CODE.CAMERA_NOT_INITIALIZED
        if self._svo is not None:
            return self._grab_svo()
        vz = self._device
        assert vz is not None
        if not vz.connected or (vz.lose_after is not None and vz.delivered >= vz.lose_after):
            vz.connected = False
            return ERROR_CODE.CAMERA_NOT_DETECTED
        try:
            frame = self._sim.read(GRAB_TIMEOUT_S)
        except (DeviceDisconnected, FrameTimeout):
            return ERROR_CODE.CAMERA_NOT_DETECTED
        except FrameRejected:
            return ERROR_CODE.CORRUPTED_FRAME
        if frame.seq in vz.corrupt_at:
            return ERROR_CODE.CORRUPTED_FRAME
        vz.delivered += 1
        if self._first_seq is None:
            self._first_seq = frame.seq
        self._grabs += 1
        self._frame = frame
        return ERROR_CODE.SUCCESS

    def _grab_svo(self) -> ERROR_CODE:
        assert self._sim is not None and self._svo is not None
        assert self._init is not None
        if self._init.svo_real_time_mode:
            # real-time playback: the frame due now; the ones nobody grabbed are skipped
            due = math.floor((time.monotonic() - self._t_open) * self._fps)
            self._next = max(self._next, min(due, self._svo["n_frames"]))
            wait = self._t_open + self._next / self._fps - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        if self._next >= self._svo["n_frames"]:
            return ERROR_CODE.END_OF_SVOFILE_REACHED
        index = self._next
        self._next += 1
        self._position = index
        # an SVO is read frame by frame: any frame can be decoded again after a seek
        frame = self._sim.frame_at(index)
        if index in self._svo["corrupt_at"]:
            self._frame = None
            return ERROR_CODE.CORRUPTED_FRAME
        self._frame = frame
        return ERROR_CODE.SUCCESS

    def retrieve_image(
        self,
        py_mat: Mat,
        view: VIEW = VIEW.LEFT,
        mem_type: MEM = MEM.CPU,
        resolution: Resolution | None = None,
    ) -> ERROR_CODE:
        """The left image of the last grab as BGRA (``U8_C4``) into ``py_mat``."""
        if self._frame is None:
            return ERROR_CODE.INVALID_FUNCTION_CALL
        if view is not VIEW.LEFT or mem_type is not MEM.CPU:
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS  # only what harvestd uses is modelled
        if resolution is not None and (resolution.width, resolution.height) not in ((0, 0), self._size):
            return ERROR_CODE.INVALID_RESOLUTION
        h, w = self._frame.color.shape[:2]
        out = py_mat._alloc(w, h, MAT_TYPE.U8_C4)
        out[..., :3] = self._frame.color[..., ::-1]
        out[..., 3] = 255
        return ERROR_CODE.SUCCESS

    def retrieve_measure(
        self,
        py_mat: Mat,
        measure: MEASURE = MEASURE.DEPTH,
        mem_type: MEM = MEM.CPU,
        resolution: Resolution | None = None,
    ) -> ERROR_CODE:
        """The depth of the last grab (``F32_C1``) in ``coordinate_units`` into ``py_mat``:
        NaN where no match, -inf nearer than ``depth_minimum_distance``, +inf further
        than ``depth_maximum_distance``."""
        if self._frame is None or self._init is None:
            return ERROR_CODE.INVALID_FUNCTION_CALL
        if measure is not MEASURE.DEPTH or mem_type is not MEM.CPU:
            return ERROR_CODE.INVALID_FUNCTION_PARAMETERS
        if resolution is not None and (resolution.width, resolution.height) not in ((0, 0), self._size):
            return ERROR_CODE.INVALID_RESOLUTION
        frame = self._frame
        z = frame.depth.astype(np.float32) * np.float32(frame.depth_scale)
        z[frame.depth == 0] = np.nan
        lo, hi = self._init.depth_minimum_distance, self._init.depth_maximum_distance
        # the limits are given in coordinate_units, like every length of the SDK
        unit_m = _METRES_PER_UNIT[self._init.coordinate_units]
        with np.errstate(invalid="ignore"):
            if lo > 0:
                z[z < np.float32(lo * unit_m)] = -np.inf
            if hi > 0:
                z[z > np.float32(hi * unit_m)] = np.inf
        h, w = z.shape
        out = py_mat._alloc(w, h, MAT_TYPE.F32_C1)
        np.divide(z, np.float32(unit_m), out=out)
        return ERROR_CODE.SUCCESS

    def get_timestamp(self, time_reference: TIME_REFERENCE) -> Timestamp:
        ts = Timestamp()
        if time_reference is TIME_REFERENCE.IMAGE and self._frame is not None:
            ts.set_nanoseconds(EPOCH_BASE_NS + self._frame.stamp_ns)
        elif time_reference is TIME_REFERENCE.CURRENT:
            ts.set_nanoseconds(time.time_ns())
        return ts

    def get_svo_position(self) -> int:
        return self._position if self._svo is not None else -1

    def get_svo_number_of_frames(self) -> int:
        return self._svo["n_frames"] if self._svo is not None else -1

    def set_svo_position(self, position: int) -> ERROR_CODE:
        if self._svo is None:
            return ERROR_CODE.INVALID_FUNCTION_CALL
        self._next = max(0, min(int(position), self._svo["n_frames"]))
        return ERROR_CODE.SUCCESS

    def get_frame_dropped_count(self) -> int:
        """Frames since the first grab that never reached a grab."""
        if self._frame is None or self._first_seq is None:
            return 0
        return self._frame.seq - self._first_seq - (self._grabs - 1)

    def get_current_fps(self) -> float:
        return float(self._fps) if self._opened else 0.0

    def get_camera_information(self, resizer: Resolution | None = None) -> CameraInformation:
        if self._sim is None:
            raise RuntimeError("camera not opened")
        k = self._sim.intrinsics
        left = CameraParameters()
        left.fx, left.fy, left.cx, left.cy = k.fx, k.fy, k.cx, k.cy
        left.image_size = Resolution(k.width, k.height)
        right = CameraParameters()
        right.fx, right.fy, right.cx, right.cy = k.fx, k.fy, k.cx, k.cy
        right.image_size = Resolution(k.width, k.height)
        calib = CalibrationParameters(left, right, 0.12)
        config = CameraConfiguration(Resolution(k.width, k.height), float(self._fps), calib, 1523)
        if self._svo is not None:
            return CameraInformation(self._svo["serial"], MODEL.ZED2i, INPUT_TYPE.SVO, config)
        assert self._device is not None
        return CameraInformation(self._device.serial, self._device.model, INPUT_TYPE.USB, config)
