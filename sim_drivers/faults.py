"""Faults of a simulated camera, injected on request (config ``faults:``, all off by
default), deterministic for a seed, and every one counted.

Two kinds:

*Stream faults* take a frame: its sequence number is used up and never delivered, so
the ``seq`` gap shows it, like a real device's frame counter.

- ``drop``: the frame is lost (a USB packet drop); the read goes on to the next one.
- ``stall``: the device delivers nothing for ``duration_s``; a read that would have
  to wait past its timeout raises ``FrameTimeout`` like a real driver's, after
  waiting its timeout. The frames exposed during the stall are lost.
- ``disconnect``: at the frames listed in ``at`` and/or with probability ``prob`` per
  frame, the read raises ``DeviceDisconnected``; reads keep raising it and ``open()``
  raises ``DeviceNotFound`` until ``down_s`` seconds have passed, then the camera
  opens again and its sequence goes on.

*Content faults* change a delivered frame:

- ``zero_depth``: a few disk-shaped patches of depth 0 ("no measurement": what a
  ``uint16`` depth image can say about a lost region).
- ``nan_depth``: the device hands over *float* depth (as the ZED SDK does) with NaN
  patches, or, with ``truncated_prob``, a truncated transfer whose last rows are all
  NaN. A ``uint16`` ``RGBDFrame`` cannot hold NaN, so the driver converts the way a
  real one must (:func:`depth_units_from_float`: NaN, inf and non-positive values
  become 0, "no measurement"): small NaN patches arrive as zero patches. A frame
  whose NaN share reaches ``reject_fraction`` is corrupt: the driver rejects it and
  the read raises ``FrameRejected`` (the frame is taken, the camera stays open; the
  service counts it in ``frames_rejected`` and reads on).
- ``exposure``: auto-exposure jumps: the colour gain changes suddenly to a factor
  drawn log-uniformly from ``gain`` and holds for ``hold_frames`` frames.

Whether a fault hits frame ``seq`` is drawn from the frame's own random stream
(:data:`~sim_drivers.streams.STREAM_FAULT_DECISION`, one slot per fault), so turning
one fault on never changes where another strikes, and content faults are a pure
function of ``(seed, seq)``: ``frame_at(seq)`` shows them too. Stream faults happen
in ``read()`` only; ``at`` triggers on the first frame read at or after each listed
``seq``.

Counts (:attr:`FaultInjector.counts`): frames taken, per fault: ``dropped``,
``stalled``, ``disconnected``, ``rejected`` (see :data:`TAKEN`); events: ``stalls``,
``stall_timeouts``, ``reopen_refused``; delivered frames changed: ``zero_depth``,
``nan_depth``, ``exposure``.
"""

from __future__ import annotations

import math
import threading
from collections import OrderedDict, deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from drivers.errors import ConfigError
from sim_drivers.streams import STREAM_FAULT_CONTENT, STREAM_FAULT_DECISION, frame_rng
from sim_drivers.validate import check_int, check_mapping, check_number, check_range

FAULTS = ("drop", "stall", "disconnect", "zero_depth", "nan_depth", "exposure")

#: counters of frames a fault took (their seq is never delivered)
TAKEN = ("dropped", "stalled", "disconnected", "rejected")
#: counters of events and of delivered frames a fault changed
EVENTS = ("stalls", "stall_timeouts", "reopen_refused", "zero_depth", "nan_depth", "exposure")

# decision slots of the per-frame uniform draws (never renumber)
_SLOT = {
    "drop": 0,
    "stall": 1,
    "disconnect": 2,
    "zero_depth": 3,
    "nan_depth": 4,
    "exposure": 5,
    "truncated": 6,
}
_N_SLOTS = 8


@dataclass(frozen=True)
class Patches:
    """Disk-shaped patches: a count drawn uniformly from ``count`` (inclusive) and
    radii from ``radius_px`` (pixels), centres uniform over the image."""

    count: tuple[int, int] = (1, 4)
    radius_px: tuple[float, float] = (4.0, 24.0)

    def mask(self, rng: np.random.Generator, height: int, width: int) -> np.ndarray:
        """``(H, W)`` bool mask of the patches."""
        n = int(rng.integers(self.count[0], self.count[1] + 1))
        centres = rng.uniform((0, 0), (width, height), size=(n, 2))
        radii = rng.uniform(*self.radius_px, size=n)
        img = np.zeros((height, width), np.uint8)
        for (cu, cv), r in zip(centres, radii, strict=True):
            cv2.circle(img, (int(cu), int(cv)), max(1, round(r)), 1, thickness=-1)
        return img > 0


@dataclass(frozen=True)
class FaultConfig:
    """Validated fault settings (see the module docstring); probabilities are per frame,
    0 = off. ``seed`` defaults to the camera's."""

    seed: int = 0
    drop_prob: float = 0.0
    stall_prob: float = 0.0
    stall_s: float = 0.5
    disconnect_at: tuple[int, ...] = ()
    disconnect_prob: float = 0.0
    disconnect_down_s: float = 0.5
    zero_prob: float = 0.0
    zero_patches: Patches = Patches()
    nan_prob: float = 0.0
    nan_patches: Patches = Patches()
    nan_truncated_prob: float = 0.25
    nan_reject_fraction: float = 0.1
    exposure_prob: float = 0.0
    exposure_gain: tuple[float, float] = (0.4, 2.5)
    exposure_hold_frames: int = 8

    @property
    def enabled(self) -> tuple[str, ...]:
        """The faults switched on, in :data:`FAULTS` order."""
        on = {
            "drop": self.drop_prob > 0,
            "stall": self.stall_prob > 0,
            "disconnect": self.disconnect_prob > 0 or bool(self.disconnect_at),
            "zero_depth": self.zero_prob > 0,
            "nan_depth": self.nan_prob > 0,
            "exposure": self.exposure_prob > 0,
        }
        return tuple(k for k in FAULTS if on[k])


def faults_from_config(d: Mapping[str, Any] | None, field: str, seed: int) -> FaultConfig:
    """A validated :class:`FaultConfig` from a camera's ``faults:`` mapping;
    ``ConfigError`` naming ``<field>.<fault>.<key>``. A fault given as ``{}`` is on with
    its default probability. Keys::

        seed: N
        drop:       {prob: 0.02}
        stall:      {prob: 0.01, duration_s: 0.5}
        disconnect: {at: [seq, ...], prob: 0.0, down_s: 0.5}
        zero_depth: {prob: 0.05, patches: [1, 4], radius_px: [4, 24]}
        nan_depth:  {prob: 0.02, patches: [1, 4], radius_px: [4, 24],
                     truncated_prob: 0.25, reject_fraction: 0.1}
        exposure:   {prob: 0.02, gain: [0.4, 2.5], hold_frames: 8}
    """
    top = check_mapping(field, d, ("seed", *FAULTS))
    out: dict[str, Any] = {"seed": check_int(f"{field}.seed", top.get("seed", seed), 0, 2**63 - 1)}

    def section(name: str, keys: tuple[str, ...]) -> dict[str, Any] | None:
        if name not in top:
            return None
        return check_mapping(f"{field}.{name}", top[name] if top[name] is not None else {}, keys)

    def prob(name: str, s: dict[str, Any], default: float) -> float:
        return check_number(f"{field}.{name}.prob", s.get("prob", default), 0.0, 1.0)

    def patches(name: str, s: dict[str, Any]) -> Patches:
        lo, hi = check_range(f"{field}.{name}.patches", s.get("patches", [1, 4]), 1, 100)
        if lo != int(lo) or hi != int(hi):
            raise ConfigError(
                f"{field}.{name}.patches", f"expected two integers [min, max], got {s['patches']!r}"
            )
        radius = check_range(f"{field}.{name}.radius_px", s.get("radius_px", [4, 24]), 1.0, 10_000.0)
        return Patches((int(lo), int(hi)), radius)

    if (s := section("drop", ("prob",))) is not None:
        out["drop_prob"] = prob("drop", s, 0.02)
    if (s := section("stall", ("prob", "duration_s"))) is not None:
        out["stall_prob"] = prob("stall", s, 0.01)
        out["stall_s"] = check_number(f"{field}.stall.duration_s", s.get("duration_s", 0.5), 0.0, 60.0, True)
    if (s := section("disconnect", ("at", "prob", "down_s"))) is not None:
        at = s.get("at", [])
        if not isinstance(at, (list, tuple)):
            raise ConfigError(f"{field}.disconnect.at", f"expected a list of frame numbers, got {at!r}")
        out["disconnect_at"] = tuple(
            sorted(check_int(f"{field}.disconnect.at[{i}]", k, 0) for i, k in enumerate(at))
        )
        out["disconnect_prob"] = prob("disconnect", s, 0.0 if at else 0.002)
        out["disconnect_down_s"] = check_number(
            f"{field}.disconnect.down_s", s.get("down_s", 0.5), 0.0, 600.0
        )
    if (s := section("zero_depth", ("prob", "patches", "radius_px"))) is not None:
        out["zero_prob"] = prob("zero_depth", s, 0.05)
        out["zero_patches"] = patches("zero_depth", s)
    keys = ("prob", "patches", "radius_px", "truncated_prob", "reject_fraction")
    if (s := section("nan_depth", keys)) is not None:
        out["nan_prob"] = prob("nan_depth", s, 0.02)
        out["nan_patches"] = patches("nan_depth", s)
        out["nan_truncated_prob"] = check_number(
            f"{field}.nan_depth.truncated_prob", s.get("truncated_prob", 0.25), 0.0, 1.0
        )
        out["nan_reject_fraction"] = check_number(
            f"{field}.nan_depth.reject_fraction", s.get("reject_fraction", 0.1), 0.0, 1.0, True
        )
    if (s := section("exposure", ("prob", "gain", "hold_frames"))) is not None:
        out["exposure_prob"] = prob("exposure", s, 0.02)
        out["exposure_gain"] = check_range(f"{field}.exposure.gain", s.get("gain", [0.4, 2.5]), 0.01, 100.0)
        out["exposure_hold_frames"] = check_int(
            f"{field}.exposure.hold_frames", s.get("hold_frames", 8), 1, 10_000
        )
    return FaultConfig(**out)


def depth_units_from_float(depth_m: np.ndarray, depth_scale: float) -> np.ndarray:
    """What a driver makes of a device's float depth: ``(H, W)`` uint16 in units of
    ``depth_scale`` metres, with NaN, inf, non-positive and out-of-range values as 0
    ("no measurement"), from ``(H, W)`` float metres."""
    units = np.asarray(depth_m, dtype=np.float32) / np.float32(depth_scale)
    ok = np.isfinite(units) & (units > 0) & (units < 65535.5)
    return np.where(ok, np.rint(np.where(ok, units, 0.0)), 0.0).astype(np.uint16)


def device_float_depth(depth: np.ndarray, depth_scale: float) -> np.ndarray:
    """The float depth a ZED-like device hands over for a ``uint16`` depth image:
    ``(H, W)`` float32 metres, NaN where there is no measurement."""
    d = depth.astype(np.float32) * np.float32(depth_scale)
    d[depth == 0] = np.nan
    return d


@dataclass(frozen=True)
class ContentFaults:
    """What the content faults did to one frame: the faults that hit it, and the share
    of its pixels the device handed over as NaN (0 without ``nan_depth``)."""

    kinds: tuple[str, ...] = ()
    nan_fraction: float = 0.0
    rejected: bool = False


class FaultInjector:
    """The faults of one camera: pure per-frame decisions and content changes, plus
    the state of the stream faults (a disconnect's downtime, the ``at`` list) and the
    counts. Used by :class:`~sim_drivers.camera.SimCamera` from its reading thread."""

    def __init__(self, config: FaultConfig) -> None:
        self.config = config
        self.counts: dict[str, int] = dict.fromkeys(TAKEN + EVENTS, 0)
        #: ``(seq, counter)`` of every frame taken or changed, oldest first (bounded)
        self.log: deque[tuple[int, str]] = deque(maxlen=100_000)
        self._pending_at = list(config.disconnect_at)
        self._draws: OrderedDict[int, np.ndarray] = OrderedDict()
        self._draws_lock = threading.Lock()  # frames render on any thread (ground truth)
        self.down_until: float | None = None  # monotonic time a disconnected camera is back

    @property
    def enabled(self) -> tuple[str, ...]:
        return self.config.enabled

    @property
    def frames_taken(self) -> int:
        """Frames the faults took so far (sum of the :data:`TAKEN` counters)."""
        return sum(self.counts[k] for k in TAKEN)

    def count(self, counter: str, seq: int | None = None, n: int = 1) -> None:
        self.counts[counter] += n
        if seq is not None:
            self.log.append((seq, counter))

    # ------------------------------------------------------------------ pure per frame

    def _u(self, seq: int) -> np.ndarray:
        """The frame's ``(8,)`` uniform decision draws (cached: exposure looks back)."""
        with self._draws_lock:
            u = self._draws.get(seq)
            if u is None:
                u = frame_rng(self.config.seed, seq, STREAM_FAULT_DECISION).random(_N_SLOTS)
                self._draws[seq] = u
                if len(self._draws) > 4096:
                    self._draws.popitem(last=False)
            return u

    def _rng(self, seq: int, fault: str) -> np.random.Generator:
        ss = np.random.SeedSequence([self.config.seed, seq, STREAM_FAULT_CONTENT, _SLOT[fault]])
        return np.random.Generator(np.random.PCG64(ss))

    def stream_fault(self, seq: int) -> str | None:
        """The stream fault drawn for frame ``seq`` (``"disconnect"``, ``"stall"``,
        ``"drop"`` in that precedence), or None. Pure: ``at`` is not included."""
        c = self.config
        if not (c.drop_prob or c.stall_prob or c.disconnect_prob):
            return None
        u = self._u(seq)
        if u[_SLOT["disconnect"]] < c.disconnect_prob:
            return "disconnect"
        if u[_SLOT["stall"]] < c.stall_prob:
            return "stall"
        if u[_SLOT["drop"]] < c.drop_prob:
            return "drop"
        return None

    def disconnect_due(self, seq: int) -> bool:
        """True (once) when a listed ``at`` frame is reached by frame ``seq``."""
        if self._pending_at and seq >= self._pending_at[0]:
            while self._pending_at and self._pending_at[0] <= seq:
                self._pending_at.pop(0)
            return True
        return False

    def color_gain(self, seq: int) -> float:
        """Exposure gain of frame ``seq``: the factor of the latest jump within the last
        ``exposure_hold_frames`` frames, else 1."""
        c = self.config
        if not c.exposure_prob:
            return 1.0
        for j in range(seq, max(seq - c.exposure_hold_frames, -1), -1):
            if self._u(j)[_SLOT["exposure"]] < c.exposure_prob:
                lo, hi = c.exposure_gain
                return float(math.exp(self._rng(j, "exposure").uniform(math.log(lo), math.log(hi))))
        return 1.0

    def apply_depth(
        self, seq: int, depth: np.ndarray, depth_scale: float
    ) -> tuple[np.ndarray, ContentFaults]:
        """Frame ``seq``'s depth ``(H, W)`` uint16 after the depth faults (a new array when
        one hit, else ``depth`` itself), and what they did."""
        c = self.config
        if not (c.zero_prob or c.nan_prob):
            return depth, ContentFaults()
        u = self._u(seq)
        kinds: list[str] = []
        h, w = depth.shape
        if u[_SLOT["zero_depth"]] < c.zero_prob:
            depth = depth.copy()
            depth[c.zero_patches.mask(self._rng(seq, "zero_depth"), h, w)] = 0
            kinds.append("zero_depth")
        nan_fraction = 0.0
        if u[_SLOT["nan_depth"]] < c.nan_prob:
            rng = self._rng(seq, "nan_depth")
            if u[_SLOT["truncated"]] < c.nan_truncated_prob:
                mask = np.zeros((h, w), bool)
                mask[int(rng.uniform(0.2, 0.8) * h) :] = True  # the transfer ended early
            else:
                mask = c.nan_patches.mask(rng, h, w)
            handed = device_float_depth(depth, depth_scale)
            handed[mask] = np.nan
            depth = depth_units_from_float(handed, depth_scale)
            nan_fraction = float(np.count_nonzero(mask)) / mask.size
            kinds.append("nan_depth")
        rejected = nan_fraction >= c.nan_reject_fraction
        return depth, ContentFaults(tuple(kinds), nan_fraction, rejected)
