"""Speed and memory of the perception pipeline, stage by stage and end to end, against
the design's budget (DESIGN.md: 2 CPU cores, 848x480, 20 targets).

    python benchmarks/bench_pipeline.py [--frames 30] [--seed 0] [--masks model|gt]
                                        [--views 1] [--warmup 3] [--no-look-again]
                                        [--profile tea|flower|corn] [--json]

Frames come from the simulated D405 over a tea scene (``--profile flower``: a greenhouse
bench of flowers, posed by the flower profile, one view; ``--profile corn``: maize rows,
the corn profile's rolling angles and grasp points, one view; ``--views N`` > 1: an arc of N
views, fused as ``pipeline.fuse.views: N`` would), made before the clock starts. Each
is run through ``Pipeline.process`` with the embedded default's pipeline (the bundled
model; ``--masks gt`` swaps in the simulator's masks, so the stages after segmentation
are timed on the shoots as they are), then turned into its ``harvestd.targets/1``
message, validated, encoded and put on a Zenoh publisher with a subscriber on loopback
(127.0.0.1) — the service's own path. Printed: each stage's median and 95th percentile
per frame, per target where the budget is per target, and the budget; the resident
memory before the pipeline, after the warm-up and at the end (peak). "End to end" is
from the frame in hand to the message on the bus: the capture itself (the camera's
transfer, the service's mailbox) is not in it; ``harvestd demo``'s report gives the
service's capture -> publish. Progress goes to stderr. The run is bounded by
``--frames``; nothing leaves the machine.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import threading
import time
from typing import Any

import numpy as np

#: DESIGN.md's budget: (stage, ms, per) with per "frame" or "target"
BUDGET = (
    ("segment", 55.0, "frame"),  # bundled nano model at 640 px (15 ms at 320)
    ("isolate", 5.0, "frame"),  # all targets
    ("geometry", 2.0, "target"),  # fuse + clean + estimate + views, per target
    ("publish", 1.0, "frame"),
    ("end to end", 120.0, "frame"),  # capture -> targets on the bus, 95th percentile
)


def _rss_mb() -> float:
    """This process's resident memory now (Linux ``/proc``), MB."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 1e6
    except OSError:
        return float("nan")


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6  # KiB on Linux


class _TruthSegmenter:
    """The simulator's own instance masks for the frame being processed, made before
    the clock starts (rendering the labels is the simulator's work, not the pipeline's)."""

    def __init__(self) -> None:
        self.masks: list[list] = []
        self.seq = 0

    def add(self, camera: Any, seq: int) -> None:
        from service.eval_tea import truth_instances

        self.masks.append([inst for inst, _ in truth_instances(camera.ground_truth(seq))])

    def segment(self, color: np.ndarray, depth_m: np.ndarray) -> list:
        return list(self.masks[self.seq])


def _camera(seed: int, views: int, profile: str = "tea"):
    from sim_drivers.camera import SimCamera

    path = {"type": "arc", "n_views": views, "span_deg": 30.0 * (views - 1)} if views > 1 else None
    return SimCamera(profile=profile, seed=seed, realtime=False, path=path)


def run(
    frames: int,
    seed: int,
    masks: str,
    views: int,
    warmup: int,
    log=None,
    look_again: bool = True,
    profile: str = "tea",
) -> dict[str, Any]:
    from pipeline.core import Pipeline
    from service.bus import Bus
    from service.cli import free_tcp_port
    from service.config import ZenohSection, load

    rss0 = _rss_mb()
    cfg = load(None)
    pcfg = cfg.pipeline
    if views > 1:
        pcfg = pcfg.model_copy(update={"fuse": pcfg.fuse.model_copy(update={"views": views})})
    if not look_again:
        pcfg = pcfg.model_copy(update={"look_again_elevation_deg": None})
    if profile != "tea":  # revalidated: the profile's own checks (flower, corn: one view)
        pcfg = type(pcfg).model_validate({**pcfg.model_dump(), "profile": profile})
    pipeline = Pipeline(pcfg)
    cam = _camera(seed, views, profile)
    truth = _TruthSegmenter() if masks == "gt" else None
    if truth is not None:
        pipeline.segmenter = truth
    total = warmup + frames
    made = []
    for i in range(total):  # frames made before the clock starts: the simulator is not timed
        made.append(cam.frame_at(i))
        if truth is not None:
            truth.add(cam, i)
        if log:
            print(f"\rframes made {i + 1}/{total}", end="", file=log, flush=True)
    if log:
        print(file=log)

    port = free_tcp_port()
    got = threading.Event()
    n_received = [0]

    def on_msg(sample) -> None:
        n_received[0] += 1
        got.set()

    rows: dict[str, list[float]] = {}
    per_target: dict[str, list[float]] = {}
    n_targets: list[int] = []
    rss_warm = float("nan")
    with Bus(ZenohSection(listen=[f"tcp/127.0.0.1:{port}"]), "bench", "bench") as bus:
        sub = bus.session.declare_subscriber("harvestd/bench/d405/targets", on_msg)
        pub = bus.publisher("harvestd/bench/d405/targets")
        for i, frame in enumerate(made):
            if truth is not None:
                truth.seq = i
            t0 = time.perf_counter()
            result = pipeline.process(frame)
            t1 = time.perf_counter()
            msg = result.to_message("bench", "d405", time.time_ns())
            pub.put(msg)
            t2 = time.perf_counter()
            if i < warmup:
                if i == warmup - 1:
                    rss_warm = _rss_mb()
                continue
            ms = dict(result.timings_ms)
            n = len(result.targets)
            geometry = sum(ms.get(k, 0.0) for k in ("fuse", "clean", "estimate", "views"))
            names = ("segment", "isolate", "fuse", "clean", "estimate", "views")
            stages = {k: ms[k] for k in names if k in ms}
            stages.update(
                {
                    "geometry": geometry,
                    "publish": (t2 - t1) * 1e3,
                    "end to end": (t2 - t0) * 1e3,
                }
            )
            for k, v in stages.items():
                rows.setdefault(k, []).append(v)
                if n:
                    per_target.setdefault(k, []).append(v / n)
            n_targets.append(n)
            if log:
                print(
                    f"\rframe {i + 1 - warmup}/{frames}: {n} targets, {stages['end to end']:.0f} ms",
                    end="",
                    file=log,
                    flush=True,
                )
        got.wait(2.0)
        sub.undeclare()
    if log:
        print(file=log)

    def stat(x: list[float]) -> dict[str, float]:
        a = np.asarray(x, float)
        return {"p50": float(np.median(a)), "p95": float(np.percentile(a, 95))} if len(a) else {}

    budget = []
    for stage, limit, per in BUDGET:
        if stage == "segment" and masks == "gt":
            continue  # no segmenter ran
        s = stat(per_target[stage] if per == "target" else rows[stage])
        q = "p95" if stage == "end to end" else "p50"
        budget.append(
            {
                "stage": stage,
                "budget_ms": limit,
                "per": per,
                "measured_ms": s[q],
                "statistic": q,
                "within": bool(s[q] <= limit),
            }
        )
    return {
        "benchmark": {
            "frames": frames,
            "warmup": warmup,
            "seed": seed,
            "profile": profile,
            "masks": masks,
            "views": views,
            "segmenter": "the simulator's" if masks == "gt" else pcfg.segmenter.type,
            "width": made[0].color.shape[1],
            "height": made[0].color.shape[0],
        },
        "targets_per_frame": stat(n_targets),
        "per_frame_ms": {k: stat(v) for k, v in rows.items()},
        "per_target_ms": {k: stat(v) for k, v in per_target.items()},
        "budget": budget,
        "messages_received": n_received[0],
        "memory_mb": {"before": rss0, "after_warmup": rss_warm, "end": _rss_mb(), "peak": _peak_mb()},
    }


def format_report(r: dict[str, Any]) -> str:
    b = r["benchmark"]
    out = [
        f"{b['profile']} pipeline, {b['width']}x{b['height']}, {b['views']} view(s), {b['segmenter']} masks, "
        f"{b['frames']} frames (seed {b['seed']}), targets per frame p50 {r['targets_per_frame']['p50']:.0f}",
        f"{'stage':<12s} {'frame p50':>10s} {'frame p95':>10s} {'target p50':>11s} {'target p95':>11s}",
    ]
    for k, s in r["per_frame_ms"].items():
        t = r["per_target_ms"].get(k, {})
        out.append(
            f"{k:<12s} {s['p50']:8.1f} ms {s['p95']:8.1f} ms {t.get('p50', float('nan')):9.2f} ms"
            f" {t.get('p95', float('nan')):9.2f} ms"
        )
    out.append("budget (DESIGN.md):")
    for row in r["budget"]:
        mark = "ok  " if row["within"] else "OVER"
        what = f"{row['statistic']} {row['measured_ms']:7.2f} ms per {row['per']:<6s}"
        note = {
            "segment": " at 640 px; measured at the model's input size",
            "end to end": " from capture; measured from the frame in hand",
        }.get(row["stage"], "")
        out.append(f"  {mark} {row['stage']:<11s} {what} (budget {row['budget_ms']:g} ms{note})")
    m = r["memory_mb"]
    out.append(
        f"memory: {m['before']:.0f} MB before the pipeline, {m['after_warmup']:.0f} MB after the warm-up, "
        f"{m['end']:.0f} MB at the end, peak {m['peak']:.0f} MB; {r['messages_received']} messages received"
    )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--masks", choices=("model", "gt"), default="model")
    ap.add_argument("--views", type=int, default=1)
    ap.add_argument(
        "--no-look-again",
        action="store_true",
        help="targets without look_again (pipeline.look_again_elevation_deg: null), to time what it costs",
    )
    ap.add_argument(
        "--profile", choices=("tea", "flower", "corn"), default="tea", help="the scene and pipeline profile"
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    args = ap.parse_args(argv)
    if args.frames < 1 or args.warmup < 1 or args.views < 1:
        ap.error("--frames, --warmup and --views must be at least 1")
    if args.profile in ("flower", "corn") and args.views > 1:
        ap.error(f"--profile {args.profile} poses each view alone: --views 1")
    r = run(
        args.frames,
        args.seed,
        args.masks,
        args.views,
        args.warmup,
        log=sys.stderr,
        look_again=not args.no_look_again,
        profile=args.profile,
    )
    print(json.dumps(r, indent=2) if args.json else format_report(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
