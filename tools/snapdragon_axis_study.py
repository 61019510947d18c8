"""Where the seed's PCA puts a snapdragon floret's axis, and whether turning it by a
fixed angle mends it. A study, not a method (docs/flower.md, "What is left").

    python tools/snapdragon_axis_study.py [--seed 0] [--scenes 40]

Poses the flowers of simulated flower scenes ``seed .. seed+scenes-1`` with the
simulator's masks, one D405 view, through the flower profile (``harvestd eval
flower``'s pipeline), and for each snapdragon floret compares the seed's axis (the
cloud's least-spread vector, signed by world down) with the true one: how far apart,
and towards which side (the azimuth about the seed's axis, 0 towards world up). Then
two corrections that need nothing but the floret's own pose: the axis turned by a
fixed angle towards world down (the hood over the mouth faces the spike's tip, which
is up), and the axis put at a fixed angle from down with the seed's azimuth.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.core import down_in_camera  # noqa: E402
from service.eval_flower import FlowerBenchmark, _pipeline  # noqa: E402
from service.eval_tea import match_instances, truth_instances  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402


def figures(e: np.ndarray) -> str:
    return f"mean {e.mean():.1f} deg, median {np.median(e):.1f}, p90 {np.percentile(e, 90):.1f}"


def angle(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(u @ v / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


def turned(n: np.ndarray, towards: np.ndarray, deg: float) -> np.ndarray:
    w = towards - (towards @ n) * n
    if np.linalg.norm(w) < 1e-9:
        return n
    w /= np.linalg.norm(w)
    t = np.radians(deg)
    return np.cos(t) * n + np.sin(t) * w


def florets(seed: int, scenes: int) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(seed's axis, true axis, world down), camera frame, of every snapdragon posed."""
    pipeline = _pipeline(FlowerBenchmark(seed=seed, scenes=scenes))
    out = []
    for s in range(seed, seed + scenes):
        cam = SimCamera(profile="flower", seed=s, sensor="d405", realtime=False)
        frame, truth = cam.frame_at(0), cam.ground_truth(0)
        byid = {t.instance_id: t for t in truth.targets}
        pipeline.segmenter.instances = [inst for inst, _ in truth_instances(truth)]
        result = pipeline.process(frame)
        down = down_in_camera(frame)
        ids = match_instances([t.extras["instance"] for t in result.targets], truth)
        for target, k in zip(result.targets, ids, strict=True):
            if k is not None and byid[k].species == "snapdragon":
                out.append((target.extras["pose"].axis, np.asarray(byid[k].camera.axis), down))
        print(f"\rscene {s - seed + 1}/{scenes}: {len(out)} florets", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", type=int, default=40)
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    rows = florets(args.seed, args.scenes)
    err = np.array([angle(n, a) for n, a, _ in rows])
    az = []
    for n, a, down in rows:
        u = -down - (-down @ n) * n
        u /= np.linalg.norm(u)
        az.append(np.degrees(np.arctan2(a @ np.cross(n, u), a @ u)) % 360)
    az = np.array(az)
    close = err < 45
    last = args.seed + args.scenes - 1
    print(f"{len(rows)} snapdragon florets, scenes {args.seed}..{last}, gt masks, one view")
    print(f"  the seed's axis: {figures(err)}")
    print(
        f"  within 45 deg: {close.sum()}, off by {np.median(err[close]):.1f} deg (median), towards azimuth "
        f"{np.median(az[close]):.0f} deg (10-90 %: {np.percentile(az[close], 10):.0f}-"
        f"{np.percentile(az[close], 90):.0f}; 180 = world down)"
    )
    for deg in (20, 25, 30, 35):
        e = np.array([angle(turned(n, down, deg), a) for n, a, down in rows])
        print(f"  turned {deg} deg towards down: {figures(e)}")
    for tilt in (35, 40, 45):
        e = []
        for n, a, down in rows:
            h = n - (n @ down) * down
            h /= np.linalg.norm(h)
            e.append(angle(np.cos(np.radians(tilt)) * down + np.sin(np.radians(tilt)) * h, a))
        print(f"  {tilt} deg from down, the seed's azimuth: {figures(np.array(e))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
