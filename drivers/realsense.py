"""``RealSenseCamera``: an Intel RealSense D405 through ``pyrealsense2``, live or playing a
recording (config ``type: realsense``); other D400 cameras that stream depth ``z16`` and
colour ``rgb8`` in one mode should work but have not been run.

Live, it opens the camera named by ``serial`` (or the only one attached) and streams
depth ``z16`` and colour ``rgb8`` at ``width`` x ``height`` and ``fps``; with
``playback: FILE`` it plays a rosbag2 ``.db3`` recording through the same
``rs.pipeline`` (``rs.config.enable_device_from_file``), so the vendor code path is the
same either way. Every read returns one frameset: colour ``(H, W, 3)`` uint8 RGB and
depth ``(H, W)`` uint16 aligned to colour (``rs.align(rs.stream.color)``, or taken as it
is when the streams are already registered: identity extrinsics and equal intrinsics, as
on a D405 whose colour comes from the left imager, where ``rs.align`` would only move
pixels), ``depth_scale`` in metres per unit from the depth sensor, the colour stream's
intrinsics, ``stamp_ns`` from the frame's device timestamp (librealsense's milliseconds,
times 1e6; its domain is in :meth:`info`), ``host_stamp_ns`` at receipt and ``seq`` from
the colour frame number. A frameset is handed out only once (:class:`FrameFilter`); in
non-real-time playback only when its depth and colour frame numbers match (a D435/D455
colour sensor keeps its own count, so live and real-time playback take the syncer's
pairs as they come). librealsense holds intrinsics and depth units as float32: they
are reported as the shortest decimal that rounds to that float32 (``1e-4``, not
``9.99999975e-05``). ``pyrealsense2`` is imported only in :meth:`open`.
"""

from __future__ import annotations

import math
import os
import time
from typing import Any

import numpy as np

from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame

#: D405 defaults: its native depth mode at 30 fps
DEFAULT_WIDTH, DEFAULT_HEIGHT, DEFAULT_FPS = 848, 480, 30

#: D400 depth presets by config name (``rs.rs400_visual_preset``); which of them a camera
#: offers depends on its model and firmware, and is checked at open
VISUAL_PRESETS = ("custom", "default", "hand", "high_accuracy", "high_density", "medium_density")

#: how depth gets onto the colour pixels: ``auto`` skips rs.align for registered streams
ALIGN_MODES = ("auto", "always")

# librealsense distortion names -> ours (drivers.types.Intrinsics)
_DISTORTION = {
    "none": "none",
    "brown_conrady": "brown_conrady",
    "inverse_brown_conrady": "inverse_brown_conrady",
    "kannala_brandt4": "kannala_brandt4",
    "modified_brown_conrady": "modified_brown_conrady",
    "ftheta": "ftheta",
}

#: a read polls the pipeline in slices this long, so the end of a recording is seen
#: at once rather than after the whole read timeout
_SLICE_S = 0.02

#: a playback that has said "stopped" this long with nothing arriving has ended
_END_S = 0.1


def _rs():
    """The ``pyrealsense2`` module, or an ImportError that says how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        hint = " and the system's libusb-1.0 (apt-get install libusb-1.0-0)" if "libusb" in str(e) else ""
        raise ImportError(
            f"drivers.realsense needs pyrealsense2: pip install 'harvestd[realsense]'{hint} ({e})"
        ) from e
    return rs


def _f32(x: float) -> float:
    """A float32 from librealsense as the shortest decimal that rounds to it (the value
    that was written), so ``1e-4`` comes back as ``1e-4``; never truncated."""
    return float(np.format_float_scientific(np.float32(x), unique=True))


def _reason(e: BaseException) -> str:
    """librealsense's own reason from one of its RuntimeErrors, on one line."""
    text = " ".join(str(e).split())
    _, sep, reason = text.partition("Reason: ")
    return reason if sep else text


def _intrinsics(rs_intr) -> Intrinsics:
    model = _DISTORTION.get(_name(rs_intr.model), _name(rs_intr.model))
    # librealsense always carries five coefficients; an undistorted stream has none
    coeffs = () if model == "none" else tuple(_f32(c) for c in rs_intr.coeffs)
    return Intrinsics(
        width=int(rs_intr.width),
        height=int(rs_intr.height),
        fx=_f32(rs_intr.fx),
        fy=_f32(rs_intr.fy),
        cx=_f32(rs_intr.ppx),
        cy=_f32(rs_intr.ppy),
        model=model,
        coeffs=coeffs,
    )


def _check_mode(field: str, value: Any) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
        raise ConfigError(field, f"expected a positive integer, got {value!r}")
    return int(value)


class FrameFilter:
    """Which framesets a read hands out, and the ``seq`` and ``stamp_ns`` they get.

    One per camera; :meth:`new_session` at every open. A frameset is taken by its colour
    and depth frame numbers and the colour's device stamp (ns, as the device gave it):

    - ``paired`` sessions (non-real-time playback, which may hand a frameset out again
      or pair one frame's depth with another's colour) take only framesets whose depth
      and colour numbers are equal. Elsewhere the syncer's pairing is taken as it is: a
      D435/D455's colour sensor counts its frames apart from the depth sensor.
    - A frameset is new when its colour (number, stamp) and its depth number are past
      the last one handed out; otherwise it is ``repeated`` (or, for a colour past and a
      depth not, a stale depth: ``unpaired``).
    - ``carry`` (playback): that memory is kept across sessions, so a reopened recording,
      which plays its start again, hands nothing out twice; with ``loop``, numbers that
      start again are the next pass and ``seq`` / ``stamp_ns`` go on by one pass (its
      frame count and time span plus ``period_ns``).
    - Without ``carry`` (a live camera) each session starts afresh: after an unplug or
      USB reset the device counts from about 0 again, and those frames are new. ``seq``
      still increases across sessions (an offset is added where the counter went back);
      ``stamp_ns`` is the device's (its clock may start again too). Within a session a
      colour number below the last one, or (where numbers need not be equal) a depth
      number below the last one, is that counter starting again, likewise.
    """

    def __init__(self, *, carry: bool, loop: bool = False) -> None:
        self.carry = carry
        self.loop = loop
        self.paired = False
        self.period_ns = 0
        self.last: tuple[int, int, int] | None = None  # (colour no, depth no, stamp_ns) as given
        self.first: tuple[int, int] | None = None  # loop: (colour no, stamp_ns) of the first
        self.max: tuple[int, int] | None = None  # loop: the last of the recording seen
        self.seq_offset = 0
        self.stamp_offset_ns = 0
        self.passes = 0  # loop: passes completed
        self.last_seq: int | None = None

    def new_session(self, *, paired: bool, period_ns: int) -> None:
        """A new open: ``paired`` as above; ``period_ns`` one frame period (loop arithmetic)."""
        self.paired, self.period_ns = paired, period_ns
        if not self.carry:
            self.last = None
            self.first = self.max = None

    def take(self, color_no: int, depth_no: int, stamp_ns: int) -> tuple[int, int] | str:
        """``(seq, stamp_ns)`` for a new frameset, or why it is not handed out:
        ``"unpaired"`` or ``"repeated"``."""
        if self.paired and depth_no != color_no:
            return "unpaired"
        raw = (color_no, stamp_ns)
        new_pass = False
        if (
            not self.carry
            and self.last is not None
            and (color_no < self.last[0] or (not self.paired and depth_no < self.last[1]))
        ):
            # live: librealsense hands a camera's frame out once, so a lower number is its
            # counter starting again (a firmware or USB reset without a reopen). Either one:
            # a D435/D455's depth and colour sensors count apart and may restart apart, and a
            # depth counter that went back would otherwise make every frameset "unpaired"
            # until it passed its old number (FrameTimeout for as long)
            self.last = None
        if self.last is not None:
            last_c, last_d, last_stamp = self.last
            if raw <= (last_c, last_stamp):
                if not (self.loop and color_no < last_c):
                    return "repeated"
                if depth_no >= last_d:  # the new pass's colour beside the old pass's depth
                    return "unpaired"
                new_pass = True
            elif depth_no <= last_d:
                return "unpaired"  # a new colour beside a depth already handed out
        if new_pass:
            first = self.first or raw
            end = self.max or (self.last[0], self.last[2])
            self.seq_offset += end[0] - first[0] + 1
            self.stamp_offset_ns += end[1] - first[1] + self.period_ns
            self.passes += 1
        if self.first is None:
            self.first = raw
        self.last = (color_no, depth_no, stamp_ns)
        self.max = raw if self.max is None else max(self.max, raw)
        seq = color_no + self.seq_offset
        if self.last_seq is not None and seq <= self.last_seq:
            # a live camera reopened with its counter started again: go on upwards
            self.seq_offset += self.last_seq + 1 - seq
            seq = self.last_seq + 1
        self.last_seq = seq
        return seq, stamp_ns + self.stamp_offset_ns


class RealSenseCamera(RGBDCamera):
    """An Intel RealSense D405 (D400 family), live or from a ``.db3`` recording.

    Config (all optional; a bad value raises ``ConfigError("camera.<key>", ...)``):
        serial: the camera's serial number (string or integer); None takes the only
            one attached (with several attached, ``DeviceNotFound`` lists them).
        width, height, fps: the mode of both streams (default 848x480 at 30 fps live;
            with ``playback``, None takes the recording's and a value must match it).
        playback: path of a rosbag2 ``.db3`` recording to play instead of a camera.
        realtime: playback paced at the recorded rate (True, like the camera: a slow
            reader misses frames) or every frame as fast as it is read (False).
        loop: playback starts again at the end (``stamp_ns`` and ``seq`` go on
            increasing across passes); False: the recording ends (see :meth:`read`).
        frame_id: the colour optical frame's name.
        align: ``auto`` (rs.align unless depth and colour are already registered) or
            ``always`` (rs.align whatever the streams).
        visual_preset: live only: a D400 depth preset (:data:`VISUAL_PRESETS`) set at
            open; one the camera does not offer is a ``ConfigError`` at open that lists
            those it does. None leaves the camera's own. (A D405 has no IR projector, so there is no
            emitter option to set.)
    """

    type_name = "realsense"

    def __init__(
        self,
        name: str = "camera",
        serial: str | int | None = None,
        width: int | None = None,
        height: int | None = None,
        fps: int | None = None,
        playback: str | os.PathLike | None = None,
        realtime: bool = True,
        loop: bool = False,
        frame_id: str = "d405_color_optical_frame",
        align: str = "auto",
        visual_preset: str | None = None,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError("camera.name", f"expected a non-empty string, got {name!r}")
        super().__init__(name=name)
        if serial is not None:
            if isinstance(serial, bool) or not isinstance(serial, (str, int)) or not str(serial).strip():
                raise ConfigError("camera.serial", f"expected the camera's serial number, got {serial!r}")
            serial = str(serial).strip()
        if playback is not None:
            if not isinstance(playback, (str, os.PathLike)) or not os.fspath(playback):
                raise ConfigError(
                    "camera.playback", f"expected the path of a .db3 recording, got {playback!r}"
                )
            playback = os.fspath(playback)
            if serial is not None:
                raise ConfigError(
                    "camera.serial", "not used with camera.playback (the recording is the device)"
                )
            if visual_preset is not None:
                raise ConfigError(
                    "camera.visual_preset", "not used with camera.playback (its options are recorded)"
                )
        self.serial: str | None = serial
        self.playback: str | None = playback
        self.width = _check_mode("camera.width", width)
        self.height = _check_mode("camera.height", height)
        self.fps = _check_mode("camera.fps", fps)
        if (self.width is None) != (self.height is None):
            raise ConfigError("camera.width", "give camera.width and camera.height together")
        for key, value in (("realtime", realtime), ("loop", loop)):
            if not isinstance(value, bool):
                raise ConfigError(f"camera.{key}", f"expected true or false, got {value!r}")
        self.realtime = realtime
        self.loop = loop
        if not isinstance(frame_id, str) or not frame_id:
            raise ConfigError("camera.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.frame_id = frame_id
        if align not in ALIGN_MODES:
            raise ConfigError("camera.align", f"expected one of {', '.join(ALIGN_MODES)}, got {align!r}")
        self.align = align
        if visual_preset is not None and visual_preset not in VISUAL_PRESETS:
            raise ConfigError(
                "camera.visual_preset",
                f"unknown preset {visual_preset!r} (one of {', '.join(VISUAL_PRESETS)})",
            )
        self.visual_preset = visual_preset

        self._pipe = None
        self._align = None  # rs.align, or None where the streams are registered
        self._playback = None  # rs.playback of the open recording
        self._ctx = None
        self._device_info: dict[str, Any] = {}
        self._intrinsics: Intrinsics | None = None
        self._depth_scale = 0.0
        self._color_format = "rgb8"
        self._domain: str | None = None
        # what was handed out: kept across close/open for a recording, per session live
        self._filter = FrameFilter(carry=playback is not None, loop=loop)
        self._ended = False  # a non-looping recording was played to its end
        self._catching_up = False  # real-time playback skips what was read before a reopen
        self._stopped_since: float | None = None  # monotonic time playback was first seen stopped
        #: framesets taken and not handed out: ``repeated`` (seen before), ``unpaired``
        #: (depth and colour frame numbers differ); ``delivered``: frames read() returned
        self.counts = {"delivered": 0, "repeated": 0, "unpaired": 0}

    # ------------------------------------------------------------------ open / close

    @property
    def made_on_read(self) -> bool:
        """Non-real-time playback waits for its reader, frame by frame: read on demand so
        that every recorded frame is processed. A camera and real-time playback stream."""
        return self.playback is not None and not self.realtime

    def _do_open(self) -> None:
        rs = _rs()
        if self.playback is not None:
            self._open_playback(rs)
        else:
            self._open_live(rs)

    def _open_playback(self, rs) -> None:
        path = self.playback
        assert path is not None
        if self._ended:
            raise DeviceNotFound(
                f"camera.playback: {path} was played to its end ({self.counts['delivered']} frames; "
                "camera.loop is false); set camera.loop: true to play it again"
            )
        if not os.path.isfile(path):
            what = "is a directory" if os.path.isdir(path) else "no such file"
            raise DeviceNotFound(f"camera.playback: cannot play {path}: {what}")
        if not path.endswith(".db3"):
            raise DeviceNotFound(
                f"camera.playback: cannot play {path}: not a .db3 file (librealsense 2.59 reads rosbag2 .db3)"
            )
        pipe, cfg = rs.pipeline(), rs.config()
        # after a reopen, run through what was read before at full speed (see _frameset)
        self._catching_up = self.realtime and self._filter.last is not None
        try:
            cfg.enable_device_from_file(path, repeat_playback=self.loop)
            # the pace is set on the resolved device before it starts: set after start, a
            # playback that began in real time may already have lost its first frame
            playback = cfg.resolve(rs.pipeline_wrapper(pipe)).get_device().as_playback()
            playback.set_real_time(self.realtime and not self._catching_up)
            # paused until the streams are read out: nothing plays (and nothing is lost)
            # while this thread is busy with them
            playback.pause()
            profile = pipe.start(cfg)
        except RuntimeError as e:
            raise DeviceNotFound(f"camera.playback: cannot play {path}: {_reason(e)}") from None
        try:
            playback = profile.get_device().as_playback()
            self._setup_streams(rs, profile, f"camera.playback: {path}")
            playback.resume()
        except BaseException:
            pipe.stop()
            raise
        self._pipe, self._playback = pipe, playback
        self._stopped_since = None

    def _open_live(self, rs) -> None:
        ctx = _live_context(rs)
        try:
            devices = list(ctx.query_devices())
        except RuntimeError as e:
            raise DeviceNotFound(f"camera.serial: cannot list RealSense cameras: {_reason(e)}") from None
        serials = [d.get_info(rs.camera_info.serial_number) for d in devices]
        found = ", ".join(serials) if serials else "none"
        if self.serial is None:
            if not serials:
                raise DeviceNotFound(
                    "camera.serial: no RealSense camera attached (found: none); plug one in, or set "
                    "camera.playback to play a recording"
                )
            if len(serials) > 1:
                raise DeviceNotFound(
                    f"camera.serial: {len(serials)} RealSense cameras attached (found: {found}); "
                    "name one in camera.serial"
                )
            serial = serials[0]
        else:
            if self.serial not in serials:
                raise DeviceNotFound(
                    f"camera.serial: no RealSense with serial {self.serial} (found: {found})"
                )
            serial = self.serial
        w, h = self.width or DEFAULT_WIDTH, self.height or DEFAULT_HEIGHT
        fps = self.fps or DEFAULT_FPS
        pipe, cfg = rs.pipeline(ctx), rs.config()
        cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.depth, w, h, rs.format.z16, fps)
        cfg.enable_stream(rs.stream.color, w, h, rs.format.rgb8, fps)
        if not cfg.can_resolve(rs.pipeline_wrapper(pipe)):
            raise ConfigError(
                "camera.width", f"RealSense {serial} has no depth z16 + colour rgb8 mode {w}x{h} at {fps} fps"
            )
        try:
            profile = pipe.start(cfg)
        except RuntimeError as e:  # taken by another process, or gone meanwhile
            raise DeviceNotFound(
                f"camera.serial: RealSense {serial} cannot be started: {_reason(e)}"
            ) from None
        try:
            if self.visual_preset is not None:
                self._set_visual_preset(rs, profile.get_device().first_depth_sensor(), serial)
            self._setup_streams(rs, profile, f"camera.serial: RealSense {serial}")
        except BaseException:
            pipe.stop()
            raise
        self._ctx, self._pipe, self._playback = ctx, pipe, None

    def _set_visual_preset(self, rs, sensor, serial: str) -> None:
        """Set ``visual_preset`` on the depth sensor; ``ConfigError`` naming the presets the
        device offers where it is not one of them (the set differs by model and firmware)."""
        offered = _visual_presets(rs, sensor)
        if self.visual_preset not in offered:
            names = ", ".join(offered) if offered else "none"
            raise ConfigError(
                "camera.visual_preset",
                f"RealSense {serial} has no preset {self.visual_preset!r} (it offers: {names})",
            )
        try:
            sensor.set_option(rs.option.visual_preset, offered[self.visual_preset])
        except RuntimeError as e:
            raise ConfigError(
                "camera.visual_preset", f"RealSense {serial} refused {self.visual_preset!r}: {_reason(e)}"
            ) from None

    def _setup_streams(self, rs, profile, where: str) -> None:
        """Read the streams' profiles, intrinsics and depth scale; choose how to align.
        ``where`` starts a ``DeviceNotFound`` message for a device that lacks a stream."""
        streams = {}
        for s in profile.get_streams():
            if s.stream_type() in (rs.stream.depth, rs.stream.color) and s.stream_type() not in streams:
                streams[s.stream_type()] = s.as_video_stream_profile()
        for kind, label in ((rs.stream.depth, "depth"), (rs.stream.color, "colour")):
            if kind not in streams:
                raise DeviceNotFound(f"{where} has no {label} stream")
        depth, color = streams[rs.stream.depth], streams[rs.stream.color]
        if depth.format() != rs.format.z16:
            raise DeviceNotFound(f"{where}: depth is {_name(depth.format())}, not z16")
        color_format = _name(color.format())
        if color_format not in ("rgb8", "bgr8", "rgba8", "bgra8"):
            raise DeviceNotFound(
                f"{where}: colour is {color_format}; harvestd reads rgb8, bgr8, rgba8, bgra8"
            )
        k = _intrinsics(color.get_intrinsics())
        if self.width is not None and (k.width, k.height) != (self.width, self.height):
            raise DeviceNotFound(
                f"{where}: colour is {k.width}x{k.height}, not camera.width x camera.height "
                f"{self.width}x{self.height}"
            )
        if self.fps is not None and color.fps() != self.fps:
            raise DeviceNotFound(f"{where}: colour runs at {color.fps()} fps, not camera.fps {self.fps}")
        sensor = profile.get_device().first_depth_sensor()
        scale = _f32(sensor.get_depth_scale())
        if not (scale > 0 and math.isfinite(scale)):
            raise DeviceNotFound(f"{where}: depth sensor reports depth scale {scale}")
        registered = _registered(depth, color)
        self._align = None if (self.align == "auto" and registered) else rs.align(rs.stream.color)
        self._intrinsics, self._depth_scale, self._color_format = k, scale, color_format
        # only non-real-time playback (and a real-time one catching up after a reopen, which
        # runs unpaced) needs depth and colour numbers equal: see FrameFilter
        self._filter.new_session(
            paired=self.playback is not None and (not self.realtime or self._catching_up),
            period_ns=round(1e9 / color.fps()) if color.fps() > 0 else 0,
        )
        dev = profile.get_device()
        info = {}
        for key, field in (
            ("model", "name"),
            ("serial", "serial_number"),
            ("firmware", "firmware_version"),
            ("usb_type", "usb_type_descriptor"),
            ("product_line", "product_line"),
        ):
            cinfo = getattr(rs.camera_info, field)
            info[key] = dev.get_info(cinfo) if dev.supports(cinfo) else None
        info["streams"] = [
            f"depth {depth.width()}x{depth.height()} {_name(depth.format())} @ {depth.fps()} fps",
            f"color {color.width()}x{color.height()} {color_format} @ {color.fps()} fps",
        ]
        info["aligned_by"] = "rs.align" if self._align is not None else "registered streams (no rs.align)"
        self._device_info = info

    def _do_close(self) -> None:
        pipe, self._pipe, self._playback, self._ctx = self._pipe, None, None, None
        self._align = None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:  # a device that went away may refuse to stop
                pass

    def _info(self) -> dict[str, Any]:
        return {
            **self._device_info,
            "recording": self.playback,
            "realtime": self.realtime if self.playback else None,
            "loop": self.loop if self.playback else None,
            "passes_completed": self._filter.passes if self.playback else None,
            "frame_id": self.frame_id,
            "intrinsics": None if self._intrinsics is None else self._intrinsics.to_dict(),
            "depth_scale": self._depth_scale or None,
            "timestamp_domain": self._domain,
            "counts": dict(self.counts),
        }

    # ------------------------------------------------------------------ reading

    def _read(self, timeout_s: float) -> RGBDFrame:
        """The next new frameset, within ``timeout_s``.

        ``FrameTimeout`` when none arrives in time; ``DeviceDisconnected`` when the camera
        was unplugged, or when a non-looping recording has played to its end ("end of
        recording"; reopening it then raises ``DeviceNotFound``, so the service backs off
        and says why instead of replaying it); ``FrameRejected`` for a frameset whose
        images do not fit the stream's size or that librealsense fails to read or align
        (the camera stays open).
        """
        if self._ended:
            raise DeviceDisconnected(self._end_text())
        assert self._pipe is not None
        deadline = time.monotonic() + max(timeout_s, 0.0)
        while True:
            left = deadline - time.monotonic()
            # playback is polled in slices, to see its end at once; live waits it all out
            wait = min(left, _SLICE_S) if self._playback is not None else left
            try:
                ok, fs = self._pipe.try_wait_for_frames(max(1, round(wait * 1000)))
            except RuntimeError as e:
                raise DeviceDisconnected(f"{self.name}: RealSense stream failed: {_reason(e)}") from None
            if ok:
                self._stopped_since = None
                frame = self._frameset(fs)
                if frame is not None:
                    return frame
            elif self._playback is not None:
                # the end: the playback stopped and nothing came for _END_S (the last
                # frameset may still be in the syncer; and a playback that has only just
                # started may say "stopped" for a moment)
                now = time.monotonic()
                if not self._playback_stopped():
                    self._stopped_since = None
                elif self._stopped_since is None:
                    self._stopped_since = now
                elif now - self._stopped_since >= _END_S:
                    self._ended = True
                    raise DeviceDisconnected(self._end_text())
            if time.monotonic() >= deadline:
                break
        if self._playback is None and not self._still_attached():
            raise DeviceDisconnected(
                f"{self.name}: RealSense {self._device_info.get('serial')} was unplugged; close and reopen"
            )
        raise FrameTimeout(f"{self.name}: no frameset within {timeout_s} s")

    def _end_text(self) -> str:
        return (
            f"camera.playback: end of recording {self.playback} ({self.counts['delivered']} frames; "
            "camera.loop is false)"
        )

    def _playback_stopped(self) -> bool:
        rs = _rs()
        return self._playback.current_status() == rs.playback_status.stopped

    def _still_attached(self) -> bool:
        rs = _rs()
        serial = self._device_info.get("serial")
        try:
            return serial in [d.get_info(rs.camera_info.serial_number) for d in self._ctx.query_devices()]
        except RuntimeError:
            return False

    def _frameset(self, fs) -> RGBDFrame | None:
        """The frame of frameset ``fs``, or None for one that must not be handed out.

        ``FrameRejected`` where librealsense fails on the frameset (a RuntimeError from
        reading its frames or from ``rs.align``) or its images do not fit the stream."""
        host_stamp_ns = time.time_ns()
        number: int | None = None
        try:
            depth_f, color_f = fs.get_depth_frame(), fs.get_color_frame()
            if not depth_f or not color_f:
                self.counts["unpaired"] += 1
                return None
            number = int(color_f.get_frame_number())
            taken = self._filter.take(
                number, int(depth_f.get_frame_number()), round(color_f.get_timestamp() * 1e6)
            )
            if isinstance(taken, str):
                self.counts[taken] += 1
                return None
            seq, stamp_ns = taken
            if self._catching_up:  # reopened in real time: now past what was read, pace again
                self._catching_up = False
                self._filter.paired = False
                self._playback.set_real_time(True)
            self._domain = _name(color_f.get_frame_timestamp_domain())
            if self._align is not None:
                aligned = self._align.process(fs)
                depth_f, color_f = aligned.get_depth_frame(), aligned.get_color_frame()
            depth = np.asanyarray(depth_f.get_data())
            color = np.asanyarray(color_f.get_data())
        except RuntimeError as e:
            # one frameset librealsense cannot read or align, not a lost device
            what = "a frameset" if number is None else f"frame {number}"
            raise FrameRejected(f"{self.name}: {what}: librealsense failed on it: {_reason(e)}") from None
        k = self._intrinsics
        assert k is not None
        channels = 4 if self._color_format in ("rgba8", "bgra8") else 3
        if depth.shape != (k.height, k.width) or color.shape != (k.height, k.width, channels):
            raise FrameRejected(
                f"{self.name}: frame {number}: depth {depth.shape}, colour {color.shape} do not fit "
                f"the {k.width}x{k.height} stream"
            )
        if self._color_format.startswith("bgr"):
            color = color[..., 2::-1]
        elif channels == 4:
            color = color[..., :3]
        self.counts["delivered"] += 1
        return RGBDFrame(
            # one copy out of librealsense's buffers (it reuses them), also of a BGR view
            color=np.array(color, dtype=np.uint8, order="C", copy=True),
            depth=np.array(depth, dtype=np.uint16, copy=True),
            depth_scale=self._depth_scale,
            intrinsics=k,
            stamp_ns=stamp_ns,
            host_stamp_ns=host_stamp_ns,
            seq=seq,
            frame_id=self.frame_id,
        )


def _live_context(rs):
    """The librealsense context a live open lists and opens cameras in (one place, so
    that a test can hand the live path a context holding a recording as its camera)."""
    return rs.context()


def _visual_presets(rs, sensor) -> dict[str, float]:
    """The depth sensor's visual presets, ``{config name: option value}`` in the
    device's order (``"High Accuracy"`` -> ``high_accuracy``); empty where it has none."""
    option = rs.option.visual_preset
    try:
        if not sensor.supports(option):
            return {}
        r = sensor.get_option_range(option)
    except RuntimeError:
        return {}
    offered: dict[str, float] = {}
    steps = round((r.max - r.min) / r.step) if r.step > 0 else 0
    for i in range(min(steps, 255) + 1):
        value = r.min + i * r.step
        try:
            text = sensor.get_option_value_description(option, value)
        except RuntimeError:
            text = None
        if not text:  # no description: librealsense's own name for the value
            try:
                text = _name(rs.rs400_visual_preset(int(value)))
            except (ValueError, TypeError):
                continue
            if text == "???":  # a value librealsense has no name for
                continue
        offered["_".join(str(text).lower().split())] = float(value)
    return offered


def _name(enum_value: Any) -> str:
    """``rs.format.z16`` -> ``"z16"``."""
    return str(enum_value).rsplit(".", 1)[-1]


def _registered(depth, color) -> bool:
    """True when depth already lies on the colour pixels: identity extrinsics and the
    same intrinsics (a D405's colour comes from its left imager)."""
    try:
        ext = depth.get_extrinsics_to(color)
    except RuntimeError:
        return False
    rotation = np.asarray(ext.rotation, dtype=np.float64)
    translation = np.asarray(ext.translation, dtype=np.float64)
    if not (np.allclose(rotation, np.eye(3).ravel(), atol=1e-6) and np.allclose(translation, 0.0, atol=1e-6)):
        return False
    a, b = depth.get_intrinsics(), color.get_intrinsics()
    return (a.width, a.height, a.fx, a.fy, a.ppx, a.ppy, a.model) == (
        b.width,
        b.height,
        b.fx,
        b.fy,
        b.ppx,
        b.ppy,
        b.model,
    ) and list(a.coeffs) == list(b.coeffs)
