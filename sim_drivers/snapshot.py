"""A side-by-side picture of one simulated frame: colour | depth colour map | ground
truth overlay (instance masks tinted by class, boxes, keypoints A, B, C, D and the
pose line D->C). For a person to look at the simulator's output; it will back
``harvestd sim snapshot``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from drivers.types import RGBDFrame
from sim_drivers.camera import SimCamera
from sim_drivers.scene import FrameTruth

#: overlay colours (RGB) per class and per keypoint
CLASS_RGB = {"tea_Y": (255, 60, 200), "tea_I": (40, 160, 255), "tea_V": (255, 140, 0), None: (150, 150, 150)}
KEYPOINT_RGB = {"A": (255, 40, 40), "B": (255, 255, 0), "C": (0, 120, 255), "D": (255, 255, 255)}


def depth_colormap(frame: RGBDFrame, min_m: float | None = None, max_m: float | None = None) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB turbo colour map of the frame's depth (near = red,
    far = blue), black where there is no measurement. The range defaults to the
    2nd..98th percentile of the valid depths."""
    d = frame.depth_m()
    valid = np.isfinite(d)
    if not valid.any():
        return np.zeros((*d.shape, 3), np.uint8)
    lo = float(np.percentile(d[valid], 2)) if min_m is None else min_m
    hi = float(np.percentile(d[valid], 98)) if max_m is None else max_m
    scaled = np.clip((hi - np.where(valid, d, hi)) / max(hi - lo, 1e-6), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    rgb = bgr[..., ::-1].copy()
    rgb[~valid] = 0
    return rgb


def overlay(frame: RGBDFrame, truth: FrameTruth) -> np.ndarray:
    """``(H, W, 3)`` uint8 RGB: the colour image with each labelled target's mask
    tinted by class, its box, class name, keypoints and pose line (tea profile)."""
    img = (frame.color.astype(np.float32) * 0.6).astype(np.uint8)
    tint = np.zeros_like(frame.color)
    labelled = np.zeros(truth.instance_ids.shape, bool)
    for t in truth.targets:
        mask = truth.instance_ids == t.instance_id
        tint[mask] = CLASS_RGB.get(t.class_name, CLASS_RGB[None])
        labelled |= mask
    img[labelled] = (0.45 * img[labelled] + 0.55 * tint[labelled]).astype(np.uint8)
    bgr = np.ascontiguousarray(img[..., ::-1])
    for t in truth.targets:
        if t.box_xyxy is None:
            continue
        c = CLASS_RGB.get(t.class_name, CLASS_RGB[None])[::-1]
        x0, y0, x1, y1 = t.box_xyxy
        cv2.rectangle(bgr, (x0, y0), (x1 - 1, y1 - 1), c, 1)
        cv2.putText(
            bgr,
            f"{t.instance_id}:{t.class_name or '-'}",
            (x0, max(y0 - 3, 8)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.33,
            c,
            1,
            cv2.LINE_AA,
        )
        uv = {name: getattr(t.uv, name) for name in "ABCD"}
        if not all(np.all(np.isfinite(p)) for p in uv.values()):
            continue
        pt = {k: (round(p[0]), round(p[1])) for k, p in uv.items()}
        cv2.arrowedLine(bgr, pt["D"], pt["C"], (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.25)
        for name, p in pt.items():
            cv2.circle(bgr, p, 2, KEYPOINT_RGB[name][::-1], -1, cv2.LINE_AA)
    return bgr[..., ::-1].copy()


def snapshot_image(frame: RGBDFrame, truth: FrameTruth) -> np.ndarray:
    """``(H, 3W, 3)`` uint8 RGB: colour | depth colour map | ground-truth overlay."""
    return np.concatenate([frame.color, depth_colormap(frame), overlay(frame, truth)], axis=1)


def snapshot(camera: SimCamera, seq: int = 0, path: str | Path | None = None) -> np.ndarray:
    """The side-by-side picture of frame ``seq`` of a ``SimCamera`` (``(H, 3W, 3)`` RGB),
    written to ``path`` (PNG, JPEG, ... by its suffix) when given."""
    image = snapshot_image(camera.frame_at(seq), camera.ground_truth(seq))
    if path is not None and not cv2.imwrite(str(path), image[..., ::-1]):
        raise OSError(f"snapshot: could not write {path}")
    return image
