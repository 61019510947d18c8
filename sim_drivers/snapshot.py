"""A side-by-side picture of one simulated frame: colour | depth colour map | ground
truth overlay (instance masks tinted by class, boxes; tea: keypoints A, B, C, D and the
pose line D->C; flower: the main axis from the top centre (yellow) to the plucking
point (red); corn: each leaf's segments tinted apart, their grasp points and
rolling angles; board: the board frame's axes and its inner corners where the truth
projects them). For a person to look at the simulator's output; it will back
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
CLASS_RGB = {
    "tea_Y": (255, 60, 200),
    "tea_I": (40, 160, 255),
    "tea_V": (255, 140, 0),
    "marigold": (255, 150, 0),
    "snapdragon": (255, 60, 200),
    "pansy": (150, 90, 255),
    None: (150, 150, 150),
}
KEYPOINT_RGB = {"A": (255, 40, 40), "B": (255, 255, 0), "C": (0, 120, 255), "D": (255, 255, 255)}
#: corn: tint per leaf segment (0, 1, 2 from the collar out), and of a twist between two
SEGMENT_RGB = ((255, 60, 200), (40, 200, 255), (255, 170, 0))
TWIST_RGB = (200, 200, 200)
#: corn: rolling angles are written next to this many of the most visible leaves
CORN_LABELS = 12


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
    if any(getattr(t, "T_camera_board", None) is not None for t in truth.targets):
        bgr = np.ascontiguousarray(img[..., ::-1])
        _draw_board(bgr, truth)  # a calibration board: no instances, its pose instead
        return bgr[..., ::-1].copy()
    tint = np.zeros_like(frame.color)
    labelled = np.zeros(truth.instance_ids.shape, bool)
    for t in truth.targets:
        mask = truth.instance_ids == t.instance_id
        tint[mask] = CLASS_RGB.get(t.class_name, CLASS_RGB[None])
        labelled |= mask
    segment_ids = getattr(truth, "segment_ids", None)
    if segment_ids is not None:  # corn: segments apart, twists grey
        table = np.array([*SEGMENT_RGB, TWIST_RGB], np.uint8)
        tint[labelled] = table[segment_ids[labelled]]
    img[labelled] = (0.45 * img[labelled] + 0.55 * tint[labelled]).astype(np.uint8)
    bgr = np.ascontiguousarray(img[..., ::-1])
    if segment_ids is not None:
        _draw_corn(bgr, truth)
        return bgr[..., ::-1].copy()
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
        if hasattr(t, "pose_line_uv"):  # flower: the main axis from the top to the plucking point
            top, pluck = t.pose_line_uv()
            if np.all(np.isfinite(top)) and np.all(np.isfinite(pluck)):
                a, b = (round(top[0]), round(top[1])), (round(pluck[0]), round(pluck[1]))
                cv2.arrowedLine(bgr, a, b, (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.25)
                cv2.circle(bgr, a, 2, KEYPOINT_RGB["B"][::-1], -1, cv2.LINE_AA)
                cv2.circle(bgr, b, 2, KEYPOINT_RGB["A"][::-1], -1, cv2.LINE_AA)
            continue
        uv = {name: getattr(t.uv, name) for name in "ABCD"}
        if not all(np.all(np.isfinite(p)) for p in uv.values()):
            continue
        pt = {k: (round(p[0]), round(p[1])) for k, p in uv.items()}
        cv2.arrowedLine(bgr, pt["D"], pt["C"], (255, 255, 255), 1, cv2.LINE_AA, tipLength=0.25)
        for name, p in pt.items():
            cv2.circle(bgr, p, 2, KEYPOINT_RGB[name][::-1], -1, cv2.LINE_AA)
    return bgr[..., ::-1].copy()


def _draw_corn(bgr: np.ndarray, truth: FrameTruth) -> None:
    """On a BGR image: for the ``CORN_LABELS`` most visible leaves, their box, their
    rolling angles (degrees, collar to tip) and the grasp points that are in sight
    (the surface seen at the point's pixel is within 5 mm of it)."""
    labelled = [t for t in truth.targets if t.class_name and t.box_xyxy is not None]
    h, w = truth.depth_m.shape
    tags: list[tuple[int, int, int, int]] = []  # label boxes drawn so far
    for t in sorted(labelled, key=lambda t: -t.visible_px)[:CORN_LABELS]:
        x0, y0, x1, y1 = t.box_xyxy
        cv2.rectangle(bgr, (x0, y0), (x1 - 1, y1 - 1), (235, 235, 235), 1)
        for seg in t.segments:
            u, v = np.rint(seg.grasp_uv).astype(int) if np.all(np.isfinite(seg.grasp_uv)) else (-1, -1)
            if not (0 <= u < w and 0 <= v < h) or not abs(truth.depth_m[v, u] - seg.grasp_camera[2]) < 0.005:
                continue
            cv2.circle(bgr, (int(u), int(v)), 5, (255, 255, 255), -1, cv2.LINE_AA)
            cv2.circle(bgr, (int(u), int(v)), 3, SEGMENT_RGB[seg.index][::-1], -1, cv2.LINE_AA)
        text = f"{t.instance_id}: " + "/".join(f"{s.rolling_angle_deg:.0f}" for s in t.segments)
        (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.42, 1)
        tag = (x0, y0, x0 + tw + 4, y0 + th + 6)
        if any(tag[0] < o[2] and o[0] < tag[2] and tag[1] < o[3] and o[1] < tag[3] for o in tags):
            continue  # it would cover another leaf's label
        tags.append(tag)
        cv2.rectangle(bgr, tag[:2], tag[2:], (30, 30, 30), -1)
        cv2.putText(
            bgr, text, (x0 + 2, y0 + th + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1, cv2.LINE_AA
        )


def _draw_board(bgr: np.ndarray, truth: FrameTruth) -> None:
    """On a BGR image: each board's true frame (x red, y green, z blue, two squares
    long; z points into the board) and its inner corners (id 0 ringed), from the truth."""
    K = truth.intrinsics.K
    for t in truth.targets:
        rvec, _ = cv2.Rodrigues(t.T_camera_board[:3, :3])
        tvec = t.T_camera_board[:3, 3]
        if tvec[2] <= 0:
            continue  # behind the camera
        for i, (u, v) in enumerate(t.corners_uv):
            if np.isfinite(u) and np.isfinite(v):
                p = (round(u), round(v))
                cv2.circle(bgr, p, 5 if i == 0 else 2, (0, 255, 255), 1 if i == 0 else -1, cv2.LINE_AA)
        cv2.drawFrameAxes(bgr, K, np.zeros(5), rvec, tvec, 2 * t.square_m, 2)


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
