"""Draw the simulated tea crops of docs/tea-pose.md ("Set harvestd for your crop") side by
side into ``docs/img/tea-crops.png``: the same scene seed rendered with the profile's
own scene parameters and with each of ``benchmarks/crops/*.yaml``, colour with the
ground truth over it (masks tinted by class, A / B / C and the pose line, as
``harvestd sim snapshot`` draws them), the middle of the frame.

    python tools/make_crop_figure.py [--seed 920] [--out PATH]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from sim_drivers.camera import SimCamera
from sim_drivers.scene import load_scene_file
from sim_drivers.snapshot import overlay

ROOT = Path(__file__).resolve().parents[1]
CROPS = (
    ("the profile's crop", None),
    ("long stems", "long-stems.yaml"),
    ("small shoots", "small-shoots.yaml"),
    ("leaning stems", "leaning.yaml"),
)


def panel(seed: int, scene: dict | None, title: str) -> np.ndarray:
    """The middle 560x300 of frame 0 (848x480) with the truth drawn, titled (BGR)."""
    cam = SimCamera(seed=seed, realtime=False, scene=scene)
    rgb = overlay(cam.frame_at(0), cam.ground_truth(0))
    h, w = rgb.shape[:2]
    y0, x0 = (h - 300) // 2, (w - 560) // 2
    bgr = np.ascontiguousarray(rgb[y0 : y0 + 300, x0 : x0 + 560, ::-1])
    cv2.rectangle(bgr, (0, 0), (560, 26), (255, 255, 255), -1)
    cv2.putText(bgr, title, (8, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    return bgr


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=920)
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "tea-crops.png"))
    args = ap.parse_args(argv)
    panels = []
    for title, name in CROPS:
        scene = load_scene_file(str(ROOT / "benchmarks" / "crops" / name)) if name else None
        panels.append(panel(args.seed, scene, title if not name else f"{title} ({name})"))
    gap = np.full((300, 6, 3), 255, np.uint8)
    rows = [
        np.concatenate([panels[0], gap, panels[1]], axis=1),
        np.concatenate([panels[2], gap, panels[3]], axis=1),
    ]
    image = np.concatenate([rows[0], np.full((6, rows[0].shape[1], 3), 255, np.uint8), rows[1]], axis=0)
    if not cv2.imwrite(args.out, image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise SystemExit(f"make_crop_figure: could not write {args.out}")
    print(f"wrote {args.out} ({image.shape[1]}x{image.shape[0]})")


if __name__ == "__main__":
    main()
