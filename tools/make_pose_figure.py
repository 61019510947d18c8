"""Draw fused tea-shoot clouds with their true (red) and estimated (blue) pose lines,
like the tea seed's Figure 13, into ``docs/img/tea-pose-fused.png``.

    python tools/make_pose_figure.py [--seed 3] [--views 3] [--shoots 4,9,12,15] [--out PATH]

Each panel is one shoot of a simulated scene as ``harvestd eval tea`` builds it
(D405 views on an arc, ground-truth masks, flying-pixel rejection, fusion in the world
frame with the reported poses, voxel + SOR), seen from the side: an orthographic view
along the horizontal direction in which the cloud is thinnest, world up at the top.
Points are shaded by depth (near is light). Red: the simulator's line D->C, blue:
``harvestd``'s, each drawn from a little above its D to a little beyond its C; the
last panel is the scene's worst shoot; the caption gives the angle and the
line-to-line distance errors (Eqs. 18-19). Open3D's offscreen renderer needs a GPU
that this project's machines lack, so this is plain numpy + OpenCV drawing.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from pipeline.clean import clean
from pipeline.config import PipelineConfig
from pipeline.metrics import angle_error_deg, line_distance
from pipeline.tea import estimate
from service.eval_tea import Benchmark, scene_shoots

PANEL = 420
RED = (40, 40, 230)  # BGR
BLUE = (230, 110, 30)


def side_view(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(right, up, towards_viewer)`` unit vectors: world z up, looking along the
    horizontal direction in which the cloud is thinnest."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    w, v = np.linalg.eigh(np.cov(xy.T))
    thin = np.array([*v[:, np.argmin(w)], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    return np.cross(up, thin), up, thin


def panel(points: np.ndarray, lines: list[tuple[np.ndarray, np.ndarray, tuple]], caption: str) -> np.ndarray:
    """One ``(PANEL, PANEL, 3)`` BGR image: the cloud and the lines ``(start, end, colour)``."""
    right, up, towards = side_view(points)
    every = np.vstack([points] + [np.stack([a, b]) for a, b, _ in lines])
    uv = np.stack([every @ right, -(every @ up)], axis=1)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    scale = 0.82 * PANEL / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2

    def px(p: np.ndarray) -> np.ndarray:
        q = np.stack([p @ right, -(p @ up)], axis=-1)
        return np.rint((q - centre) * scale + PANEL / 2).astype(np.int32)

    img = np.full((PANEL, PANEL, 3), 255, np.uint8)
    depth = points @ towards
    order = np.argsort(depth)  # far first, near drawn over it
    shade = (depth[order] - depth.min()) / max(float(np.ptp(depth)), 1e-9)
    colours = np.stack([60 + 60 * shade, 120 + 100 * shade, 40 + 60 * shade], axis=1).astype(np.uint8)
    for (u, v), c in zip(px(points[order]), colours, strict=True):
        cv2.circle(img, (int(u), int(v)), 2, tuple(int(x) for x in c), -1, cv2.LINE_AA)
    for a, b, colour in lines:
        (u0, v0), (u1, v1) = px(np.stack([a, b]))
        cv2.line(img, (int(u0), int(v0)), (int(u1), int(v1)), colour, 2, cv2.LINE_AA)
    cv2.putText(img, caption, (10, PANEL - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    return img


def segment(D: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line D->C drawn from 40 % of |DC| above D to 40 % beyond C."""
    return D - 0.4 * (C - D), C + 0.4 * (C - D)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3, help="scene seed (3: a tuning scene, not the benchmark's)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument(
        "--shoots", default="", help="shoot ids, comma-separated (default: four spread over the row)"
    )
    ap.add_argument("--out", default="docs/img/tea-pose-fused.png")
    args = ap.parse_args(argv)

    pcfg = PipelineConfig()
    shoots, _ = scene_shoots(Benchmark(views=args.views), args.seed, pcfg, None)
    up = np.array([0.0, 0.0, 1.0])
    posed = {}
    for s in shoots:
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        if len(pts) >= pcfg.min_points:
            line = estimate("harvestd", pts, up, canopy=s.surroundings)
            posed[s.shoot] = (s, pts, line, float(angle_error_deg(line.direction, s.direction)))
    if args.shoots:
        wanted = [int(k) for k in args.shoots.split(",")]
    else:  # three spread over the row and the scene's worst, as the seed's figure shows failures
        worst = max(posed, key=lambda k: posed[k][3])
        wanted = [k for k in sorted(posed) if k != worst][:: max(len(posed) // 3, 1)][:3] + [worst]
    tiles = []
    for k in wanted:
        s, pts, line, a = posed[k]
        d = 1e3 * float(line_distance(line.point, line.direction, s.D, s.direction))
        caption = f"shoot {k}, {s.n_views} views, {len(pts)} pts: {a:.1f} deg, {d:.2f} mm"
        lines = [(*segment(s.D, s.C), RED), (*segment(line.point, line.stem_point), BLUE)]
        tiles.append(panel(pts, lines, caption))
    while len(tiles) % 2:
        tiles.append(np.full_like(tiles[0], 255))
    rows = [np.hstack(tiles[i : i + 2]) for i in range(0, len(tiles), 2)]
    grid = np.vstack(rows)
    cv2.rectangle(grid, (0, 0), (grid.shape[1] - 1, grid.shape[0] - 1), (200, 200, 200), 1)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid)
    print(f"wrote {out} ({len(wanted)} shoots of scene {args.seed})")


if __name__ == "__main__":
    main()
