"""Maps a config ``type:`` to a device model class.

Models come from three places, in this order: ones registered in-process with
:func:`register`, the real drivers of this package (imported lazily so a missing
vendor SDK only matters when that driver is chosen), and the entry-point groups
``harvestd.cameras``, ``harvestd.lidars`` and ``harvestd.arms`` that any installed
distribution can add to (``sim_drivers`` registers its models that way).
"""

from __future__ import annotations

import importlib
from importlib import metadata
from typing import Any

from drivers.errors import ConfigError

KINDS = ("camera", "lidar", "arm")
_GROUPS = {"camera": "harvestd.cameras", "lidar": "harvestd.lidars", "arm": "harvestd.arms"}

# Real drivers in this package, "module:Class", imported only when chosen.
_BUILTIN: dict[str, dict[str, str]] = {
    "camera": {
        "realsense": "drivers.realsense:RealSenseCamera",
        "zed": "drivers.zed:ZedCamera",
        "oak": "drivers.oak:OakCamera",
    },
    "lidar": {"hokuyo": "drivers.hokuyo:HokuyoLidar"},
    "arm": {"ur": "drivers.ur:URArm"},
}

_registered: dict[str, dict[str, type]] = {k: {} for k in KINDS}


def register(kind: str, type_name: str, cls: type) -> None:
    """Register ``cls`` as model ``type_name`` of ``kind`` for this process."""
    if kind not in KINDS:
        raise ValueError(f"unknown device kind {kind!r} (one of {', '.join(KINDS)})")
    _registered[kind][type_name] = cls


def _entry_points(kind: str) -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=_GROUPS[kind])}


def available(kind: str) -> list[str]:
    """Every type name that :func:`create` accepts for ``kind``."""
    names = set(_registered[kind]) | set(_BUILTIN[kind]) | set(_entry_points(kind))
    return sorted(names)


def origin(kind: str, type_name: str) -> str:
    """Where model ``type_name`` comes from: ``registered``, the module of a built-in
    real driver (``drivers.realsense``), or ``entry point <module>``; ``ConfigError``
    if unknown. Nothing is imported."""
    if type_name in _registered[kind]:
        return "registered"
    if type_name in _BUILTIN[kind]:
        return _BUILTIN[kind][type_name].partition(":")[0]
    eps = _entry_points(kind)
    if type_name in eps:
        return f"entry point {eps[type_name].value.partition(':')[0]}"
    raise ConfigError(
        f"{kind}.type", f"unknown {kind} model {type_name!r} (available: {', '.join(available(kind))})"
    )


def resolve(kind: str, type_name: str) -> type:
    """The class of model ``type_name``; ``ConfigError`` naming the choices if unknown."""
    if type_name in _registered[kind]:
        return _registered[kind][type_name]
    if type_name in _BUILTIN[kind]:
        module, _, attr = _BUILTIN[kind][type_name].partition(":")
        return getattr(importlib.import_module(module), attr)
    eps = _entry_points(kind)
    if type_name in eps:
        return eps[type_name].load()
    raise ConfigError(
        f"{kind}.type", f"unknown {kind} model {type_name!r} (available: {', '.join(available(kind))})"
    )


def create(kind: str, config: dict[str, Any], name: str | None = None):
    """Construct (not open) the model named by ``config['type']`` with the other keys.

    A model refusing its parameters is a ``ConfigError`` naming ``kind``: its own
    ``ConfigError`` as it is, a ``TypeError`` or ``ValueError`` as ``"<kind>: <type>: ..."``."""
    params = dict(config)
    type_name = params.pop("type", None)
    if not type_name:
        raise ConfigError(f"{kind}.type", "missing (which model to use)")
    cls = resolve(kind, type_name)
    try:
        return cls(name=name or kind, **params)
    except ConfigError:
        raise
    except (TypeError, ValueError) as e:  # a model refusing its parameters (an unknown key, a bad value)
        raise ConfigError(kind, f"{type_name}: {e}") from None
