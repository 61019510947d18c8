"""Plot harvestd's measured stem length against its angle error, shoot by shoot, into
``docs/img/tea-stem-length.png``: what the pipeline's ``quality.stem_seen`` flag
(``pipeline.min_stem_length_m``) sees.

    python tools/make_stem_figure.py [--seed 2000] [--scenes 12] [--out PATH]

Two panels, each one ``harvestd eval tea`` run (``service.eval_tea.run``): three views
on ground-truth masks (the default benchmark), and one view on the bundled model's
masks (what the embedded default runs). x: the stem length harvestd measured along
its graph (``info["stem_length_m"]``), y: its angle error (log scale); red: shoots
over 7.5 deg. The vertical line is the threshold: shoots left of it are published
with ``stem_seen: false`` and not cut. Plain numpy + OpenCV drawing, as
``tools/make_pose_figure.py``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from pipeline.config import PipelineConfig
from service.eval_tea import Benchmark, run

W, H = 560, 400
LEFT, RIGHT, TOP, BOTTOM = 62, 16, 34, 48
X_MAX_MM = 60.0
Y_MIN, Y_MAX = 0.1, 180.0
GREY, RED, INK, GUIDE = (150, 150, 150), (40, 40, 220), (30, 30, 30), (200, 120, 40)


def _xy(length_mm: float, angle: float) -> tuple[int, int]:
    x = LEFT + (W - LEFT - RIGHT) * min(max(length_mm, 0.0), X_MAX_MM) / X_MAX_MM
    a = np.clip(angle, Y_MIN, Y_MAX)
    y = TOP + (H - TOP - BOTTOM) * (1.0 - np.log(a / Y_MIN) / np.log(Y_MAX / Y_MIN))
    return int(round(x)), int(round(y))


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.45) -> None:
    cv2.putText(img, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, INK, 1, cv2.LINE_AA)


def panel(length_m: np.ndarray, angle: np.ndarray, threshold_m: float, title: str) -> np.ndarray:
    img = np.full((H, W, 3), 255, np.uint8)
    x0, y0 = _xy(0, Y_MIN)
    x1, y1 = _xy(X_MAX_MM, Y_MAX)
    cv2.rectangle(img, (x0, y1), (x1, y0), INK, 1)
    for mm in range(0, int(X_MAX_MM) + 1, 10):
        x, _ = _xy(mm, Y_MIN)
        cv2.line(img, (x, y0), (x, y0 + 4), INK, 1)
        _text(img, str(mm), (x - 8, y0 + 18))
    for deg in (0.1, 1, 10, 100):
        _, y = _xy(0, deg)
        cv2.line(img, (x0 - 4, y), (x0, y), INK, 1)
        _text(img, f"{deg:g}", (x0 - 34, y + 4))
    _text(img, "stem length seen (mm)", (W // 2 - 80, H - 10))
    _text(img, "deg", (8, TOP + 10))
    tx, _ = _xy(threshold_m * 1e3, Y_MIN)
    cv2.line(img, (tx, y1), (tx, y0), GUIDE, 1, cv2.LINE_AA)
    _, ty = _xy(0, 7.5)
    cv2.line(img, (x0, ty), (x1, ty), GUIDE, 1, cv2.LINE_AA)
    over = angle > 7.5
    for length, a, bad in zip(length_m * 1e3, angle, over, strict=True):
        cv2.circle(img, _xy(length, a), 3, RED if bad else GREY, -1, cv2.LINE_AA)
    flagged = length_m < threshold_m
    _text(img, title, (LEFT, 20), 0.5)
    _text(
        img,
        f"left of {threshold_m * 1e3:g} mm: {flagged.sum()} flagged, "
        f"{(flagged & over).sum()} of them > 7.5 deg",
        (LEFT + 6, TOP + 18),
    )
    _text(
        img,
        f"right: {(~flagged).sum()} trusted, {(~flagged & over).sum()} > 7.5 deg",
        (LEFT + 6, TOP + 36),
    )
    return img


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=2000)
    ap.add_argument("--scenes", type=int, default=12)
    ap.add_argument("--out", default="docs/img/tea-stem-length.png")
    args = ap.parse_args(argv)
    threshold = PipelineConfig().min_stem_length_m
    panels = []
    scenes = {"seed": args.seed, "scenes": args.scenes}
    for bench, title in (
        (Benchmark(**scenes), "3 views, ground-truth masks"),
        (Benchmark(**scenes, views=1, masks="model"), "1 view, bundled model's masks"),
    ):
        r = run(bench, log=print)["_per_shoot"]["harvestd"]
        panels.append(panel(r["stem_length_m"], r["angle_deg"], threshold, title))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.concatenate(panels, axis=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
