"""Draw simulated corn leaves with their true segments and the two methods' segments,
grasp points and rolling angles, and each leaf's distribution of per-point angles (like
the corn seed's Figures 5-7), into ``docs/img/corn-segments.png``.

    python tools/make_corn_figure.py [--seed 3] [--out docs/img/corn-segments.png]

Colours are rolling angles (OpenCV's turbo map, 40 deg blue to 140 deg red): a
segment coloured as the truth's under it has its angle. One row per leaf: the leaves
of the scene with two or three segments seen by at least 1,500 pixels, the largest
first (``--leaves`` of them). Columns:

1. the truth: the leaf's pixels coloured by their true segment's rolling angle (grey: a
   twist between two), each segment's angle written on it;
2. ``harvestd`` (ours, the mask's points) and 3. ``seed`` (the box's points): the points
   of each segment the method found, coloured by its rolling angle, a cross at its grasp
   point and its angle beside it (points the method left out of every segment: grey);
4. the histogram of the leaf's per-point rolling angles (``harvestd``'s normals) with
   the true angles (red ticks) and ours (blue ticks).

The simulator's masks; the camera's colour image, darkened, behind. Plain numpy +
OpenCV drawing.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.core import Pipeline  # noqa: E402
from service.eval_cli import FixedSegmenter  # noqa: E402
from service.eval_corn import pixels_of  # noqa: E402
from service.eval_tea import truth_instances  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402

TILE = 300
GREY = (150, 150, 150)
RED = (40, 40, 230)
BLUE = (230, 110, 30)


def colour_of(angle_deg: float) -> tuple[int, int, int]:
    """A rolling angle's colour (BGR, OpenCV's turbo map over 40-140 deg): the same angle
    is the same colour in every panel."""
    x = np.uint8(np.clip((angle_deg - 40.0) / 100.0, 0.0, 1.0) * 255)
    return tuple(int(c) for c in cv2.applyColorMap(np.array([[x]], np.uint8), cv2.COLORMAP_TURBO)[0, 0])


def _crop(box, shape, pad=10):
    x0, y0, x1, y1 = box
    return max(x0 - pad, 0), max(y0 - pad, 0), min(x1 + pad, shape[1]), min(y1 + pad, shape[0])


def _tile(img: np.ndarray, crop) -> tuple[np.ndarray, float, tuple[int, int]]:
    """The crop of ``img`` scaled into a TILE x TILE tile: (tile, scale, offset)."""
    x0, y0, x1, y1 = crop
    part = img[y0:y1, x0:x1]
    s = TILE / max(part.shape[0], part.shape[1])
    small = cv2.resize(part, (max(int(part.shape[1] * s), 1), max(int(part.shape[0] * s), 1)))
    tile = np.full((TILE, TILE, 3), 255, np.uint8)
    oy, ox = (TILE - small.shape[0]) // 2, (TILE - small.shape[1]) // 2
    tile[oy : oy + small.shape[0], ox : ox + small.shape[1]] = small
    return tile, s, (ox - int(x0 * s), oy - int(y0 * s))


def _label(tile: np.ndarray, text: str) -> None:
    cv2.putText(tile, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)


def _put(tile, xy, text, colour):
    x, y = int(np.clip(xy[0], 2, TILE - 60)), int(np.clip(xy[1], 30, TILE - 4))
    cv2.putText(tile, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 3, cv2.LINE_AA)
    cv2.putText(tile, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)


def _method_tile(bg, crop, target_list, K, name):
    tile, s, (ox, oy) = _tile(bg, crop)
    if not target_list:
        _label(tile, f"{name}: no segment")
        return tile
    leaf = target_list[0].extras["leaf"]
    u, v = pixels_of(leaf.points, K)
    colours = [colour_of(seg.rolling_angle_deg) for seg in leaf.segments]
    for k in range(len(leaf.points)):
        j = leaf.labels[k]
        c = GREY if j < 0 else colours[j]
        cv2.circle(tile, (int(u[k] * s + ox), int(v[k] * s + oy)), 2, c, -1)
    for t in target_list:
        j = t.extras["segment_index"]
        gu, gv = pixels_of(t.action_point[None], K)
        p = (int(gu[0] * s + ox), int(gv[0] * s + oy))
        cv2.drawMarker(tile, p, (0, 0, 0), cv2.MARKER_CROSS, 14, 3)
        cv2.drawMarker(tile, p, colours[j], cv2.MARKER_CROSS, 12, 1)
        _put(tile, (p[0] + 8, p[1] - 6), f"{t.rolling_angle_deg:.0f}", (0, 0, 0))
    _label(tile, f"{name}: {len(target_list)} segment(s)")
    return tile


def _histogram(angles: np.ndarray, true_deg, ours_deg) -> np.ndarray:
    tile = np.full((TILE, TILE, 3), 255, np.uint8)
    lo, hi, m = 20.0, 160.0, 24
    h, _ = np.histogram(angles, bins=np.arange(lo, hi + 1, 2.0))
    top = max(h.max(), 1)
    w = (TILE - 2 * m) / len(h)
    for i, c in enumerate(h):
        y = int((TILE - m) - c / top * (TILE - 3 * m))
        cv2.rectangle(tile, (int(m + i * w), y), (int(m + (i + 1) * w) - 1, TILE - m), GREY, -1)
    cv2.line(tile, (m, TILE - m), (TILE - m, TILE - m), (0, 0, 0), 1)

    def x_of(a):
        return int(m + (a - lo) / (hi - lo) * (TILE - 2 * m))

    for a in (40, 90, 140):
        cv2.putText(tile, f"{a}", (x_of(a) - 8, TILE - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    for a in true_deg:
        cv2.line(tile, (x_of(a), TILE - m), (x_of(a), 2 * m), RED, 2)
    for a in ours_deg:
        cv2.line(tile, (x_of(a), TILE - m + 4), (x_of(a), TILE - m - 12), BLUE, 2)
    _label(tile, "angles, deg: true (red), ours (blue)")
    return tile


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3, help="scene seed (3: a tuning scene, not the benchmark's)")
    ap.add_argument("--leaves", type=int, default=3)
    ap.add_argument("--out", default="docs/img/corn-segments.png")
    args = ap.parse_args(argv)
    cam = SimCamera(profile="corn", seed=args.seed, realtime=False)
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    K = frame.intrinsics
    pairs = truth_instances(truth)
    results = {}
    for method in ("harvestd", "seed"):
        p = Pipeline(
            PipelineConfig.model_validate(
                {"profile": "corn", "max_targets": 10_000, "corn": {"method": method}}
            )
        )
        p.segmenter = FixedSegmenter()
        p.segmenter.instances = [inst for inst, _ in pairs]
        results[method] = p.process(frame).targets
    byid = {t.instance_id: t for t in truth.targets}
    picked = [
        (inst, k)
        for inst, k in pairs
        if sum(s.visible_px >= 1500 for s in byid[k].segments) >= 2
        and any(t.extras["instance"] is inst for t in results["harvestd"])
    ]
    picked.sort(key=lambda ik: -byid[ik[1]].visible_px)
    bg = (frame.color[..., ::-1].astype(np.float32) * 0.45 + 140).astype(np.uint8)  # BGR, pale
    rows = []
    for inst, k in picked[: args.leaves]:
        crop = _crop(inst.box, bg.shape)
        tr = byid[k]
        paint = bg.copy()
        own = truth.instance_ids == k
        for s in tr.segments:
            paint[own & (truth.segment_ids == s.index)] = colour_of(s.rolling_angle_deg)
        paint[own & (truth.segment_ids < 0)] = GREY
        t0, sc, (ox, oy) = _tile(paint, crop)
        for s in tr.segments:
            if s.visible_px:
                vs, us = np.nonzero(own & (truth.segment_ids == s.index))
                p = (int(np.median(us) * sc + ox), int(np.median(vs) * sc + oy))
                _put(t0, p, f"{s.rolling_angle_deg:.0f}", (0, 0, 0))
        _label(t0, f"truth: leaf {k}, {len(tr.segments)} segment(s)")
        tiles = [t0]
        for method in ("harvestd", "seed"):
            mine = [t for t in results[method] if t.extras["instance"] is inst]
            tiles.append(_method_tile(bg, crop, mine, K, method))
        ours = [t for t in results["harvestd"] if t.extras["instance"] is inst]
        leaf = ours[0].extras["leaf"]
        tiles.append(
            _histogram(
                leaf.angles_deg,
                [s.rolling_angle_deg for s in tr.segments if s.visible_px],
                [t.rolling_angle_deg for t in ours],
            )
        )
        rows.append(np.hstack([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=230) for t in tiles]))
    if not rows:
        raise SystemExit(
            f"scene {args.seed}: no leaf with two segments seen that ours found; try another --seed"
        )
    grid = np.vstack(rows)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid)
    print(f"wrote {out} ({len(rows)} leaves of scene {args.seed})")


if __name__ == "__main__":
    main()
