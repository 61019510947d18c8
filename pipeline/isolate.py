"""Isolation: back-project only each instance's masked pixels to 3D.

Works on box-cropped masks, vectorised per instance (never a Python loop over
pixels or points), so isolating 20 targets on 848x480 stays within a few ms.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy.ndimage import minimum_filter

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


def depth_support(depth_m: np.ndarray, tol_m: float, tol_rel: float) -> np.ndarray:
    """``(H, W)`` int: how many of each pixel's 8 neighbours have a depth within
    ``max(tol_m, tol_rel * z)`` of its own (NaN neighbours never count)."""
    z = np.asarray(depth_m, dtype=np.float32)
    H, W = z.shape
    # OpenCV's element-wise kernels (twice numpy's speed here); no NaN goes into them, so
    # no platform's SIMD path has to agree on NaN comparisons: a missing neighbour is far
    # above every depth, a missing pixel far below, and neither is within tolerance
    pad = cv2.copyMakeBorder(z, 1, 1, 1, 1, cv2.BORDER_CONSTANT, value=1e9)
    cv2.patchNaNs(pad, 1e9)
    centre = z.copy()
    cv2.patchNaNs(centre, -1e9)
    tol = np.maximum(np.float32(tol_m), np.float32(tol_rel) * centre)
    count = np.zeros((H, W), dtype=np.uint8)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            if dy == 1 and dx == 1:
                continue
            near = cv2.compare(cv2.absdiff(pad[dy : dy + H, dx : dx + W], centre), tol, cv2.CMP_LE)
            count = cv2.add(count, cv2.bitwise_and(near, 1))
    return count


def flying_pixels(depth_m: np.ndarray, tol_m: float, tol_rel: float, min_support: int) -> np.ndarray:
    """``(H, W)`` bool: valid pixels with fewer than ``min_support`` neighbours at their
    depth (see :func:`depth_support`). A stereo camera gives pixels on a depth edge a
    depth between the two surfaces ("flying pixels"): such a pixel agrees with neither
    side, while a point on a surface, even a 2-3 px wide stem, agrees with the pixels
    along it."""
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(depth_m)
    return valid & (depth_support(depth_m, tol_m, tol_rel) < min_support)


def trim_behind(
    depth_m: np.ndarray, inst: Instance, window_px: int, tol_m: float, shared_m: float = 0.0
) -> Instance:
    """The instance without the mask pixels that see *behind* it.

    A segmenter's mask is coarser than the image (YOLO-seg decodes its masks at a
    quarter of its input), so its edge spills a pixel or two past the object onto
    whatever lies behind: the canopy, the ground, a shoot further back. Back-projected,
    those pixels are a sheet of foreign points centimetres behind the shoot, and they
    pull any pose fit towards them. A pixel is *behind* when its depth is more than
    ``tol_m`` behind the nearest masked pixel within ``window_px`` (a square window):
    on the object's own surface neighbouring pixels differ by far less.

    With ``shared_m > 0`` a pixel behind is dropped only when the surface it sees goes
    on outside the mask: some pixel within the same window that is not the mask's
    lies within ``shared_m`` of its depth (the canopy seen past the mask's edge is
    also seen beside it). A pixel behind that nothing outside the mask shares is the
    object's own part behind a nearer one — a stem under its bud, a bud seen past
    the leaf's edge — and stays. ``shared_m = 0`` drops every pixel behind. Pixels
    with no depth are kept (they back-project to nothing). ``window_px: 0`` returns
    ``inst``.

    Args:
        depth_m: ``(H, W)`` float32 metres, NaN where no measurement.
        inst: the instance (box-cropped mask).
        window_px: half-width of the window, pixels.
        tol_m: how far behind the nearest masked surface a pixel may be, metres.
        shared_m: depth agreement with an unmasked pixel that marks a pixel behind as
            the background's, metres (0: off).
    """
    if window_px <= 0 or not inst.mask.any():
        return inst
    x0, y0, x1, y1 = inst.box
    z = np.asarray(depth_m[y0:y1, x0:x1], dtype=np.float32)
    with np.errstate(invalid="ignore"):
        zm = np.where(inst.mask & np.isfinite(z), z, np.inf)
        nearest = minimum_filter(zm, size=2 * window_px + 1, mode="constant", cval=np.inf)
        behind = inst.mask & (z > nearest + np.float32(tol_m))
    if shared_m > 0 and behind.any():
        behind &= shared_outside(depth_m, inst, behind, window_px, shared_m)
    if not behind.any():
        return inst
    return Instance(inst.class_name, inst.score, inst.box, inst.mask & ~behind)


def shared_outside(
    depth_m: np.ndarray, inst: Instance, pixels: np.ndarray, window_px: int, tol_m: float
) -> np.ndarray:
    """Box-cropped ``(h, w)`` bool: those of ``pixels`` (box-cropped, a subset of the
    mask) that have a pixel outside the mask within ``window_px`` (a square window,
    anywhere in the frame) whose depth is within ``tol_m`` of theirs. Vectorised over
    the pixels asked about: one gather of their windows, no loop over offsets."""
    H, W = depth_m.shape
    x0, y0, x1, y1 = inst.box
    w = int(window_px)
    h_box, w_box = y1 - y0, x1 - x0
    # the box with a margin of w, padded with no-depth where it leaves the frame; the
    # mask's own pixels get no depth, so only pixels outside the mask can agree
    zo = np.full((h_box + 2 * w, w_box + 2 * w), np.nan, dtype=np.float32)
    X0, Y0, X1, Y1 = max(0, x0 - w), max(0, y0 - w), min(W, x1 + w), min(H, y1 + w)
    zo[Y0 - y0 + w : Y1 - y0 + w, X0 - x0 + w : X1 - x0 + w] = depth_m[Y0:Y1, X0:X1]
    ys, xs = np.nonzero(pixels)
    zp = zo[ys + w, xs + w]  # the pixels' own depths, before the mask's are blanked
    zo[w : w + h_box, w : w + w_box][inst.mask] = np.nan
    windows = sliding_window_view(zo, (2 * w + 1, 2 * w + 1))[ys, xs]  # (P, 2w+1, 2w+1), the window of each
    with np.errstate(invalid="ignore"):
        near = np.abs(windows - zp[:, None, None]) <= np.float32(tol_m)
    out = np.zeros(pixels.shape, dtype=bool)
    out[ys, xs] = near.any(axis=(1, 2))
    return out


def grow_into(
    instances: list[Instance],
    allowed: np.ndarray,
    steps: int,
    classes: set[str] | None = None,
    depth_m: np.ndarray | None = None,
    jump_m: float | None = None,
) -> list[Instance]:
    """Each instance's mask grown by up to ``steps`` 8-connected pixels into ``allowed``.

    A segmenter's mask misses what is thinner than its decoding grid (YOLO-seg decodes
    at a quarter of its input): a tea shoot's stem, 2-4 px wide, is often left out but
    for its top, and the pose then ends at the foot of bud and leaf. ``allowed``
    (``(H, W)`` bool) says which pixels may be the object's — for the YOLO segmenter the
    pixels surely of young tissue's colour, off any depth jump
    (:class:`pipeline.config.MaskGrowConfig`) — and a mask takes those it reaches
    through such pixels within ``steps`` (a geodesic dilation), never a pixel another
    instance's mask holds (as the masks came in: two neighbours may both reach one
    free pixel). Instances whose class is not in ``classes`` (None: all) are returned
    as they are; so is every instance with ``steps <= 0``.

    With ``depth_m`` (``(H, W)`` metres, NaN: none) each step must also be
    depth-continuous: from a pixel of the mask onto a neighbour within ``jump_m`` of its
    depth. A thin stem in front of the canopy is continuous along itself, while every
    pixel of it is next to the jump to the canopy, so a rule on the pixels alone ("off
    any depth jump") keeps it out; the step rule follows it and never steps across the
    jump onto the canopy.
    """
    if depth_m is not None and jump_m is None:
        raise ValueError("grow_into: depth_m needs jump_m, the largest depth step (metres)")
    if steps <= 0 or not instances:
        return instances
    H, W = allowed.shape
    claims = np.zeros((H, W), dtype=np.uint8)
    for inst in instances:
        x0, y0, x1, y1 = inst.box
        claims[y0:y1, x0:x1] += inst.mask
    kernel = np.ones((3, 3), np.uint8)
    out = []
    for inst in instances:
        if classes is not None and inst.class_name not in classes:
            out.append(inst)
            continue
        x0, y0, x1, y1 = inst.box
        X0, Y0, X1, Y1 = max(0, x0 - steps), max(0, y0 - steps), min(W, x1 + steps), min(H, y1 + steps)
        own = np.zeros((Y1 - Y0, X1 - X0), dtype=bool)
        own[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0] = inst.mask
        free = (allowed[Y0:Y1, X0:X1] & (claims[Y0:Y1, X0:X1] == own)) | own
        links = None if depth_m is None else _continuous_steps(depth_m[Y0:Y1, X0:X1], float(jump_m))
        cur = own
        for _ in range(steps):
            if links is None:
                nxt = (cv2.dilate(cur.view(np.uint8), kernel) > 0) & free
            else:
                nxt = cur.copy()
                for a, b, ok in links:  # a step either way between the slices a and b
                    nxt[a] |= cur[b] & ok
                    nxt[b] |= cur[a] & ok
                nxt &= free
            if np.array_equal(nxt, cur):
                break
            cur = nxt
        if cur is own:  # the first step added nothing (growth only adds: a later step's cur differs)
            out.append(inst)
            continue
        ys, xs = np.nonzero(cur.any(axis=1))[0], np.nonzero(cur.any(axis=0))[0]
        box = (X0 + int(xs[0]), Y0 + int(ys[0]), X0 + int(xs[-1]) + 1, Y0 + int(ys[-1]) + 1)
        out.append(Instance(inst.class_name, inst.score, box, cur[ys[0] : ys[-1] + 1, xs[0] : xs[-1] + 1]))
    return out


def _continuous_steps(
    z: np.ndarray, jump_m: float
) -> list[tuple[tuple[slice, slice], tuple[slice, slice], np.ndarray]]:
    """The steps a growth may take in ``z`` (depths, NaN: none): for 4 of the 8
    neighbour offsets (the other 4 are the same pairs the other way) two slices ``a``
    and ``b`` such that ``z[a]`` and ``z[b]`` are neighbours at that offset, and where
    a step between them is allowed: both have depth within ``jump_m`` of each other."""
    h, w = z.shape
    links = []
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):
        a = (slice(dy, h), slice(max(0, dx), w + min(0, dx)))
        b = (slice(0, h - dy), slice(max(0, -dx), w - max(0, dx)))
        with np.errstate(invalid="ignore"):
            ok = np.abs(z[a] - z[b]) <= jump_m  # NaN on either side: False
        links.append((a, b, ok))
    return links
