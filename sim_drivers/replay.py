"""``ReplayCamera``: plays back a recording that ``service.record`` wrote (config
``camera: {type: replay, path: DIR}``; the format is ``drivers/recording.py``).

Any camera's frames replay so: a session recorded on a robot (a D405, a ZED, an OAK)
runs through this machine's pipeline exactly as it ran there, colour and depth bit for
bit, each frame with the pose it was processed with (``service.camera_pose: driver``
uses it, as the simulator's). ``host_stamp_ns`` is the time of the read, as a live
camera's is; the device stamps and sequence numbers are the recording's.

Config:
    path: the session folder (``<service.record.dir>/<YYYYmmdd-HHMMSS>-<camera>``).
    realtime: False (default): each read returns the next frame at once, and the
        service reads one each time the pipeline is ready (``service.capture: auto``),
        so that every recorded frame is processed; True: frames come at the pace of
        their device stamps, and those not read in time are skipped, as a streaming
        camera's are.
    loop: play the recording again after its last frame (stamps and sequence numbers
        go on increasing, so no frame is ever returned twice); else a read after the
        last frame waits out its timeout and raises ``FrameTimeout`` saying the
        recording has ended.
    start, n_frames: play the frames ``start .. start + n_frames - 1`` only.

A frame whose image is missing or damaged raises ``FrameRejected`` (the service counts
it and reads on); lines of the index that could not be read are skipped, counted in
``info()["lines_skipped"]``.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

from drivers.errors import ConfigError, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.recording import Recording, RecordingError, open_recording
from drivers.types import RGBDFrame
from sim_drivers.validate import check_bool, check_int


class ReplayCamera(RGBDCamera):
    """A recorded session played back (module docstring)."""

    type_name = "replay"

    def __init__(
        self,
        name: str = "camera",
        path: str | None = None,
        realtime: bool = False,
        loop: bool = False,
        start: int = 0,
        n_frames: int | None = None,
    ) -> None:
        super().__init__(name)
        if not isinstance(path, str) or not path:
            raise ConfigError("camera.path", "the recording's session folder is needed (a path)")
        self.path = path
        self.realtime = check_bool("camera.realtime", realtime)
        self.loop = check_bool("camera.loop", loop)
        self.start = check_int("camera.start", start, 0)
        self.n_frames = None if n_frames is None else check_int("camera.n_frames", n_frames, 1)
        self._rec: Recording | None = None
        self._entries: list = []
        self._next = 0  # index into _entries of the next frame, counting every loop
        self._anchor = 0.0
        self._span = 0  # one pass's length on the device clock, plus one frame period
        self.frames_played = 0
        self.frames_skipped = 0

    @property
    def made_on_read(self) -> bool:
        """Not in real time, a read takes the next frame whenever it comes: read on
        demand, every frame is processed. In real time frames stream like a device's."""
        return not self.realtime

    def _do_open(self) -> None:
        try:
            rec = open_recording(self.path)
        except RecordingError as e:
            raise DeviceNotFound(f"{self.name}: {e}") from None
        entries = rec.entries[self.start :]
        if self.n_frames is not None:
            entries = entries[: self.n_frames]
        if not entries:
            raise DeviceNotFound(
                f"{self.name}: {self.path}: camera.start {self.start} is past its {len(rec.entries)} frames"
            )
        self._rec, self._entries = rec, entries
        self._next = 0
        self._anchor = time.monotonic()
        first, last = entries[0].stamp_ns, entries[-1].stamp_ns
        period = (last - first) // (len(entries) - 1) if len(entries) > 1 else 33_333_333
        self._span = last - first + max(period, 1)

    def _do_close(self) -> None:
        self._rec = None

    def _info(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "model": "replay",
            "path": self.path,
            "realtime": self.realtime,
            "loop": self.loop,
        }
        if self._rec is not None:
            cam = self._rec.header.get("camera", {})
            out.update(
                serial=str(cam.get("serial", "")),
                recorded=cam,
                created=self._rec.header.get("created"),
                frames=len(self._entries),
                lines_skipped=self._rec.skipped,
                frame_id=self._entries[0].frame_id,
                intrinsics=self._entries[0].intrinsics.to_dict(),
            )
        return out

    def _read(self, timeout_s: float) -> RGBDFrame:
        assert self._rec is not None
        n = len(self._entries)
        k = self._next
        if self.realtime:
            # the frame due now: the device clock runs from the first frame's stamp
            now = time.monotonic()
            span = self._span
            first = self._entries[0].stamp_ns

            def due_ns(j: int) -> float:
                return (j // n) * span + self._entries[j % n].stamp_ns - first

            elapsed_ns = (now - self._anchor) * 1e9
            while (self.loop or k + 1 < n) and due_ns(k + 1) <= elapsed_ns:
                k += 1
            self.frames_skipped += k - self._next  # k itself is due: this read does not time out
            if k < n or self.loop:
                wait = due_ns(k) / 1e9 - (now - self._anchor)
                if wait > timeout_s:
                    time.sleep(max(timeout_s, 0.0))
                    raise FrameTimeout(f"{self.name}: no frame within {timeout_s} s (the recording's pace)")
                if wait > 0:
                    time.sleep(wait)
        if k >= n and not self.loop:
            time.sleep(max(timeout_s, 0.0))
            raise FrameTimeout(
                f"{self.name}: end of recording {self.path} ({n} frames played; "
                "camera.loop: true plays it again)"
            )
        self._next = k + 1
        entry = self._entries[k % n]
        try:
            frame = self._rec.load(entry)
        except RecordingError as e:
            raise FrameRejected(f"{self.name}: {e}") from None
        self.frames_played += 1
        turn = k // n
        if turn:  # a later pass: on after the last pass's stamps and numbers
            seqs = self._entries[-1].seq - self._entries[0].seq + 1
            frame = replace(frame, stamp_ns=frame.stamp_ns + turn * self._span, seq=frame.seq + turn * seqs)
        return replace(frame, host_stamp_ns=time.time_ns())
