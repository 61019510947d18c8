"""Checks of simulator config values: each raises one ``ConfigError`` naming the
field (``camera.path.radius_m: must be in (0.0, 5.0], got 0``), never a traceback.

Shared by :mod:`sim_drivers.camera`, :mod:`sim_drivers.paths` and
:mod:`sim_drivers.faults`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from drivers.errors import ConfigError


def check_int(field: str, value: Any, lo: int, hi: int | None = None) -> int:
    """``value`` as an int in ``lo..hi`` (``hi`` None: no upper bound)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(field, f"expected an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise ConfigError(field, f"must be in {lo}..{hi if hi is not None else 'inf'}, got {value}")
    return int(value)


def check_number(field: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    """``value`` as a finite float in ``[lo, hi]`` (``(lo, hi]`` when ``lo_open``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(field, f"expected a number, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(field, f"expected a number, got {value!r}")
    if value < lo or value > hi or (lo_open and value == lo):
        raise ConfigError(field, f"must be in {'(' if lo_open else '['}{lo}, {hi}], got {value}")
    return float(value)


def check_bool(field: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(field, f"expected true or false, got {value!r}")
    return value


def check_vector(field: str, value: Any, n: int, lo: float = -1e3, hi: float = 1e3) -> tuple[float, ...]:
    """``value`` as ``n`` finite numbers in ``[lo, hi]`` (a list or tuple)."""
    ok = isinstance(value, (list, tuple)) and len(value) == n
    if not ok:
        raise ConfigError(field, f"expected {n} numbers, got {value!r}")
    return tuple(check_number(f"{field}[{i}]", v, lo, hi) for i, v in enumerate(value))


def check_range(field: str, value: Any, lo: float, hi: float) -> tuple[float, float]:
    """``value`` as an ordered pair ``[a, b]`` with ``lo <= a <= b <= hi``."""
    a, b = check_vector(field, value, 2, lo, hi)
    if a > b:
        raise ConfigError(field, f"expected [low, high] with low <= high, got {value!r}")
    return a, b


def check_mapping(field: str, value: Any, known: Iterable[str]) -> dict[str, Any]:
    """``value`` (None: empty) as a dict whose keys are all in ``known``."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(field, f"expected a mapping, got {value!r}")
    known = list(known)
    for key in value:
        if key not in known:
            raise ConfigError(f"{field}.{key}", f"unknown key (known: {', '.join(known)})")
    return dict(value)
