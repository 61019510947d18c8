"""Draw simulated flowers' clouds with their true (red) and estimated (blue) main axes
and plucking points, like the flower seed's Figure 15, into ``docs/img/flower-pose.png``.

    python tools/make_flower_figure.py [--seed 5] [--out docs/img/flower-pose.png]

Each panel is one ripe flower of the scene as ``harvestd eval flower`` poses it (one
D405 view, the simulator's masks, flying-pixel rejection, voxel + SOR, the flower
profile's PCA pose), seen from the side (world up at the top, looking along the
horizontal direction in which the cloud is thinnest): red the true main axis from the
top centre to the true plucking point (a red square), blue the estimated one to the
plucking point the seed's upper line gives (a blue square), a blue circle where the
seed's regression line would put it. Two panels per species: its best-posed and its
worst-posed flower of the scene. Plain numpy + OpenCV drawing (the tea figure's).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_pose_figure import BLUE, PANEL, RED, panel, write_grid  # noqa: E402

from pipeline.config import PipelineConfig  # noqa: E402
from pipeline.core import Pipeline  # noqa: E402
from pipeline.flower import SEED_FIT_MM, pluck_height_m  # noqa: E402
from service.eval_cli import FixedSegmenter  # noqa: E402
from service.eval_flower import flower_errors  # noqa: E402
from service.eval_tea import match_instances, truth_instances  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402


def _world(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return np.asarray(p) @ T[:3, :3].T + T[:3, 3]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=5, help="scene seed (5: a tuning scene, not the benchmark's)")
    ap.add_argument("--out", default="docs/img/flower-pose.png")
    args = ap.parse_args(argv)
    cfg = PipelineConfig(profile="flower")
    pipeline = Pipeline(cfg)
    cam = SimCamera(profile="flower", seed=args.seed, realtime=False)
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    byid = {t.instance_id: t for t in truth.targets}
    pipeline.segmenter = FixedSegmenter()
    pipeline.segmenter.instances = [inst for inst, _ in truth_instances(truth)]
    result = pipeline.process(frame)
    T = frame.T_world_camera
    posed = []
    for target, k in zip(
        result.targets, match_instances([t.extras["instance"] for t in result.targets], truth), strict=True
    ):
        if k is not None:
            posed.append((target, byid[k], flower_errors(target, byid[k])))
    tiles = []
    for species in ("marigold", "snapdragon", "pansy"):
        mine = sorted((p for p in posed if p[1].species == species), key=lambda p: p[2]["axis_deg"])
        for target, tr, err in [mine[0], mine[-1]] if len(mine) > 1 else mine:
            pts = _world(T, target.extras["points"])
            pose = target.extras["pose"]
            fit = pose.top + pluck_height_m(pose.diameter_m, SEED_FIT_MM[species]) * pose.axis
            lines = [
                (_world(T, tr.camera.top), _world(T, tr.camera.plucking_point)),
                (_world(T, pose.top), _world(T, pose.plucking_point)),
            ]
            caption = (
                f"{species} {args.seed}/{tr.instance_id}: axis {err['axis_deg']:.1f} deg, "
                f"d {target.diameter_mm:.0f} mm ({1e3 * tr.diameter_m:.0f})"
            )
            img = panel(pts, [(a, b, c) for (a, b), c in zip(lines, (RED, BLUE), strict=True)], caption)
            tiles.append(_mark_ends(img, pts, lines, _world(T, fit)))
    write_grid(tiles, args.out)
    print(f"wrote {args.out} ({len(tiles)} flowers of scene {args.seed})")


def _mark_ends(img: np.ndarray, pts: np.ndarray, lines: list, fit: np.ndarray) -> np.ndarray:
    """Squares at the lines' far ends (the plucking points) and a circle at ``fit``, in
    the panel's own projection (the same as :func:`panel`'s)."""
    from make_pose_figure import side_view

    right, up, _ = side_view(pts)
    every = np.vstack([pts] + [np.stack([a, b]) for a, b in lines])
    uv = np.stack([every @ right, -(every @ up)], axis=1)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    scale = 0.82 * PANEL / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2

    def px(p: np.ndarray) -> tuple[int, int]:
        q = np.array([p @ right, -(p @ up)])
        u, v = np.rint((q - centre) * scale + PANEL / 2).astype(int)
        return int(u), int(v)

    for (_, end), colour in zip(lines, (RED, BLUE), strict=True):
        cv2.drawMarker(img, px(end), colour, cv2.MARKER_SQUARE, 12, 2, cv2.LINE_AA)
    cv2.circle(img, px(fit), 6, BLUE, 1, cv2.LINE_AA)
    return img


if __name__ == "__main__":
    main()
