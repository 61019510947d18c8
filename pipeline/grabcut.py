"""Weight-free box-prompted segmentation: OpenCV GrabCut seeded by the box and by depth.

The flower pipeline's zero-shot path (boxes from a detector, a mask per box) must run
on a fresh install with no SAM weights. GrabCut fits colour models to the inside and
outside of a box and cuts the object out along colour edges; depth makes the seed
much better than the box alone: inside the box, pixels within ``depth_band_m`` of
the object's depth (the lower quartile of the valid depths in the box's central part,
where the object is, in front of what lies behind it) start as *probably
foreground*, the rest as *probably background*; pixels clearly behind the object
(more than ``behind_m`` farther) and everything outside the box are *background*; the
central part of the box at the object's depth (within ``seed_band_m``) is
*foreground*. That large depth seed matters for flowers of two colours (a
snapdragon's yellow palate in magenta lips): seeded only at the centre, GrabCut keeps
the palate and gives the lips to the background (mean IoU on simulated flowers 0.74
with a 15 % colour-only core, 0.91 with this seed). The lower quartile, not the
median, matters for thin objects: a tea shoot lying across its box fills a fifth of
the core, and the median is then the canopy's (the bundled model's boxes on six
simulated tea views: mean mask IoU 0.685 with the median, 0.747 with the quartile,
masks under 0.5 IoU 38 → 29 of 139; simulated flowers 0.928 → 0.921). The largest
connected piece of the result inside the box is kept, with its holes filled.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.instances import Instance

#: the sure-foreground core (fraction of the box) when there is no depth to check it
COLOUR_ONLY_SEED = 0.15


@dataclass(frozen=True)
class GrabCutParams:
    """GrabCut settings (see the module docstring)."""

    iterations: int = 4
    #: context around the box that GrabCut sees as background, fraction of the box size
    margin: float = 0.25
    #: central part of the box whose depth at ``depth_quantile`` is the object's depth
    #: (fraction of the box)
    core: float = 0.4
    #: the quantile of the core's depths taken for the object's: a thin object (a tea
    #: shoot across its box) fills a fifth of the core, and the median is then the
    #: background's; the object stands in front of it
    depth_quantile: float = 0.25
    #: |depth - object depth| below this: probably foreground (metres)
    depth_band_m: float = 0.03
    #: farther than object depth + this: background (metres)
    behind_m: float = 0.05
    #: sure foreground: the central part of the box (fraction of its size) ...
    seed: float = 0.6
    #: ... where the depth is this close to the object's (metres)
    seed_band_m: float = 0.012


def _largest_filled(fg: np.ndarray) -> np.ndarray:
    """The largest 8-connected component of bool ``fg``, holes filled."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(fg.astype(np.uint8), connectivity=8)
    if n <= 1:
        return np.zeros_like(fg)
    lab = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    part = (labels == lab).astype(np.uint8)
    contours, _ = cv2.findContours(part, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    filled = np.zeros_like(part)
    cv2.drawContours(filled, contours, -1, 1, thickness=cv2.FILLED)
    return filled > 0


def grabcut_box(
    color: np.ndarray,
    depth_m: np.ndarray | None,
    box: Sequence[float],
    params: GrabCutParams = GrabCutParams(),
) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """Segment the object in ``box`` (xyxy pixels) of ``color`` (``(H, W, 3)`` uint8 RGB)
    with ``depth_m`` (``(H, W)`` metres, NaN = none; None: colour only).

    Returns the integer box ``(x0, y0, x1, y1)`` (the prompt box, rounded outwards and
    clipped) and its ``(y1 - y0, x1 - x0)`` bool mask (possibly empty).
    """
    H, W = color.shape[:2]
    x0, y0 = max(int(np.floor(box[0])), 0), max(int(np.floor(box[1])), 0)
    x1, y1 = min(int(np.ceil(box[2])), W), min(int(np.ceil(box[3])), H)
    bw, bh = x1 - x0, y1 - y0
    if bw < 2 or bh < 2:
        return (x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)), np.zeros((max(bh, 1), max(bw, 1)), bool)
    mx, my = max(int(params.margin * bw), 4), max(int(params.margin * bh), 4)
    rx0, ry0, rx1, ry1 = max(x0 - mx, 0), max(y0 - my, 0), min(x1 + mx, W), min(y1 + my, H)
    roi = np.ascontiguousarray(color[ry0:ry1, rx0:rx1, ::-1])
    mask = np.full(roi.shape[:2], cv2.GC_BGD, np.uint8)
    bx0, by0, bx1, by1 = x0 - rx0, y0 - ry0, x1 - rx0, y1 - ry0
    inner = mask[by0:by1, bx0:bx1]
    inner[:] = cv2.GC_PR_FGD
    cx, cy = (bx0 + bx1) / 2, (by0 + by1) / 2

    def central(frac: float) -> tuple[slice, slice]:
        hw, hh = max(frac * bw / 2, 1), max(frac * bh / 2, 1)
        return slice(int(cy - hh), int(np.ceil(cy + hh))), slice(int(cx - hw), int(np.ceil(cx + hw)))

    seed = np.zeros(roi.shape[:2], bool)
    seed[central(COLOUR_ONLY_SEED)] = True  # without depth, only a small sure core
    if depth_m is not None:
        d = depth_m[ry0:ry1, rx0:rx1]
        core = d[central(params.core)]
        core = core[np.isfinite(core)]
        if core.size:
            z = float(np.quantile(core, params.depth_quantile))
            db = d[by0:by1, bx0:bx1]
            valid = np.isfinite(db)
            inner[valid & (np.abs(db - z) > params.depth_band_m)] = cv2.GC_PR_BGD
            inner[valid & (db > z + params.behind_m)] = cv2.GC_BGD
            seed[:] = False
            seed[central(params.seed)] = True
            seed &= np.isfinite(d) & (np.abs(d - z) <= params.seed_band_m)
    mask[seed] = cv2.GC_FGD
    if (mask == cv2.GC_BGD).all() or not ((mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)).any():
        return (x0, y0, x1, y1), np.zeros((bh, bw), bool)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    # GrabCut starts its colour models from k-means on OpenCV's random generator: seeded
    # here, a box's mask depends on the box and the image only, not on what ran before
    cv2.setRNGSeed(0)
    cv2.grabCut(roi, mask, None, bgd, fgd, params.iterations, cv2.GC_INIT_WITH_MASK)
    fg = (mask == cv2.GC_FGD) | (mask == cv2.GC_PR_FGD)
    return (x0, y0, x1, y1), _largest_filled(fg[by0:by1, bx0:bx1])


class GrabCutSegmenter:
    """Box prompts -> instances with GrabCut masks (one GrabCut per box)."""

    def __init__(self, params: GrabCutParams = GrabCutParams(), min_area_px: int = 4) -> None:
        self.params = params
        self.min_area_px = min_area_px

    def segment_boxes(
        self,
        color: np.ndarray,
        depth_m: np.ndarray | None,
        boxes: np.ndarray,
        names: Sequence[str],
        scores: np.ndarray,
    ) -> list[Instance]:
        """Instances for ``boxes`` (N, 4) xyxy; a box whose mask is smaller than
        ``min_area_px`` is dropped. Each mask is cropped to its own bounding box."""
        out: list[Instance] = []
        for box, name, score in zip(boxes, names, scores, strict=True):
            (x0, y0, _, _), m = grabcut_box(color, depth_m, box, self.params)
            if m.sum() < self.min_area_px:
                continue
            rows, cols = np.flatnonzero(m.any(1)), np.flatnonzero(m.any(0))
            r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            out.append(
                Instance(
                    str(name), float(score), (x0 + c0, y0 + r0, x0 + c1, y0 + r1), m[r0:r1, c0:c1].copy()
                )
            )
        return out
