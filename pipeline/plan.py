"""Where to look again: one more view of a shoot whose stem foot the views did not see.

A tea shoot's pose line ends at C, the stem's foot on the canopy. Where no view saw the
foot — behind the shoot's own leaf, an old leaf, or the canopy's rim as the views stood
— harvestd continues the stem down the bud's axis by a length prior
(``bud_stem_m``), and the pose is as good as that guess (docs/tea-pose.md, "What is
left"). The views of a window usually stand on one side of the row (an arm beside it,
sweeping an arc), and what hides a foot from all of them is seldom in the way from the
other side. :func:`look_again_pose` puts the camera there: at the views' mean distance
from C, ``elevation_deg`` above C's horizontal plane, on the azimuth opposite the
views' mean one, looking at C.

:func:`wants_look_again` says which targets it is for: those whose stem harvestd
continued (less than ``bud_stem_m`` of it seen) or does not trust
(``quality.stem_seen`` false).

Pure numpy: poses in, a pose out. Measured with ``harvestd eval tea --look-again``
(docs/tea-pose.md, "Looking again").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def look_again_pose(
    target: np.ndarray,
    eyes: np.ndarray,
    up: np.ndarray = (0.0, 0.0, 1.0),
    elevation_deg: float = 45.0,
    radius_m: float | None = None,
) -> np.ndarray:
    """The ``(4, 4)`` T_world_camera of one more view of ``target``.

    Args:
        target: ``(3,)`` the point to look at (a pose's C), world frame.
        eyes: ``(K, 3)`` the optical centres of the views that saw it (their
            ``T_world_camera[:3, 3]``), same frame; K >= 1.
        up: ``(3,)`` the direction opposite gravity in that frame.
        elevation_deg: the new view's elevation above the target's horizontal plane
            (90: straight down), in (0, 90].
        radius_m: its distance from the target; None: the views' mean distance.

    The azimuth is opposite the resultant of the eyes' horizontal directions from the
    target; where they cancel (views all round it, or straight above), the one opposite
    the first eye that has a horizontal offset, else any. Image right is horizontal,
    along the counter-clockwise tangent, as the simulator's arc views. ``ValueError``
    for no eyes, a non-finite input, or an elevation outside (0, 90].
    """
    target = np.asarray(target, dtype=np.float64).reshape(3)
    eyes = np.asarray(eyes, dtype=np.float64).reshape(-1, 3)
    up = np.asarray(up, dtype=np.float64).reshape(3)
    if not len(eyes):
        raise ValueError("look_again_pose: no eyes (the views that saw the target)")
    if not (np.all(np.isfinite(target)) and np.all(np.isfinite(eyes)) and np.all(np.isfinite(up))):
        raise ValueError("look_again_pose: target, eyes and up must be finite")
    if not 0.0 < elevation_deg <= 90.0:
        raise ValueError(f"look_again_pose: elevation_deg must be in (0, 90], got {elevation_deg}")
    n = float(np.linalg.norm(up))
    if n < 1e-9:
        raise ValueError("look_again_pose: up must not be zero")
    up = up / n
    rel = eyes - target
    dist = np.linalg.norm(rel, axis=1)
    radius = float(dist.mean()) if radius_m is None else float(radius_m)
    if not radius > 0:
        raise ValueError(f"look_again_pose: the distance must be positive, got {radius}")
    flat = rel - np.outer(rel @ up, up)
    lengths = np.linalg.norm(flat, axis=1)
    unit = flat[lengths > 1e-9] / lengths[lengths > 1e-9, None]
    mean = unit.sum(axis=0) if len(unit) else np.zeros(3)
    if np.linalg.norm(mean) > 1e-6 * max(len(unit), 1):
        away = -mean / np.linalg.norm(mean)
    elif len(unit):
        away = -unit[0]
    else:  # every view straight above: any horizontal direction, the world's x where it can be
        away = np.array([1.0, 0.0, 0.0]) - up[0] * up
        if np.linalg.norm(away) < 1e-6:
            away = np.array([0.0, 1.0, 0.0]) - up[1] * up
        away /= np.linalg.norm(away)
    el = math.radians(elevation_deg)
    back = math.cos(el) * away + math.sin(el) * up  # unit: away is horizontal
    # the frame sim_drivers.paths.look_at(eye, target, right=up x away) gives, built here:
    # right is already across the line of sight (np.cross is slow on 3-vectors)
    x = _cross(up, away)  # image right: counter-clockwise seen from above
    z = -back
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, _cross(z, x), z, target + radius * back
    return T


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def wants_look_again(info: dict[str, Any], stem_seen: bool) -> bool:
    """Whether a harvestd pose is one :func:`look_again_pose` is for: its stem was
    continued down the bud's axis (``info["stem_continued_m"]``, less than
    ``bud_stem_m`` seen) or put under a hanging leaf (``info["stem_hidden"]``), or the
    pipeline does not trust it (``stem_seen`` false: ``quality.stem_seen``)."""
    return (not stem_seen) or "stem_continued_m" in info or bool(info.get("stem_hidden"))
