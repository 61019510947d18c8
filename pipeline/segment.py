"""Segmenters: image (+ depth) in, :class:`Instance` list out.

``color`` is the weight-free segmenter: young tea shoots are lighter and yellower
than the mature canopy around them, so a colour window in HSV, restricted to pixels
with valid depth, finds shoot pixels; depth discontinuities then cut shoots that
touch in the image apart, and connected components become instances. It needs no
model file, so the service runs on a fresh install. Model-based segmenters (ONNX)
sit beside it behind the same ``segment(color, depth_m)`` call.
"""

from __future__ import annotations

import cv2
import numpy as np

from pipeline.config import ColorSegmenterConfig
from pipeline.instances import Instance


class ColorSegmenter:
    """Colour + depth + connected components. Class name ``tea_shoot``.

    The score is the fraction of the component's box-neighbourhood pixels that are
    young-tissue coloured and depth-valid: compact, well-measured blobs score high.
    """

    class_name = "tea_shoot"

    def __init__(self, config: ColorSegmenterConfig | None = None) -> None:
        self.config = config or ColorSegmenterConfig()

    def shoot_pixels(self, color: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(strong, weak)``, each ``(H, W)`` bool: pixels whose colour is surely / possibly
        young tissue and whose depth is valid (``strong`` is a subset of ``weak``)."""
        c = self.config
        hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)
        h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
        rise = c.value_slope * np.maximum(h.astype(np.float32) - c.value_knee_hue, 0)
        hue_ok = (h >= c.hue[0]) & (h <= c.hue[1]) & np.isfinite(depth_m)
        weak = hue_ok & (s >= c.weak_min_saturation) & (v >= c.weak_min_value + rise)
        strong = weak & (s >= c.min_saturation) & (v >= c.min_value + rise)
        return strong, weak

    def depth_edges(self, depth_m: np.ndarray) -> np.ndarray:
        """``(H, W)`` bool: pixels next to a depth jump larger than ``depth_edge_m``."""
        d = np.nan_to_num(depth_m, nan=0.0)
        gx = np.abs(np.diff(d, axis=1, append=d[:, -1:]))
        gy = np.abs(np.diff(d, axis=0, append=d[-1:, :]))
        return (gx > self.config.depth_edge_m) | (gy > self.config.depth_edge_m)

    def segment(self, color: np.ndarray, depth_m: np.ndarray) -> list[Instance]:
        """Instances in ``color`` (``(H, W, 3)`` uint8 RGB) with ``depth_m`` (metres, NaN = none)."""
        c = self.config
        H, W = depth_m.shape
        strong, weak = self.shoot_pixels(color, depth_m)
        edges = self.depth_edges(depth_m)
        k = np.ones((c.morph_kernel_px, c.morph_kernel_px), np.uint8)
        # seeds: strong pixels, opened so that glints on old leaves do not seed
        seeds = cv2.morphologyEx((strong & ~edges).astype(np.uint8), cv2.MORPH_OPEN, k) > 0
        n, labels = cv2.connectedComponents((weak & ~edges).astype(np.uint8), connectivity=4)
        seeded = np.zeros(n, dtype=bool)
        seeded[labels[seeds]] = True
        seeded[0] = False
        fg8 = seeded[labels].astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(fg8, connectivity=4)
        min_area = max(1, int(round(c.min_area_px * (H * W) / (848 * 480))))
        out: list[Instance] = []
        for lab in range(1, n):  # one iteration per component, not per pixel
            x, y, w, h, area = (int(v) for v in stats[lab])
            if area < min_area:
                continue
            mask = labels[y : y + h, x : x + w] == lab
            score = float(np.clip(area / max(w * h, 1) * 1.6, 0.05, 1.0))
            out.append(Instance(self.class_name, score, (x, y, x + w, y + h), mask))
        return out


def make_segmenter(config: ColorSegmenterConfig):
    """The segmenter a ``pipeline.segmenter`` config section names."""
    if config.type == "color":
        return ColorSegmenter(config)
    raise ValueError(f"pipeline.segmenter.type: unknown segmenter {config.type!r}")
