"""The corn profile from the seed's method to ours, one change at a time, measured as
``harvestd eval corn`` measures (docs/corn.md, "What we changed and why").

    python tools/corn_steps.py [--seed 0] [--scenes 6] [--masks gt|model] [--json]

Each row adds one change to the row above it, from ``seed`` (the corn seed's steps as
it gives them: the box's points, the cluster with the most points over distance, every
mixture component a segment with its mean for an angle and its largest cluster for a
grasp point) to ``harvestd`` (ours, ``pipeline.corn.method: harvestd``); a last row
runs ours on the box's points (``pipeline.corn.points: box``). The default
scenes 0-5 are the ones ours was tuned on; the held-out benchmark is ``harvestd eval
corn`` (seeds 2000-2011).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from pipeline.corn import CornParams, method_params  # noqa: E402
from service.eval_corn import CornBenchmark, run  # noqa: E402


def steps() -> dict[str, tuple[str, CornParams]]:
    """The cumulative variants, by name: (points, settings)."""
    p = method_params("seed", CornParams(voxel_m=0.0))
    out = {"seed": ("box", p)}
    out["+ the mask's points"] = ("mask", p)
    p = replace(p, one_cluster=False)
    out["+ every cluster"] = ("mask", p)
    p = replace(p, merge_deg=8.0)
    out["+ merge within 8 deg"] = ("mask", p)
    p = replace(p, max_sd_deg=15.0)
    out["+ drop sd > 15 deg"] = ("mask", p)
    p = replace(p, all_pieces=True)
    out["+ every piece"] = ("mask", p)
    p = replace(p, piece_angle="median")
    out["+ own median (harvestd)"] = ("mask", p)
    assert p == method_params("harvestd", CornParams(voxel_m=0.0)), "the last step is ours"
    out["harvestd, the box's points"] = ("box", p)  # not a step: ours on the seed's points
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenes", type=int, default=6)
    ap.add_argument("--masks", choices=("gt", "model"), default="gt")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    b = CornBenchmark(seed=args.seed, scenes=args.scenes, masks=args.masks)
    report = run(
        b, None if args.json else (lambda s: print(s, file=sys.stderr, flush=True)), variants=steps()
    )
    report.pop("_per_target")
    if args.json:
        print(json.dumps(report))
        return 0
    c = report["counts"]
    print(
        f"corn, {args.scenes} scenes from seed {args.seed}, {args.masks} masks: {c['instances']} instances, "
        f"{c['segments']} segments seen by >= {b.min_px} px"
    )
    print(
        f"{'':28}{'segments found':>16}{'angle rmse':>12}{'targets':>9}{'off':>6}{'rmse':>7}"
        f"{'> 10 deg':>10}{'surface p90':>13}{'ms/leaf':>9}"
    )
    for name, m in report["methods"].items():
        s, t = m["segments"], m["targets"]
        print(
            f"{name:28}{s['found']:>8} ({s['recall']:.3f}){s['angle_deg']['rmse']:>12.2f}{t['n']:>9}"
            f"{t['off_segment']:>6}{t['angle_deg']['rmse']:>7.2f}{t['over_10_deg']:>10}"
            f"{t['surface_mm']['p90']:>10.1f} mm{m['ms_per_instance']:>9.1f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
