"""Isolation: back-project only each instance's masked pixels to 3D.

Works on box-cropped masks, vectorised per instance (never a Python loop over
pixels or points), so isolating 20 targets on 848x480 stays within a few ms.
"""

from __future__ import annotations

import numpy as np

from drivers.types import Intrinsics
from pipeline.instances import Instance


def backproject_instance(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    inst: Instance,
    depth_range_m: tuple[float, float],
) -> tuple[np.ndarray, np.ndarray]:
    """3D points of the instance's pixels with a valid depth, in the optical frame.

    Args:
        depth_m: ``(H, W)`` float32 metres, NaN where no measurement.
        intrinsics: of the (aligned) depth image.
        inst: the instance; only pixels of its box-cropped mask are read.
        depth_range_m: ``(near, far)``; depths outside (and NaN) are ignored.

    Returns:
        ``(points, pixels)``: ``(N, 3)`` float64 metres and ``(N, 2)`` int (u, v).
    """
    x0, y0, x1, y1 = inst.box
    z = depth_m[y0:y1, x0:x1]
    near, far = depth_range_m
    with np.errstate(invalid="ignore"):
        ok = inst.mask & (z >= near) & (z <= far)
    vs, us = np.nonzero(ok)
    zz = z[vs, us].astype(np.float64)
    us = us + x0
    vs = vs + y0
    x = (us - intrinsics.cx) * zz / intrinsics.fx
    y = (vs - intrinsics.cy) * zz / intrinsics.fy
    return np.stack([x, y, zz], axis=1), np.stack([us, vs], axis=1)


def backproject_all(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    instances: list[Instance],
    depth_range_m: tuple[float, float],
) -> list[np.ndarray]:
    """``backproject_instance`` for every instance; returns the ``(N_i, 3)`` clouds."""
    return [backproject_instance(depth_m, intrinsics, i, depth_range_m)[0] for i in instances]
