"""Could the 2D LiDAR find the corn stalks? A study, not a pipeline stage (docs/corn.md,
"What is left").

    python tools/lidar_stalk_study.py [--scenes 8] [--scans 1,20,40]

The simulated UTM-30LX (``sim_drivers/lidar.py``: a horizontal plane 0.20 m up on the
lane's centre line, 10 mm range noise) scans corn scenes ``0 .. scenes-1``; the ranges
of ``n`` scans of a standing robot are averaged per beam (outliers over 30 mm from
the median dropped), the returns are cut into segments at range jumps, and each
segment whose circle fit (algebraic, then Gauss-Newton on the distances) has a radius
of 5-22.5 mm, a centre behind the arc and an RMS residual under ``--rms-mm`` is called
a stalk. A call is right when a stalk's axis (the simulator's truth) is within 20 mm;
recall counts the stalks hit by at least 6 beams. Prints recall, precision, the centre
error and the diameter error for each ``n`` and jump threshold.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sim_drivers.lidar import SimLidar  # noqa: E402
from sim_drivers.scene import Part  # noqa: E402


def segments(r: np.ndarray, jump_m: float) -> list[np.ndarray]:
    """Runs of consecutive valid beams whose ranges step by at most ``jump_m``."""
    out: list[list[int]] = []
    cur: list[int] = []
    for i in range(len(r)):
        if not np.isfinite(r[i]) or (cur and abs(r[i] - r[cur[-1]]) > jump_m):
            if cur:
                out.append(cur)
            cur = [] if not np.isfinite(r[i]) else [i]
            continue
        cur.append(i)
    if cur:
        out.append(cur)
    return [np.array(s) for s in out]


def fit_circle(p: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Centre, radius and RMS residual of the circle through ``(N, 2)`` points."""
    A = np.column_stack([p, np.ones(len(p))])
    c, *_ = np.linalg.lstsq(A, (p * p).sum(1), rcond=None)
    ctr = c[:2] / 2
    R = float(np.sqrt(max(c[2] + ctr @ ctr, 0.0)))
    for _ in range(10):
        d = p - ctr
        dist = np.linalg.norm(d, axis=1)
        J = np.column_stack([-d / dist[:, None], -np.ones(len(p))])
        step, *_ = np.linalg.lstsq(J, -(dist - R), rcond=None)
        ctr, R = ctr + step[:2], R + step[2]
    res = np.linalg.norm(p - ctr, axis=1) - R
    return ctr, float(R), float(np.sqrt(np.mean(res**2)))


def averaged(scans: np.ndarray) -> np.ndarray:
    """Per-beam mean of ``(n, N)`` ranges within 30 mm of their median (NaN where fewer
    than half the scans returned)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        med = np.nanmedian(scans, 0)
    ok = np.isfinite(scans) & (np.abs(scans - med) < 0.03)
    n = ok.sum(0)
    return np.where(n >= max(1, len(scans) // 2), np.where(ok, scans, 0).sum(0) / np.maximum(n, 1), np.nan)


def detect(r: np.ndarray, a: np.ndarray, jump_m: float, rms_m: float, min_beams: int) -> list[tuple]:
    found = []
    for s in segments(r, jump_m):
        if len(s) < min_beams:
            continue
        p = np.column_stack([r[s] * np.cos(a[s]), r[s] * np.sin(a[s])])
        if np.linalg.norm(p[-1] - p[0]) > 0.045:
            continue
        ctr, R, rms = fit_circle(p)
        if 0.005 <= R <= 0.0225 and np.linalg.norm(ctr) > np.min(r[s]) and rms <= rms_m:
            found.append((ctr, R))
    return found


def stalks(lidar: SimLidar) -> list[tuple[np.ndarray, float, int]]:
    """Each stalk's axis in the laser frame at the scan's height, its radius there, and
    how many beams hit it (a collar's band round it, a mesh of its own, not counted)."""
    truth = lidar.ground_truth(0)
    T = truth.T_world_laser
    Ti = np.linalg.inv(T)
    out = []
    for k, m in enumerate(lidar.scene.meshes):
        if m.part_id != Part.STALK or m.category != "stalk":  # not a collar's band (also STALK)
            continue
        c = m.vertices[:, :2].mean(0)
        near = m.vertices[np.abs(m.vertices[:, 2] - T[2, 3]) < 0.05]
        radius = float(np.median(np.linalg.norm(near[:, :2] - c, axis=1)))
        out.append(
            ((Ti @ np.array([c[0], c[1], T[2, 3], 1.0]))[:2], radius, int((truth.mesh_index == k).sum()))
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=8)
    ap.add_argument("--scans", default="1,20,40", help="scans averaged, comma-separated")
    ap.add_argument("--jump-mm", default="12,20")
    ap.add_argument("--rms-mm", type=float, default=2.0)
    ap.add_argument("--min-beams", type=int, default=7)
    args = ap.parse_args(argv)
    ns = [int(x) for x in args.scans.split(",")]
    scenes = []
    leaf = 0  # beams that hit a leaf blade
    for seed in range(args.scenes):
        lidar = SimLidar(profile="corn", seed=seed)
        leaf += int((lidar.ground_truth(0).part_ids == Part.LEAF).sum())
        scans = np.stack([lidar.scan_at(k).ranges_m.astype(np.float64) for k in range(max(ns))])
        scenes.append((lidar.scan_at(0).angles, scans, stalks(lidar)))
        print(f"\rscene {seed + 1}/{args.scenes}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    total = sum(len(t) for _, _, t in scenes)
    hit = sum(1 for _, _, t in scenes for _, _, beams in t if beams)
    stalk = sum(b for _, _, t in scenes for _, _, b in t)
    print(
        f"{total} stalks in {args.scenes} scenes, {hit} hit by a beam; "
        f"{stalk} beams hit a stalk, {leaf} a leaf"
    )
    for n in ns:
        for jump in (float(x) / 1e3 for x in args.jump_mm.split(",")):
            visible = hits = calls = wrong = 0
            pos, diam = [], []
            for a, scans, truth in scenes:
                r = averaged(scans[:n]) if n > 1 else scans[0]
                seen = {i for i, (_, _, beams) in enumerate(truth) if beams >= 6}
                visible += len(seen)
                taken: set[int] = set()
                for ctr, R in detect(r, a, jump, args.rms_mm / 1e3, args.min_beams):
                    calls += 1
                    d = [
                        np.linalg.norm(c - ctr) if b and i not in taken else np.inf
                        for i, (c, _, b) in enumerate(truth)
                    ]
                    i = int(np.argmin(d))
                    if d[i] > 0.02:
                        wrong += 1
                        continue
                    taken.add(i)
                    hits += i in seen
                    pos.append(d[i] * 1e3)
                    diam.append(abs(2 * (R - truth[i][1])) * 1e3)
            print(
                f"{n:3d} scans, jump {jump * 1e3:4.0f} mm: recall {hits / max(visible, 1):.2f} "
                f"({hits}/{visible} stalks hit by >= 6 beams), "
                f"precision {1 - wrong / max(calls, 1):.2f} ({calls} calls), "
                f"centre {np.median(pos) if pos else float('nan'):.1f} mm median, diameter "
                f"{np.median(diam) if diam else float('nan'):.1f} mm median off"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
