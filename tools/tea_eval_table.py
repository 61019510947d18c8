"""Run the held-out tea pose benchmarks of ``docs/tea-pose.md`` and print its tables.

    python tools/tea_eval_table.py [--only 3v,1v] [--scenes 12] [--json-dir DIR] [--from-json DIR]

Each row is one ``harvestd eval tea`` run (``service.eval_tea.run``) on the held-out
scenes 2000-2011: the default benchmark (3 views, ground-truth masks), one view, the
views tilted 35 deg, five views, the bundled model's masks and the colour segmenter's,
the seed's failure cases as scenarios, and noisy reported poses without registration,
with one registration per view and with one per shoot's patch (errors in the world
frame, and in the camera frame the pipeline publishes in), and three of them with one
more view for each shoot that wants it (``--look-again``: docs/tea-pose.md, "Looking
again").
The first table is the seed's Tables 5 and 6 side by side for the three methods; the
second splits harvestd's shoots by its own verdict (``stem_length_m`` against the
pipeline's ``min_stem_length_m``: the targets the arm acts on, and those it flags as
stem unseen); the third says where the cutter goes (the picking point against the true
one, the picks that would cut nothing, and the tracks besides the shoots' own). With
``--json-dir`` every run's report is also written there as ``NAME.json``;
``--from-json`` prints the tables from such a folder without running anything.
Progress goes to stderr. All of it takes 10-15 minutes on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

from service.eval_tea import Benchmark, run

#: (name, label, benchmark): the rows, in the order the docs show them
BENCHMARKS: tuple[tuple[str, str, Benchmark], ...] = (
    ("3v", "3 views, gt masks (the default)", Benchmark()),
    ("1v", "1 view, gt masks", Benchmark(views=1)),
    ("3v-tilt35", "3 views, gt, 35° tilt", Benchmark(tilt_deg=35.0)),
    ("5v", "5 views, gt masks", Benchmark(views=5)),
    ("3v-model", "3 views, bundled model's masks", Benchmark(masks="model")),
    ("1v-model", "1 view, bundled model's masks (the embedded default)", Benchmark(views=1, masks="model")),
    ("3v-color", "3 views, colour segmenter's masks", Benchmark(masks="model", segmenter="color")),
    ("1v-color", "1 view, colour segmenter's masks", Benchmark(views=1, masks="model", segmenter="color")),
    ("3v-stem-missing", "3 views, gt, stem missing", Benchmark(scenario="stem-missing")),
    ("3v-partial", "3 views, gt, bud/leaf partly missing", Benchmark(scenario="partial")),
    ("3v-far", "3 views, gt, small shoots far away", Benchmark(scenario="far")),
    ("3v-pose-noise", "3 views, gt, pose noise 2 mm / 1°", Benchmark(pose_noise_mm=2.0, pose_noise_deg=1.0)),
    (
        "3v-pose-noise-icp",
        "3 views, gt, pose noise 2 mm / 1°, ICP of each view",
        Benchmark(pose_noise_mm=2.0, pose_noise_deg=1.0, icp=True),
    ),
    (
        "3v-pose-noise-camera",
        "3 views, gt, pose noise 2 mm / 1°, errors in the camera frame",
        Benchmark(pose_noise_mm=2.0, pose_noise_deg=1.0, frame="camera"),
    ),
    (
        "3v-pose-noise-icp-camera",
        "3 views, gt, pose noise 2 mm / 1°, ICP of each view, errors in the camera frame",
        Benchmark(pose_noise_mm=2.0, pose_noise_deg=1.0, icp=True, frame="camera"),
    ),
    (
        "3v-pose-noise-icp-patch",
        "3 views, gt, pose noise 2 mm / 1°, ICP of each shoot's patch",
        Benchmark(pose_noise_mm=2.0, pose_noise_deg=1.0, icp=True, icp_scope="patch"),
    ),
    ("3v-look-again", "3 views, gt masks, and a look again", Benchmark(look_again=True)),
    (
        "3v-model-look-again",
        "3 views, bundled model's masks, and a look again",
        Benchmark(masks="model", look_again=True),
    ),
    (
        "1v-model-look-again",
        "1 view, bundled model's masks, and a look again",
        Benchmark(views=1, masks="model", look_again=True),
    ),
)
METHODS = ("lsq", "pso-wls", "harvestd")


def _ci(s: dict) -> str:
    lo, hi = s["mean_ci95"]
    return f"{s['mean']:.2f} [{lo:.2f}, {hi:.2f}]"


def methods_table(rows: list[tuple[str, dict]]) -> str:
    """The seed's Tables 5 and 6 for every method, one block of rows per benchmark."""
    out = [
        "| benchmark | method | n | recall | angle max | mean [95 % CI] | median | MAD | > 7.5° "
        "| dist max (mm) | mean [95 % CI] | median | MAD | ms median |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, report in rows:
        for i, name in enumerate(METHODS):
            m = report["methods"][name]
            if not m["n"]:
                first = label if i == 0 else ""
                out.append(f"| {first} | {name} | 0 | {m['recall']:.3f} |" + " |" * 10)
                continue
            a, d = m["angle_deg"], m["distance_mm"]
            bold = "**" if name == "harvestd" else ""
            out.append(
                f"| {label if i == 0 else ''} | {bold}{name}{bold} | {m['n']} | {m['recall']:.3f} "
                f"| {a['max']:.1f} | {bold}{_ci(a)}{bold} | {a['median']:.2f} | {a['mad']:.2f} "
                f"| {m['n_angle_over_7.5_deg']} | {d['max']:.2f} | {_ci(d)} | {d['median']:.2f} "
                f"| {d['mad']:.2f} | {m['time_ms']['median']:.2f} |"
            )
    return "\n".join(out)


def trusted_table(rows: list[tuple[str, dict]]) -> str:
    """harvestd's shoots split by its own verdict: trusted (stem seen) and flagged; and
    the trusted ones the arm client takes (mask agreement at least its default)."""
    out = [
        "| benchmark | trusted: n | mean | median | max | > 7.5° | flagged: n | mean | max | > 7.5° "
        "| arm takes: n | mean | max | > 7.5° |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, report in rows:
        f = report["methods"]["harvestd"].get("flagged")
        if not f:
            continue
        cells = []
        parts = (("stem_seen", ("mean", "median", "max")), ("stem_unseen", ("mean", "max")))
        parts += (("arm_takes", ("mean", "max")),) if "arm_takes" in f else ()
        for key, stats in parts:
            part = f[key]
            if not part["n"]:
                cells += ["0"] + [""] * (len(stats) + 1)
                continue
            a = part["angle_deg"]
            cells += [str(part["n"])] + [f"{a[s]:.2f}" for s in stats] + [str(part["n_angle_over_7.5_deg"])]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def picks_table(rows: list[tuple[str, dict]]) -> str:
    """Where the cutter goes: each method's picking-point error (median, max) and misses
    (no stem within the cutter's reach), harvestd's on the shoots the arm takes, and the
    tracks that are not one shoot's own (published as targets too) that the arm takes.
    Rows from reports made before these figures existed are left out."""
    out = [
        "| benchmark | lsq: median | misses | pso-wls: median | misses | harvestd: median | max | misses "
        "| arm takes: median | max | misses | other tracks | the arm takes | cutting nothing |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, report in rows:
        m = report["methods"]
        if "pick_mm" not in m["harvestd"] or not m["harvestd"]["n"]:
            continue
        cells = []
        for name in METHODS:
            p = m[name]["pick_mm"]
            cells += [f"{p['median']:.1f}"] + ([f"{p['max']:.1f}"] if name == "harvestd" else [])
            cells.append(str(m[name]["n_pick_misses"]))
        takes = m["harvestd"].get("flagged", {}).get("arm_takes")
        if takes and takes.get("pick_mm"):
            p = takes["pick_mm"]
            cells += [f"{p['median']:.1f}", f"{p['max']:.1f}", str(takes["n_pick_misses"])]
        else:
            cells += ["", "", ""]
        x = report.get("extra_targets") or {}
        t = x.get("arm_takes") or {}
        cells += [str(x.get("tracks", "")), str(t.get("n", "")), str(t.get("cut_nothing", ""))]
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", help="comma-separated names: " + ", ".join(n for n, _, _ in BENCHMARKS))
    ap.add_argument("--scenes", type=int, help="scenes per benchmark (12: the docs' figures)")
    ap.add_argument("--json-dir", help="also write each run's report here as NAME.json")
    ap.add_argument("--from-json", help="print the tables from the NAME.json files in this folder")
    args = ap.parse_args(argv)

    known = {n for n, _, _ in BENCHMARKS}
    only = [s.strip() for s in args.only.split(",")] if args.only else [n for n, _, _ in BENCHMARKS]
    unknown = [n for n in only if n not in known]
    if unknown:
        names = ", ".join(sorted(known))
        print(f"tea_eval_table: unknown benchmark {unknown[0]!r} (known: {names})", file=sys.stderr)
        return 2
    rows: list[tuple[str, dict]] = []
    for name, label, b in BENCHMARKS:
        if name not in only:
            continue
        if args.from_json:
            path = Path(args.from_json) / f"{name}.json"
            if not path.is_file():
                print(f"tea_eval_table: {path} missing, row left out", file=sys.stderr)
                continue
            rows.append((label, json.loads(path.read_text())))
            continue
        if args.scenes:
            b = dataclasses.replace(b, scenes=args.scenes)
        t0 = time.perf_counter()
        print(f"[{len(rows) + 1}/{len(only)}] {name}: {label} ...", file=sys.stderr, flush=True)
        report = run(b)
        report.pop("_per_shoot", None)
        print(f"    {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        rows.append((label, report))
        if args.json_dir:
            Path(args.json_dir).mkdir(parents=True, exist_ok=True)
            (Path(args.json_dir) / f"{name}.json").write_text(json.dumps(report, indent=1))
    if not rows:
        print("tea_eval_table: no rows", file=sys.stderr)
        return 1
    print(methods_table(rows))
    print()
    print(trusted_table(rows))
    print()
    print(picks_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
