"""A stand-in for the device side of ``depthai`` v3, backed by the simulator.

The installed ``depthai`` finds no OAK here, so this module takes its place in
``sys.modules["depthai"]`` in tests and mirrors the calls :mod:`drivers.oak` makes:
``Device.getAllAvailableDevices()``, ``Device(DeviceInfo)``, ``readCalibration()``,
``Pipeline(device)``, ``pipeline.create(node.Camera).build(socket)``,
``requestOutput(size, type, resizeMode, fps, enableUndistortion)``,
``node.StereoDepth`` (``left``/``right``/``inputAlignTo`` inputs, ``setDepthAlign``,
``setOutputSize``, presets), ``Output.link``, ``Output.createOutputQueue``,
``pipeline.start()/stop()/isRunning()``. Whatever the installed package can do on the
host is the real thing, re-exported: ``ImgFrame`` (the frames, with
``getCvFrame``/``getFrame``/``getSequenceNum``/``getTimestampDevice``),
``MessageQueue`` (``get(timedelta)``/``tryGet``, oldest message dropped when a
non-blocking queue is full, ``QueueException`` once closed), ``CalibrationHandler``
(its own crop-and-scale of the intrinsics), ``ImgTransformation`` (what a frame says
about its own geometry: ``getIntrinsicMatrix``, ``isAlignedTo``), ``DeviceInfo`` and
the enums.

A virtual OAK is "plugged in" with :func:`plug`: a device id, a :class:`SimCamera`
config (``sensor: oakd``), the colour size its EEPROM was calibrated for
(``color_size``, one of the sensor's modes; the EEPROM holds it at 1.5 times that
size, as a 1080P calibration of the IMX378 would for 1280x720) and faults: lost after
``k`` frames (once the host has taken them, or after 1 s: its queues close, it
leaves the bus until :func:`replug`), corrupt
(truncated) depth frames, colour or depth frames that never arrive. When the pipeline
starts, a device thread (joined by ``stop()``) streams frame ``seq`` of a fresh
simulator at the requested fps: colour as the requested ``BGR888i``/``RGB888i``, depth
as ``RAW16`` millimetres aligned to colour, both with the sim's ``seq`` and
``stamp_ns`` (as a ``timedelta``, so microseconds, as depthai's Python API gives them).

Geometry, as depthai v3 describes it: every colour frame carries an ``ImgTransformation``
from the sensor mode (the EEPROM size and matrix, the undistorted output's zero
distortion) through the Camera node's scale to the output, so its
``getIntrinsicMatrix()`` is the simulator's camera matrix, the one its pixels follow.
``crop_offset`` models a Camera node whose crop window is not the centred
crop-and-scale that ``CalibrationHandler.getCameraIntrinsics`` assumes: the EEPROM's
principal point is then that many output pixels off the frames' (the frames' K stays
the sim's). Depth linked to ``StereoDepth.inputAlignTo`` from the colour output carries
that output's transformation (aligned: ``isAlignedTo`` is true); depth aligned with
``setDepthAlign(CAM_A)`` alone follows CAM_A's calibration (centred crop, the raw
sensor's distortion), which ``isAlignedTo`` tells apart from the undistorted output
(the review's reading of depthai's docs, not checked on a device). Faults:
``misalign_depth_at`` (depth frames with the calibration's transformation),
``transformations=False`` (frames with none, as an ``ImgFrame`` made on the host has),
``depth_seq_offset`` (the depth counter offset from the colour one: nothing pairs).

Pacing: the device thread sends at most ``fps`` frames a second. By default it sends the
next frame only once every output queue has room (``drop_when_full=False``): a host that
stalls (a loaded CI machine) loses no frame, so tests can expect exact seq lists, while
the driver's own queues, reads and pairing stay the real ones. ``drop_when_full=True`` is
a real OAK: it sends on its clock whatever the host does, and a full non-blocking queue
drops its oldest message (depthai's ``MessageQueue`` does that itself).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from datetime import timedelta
from typing import Any

import depthai as _dai
import numpy as np

from drivers.errors import DeviceDisconnected, FrameRejected, FrameTimeout
from sim_drivers.camera import SimCamera

__version__ = _dai.__version__

# the host-side parts of the installed depthai, used as they are
ImgFrame = _dai.ImgFrame
MessageQueue = _dai.MessageQueue
CalibrationHandler = _dai.CalibrationHandler
CameraBoardSocket = _dai.CameraBoardSocket
DeviceInfo = _dai.DeviceInfo
ImgResizeMode = _dai.ImgResizeMode
Platform = _dai.Platform
CameraModel = _dai.CameraModel
StereoDepthConfig = _dai.StereoDepthConfig
XLinkDeviceState = _dai.XLinkDeviceState
XLinkProtocol = _dai.XLinkProtocol
XLinkPlatform = _dai.XLinkPlatform
Size2f = _dai.Size2f
Point2f = _dai.Point2f
ImgTransformation = _dai.ImgTransformation

#: what the mono cameras (OV9282) give for requestFullResolutionOutput
MONO_FULL_SIZE = (1280, 800)
#: the EEPROM holds the colour intrinsics at this multiple of the calibrated size
EEPROM_SCALE = 1.5
#: the raw colour sensor's distortion in the EEPROM (depthai's 14 coefficients: k1, k2,
#: p1, p2, k3, k4..k6, s1..s4, tx, ty); the undistorted output reports none
EEPROM_DISTORTION = (-0.05, 0.07, 0.0, 0.0, -0.02) + (0.0,) * 9


@dataclasses.dataclass
class VirtualOak:
    """A simulated OAK-D on the fake bus (see :func:`plug`)."""

    device_id: str
    sim: dict[str, Any]
    color_size: tuple[int, int] = (1280, 720)
    name: str = "1.3"
    product: str = "OAK-D"
    lose_after: int | None = None
    corrupt_at: frozenset[int] = frozenset()
    drop_depth_at: frozenset[int] = frozenset()
    drop_color_at: frozenset[int] = frozenset()
    #: output pixels the Camera node's crop sits off the calibration's centred one
    crop_offset: tuple[float, float] = (0.0, 0.0)
    misalign_depth_at: frozenset[int] = frozenset()
    #: frames carry an ImgTransformation (False: none, as older firmware gives)
    transformations: bool = True
    depth_seq_offset: int = 0
    #: send on the device clock even into a full queue (its oldest is dropped), as a real
    #: OAK does; False: wait for room, so a stalled host loses nothing
    drop_when_full: bool = False
    connected: bool = True
    delivered: int = 0
    #: the SimCamera of the running pipeline (a fresh one per start: a reboot)
    camera: SimCamera | None = dataclasses.field(default=None, repr=False)
    #: what the last started pipeline asked for (sizes, fps, StereoDepth settings)
    stream: dict[str, Any] = dataclasses.field(default_factory=dict)


_lock = threading.Lock()
# One process-wide bus, like the USB bus XLink searches; tests reset() it in a fixture.
_bus: dict[str, VirtualOak] = {}


def plug(
    device_id: str,
    sim: dict[str, Any] | None = None,
    *,
    color_size: tuple[int, int] = (1280, 720),
    name: str = "1.3",
    lose_after: int | None = None,
    corrupt_at: tuple[int, ...] | list[int] = (),
    drop_depth_at: tuple[int, ...] | list[int] = (),
    drop_color_at: tuple[int, ...] | list[int] = (),
    crop_offset: tuple[float, float] = (0.0, 0.0),
    misalign_depth_at: tuple[int, ...] | list[int] = (),
    transformations: bool = True,
    depth_seq_offset: int = 0,
    drop_when_full: bool = False,
) -> VirtualOak:
    """Connect a simulated OAK with ``device_id`` (its mxid) on USB port ``name`` (the
    faults and geometry options are described in the module docstring)."""
    vo = VirtualOak(
        device_id=device_id,
        sim=dict(sim or {"profile": "tea", "seed": 0, "sensor": "oakd"}),
        color_size=tuple(color_size),
        name=name,
        lose_after=lose_after,
        corrupt_at=frozenset(corrupt_at),
        drop_depth_at=frozenset(drop_depth_at),
        drop_color_at=frozenset(drop_color_at),
        crop_offset=(float(crop_offset[0]), float(crop_offset[1])),
        misalign_depth_at=frozenset(misalign_depth_at),
        transformations=bool(transformations),
        depth_seq_offset=int(depth_seq_offset),
        drop_when_full=bool(drop_when_full),
    )
    with _lock:
        _bus[device_id] = vo
    return vo


def replug(device_id: str) -> None:
    """Plug a device lost by ``lose_after`` back in (it streams without that fault)."""
    with _lock:
        vo = _bus[device_id]
        vo.connected, vo.lose_after = True, None


def reset() -> None:
    """Unplug every simulated device."""
    with _lock:
        _bus.clear()


def _info_of(vo: VirtualOak) -> DeviceInfo:
    return DeviceInfo(
        vo.name,
        vo.device_id,
        XLinkDeviceState.X_LINK_UNBOOTED,
        XLinkProtocol.X_LINK_USB_VSC,
        XLinkPlatform.X_LINK_MYRIAD_X,
        _dai.XLinkError_t.X_LINK_SUCCESS,
    )


def _eeprom(vo: VirtualOak) -> tuple[list[list[float]], tuple[int, int]]:
    """The EEPROM's CAM_A matrix and the size it holds it at: the sim's camera matrix
    at 1.5x, its principal point ``crop_offset`` output pixels off the frames'."""
    w, h = vo.color_size
    sensor = SimCamera(name="eeprom", **{**vo.sim, "width": w, "height": h}).intrinsics
    s = EEPROM_SCALE
    cx, cy = sensor.cx + vo.crop_offset[0], sensor.cy + vo.crop_offset[1]
    K = [[sensor.fx * s, 0.0, cx * s], [0.0, sensor.fy * s, cy * s], [0.0, 0.0, 1.0]]
    return K, (round(w * s), round(h * s))


def _output_transformation(vo: VirtualOak, undistort: bool) -> ImgTransformation:
    """What a CAM_A output of ``vo.color_size`` reports: the sensor mode (the EEPROM's size
    and matrix) scaled to the output and shifted by the node's crop, which is where the
    simulator's camera matrix comes out; undistorted: no distortion left."""
    K, (sw, sh) = _eeprom(vo)
    w, h = vo.color_size
    coeffs = [0.0] * len(EEPROM_DISTORTION) if undistort else list(EEPROM_DISTORTION)
    tf = ImgTransformation(sw, sh, K, CameraModel.Perspective, coeffs)
    tf.addScale(w / sw, h / sh)
    dx, dy = vo.crop_offset
    if dx or dy:
        tf.addTransformation([[1.0, 0.0, -dx], [0.0, 1.0, -dy], [0.0, 0.0, 1.0]])
    return tf


def _calibration_transformation(vo: VirtualOak) -> ImgTransformation:
    """Depth aligned to CAM_A's calibration (``setDepthAlign``): the EEPROM's centred
    crop-and-scale to the output size, with the raw sensor's distortion."""
    K, (sw, sh) = _eeprom(vo)
    w, h = vo.color_size
    tf = ImgTransformation(sw, sh, K, CameraModel.Perspective, list(EEPROM_DISTORTION))
    tf.addScale(w / sw, h / sh)
    return tf


# ---------------------------------------------------------------------------------- device


class Device:
    """A connection to one OAK (``Device()``: the first available; ``Device(DeviceInfo)``
    or ``Device("<id or name>")``: that one), as ``depthai.Device``."""

    def __init__(self, deviceInfo: DeviceInfo | str | None = None, *args: Any) -> None:  # noqa: N803
        with _lock:
            present = [vo for vo in _bus.values() if vo.connected]
        if deviceInfo is None:
            if not present:
                raise RuntimeError("No available devices")
            self._vo = present[0]
        else:
            want = deviceInfo if isinstance(deviceInfo, str) else deviceInfo.getDeviceId() or deviceInfo.name
            match = [vo for vo in present if want in (vo.device_id, vo.name)]
            if not match:
                raise RuntimeError("Cannot find any device with given deviceInfo")
            self._vo = match[0]
        self._closed = False

    @staticmethod
    def getAllAvailableDevices() -> list[DeviceInfo]:  # noqa: N802 -- depthai's names
        with _lock:
            return [_info_of(vo) for vo in _bus.values() if vo.connected]

    def readCalibration(self) -> CalibrationHandler:  # noqa: N802
        """The EEPROM: CAM_A intrinsics at 1.5x the calibrated colour size (depthai's
        convention: ``getCameraIntrinsics`` scales ``fx, fy, cx, cy`` by the same factor)
        and the raw sensor's distortion."""
        K, (w, h) = _eeprom(self._vo)
        calib = CalibrationHandler()
        calib.setCameraIntrinsics(CameraBoardSocket.CAM_A, K, w, h)
        calib.setDistortionCoefficients(CameraBoardSocket.CAM_A, list(EEPROM_DISTORTION))
        return calib

    def getDeviceId(self) -> str:  # noqa: N802
        return self._vo.device_id

    def getMxId(self) -> str:  # noqa: N802
        return self._vo.device_id

    def getDeviceName(self) -> str:  # noqa: N802
        return self._vo.product

    def getProductName(self) -> str:  # noqa: N802
        return self._vo.product

    def getPlatform(self) -> Platform:  # noqa: N802
        return Platform.RVC2

    def getDeviceInfo(self) -> DeviceInfo:  # noqa: N802
        return _info_of(self._vo)

    def close(self) -> None:
        self._closed = True

    def isClosed(self) -> bool:  # noqa: N802
        return self._closed or not self._vo.connected

    def __enter__(self) -> Device:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ---------------------------------------------------------------------------------- nodes


class _Input:
    def __init__(self, node: Any, name: str) -> None:
        self.node = node
        self.name = name
        self.source: _Output | None = None


class _Output:
    def __init__(self, node: Any, name: str, **props: Any) -> None:
        self.node = node
        self.name = name
        self.props = props
        self.queues: list[MessageQueue] = []

    def link(self, input: _Input) -> None:  # noqa: A002 -- depthai's name
        input.source = self

    def createOutputQueue(self, maxSize: int = 16, blocking: bool = False) -> MessageQueue:  # noqa: N802,N803
        q = MessageQueue(f"{self.name}", maxSize, blocking)
        self.queues.append(q)
        return q


class _Node:
    def __init__(self, pipeline: Pipeline) -> None:
        self.pipeline = pipeline


class _CameraNode(_Node):
    """``dai.node.Camera``: ``build(socket)``, then one output per ``requestOutput``."""

    def __init__(self, pipeline: Pipeline) -> None:
        super().__init__(pipeline)
        self.socket: CameraBoardSocket | None = None
        self.outputs: list[_Output] = []

    def build(
        self,
        boardSocket: CameraBoardSocket = CameraBoardSocket.AUTO,  # noqa: N803
        sensorResolution: tuple[int, int] | None = None,  # noqa: N803
        sensorFps: float | None = None,  # noqa: N803
    ) -> _CameraNode:
        self.socket = CameraBoardSocket.CAM_A if boardSocket == CameraBoardSocket.AUTO else boardSocket
        return self

    def getBoardSocket(self) -> CameraBoardSocket:  # noqa: N802
        if self.socket is None:
            raise RuntimeError("Camera node is not built")
        return self.socket

    def requestOutput(  # noqa: N802
        self,
        size: tuple[int, int],
        type: Any = None,  # noqa: A002
        resizeMode: ImgResizeMode = ImgResizeMode.CROP,  # noqa: N803
        fps: float | None = None,
        enableUndistortion: bool | None = None,  # noqa: N803
        alphaScaling: float | None = None,  # noqa: N803
    ) -> _Output:
        if self.socket is None:
            raise RuntimeError("Camera node must be built before requesting outputs")
        w, h = (int(v) for v in size)
        out = _Output(
            self, f"{self.socket.name}_{w}x{h}", size=(w, h), type=type, fps=fps, undistort=enableUndistortion
        )
        self.outputs.append(out)
        return out

    def requestFullResolutionOutput(  # noqa: N802
        self,
        type: Any = None,
        fps: float | None = None,
        useHighestResolution: bool = False,  # noqa: A002,N803
    ) -> _Output:
        return self.requestOutput(MONO_FULL_SIZE, type=type, fps=fps)


class _StereoDepthNode(_Node):
    """``dai.node.StereoDepth`` with the settings the driver makes."""

    PresetMode = _dai.node.StereoDepth.PresetMode

    def __init__(self, pipeline: Pipeline) -> None:
        super().__init__(pipeline)
        self.left = _Input(self, "left")
        self.right = _Input(self, "right")
        self.inputAlignTo = _Input(self, "inputAlignTo")
        self.depth = _Output(self, "depth")
        self.disparity = _Output(self, "disparity")
        self.align: Any = None
        self.output_size: tuple[int, int] | None = None
        self.settings: dict[str, Any] = {}

    def setDepthAlign(self, align: Any) -> None:  # noqa: N802
        self.align = align

    def setOutputSize(self, width: int, height: int) -> None:  # noqa: N802
        self.output_size = (int(width), int(height))

    def setDefaultProfilePreset(self, mode: Any) -> None:  # noqa: N802
        if not isinstance(mode, self.PresetMode):
            raise TypeError("setDefaultProfilePreset(): incompatible function arguments")
        self.settings["preset"] = mode

    def setLeftRightCheck(self, enable: bool) -> None:  # noqa: N802
        self.settings["lr_check"] = bool(enable)

    def setSubpixel(self, enable: bool) -> None:  # noqa: N802
        self.settings["subpixel"] = bool(enable)

    def setExtendedDisparity(self, enable: bool) -> None:  # noqa: N802
        self.settings["extended_disparity"] = bool(enable)

    def setRectification(self, enable: bool) -> None:  # noqa: N802
        self.settings["rectification"] = bool(enable)


class node:  # noqa: N801 -- ``dai.node`` is a namespace of node classes
    Camera = _CameraNode
    StereoDepth = _StereoDepthNode


# ---------------------------------------------------------------------------------- pipeline


class Pipeline:
    """``dai.Pipeline(device)``: nodes, links, queues; ``start()`` runs the device thread."""

    def __init__(self, defaultDevice: Device | bool = True) -> None:  # noqa: N803
        if isinstance(defaultDevice, Device):
            self._device: Device | None = defaultDevice
        elif defaultDevice:
            self._device = Device()
        else:
            self._device = None
        self._nodes: list[_Node] = []
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._running = False
        self._queues: list[MessageQueue] = []
        #: what start() found in the graph (for tests to look at)
        self.stream: dict[str, Any] = {}

    def create(self, cls: type, *args: Any, **kwargs: Any) -> Any:
        n = cls(self, *args, **kwargs)
        self._nodes.append(n)
        return n

    def getDefaultDevice(self) -> Device | None:  # noqa: N802
        return self._device

    def isRunning(self) -> bool:  # noqa: N802
        return self._running

    def __enter__(self) -> Pipeline:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _graph(self) -> dict[str, Any]:
        """The colour output, the stereo node and the stream settings; RuntimeError for a
        graph this fake does not model (it models what a real one would run)."""
        cams = {n.socket: n for n in self._nodes if isinstance(n, _CameraNode)}
        stereos = [n for n in self._nodes if isinstance(n, _StereoDepthNode)]
        if CameraBoardSocket.CAM_A not in cams or len(stereos) != 1:
            raise RuntimeError("fake depthai: models a CAM_A colour camera and one StereoDepth node")
        color_outs = [o for o in cams[CameraBoardSocket.CAM_A].outputs if o.queues]
        if len(color_outs) != 1:
            raise RuntimeError("fake depthai: expected one CAM_A output with an output queue")
        color, stereo = color_outs[0], stereos[0]
        for inp, socket in ((stereo.left, CameraBoardSocket.CAM_B), (stereo.right, CameraBoardSocket.CAM_C)):
            src = inp.source
            if src is None or not isinstance(src.node, _CameraNode) or src.node.socket != socket:
                raise RuntimeError(f"StereoDepth.{inp.name} must be linked from the {socket.name} camera")
        align_src = stereo.inputAlignTo.source
        if align_src is not None:
            if align_src is not color:
                raise RuntimeError("fake depthai: models inputAlignTo linked from the queued CAM_A output")
            align = "inputAlignTo"
        elif stereo.align == CameraBoardSocket.CAM_A:
            align = "setDepthAlign"
        else:
            raise RuntimeError("fake depthai: models depth aligned to CAM_A (inputAlignTo or setDepthAlign)")
        size = color.props["size"]
        depth_size = stereo.output_size or size
        if depth_size != size:
            raise RuntimeError(f"fake depthai: depth output {depth_size} differs from the colour size {size}")
        if color.props["type"] not in (ImgFrame.Type.BGR888i, ImgFrame.Type.RGB888i):
            raise RuntimeError("fake depthai: models colour outputs of type BGR888i or RGB888i")
        if self._device is None or not stereo.depth.queues:
            raise RuntimeError("fake depthai: needs a device and a queue on StereoDepth.depth")
        vo = self._device._vo
        if tuple(size) != tuple(vo.color_size):
            raise RuntimeError(f"fake depthai: this virtual OAK renders colour at {vo.color_size} only")
        return {
            "color": color,
            "depth": stereo.depth,
            "size": size,
            "fps": float(color.props["fps"] or 30.0),
            "type": color.props["type"],
            "undistort": color.props["undistort"],
            "align": align,
            **stereo.settings,
        }

    def start(self) -> None:
        if self._running:
            return
        g = self._graph()
        self.stream = g
        assert self._device is not None
        vo = self._device._vo
        w, h = g["size"]
        sim = SimCamera(name="oak", **{**vo.sim, "width": w, "height": h, "fps": g["fps"], "realtime": False})
        sim.open()
        vo.camera, vo.stream = sim, g
        self._queues = [*g["color"].queues, *g["depth"].queues]
        self._stop.clear()
        self._running = True
        self._thread = threading.Thread(target=self._stream, args=(vo, sim, g), name="fake-oak", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        for q in self._queues:
            q.close()  # wakes a device thread blocked on a full blocking queue
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._running = False

    def _lose(self, vo: VirtualOak) -> None:
        vo.connected = False
        self._running = False
        for q in self._queues:
            q.close()

    def _stream(self, vo: VirtualOak, sim: SimCamera, g: dict[str, Any]) -> None:
        fps = g["fps"]
        color_tf = _output_transformation(vo, bool(g["undistort"]))
        calib_tf = _calibration_transformation(vo)
        t0 = time.monotonic()
        k = 0
        while not self._stop.wait(max(0.0, t0 + k / fps - time.monotonic())):
            k += 1
            if vo.lose_after is not None and vo.delivered >= vo.lose_after:
                # closing a queue discards what it holds, as a real link loss does; wait
                # (bounded) until the host took the frames sent, so a test knows how many
                end = time.monotonic() + 1.0
                while any(q.getSize() for q in self._queues) and time.monotonic() < end:
                    if self._stop.wait(0.005):
                        return
                self._lose(vo)
                return
            if not vo.drop_when_full and any(q.isFull() for q in self._queues):
                # the next frame is made only when the host has made room for it (one
                # producer: room does not go away again); pacing goes on from then
                while any(q.isFull() and not q.isClosed() for q in self._queues):
                    if self._stop.wait(0.002):
                        return
                t0 = time.monotonic() - (k - 1) / fps
            try:
                f = sim.read(1.0)
            except (DeviceDisconnected, FrameTimeout):
                self._lose(vo)
                return
            except FrameRejected:
                continue
            stamp = timedelta(microseconds=f.stamp_ns / 1000)
            host = timedelta(seconds=time.monotonic())
            msgs: list[tuple[list[MessageQueue], ImgFrame, int]] = []
            if f.seq not in vo.drop_color_at:
                c = ImgFrame()
                # setCvFrame takes BGR and converts to the output's type
                c.setCvFrame(np.ascontiguousarray(f.color[..., ::-1]), g["type"])
                if vo.transformations:
                    c.setTransformation(color_tf)
                msgs.append((g["color"].queues, c, f.seq))
            if f.seq not in vo.drop_depth_at:
                d = ImgFrame()
                d.setType(ImgFrame.Type.RAW16)
                d.setWidth(f.depth.shape[1])
                d.setHeight(f.depth.shape[0])
                if f.seq in vo.corrupt_at:
                    # a truncated transfer: a third of the bytes made it
                    d.setData(f.depth.view(np.uint8).ravel()[: f.depth.nbytes // 3].copy())
                else:
                    d.setFrame(f.depth)
                if vo.transformations:
                    aligned = g["align"] == "inputAlignTo" and f.seq not in vo.misalign_depth_at
                    d.setTransformation(color_tf if aligned else calib_tf)
                msgs.append((g["depth"].queues, d, f.seq + vo.depth_seq_offset))
            try:
                for queues, m, seq in msgs:
                    m.setSequenceNum(seq)
                    m.setTimestampDevice(stamp)
                    m.setTimestamp(host)
                    for q in queues:
                        q.send(m)
            except MessageQueue.QueueException:  # stop() closed the queues
                return
            vo.delivered += 1
