"""harvestd's own recordings of RGB-D frames: what ``service.record`` writes and the
``replay`` camera (``sim_drivers/replay.py``) plays back.

A recording is one folder per service session::

    <service.record.dir>/<YYYYmmdd-HHMMSS>-<camera>/
        recording.json      {"schema": "harvestd.recording/1", "camera": ..., "created": ...}
        frames.jsonl        one JSON object per frame, in the order written
        000000.png          colour (8-bit RGB, stored as PNG)
        000000_depth.png    depth (16-bit PNG, the driver's units; 0 = no measurement)
        ...
        targets.jsonl       the targets message published for each frame (service.record)
        arm_events.jsonl    the arm client's events heard while recording (service.record)
        config.yaml         the service's config, every field (service.record)

A line of ``frames.jsonl`` holds everything else of the :class:`~drivers.types.RGBDFrame`:
``seq``, ``stamp_ns``, ``host_stamp_ns``, ``frame_id``, ``depth_scale``, the
``intrinsics`` and ``T_world_camera`` (16 numbers row-major, or null), with the two
file names. PNG is lossless and JSON writes floats so that they read back to the same
bits, so a replayed frame equals the recorded one exactly. The images are written
before their line, and the line is flushed whole: a session cut off (power lost, the
service killed) leaves at most an image without a line, or a last line cut short,
which the reader skips and counts.

The format needs numpy and OpenCV only (no vendor SDK): any camera's frames can be
recorded, and a recording made on a robot replays on any machine.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from drivers.types import Intrinsics, RGBDFrame

SCHEMA = "harvestd.recording/1"
HEADER = "recording.json"
INDEX = "frames.jsonl"
TARGETS = "targets.jsonl"
ARM_EVENTS = "arm_events.jsonl"
CONFIG = "config.yaml"


class RecordingError(Exception):
    """A recording that cannot be read, or written, with what is wrong and where."""


def session_dir(parent: str | Path, camera: str, now: float | None = None) -> Path:
    """A new session folder's path under ``parent``: ``<YYYYmmdd-HHMMSS>-<camera>``, with
    ``-2``, ``-3``, ... when a folder of that name is there already (not created)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(time.time() if now is None else now))
    base = Path(parent) / f"{stamp}-{camera}"
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


#: frames between two looks at the file system's free space
FREE_CHECK_EVERY = 16


class RecordingWriter:
    """Writes frames into a new session folder (created by the constructor).

    ``max_frames`` and ``max_bytes`` bound the session, and ``min_free_bytes`` the
    space it leaves on its file system (checked before the first frame and every
    :data:`FREE_CHECK_EVERY` frames after): :meth:`write` returns False and writes
    nothing once any is reached (``full`` says which). Errors of the file system (a
    full disk, a folder made read-only) raise :class:`RecordingError`.
    """

    def __init__(
        self,
        path: str | Path,
        camera: dict[str, Any],
        max_frames: int | None = None,
        max_bytes: int | None = None,
        min_free_bytes: int | None = None,
    ) -> None:
        self.path = Path(path)
        self.max_frames = max_frames
        self.max_bytes = max_bytes
        self.min_free_bytes = min_free_bytes
        self._low_space: str | None = None
        self.frames = 0
        self.bytes = 0
        self._lines: dict[str, Any] = {}  # targets.jsonl, arm_events.jsonl, opened when first written
        self._seqs: set[int] = set()  # the frames written
        try:
            self.path.mkdir(parents=True, exist_ok=False)
            header = {"schema": SCHEMA, "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "camera": camera}
            (self.path / HEADER).write_text(json.dumps(header, indent=1, default=str) + "\n")
            self._index = open(self.path / INDEX, "a", encoding="utf-8")  # noqa: SIM115 (closed in close())
        except OSError as e:
            raise RecordingError(f"{self.path}: cannot start a recording: {e.strerror or e}") from None

    @property
    def full(self) -> str | None:
        """Why no more frames are written (None: they are)."""
        if self.max_frames is not None and self.frames >= self.max_frames:
            return f"{self.frames} frames (max_frames)"
        if self.max_bytes is not None and self.bytes >= self.max_bytes:
            return f"{self.bytes / 1e6:.0f} MB (max_mb)"
        return self._low_space

    def _check_space(self) -> None:
        if self.min_free_bytes is None or self._low_space or self.frames % FREE_CHECK_EVERY:
            return
        try:
            free = shutil.disk_usage(self.path).free
        except OSError:
            return  # the write that follows says what is wrong
        if free < self.min_free_bytes:
            limit = self.min_free_bytes / 1e6
            self._low_space = f"{free / 1e6:.0f} MB left on its disk (min_free_mb {limit:g})"

    def write(self, frame: RGBDFrame) -> bool:
        """Append ``frame``; False (nothing written) when the session is full."""
        self._check_space()
        if self.full:
            return False
        k = self.frames
        color_name, depth_name = f"{k:06d}.png", f"{k:06d}_depth.png"
        ok_c, color_png = cv2.imencode(".png", cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        ok_d, depth_png = cv2.imencode(".png", frame.depth)
        if not (ok_c and ok_d):
            raise RecordingError(f"{self.path}: frame seq {frame.seq}: PNG encoding failed")
        T = frame.T_world_camera
        line = {
            "seq": int(frame.seq),
            "stamp_ns": int(frame.stamp_ns),
            "host_stamp_ns": int(frame.host_stamp_ns),
            "frame_id": frame.frame_id,
            "depth_scale": float(frame.depth_scale),
            "intrinsics": frame.intrinsics.to_dict(),
            "T_world_camera": None if T is None else [float(v) for v in np.asarray(T).reshape(16)],
            "color": color_name,
            "depth": depth_name,
        }
        text = json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n"
        try:
            (self.path / color_name).write_bytes(color_png.tobytes())
            (self.path / depth_name).write_bytes(depth_png.tobytes())
            self._index.write(text)
            self._index.flush()
        except (OSError, ValueError) as e:  # ValueError: written after close()
            why = getattr(e, "strerror", None) or e
            raise RecordingError(f"{self.path}: frame seq {frame.seq}: {why}") from None
        self.frames += 1
        self.bytes += len(color_png) + len(depth_png) + len(text)
        self._seqs.add(int(frame.seq))
        return True

    def write_text(self, name: str, text: str) -> None:
        """A file of the session beside its frames (``config.yaml``)."""
        try:
            (self.path / name).write_text(text)
        except OSError as e:
            raise RecordingError(f"{self.path / name}: {e.strerror or e}") from None

    def write_targets(self, msg: dict[str, Any]) -> None:
        """Append the targets message published for a recorded frame (one JSON line);
        a message for a frame this session did not write is left out."""
        if msg.get("seq") in self._seqs:
            self._append(TARGETS, msg)

    def write_event(self, msg: dict[str, Any]) -> None:
        """Append an arm client's event (one JSON line), whatever frame it is about."""
        self._append(ARM_EVENTS, msg)

    def _append(self, name: str, msg: dict[str, Any]) -> None:
        text = json.dumps(msg, separators=(",", ":"), allow_nan=False) + "\n"
        try:
            f = self._lines.get(name)
            if f is None:
                f = self._lines[name] = open(self.path / name, "a", encoding="utf-8")  # noqa: SIM115
            f.write(text)
            f.flush()
        except (OSError, ValueError) as e:
            why = getattr(e, "strerror", None) or e
            raise RecordingError(f"{self.path / name}: {why}") from None
        self.bytes += len(text)

    def close(self) -> None:
        for f in (self._index, *self._lines.values()):
            try:
                if f is not None:
                    f.close()
            except OSError:
                pass


@dataclass(frozen=True)
class FrameEntry:
    """One line of ``frames.jsonl``: a frame's fields without its images."""

    index: int
    seq: int
    stamp_ns: int
    host_stamp_ns: int
    frame_id: str
    depth_scale: float
    intrinsics: Intrinsics
    T_world_camera: np.ndarray | None
    color: str
    depth: str


@dataclass(frozen=True)
class Recording:
    """A session folder read back: its header and the frames' entries, in order.
    ``skipped`` counts lines that could not be read (a last line cut short, a line
    that is not a frame's), with ``problems`` saying which and why. ``targets`` maps a
    frame's ``seq`` to the targets message published for it (empty if none was kept);
    ``arm_events`` are the arm client's events heard while recording, in order."""

    path: Path
    header: dict[str, Any]
    entries: list[FrameEntry]
    skipped: int
    problems: list[str]
    targets: dict[int, dict[str, Any]]
    arm_events: list[dict[str, Any]]

    def load(self, entry: FrameEntry) -> RGBDFrame:
        """The frame of ``entry``, its images read; :class:`RecordingError` for an image
        that is missing, is not a PNG, or does not fit the entry's size."""
        h, w = entry.intrinsics.height, entry.intrinsics.width
        color = cv2.imread(str(self.path / entry.color), cv2.IMREAD_COLOR)
        depth = cv2.imread(str(self.path / entry.depth), cv2.IMREAD_UNCHANGED)
        where = f"{self.path.name}: frame {entry.index} (seq {entry.seq})"
        if color is None or depth is None:
            missing = entry.color if color is None else entry.depth
            raise RecordingError(f"{where}: {missing} is missing or not an image")
        if color.shape != (h, w, 3) or depth.shape != (h, w) or depth.dtype != np.uint16:
            raise RecordingError(
                f"{where}: images {color.shape} / {depth.shape} {depth.dtype} do not fit the "
                f"recorded {w}x{h} (colour 8-bit RGB, depth 16-bit)"
            )
        return RGBDFrame(
            color=cv2.cvtColor(color, cv2.COLOR_BGR2RGB),
            depth=depth,
            depth_scale=entry.depth_scale,
            intrinsics=entry.intrinsics,
            stamp_ns=entry.stamp_ns,
            host_stamp_ns=entry.host_stamp_ns,
            seq=entry.seq,
            frame_id=entry.frame_id,
            T_world_camera=entry.T_world_camera,
        )


def _entry(index: int, d: Any) -> FrameEntry:
    if not isinstance(d, dict):
        raise ValueError("not a JSON object")
    T = d["T_world_camera"]
    if T is not None:
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (16,) or not np.all(np.isfinite(T)):
            raise ValueError("T_world_camera is not 16 finite numbers")
        T = T.reshape(4, 4)
    k = d["intrinsics"]
    intr = Intrinsics(
        int(k["width"]),
        int(k["height"]),
        float(k["fx"]),
        float(k["fy"]),
        float(k["cx"]),
        float(k["cy"]),
        str(k.get("model", "none")),
        tuple(float(c) for c in k.get("coeffs", ())),
    )
    for name in ("color", "depth"):
        if not isinstance(d[name], str) or os.sep in d[name] or d[name].startswith("."):
            raise ValueError(f"{name}: expected a file name in the session folder, got {d[name]!r}")
    scale = float(d["depth_scale"])
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"depth_scale must be a positive number, got {scale}")
    return FrameEntry(
        index,
        int(d["seq"]),
        int(d["stamp_ns"]),
        int(d["host_stamp_ns"]),
        str(d["frame_id"]),
        scale,
        intr,
        T,
        d["color"],
        d["depth"],
    )


def _lines(p: Path, name: str, problems: list[str], parse: Any, optional: bool = False) -> list[Any]:
    """``parse(k, obj)`` of each JSON line of ``p / name`` (``k`` counts the lines
    parsed); a line that does not parse is left out and said in ``problems``. A file
    that is not there is no line (``optional``), or raises ``OSError``."""
    if optional and not (p / name).is_file():
        return []
    out: list[Any] = []
    for number, text in enumerate((p / name).read_text(encoding="utf-8").split("\n"), start=1):
        if not text.strip():
            continue
        try:
            out.append(parse(len(out), json.loads(text)))
        except (ValueError, KeyError, TypeError) as e:
            problems.append(f"{name} line {number}: {e}")
    return out


def _targets_line(_k: int, msg: Any) -> dict[str, Any]:
    int(msg["seq"])
    if not isinstance(msg["targets"], list):
        raise TypeError("targets is not a list")
    return msg


def _event_line(_k: int, msg: Any) -> dict[str, Any]:
    if not isinstance(msg, dict) or "event" not in msg:
        raise ValueError("not an arm event")
    return msg


def sessions(parent: str | Path) -> list[Path]:
    """The session folders directly under ``parent`` (those with a ``recording.json``), sorted."""
    p = Path(parent)
    return sorted(q for q in p.iterdir() if (q / HEADER).is_file()) if p.is_dir() else []


def open_recording(path: str | Path) -> Recording:
    """Read a session folder's header and index (not its images).

    Raises :class:`RecordingError` for a path that is no recording (naming the
    sessions below it when it is their parent), a header of another schema, or an
    index with no frame in it."""
    p = Path(path)
    if not p.is_dir():
        raise RecordingError(f"{p}: no such folder")
    if not (p / HEADER).is_file():
        below = sessions(p)
        if below:
            names = ", ".join(q.name for q in below[-5:])
            raise RecordingError(
                f"{p}: a folder of {len(below)} recording(s), not one: name one of them (latest: {names})"
            )
        raise RecordingError(f"{p}: not a harvestd recording (no {HEADER})")
    try:
        header = json.loads((p / HEADER).read_text())
    except (OSError, ValueError) as e:
        raise RecordingError(f"{p / HEADER}: cannot be read: {e}") from None
    if not isinstance(header, dict) or header.get("schema") != SCHEMA:
        got = header.get("schema") if isinstance(header, dict) else header
        raise RecordingError(f"{p / HEADER}: schema {got!r}, expected {SCHEMA!r}")
    problems: list[str] = []
    try:
        entries = _lines(p, INDEX, problems, _entry)
    except OSError as e:
        raise RecordingError(f"{p / INDEX}: cannot be read: {e.strerror or e}") from None
    if not entries:
        raise RecordingError(f"{p}: no frame in {INDEX}" + (f" ({problems[0]})" if problems else ""))
    targets = {int(m["seq"]): m for m in _lines(p, TARGETS, problems, _targets_line, optional=True)}
    events = _lines(p, ARM_EVENTS, problems, _event_line, optional=True)
    return Recording(p, header, entries, len(problems), problems, targets, events)
