"""How well could any estimator pose the tea benchmark's shoots from what the views saw?

    python tools/tea_pose_bound.py [--seed 2000] [--scenes 12] [--views 3] [--tilt-deg T]
                                   [--prior-mm 18] [--json] [--figure PNG]

A diagnosis of ``harvestd eval tea`` (ground-truth masks), not a method: it reads the
simulator's geometry. For every shoot it takes the fused, cleaned cloud the estimators
get and asks how much of the stem is in it: the cloud's points within the stem's radius
plus ``--tol-mm`` of the true stem axis (the top 2 mm left out: the bud's base sits
there) give the lowest stem point any view saw. Then it poses the shoot as an estimator
would that knew everything seen exactly and nothing else:

* the foot seen (the lowest seen stem point within 1.5 mm of C along the stem): C
  itself;
* else the stem is followed down its true axis from the lowest point seen, for as much
  as a prior of the stem's total length (``--prior-mm``, harvestd's ``bud_stem_m``)
  leaves after the part seen (none when more than that was seen), and past the foot
  along the axis's last direction when the prior is longer than the stem;
* the apices: the true A and B (``bound``), or harvestd's (``bound, harvestd's
  apices``).

What the bound gets wrong is the hidden stem's length, which the cloud does not hold:
the stem's length is drawn from 15-40 mm independently of the bud and leaf. So the
shoots above 7.5 deg in the bound are above it for any estimator that reads the cloud
alone; the gap between harvestd and the bound is the estimator's. ``--figure`` draws
each shoot's two errors against each other (log axes, the 7.5 deg lines). Progress
goes to stderr; a 12-scene run takes about 20 s on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.clean import clean
from pipeline.core import harvestd_params
from pipeline.metrics import angle_error_deg
from pipeline.tea import estimate
from service.config import load as load_config
from service.eval_tea import Benchmark, scene_shoots
from sim_drivers.tea import ShootGeometry, build_tea_scene

UP = np.array([0.0, 0.0, 1.0])


def _dense_axis(stem_axis: np.ndarray, n: int = 400) -> tuple[np.ndarray, np.ndarray]:
    """The stem axis (``(K, 3)`` from C up) resampled to ``n`` points, and their arc
    length from C."""
    t = np.linspace(0.0, len(stem_axis) - 1.0, n)
    k = np.arange(len(stem_axis))
    dense = np.column_stack([np.interp(t, k, stem_axis[:, j]) for j in range(3)])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    return dense, arc


def seen_stem_bottom(
    points: np.ndarray, geometry: ShootGeometry, tol_m: float = 0.0008, top_skip_m: float = 0.002
) -> float:
    """Arc length from C (metres) of the lowest cloud point on the stem: within the
    stem's radius plus ``tol_m`` of its axis, below its top ``top_skip_m``. The stem's
    length when no point is on it."""
    dense, arc = _dense_axis(np.asarray(geometry.stem_axis, dtype=np.float64))
    pts = np.asarray(points, dtype=np.float64)
    if not len(pts):
        return float(arc[-1])
    dist, nearest = cKDTree(dense).query(pts)
    on = dist <= geometry.stem_diameter_m / 2 + tol_m
    arcs = arc[nearest[on]]
    arcs = arcs[arcs < arc[-1] - top_skip_m]
    return float(arcs.min()) if len(arcs) else float(arc[-1])


def bound_stem_point(
    geometry: ShootGeometry, bottom_m: float, prior_m: float, foot_m: float = 0.0015
) -> np.ndarray:
    """C as an estimator that knew the seen stem exactly would put it: the true C when
    the lowest seen stem point (``bottom_m`` up the stem from C) is within ``foot_m``
    of it; else ``prior_m`` of stem in all (the part seen counted) down the true axis
    from that point, extended past C along the axis's last direction if the prior is
    longer."""
    dense, arc = _dense_axis(np.asarray(geometry.stem_axis, dtype=np.float64))
    if bottom_m <= foot_m:
        return np.asarray(geometry.keypoints.C, dtype=np.float64)
    hidden = max(0.0, prior_m - (arc[-1] - bottom_m))
    at = bottom_m - hidden
    if at >= 0.0:
        return dense[int(np.abs(arc - at).argmin())]
    last = dense[0] - dense[10]
    return dense[0] + (-at) * last / np.linalg.norm(last)


def _angle(a: np.ndarray, b: np.ndarray, c: np.ndarray, direction: np.ndarray) -> float:
    """The pose line's angle error (deg) with keypoints ``a``, ``b``, ``c``: D->C with D
    their mean."""
    v = 2.0 * c - a - b
    return float(angle_error_deg(v / np.linalg.norm(v), direction))


def run(b: Benchmark, prior_m: float, log=None) -> dict:
    """Per shoot: harvestd's angle error, the bound's with the true apices and with
    harvestd's, and how much of the stem the views saw; and the summary."""
    if b.masks != "gt":
        raise ValueError("the bound reads ground-truth masks' clouds (--masks gt)")
    cfg = load_config(b.config)
    pcfg = cfg.pipeline
    pcfg = pcfg.model_copy(update={"fuse": pcfg.fuse.for_segmenter(None)})
    harvestd = harvestd_params(pcfg)
    rows = []
    t0 = time.perf_counter()
    for seed in range(b.seed, b.seed + b.scenes):
        shoots, _ = scene_shoots(b, seed, pcfg, None)
        scene = build_tea_scene(seed)
        for s in shoots:
            pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
            if len(pts) < max(pcfg.min_points, 10):
                continue
            g = scene.targets[s.shoot - 1]
            line = estimate(
                "harvestd", pts, UP, canopy=s.surroundings, seen_through=s.seen_through, **harvestd
            )
            bottom = seen_stem_bottom(pts, g)
            c_hat = bound_stem_point(g, bottom, prior_m)
            k = g.keypoints
            a1, a2, _ = line.keypoints
            swapped = np.linalg.norm(a1 - k.B) + np.linalg.norm(a2 - k.A)
            if np.linalg.norm(a1 - k.A) + np.linalg.norm(a2 - k.B) > swapped:
                a1, a2 = a2, a1
            seen_a, seen_b = (pts[np.argmin(np.linalg.norm(pts - p, axis=1))] for p in (k.A, k.B))
            rows.append(
                {
                    "shoot": f"{s.seed}/{s.shoot}",
                    "harvestd_deg": float(angle_error_deg(line.direction, s.direction)),
                    "bound_deg": _angle(seen_a, seen_b, c_hat, s.direction),
                    "bound_true_apices_deg": _angle(k.A, k.B, c_hat, s.direction),
                    "bound_harvestd_apices_deg": _angle(a1, a2, c_hat, s.direction),
                    "apex_gap_mm": 1e3 * max(np.linalg.norm(seen_a - k.A), np.linalg.norm(seen_b - k.B)),
                    "stem_mm": 1e3 * _dense_axis(np.asarray(g.stem_axis, dtype=np.float64))[1][-1],
                    "lowest_seen_mm": 1e3 * bottom,
                }
            )
        if log:
            log(f"scene {seed}: {len(shoots)} shoots ({time.perf_counter() - t0:.0f} s)")

    def summary(key: str) -> dict:
        a = np.array([r[key] for r in rows])
        return {"mean": float(a.mean()), "max": float(a.max()), "over_7_5": int((a > 7.5).sum())}

    hidden = sum(r["lowest_seen_mm"] > 1.5 for r in rows)
    return {
        "benchmark": {"seed": b.seed, "scenes": b.scenes, "views": b.views, "tilt_deg": b.tilt_deg},
        "prior_mm": 1e3 * prior_m,
        "n": len(rows),
        "foot_unseen": int(hidden),
        "harvestd": summary("harvestd_deg"),
        "bound": summary("bound_deg"),
        "bound_true_apices": summary("bound_true_apices_deg"),
        "bound_harvestd_apices": summary("bound_harvestd_apices_deg"),
        "shoots": rows,
    }


def draw_figure(r: dict, path: str, size: int = 560) -> None:
    """Each shoot as a dot: the bound's angle error across, harvestd's up (log axes,
    0.05-100 deg), the diagonal, and the 7.5 deg lines. Above the horizontal line and
    left of the vertical: harvestd's errors the data did not force."""
    lo, hi, pad = np.log10(0.05), np.log10(100.0), 60
    span = size - 2 * pad
    img = np.full((size, size, 3), 255, np.uint8)

    def xy(b: float, h: float) -> tuple[int, int]:
        fx = (np.log10(max(b, 0.05)) - lo) / (hi - lo)
        fy = (np.log10(max(h, 0.05)) - lo) / (hi - lo)
        return int(pad + fx * span), int(size - pad - fy * span)

    grey, dark, font = (200, 200, 200), (40, 40, 40), cv2.FONT_HERSHEY_SIMPLEX
    for v in (0.1, 1.0, 10.0, 100.0):
        x, y = xy(v, v)
        cv2.line(img, (x, pad), (x, size - pad), grey, 1)
        cv2.line(img, (pad, y), (size - pad, y), grey, 1)
        cv2.putText(img, f"{v:g}", (x - 10, size - pad + 18), font, 0.45, dark, 1, cv2.LINE_AA)
        cv2.putText(img, f"{v:g}", (pad - 40, y + 5), font, 0.45, dark, 1, cv2.LINE_AA)
    cv2.line(img, xy(0.05, 0.05), xy(100, 100), (150, 150, 150), 1, cv2.LINE_AA)
    x75, y75 = xy(7.5, 7.5)
    cv2.line(img, (x75, pad), (x75, size - pad), (80, 80, 220), 1, cv2.LINE_AA)
    cv2.line(img, (pad, y75), (size - pad, y75), (80, 80, 220), 1, cv2.LINE_AA)
    for x in r["shoots"]:
        over = x["harvestd_deg"] > 7.5
        colour = (40, 40, 200) if over else (180, 110, 30)
        cv2.circle(img, xy(x["bound_deg"], x["harvestd_deg"]), 3, colour, -1, cv2.LINE_AA)
        if over:
            u, v = xy(x["bound_deg"], x["harvestd_deg"])
            cv2.putText(img, x["shoot"], (u + 5, v - 4), font, 0.4, colour, 1, cv2.LINE_AA)
    b = r["benchmark"]
    title = f"scenes {b['seed']}-{b['seed'] + b['scenes'] - 1}, {b['views']} view(s), {r['n']} shoots"
    cv2.putText(img, title, (pad, 24), font, 0.5, dark, 1, cv2.LINE_AA)
    cv2.putText(img, "harvestd's angle error (deg)", (8, 44), font, 0.45, dark, 1, cv2.LINE_AA)
    label = "bound's angle error (deg): what the views saw allows"
    cv2.putText(img, label, (pad, size - 16), font, 0.45, dark, 1, cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise OSError(f"could not write {path}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=2000, help="first scene (2000: the held-out scenes)")
    p.add_argument("--scenes", type=int, default=12)
    p.add_argument("--views", type=int, default=3)
    p.add_argument("--tilt-deg", type=float, default=None)
    p.add_argument("--prior-mm", type=float, default=None, help="the stem's length prior (bud_stem_m)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--figure", metavar="PNG", help="draw harvestd's error against the bound's")
    args = p.parse_args(argv)
    b = Benchmark(seed=args.seed, scenes=args.scenes, views=args.views, tilt_deg=args.tilt_deg)
    prior = load_config(None).pipeline.harvestd.bud_stem_m if args.prior_mm is None else args.prior_mm * 1e-3
    r = run(b, prior, log=lambda m: print(m, file=sys.stderr))
    if args.figure:
        draw_figure(r, args.figure)
    if args.json:
        print(json.dumps(r, indent=1))
        return 0
    print(
        f"tea pose bound: scenes {b.seed}..{b.seed + b.scenes - 1}, {b.views} view(s), gt masks, "
        f"{r['n']} shoots, foot unseen on {r['foot_unseen']}, stem prior {r['prior_mm']:.0f} mm"
    )
    print(f"{'':36s} {'mean':>6s} {'max':>6s} {'> 7.5':>6s}")
    for key, label in (
        ("harvestd", "harvestd"),
        ("bound", "bound (A, B: nearest points seen)"),
        ("bound_true_apices", "bound with the true A, B"),
        ("bound_harvestd_apices", "bound with harvestd's A, B"),
    ):
        s = r[key]
        print(f"{label:36s} {s['mean']:6.2f} {s['max']:6.1f} {s['over_7_5']:6d}")
    worst = [x for x in r["shoots"] if max(x["harvestd_deg"], x["bound_deg"]) > 7.5]
    for x in sorted(worst, key=lambda x: -x["harvestd_deg"]):
        print(
            f"  {x['shoot']:>8s}: harvestd {x['harvestd_deg']:5.1f}, bound {x['bound_deg']:5.1f} "
            f"(with harvestd's A, B {x['bound_harvestd_apices_deg']:5.1f}); stem {x['stem_mm']:.0f} mm, "
            f"lowest seen {x['lowest_seen_mm']:.1f} mm up, apices seen within {x['apex_gap_mm']:.1f} mm"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
