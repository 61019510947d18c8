"""``harvestd eval corn``: the corn profile's rolling angles and grasp points against the
simulator's truth, the seed's method and ours side by side (docs/corn.md).

Each scene seed renders one view of simulated maize rows (the D405 in the lane, 0.60 m
up, looking 30 deg down into the row; the rolling angle is measured in the robot
frame, which the simulated frames carry). The leaves the simulator labels in it are
the instances: their masks and boxes are the simulator's (``--masks gt``) or the
segmenter's (``--masks model``: the configured one, or ``--segmenter yolo|grabcut``).
Every method (``pipeline.corn.METHODS``: ``seed``, ``harvestd``) runs on the same
instances, through the pipeline as the service runs it (``pipeline.profile: corn``).

A target is judged on the surface its points lie on: the true segment (a leaf's part of
one rolling angle, :class:`sim_drivers.corn.CornSegmentTruth`) that more than half of
its points see in the simulator's per-pixel ids, of whichever leaf -- a box's points
may be a neighbour's, and a grasp there is judged as a grasp of that leaf. A target
with no such segment (its points mostly on a twist between segments, a stalk, the
soil, or spread over several surfaces) is *off* a segment.

* **segments**: the true segments of the labelled leaves seen by at least ``--min-px``
  pixels (default 1,500: about 13 cm^2 of leaf at 0.4 m, a gripper's pad and more); one
  is *found* when a target lies on it, and its error is that of the target with the
  most points on it. The seed reports the RMSE of its angles (6.53 deg, 46 angles of
  24 plastic leaves). ``common`` is the same over the segments every method found.
* **targets**: every target; of those on a segment, the absolute rolling-angle error
  (degrees) and the grasp point's distance from the segment's visible surface (mm; the
  seed's grasp point is its points' mean, which lies off a curved surface).

The default seeds (2000-2011) were not used to choose anything; the ``harvestd`` method
was tuned on seeds 0-5 (docs/corn.md); the bundled model was trained on corn scenes
300000-300199; tests use 41-42.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pipeline.corn import METHODS
from pipeline.metrics import bootstrap_mean_ci
from service.eval_cli import FixedSegmenter, add_scene_options, run_benchmark

#: seeds of the default benchmark (held out: nothing was chosen on them)
DEFAULT_SEED = 2000


@dataclass(frozen=True)
class CornBenchmark:
    """What ``harvestd eval corn`` renders and how (its JSON's ``benchmark``)."""

    seed: int = DEFAULT_SEED
    scenes: int = 12
    masks: str = "gt"
    segmenter: str = "configured"
    sensor: str = "d405"
    min_px: int = 1500
    methods: tuple[str, ...] = ("seed", "harvestd")
    config: str | None = None
    #: the corn scene's parameters (``camera.scene``)
    scene: dict = field(default_factory=dict)


def _config(b: CornBenchmark, method: str | None = None) -> Any:
    from pipeline.config import GrabCutSegmenterConfig, YoloSegmenterConfig
    from service.config import load as load_config

    pcfg = load_config(b.config).pipeline
    update: dict[str, Any] = {"profile": "corn", "max_targets": 10_000}
    if pcfg.fuse.views != 1:
        update["fuse"] = pcfg.fuse.model_copy(update={"views": 1}).model_dump()
    named = {"yolo": YoloSegmenterConfig(), "grabcut": GrabCutSegmenterConfig()}
    if b.segmenter != "configured" and b.segmenter not in named:
        raise ValueError(f"--segmenter: expected configured, yolo or grabcut, got {b.segmenter!r}")
    if b.segmenter in named:
        update["segmenter"] = named[b.segmenter].model_dump()
    elif pcfg.segmenter.type == "color":  # not run with gt masks; refused by the corn profile
        if b.masks == "model":
            raise ValueError("--masks model: the configured segmenter is color, which finds no corn leaves")
        update["segmenter"] = YoloSegmenterConfig().model_dump()
    if method is not None:
        update["corn"] = {**pcfg.corn.model_dump(), "method": method}
    return type(pcfg).model_validate({**pcfg.model_dump(), **update})


def pixels_of(points: np.ndarray, K: Any) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(u, v)`` of camera-frame points (clipped to the image)."""
    z = np.maximum(points[:, 2], 1e-9)
    u = np.clip(np.round(points[:, 0] / z * K.fx + K.cx).astype(np.int64), 0, K.width - 1)
    v = np.clip(np.round(points[:, 1] / z * K.fy + K.cy).astype(np.int64), 0, K.height - 1)
    return u, v


class _Surfaces:
    """The true surface of each (leaf, segment) of one frame: the simulator's noise-free
    depth at the pixels that see it, back-projected, in a k-d tree (built when asked)."""

    def __init__(self, truth: Any) -> None:
        self.truth = truth
        self._trees: dict[tuple[int, int], Any] = {}

    def distance_m(self, key: tuple[int, int], point: np.ndarray) -> float:
        from scipy.spatial import cKDTree

        if key not in self._trees:
            t, K = self.truth, self.truth.intrinsics
            vs, us = np.nonzero((t.instance_ids == key[0]) & (t.segment_ids == key[1]))
            z = t.depth_m[vs, us].astype(np.float64)
            ok = np.isfinite(z)
            pts = np.column_stack([(us[ok] - K.cx) * z[ok] / K.fx, (vs[ok] - K.cy) * z[ok] / K.fy, z[ok]])
            self._trees[key] = cKDTree(pts) if len(pts) else None
        tree = self._trees[key]
        return math.inf if tree is None else float(tree.query(point)[0])


def judge_target(target: Any, truth: Any, surfaces: _Surfaces) -> dict[str, Any]:
    """Where one corn ``target``'s points lie (module docstring) and its errors there:
    ``on`` ((leaf id, segment index), or None: no segment holds more than half of its
    points), ``share`` (of its points on the segment most of them see), ``n_on`` (its
    points on ``on``), ``angle_deg``, ``surface_mm``."""
    leaf, j = target.extras["leaf"], target.extras["segment_index"]
    pts = leaf.points[leaf.labels == j]
    u, v = pixels_of(pts, truth.intrinsics)
    inst = truth.instance_ids[v, u].astype(np.int64)
    seg = truth.segment_ids[v, u].astype(np.int64)
    key = np.where((inst > 0) & (seg >= 0), inst * 8 + seg, -1)
    vals, counts = np.unique(key, return_counts=True)
    top = int(vals[np.argmax(counts)])
    share = float(counts.max() / len(key))
    if top < 0 or share <= 0.5:
        return {"on": None, "share": share, "n_points": len(pts)}
    k, s = divmod(top, 8)
    true_angle = truth.targets[k - 1].segments[s].rolling_angle_deg
    return {
        "on": (k, s),
        "share": share,
        "n_points": len(pts),
        "n_on": int(counts.max()),
        "angle_deg": abs(target.rolling_angle_deg - true_angle),
        "surface_mm": 1e3 * surfaces.distance_m((k, s), target.action_point),
    }


def _stats(x: list[float]) -> dict[str, float] | None:
    a = np.asarray(x, dtype=np.float64)
    a = a[np.isfinite(a)]
    if not len(a):
        return None
    lo, hi = bootstrap_mean_ci(a * a)  # of the mean square: its square root is monotone
    return {
        "rmse": float(np.sqrt(np.mean(a * a))),
        "rmse_ci95": [float(np.sqrt(lo)), float(np.sqrt(hi))],
        "mean": float(a.mean()),
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "max": float(a.max()),
    }


def run(
    b: CornBenchmark, log: Any = None, variants: dict[str, tuple[str, Any]] | None = None
) -> dict[str, Any]:
    """Run the benchmark; the JSON-ready report (``benchmark``, ``methods``, ``counts``)
    and ``_per_target`` (each method's judged targets, with ``seed/leaf`` ids).

    ``variants``: instead of ``b.methods``, named settings of the steps to compare, each
    ``(points, pipeline.corn.CornParams)`` with points ``box`` or ``mask``
    (``tools/corn_steps.py``)."""
    from pipeline.core import Pipeline
    from pipeline.segment import make_segmenter
    from service.eval_tea import truth_instances
    from sim_drivers.camera import SimCamera

    if b.masks not in ("gt", "model"):
        raise ValueError(f"--masks: expected gt or model, got {b.masks!r}")
    if b.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {b.scenes}")
    if b.min_px < 1:
        raise ValueError(f"--min-px must be >= 1, got {b.min_px}")
    if b.masks == "gt" and b.segmenter != "configured":
        raise ValueError(f"--segmenter {b.segmenter}: with --masks gt no segmenter runs (add --masks model)")
    unknown = [m for m in b.methods if m not in METHODS]
    if variants is None and (unknown or not b.methods):
        raise ValueError(
            f"--methods: expected some of {', '.join(METHODS)}, got {', '.join(b.methods) or 'none'}"
        )
    pipelines = {}
    if variants is None:
        for m in b.methods:
            pipelines[m] = Pipeline(_config(b, m))
    else:
        for name, (points, params) in variants.items():
            cfg = _config(b)
            cfg = cfg.model_copy(update={"corn": cfg.corn.model_copy(update={"points": points})})
            pipelines[name] = Pipeline(cfg)
            pipelines[name].corn_params = params
        b = dataclasses.replace(b, methods=tuple(variants))
    for p in pipelines.values():
        p.segmenter = FixedSegmenter()
    segmenter = None
    if b.masks == "model":
        cfg = _config(b)
        segmenter = make_segmenter(cfg.segmenter, "corn")
    per_target: dict[str, list[dict[str, Any]]] = {m: [] for m in b.methods}
    found: dict[str, dict[str, float]] = {m: {} for m in b.methods}  # segment id -> error
    true_segments: list[str] = []
    n_leaves = n_instances = 0
    seconds = {m: 0.0 for m in b.methods}
    t0 = time.perf_counter()
    for seed in range(b.seed, b.seed + b.scenes):
        cam = SimCamera(profile="corn", seed=seed, sensor=b.sensor, realtime=False, scene=b.scene or None)
        frame, truth = cam.frame_at(0), cam.ground_truth(0)
        labelled = truth.labelled()
        n_leaves += len(labelled)
        for t in labelled:
            true_segments += [
                f"{seed}/{t.instance_id}/{s.index}" for s in t.segments if s.visible_px >= b.min_px
            ]
        if segmenter is None:
            instances = [inst for inst, _ in truth_instances(truth)]
        else:
            instances = segmenter.segment(frame.color, frame.depth_m())
        n_instances += len(instances)
        surfaces = _Surfaces(truth)
        for m, p in pipelines.items():
            p.segmenter.instances = instances
            t1 = time.perf_counter()
            result = p.process(frame)
            seconds[m] += time.perf_counter() - t1
            best: dict[str, tuple[int, float]] = {}
            for target in result.targets:
                j = judge_target(target, truth, surfaces)
                row = {"id": f"{seed}/{target.box_xyxy}", **j}
                if j["on"] is not None:
                    k, s = j["on"]
                    sid = f"{seed}/{k}/{s}"
                    row["on"] = sid
                    if sid not in best or j["n_on"] > best[sid][0]:
                        best[sid] = (j["n_on"], j["angle_deg"])
                per_target[m].append(row)
            found[m].update({sid: err for sid, (_, err) in best.items()})
        if log:
            log(
                f"scene {seed}: {len(instances)} instances, {len(labelled)} leaves labelled; "
                + ", ".join(
                    f"{m} {sum(1 for r in per_target[m] if r['id'].startswith(f'{seed}/'))} targets"
                    for m in b.methods
                )
                + f" ({time.perf_counter() - t0:.0f} s)"
            )

    methods = {}
    wanted = set(true_segments)
    common = set.intersection(wanted, *(set(found[m]) for m in b.methods))
    for m in b.methods:
        rows = per_target[m]
        on = [r for r in rows if r["on"] is not None]
        hit = {sid: e for sid, e in found[m].items() if sid in wanted}
        angles = [r["angle_deg"] for r in on]
        methods[m] = {
            "segments": {
                "n": len(wanted),
                "found": len(hit),
                "recall": len(hit) / len(wanted) if wanted else None,
                "angle_deg": _stats(list(hit.values())),
                "common": {"n": len(common), "angle_deg": _stats([found[m][sid] for sid in sorted(common)])},
            },
            "targets": {
                "n": len(rows),
                "on_segment": len(on),
                "off_segment": len(rows) - len(on),
                "over_10_deg": int(sum(a > 10.0 for a in angles)),
                "angle_deg": _stats(angles),
                "surface_mm": _stats([r["surface_mm"] for r in on]),
            },
            "leaves_rejected": int(pipelines[m].poses_rejected),
            "ms_per_instance": 1e3 * seconds[m] / max(n_instances, 1),
        }
    return {
        "benchmark": {**asdict(b), "methods": list(b.methods)},
        "methods": methods,
        "counts": {
            "leaves_labelled": n_leaves,
            "instances": n_instances,
            "segments": len(wanted),
            "seconds": round(time.perf_counter() - t0, 2),
        },
        "_per_target": per_target,
    }


def format_tables(report: dict[str, Any]) -> str:
    """The report as text: a column per method."""
    b, c, ms = report["benchmark"], report["counts"], report["methods"]
    names = list(ms)
    w = 30

    def cell(s: dict | None, keys=("rmse", "mean", "median", "max")) -> str:
        return "-" if s is None else " / ".join(f"{s[k]:.1f}" for k in keys)

    def ci(s: dict | None) -> str:
        return "-" if s is None else "{:.1f} - {:.1f}".format(*s["rmse_ci95"])

    rows = [
        (
            "segments found (recall)",
            lambda m: (
                f"{m['segments']['found']} of {m['segments']['n']} "
                + ("" if m["segments"]["recall"] is None else f"({m['segments']['recall']:.3f})")
            ),
        ),
        ("  angle, deg: rmse/mean/med/max", lambda m: cell(m["segments"]["angle_deg"])),
        ("  rmse 95 % interval", lambda m: ci(m["segments"]["angle_deg"])),
        (
            "  on the segments all found",
            lambda m: f"{m['segments']['common']['n']}: " + cell(m["segments"]["common"]["angle_deg"]),
        ),
        ("targets (off a segment)", lambda m: f"{m['targets']['n']} ({m['targets']['off_segment']})"),
        ("  angle, deg: rmse/mean/med/max", lambda m: cell(m["targets"]["angle_deg"])),
        ("  more than 10 deg off", lambda m: str(m["targets"]["over_10_deg"])),
        (
            "  grasp to surface, mm: med/p90/max",
            lambda m: cell(m["targets"]["surface_mm"], ("median", "p90", "max")),
        ),
        ("leaves without a target", lambda m: str(m["leaves_rejected"])),
        ("ms per leaf", lambda m: f"{m['ms_per_instance']:.1f}"),
    ]
    lines = [
        f"corn rolling angles, {b['scenes']} scenes from seed {b['seed']}, {b['masks']} masks"
        + ("" if b["masks"] == "gt" else f" ({b['segmenter']} segmenter)")
        + f", {b['sensor']}: {c['leaves_labelled']} leaves labelled, {c['instances']} instances, "
        f"{c['segments']} segments seen by >= {b['min_px']} px, {c['seconds']:.0f} s",
        "",
        f"{'':36}" + "".join(f"{n:>{w}}" for n in names),
    ]
    for label, f in rows:
        lines.append(f"{label:36}" + "".join(f"{f(ms[n]):>{w}}" for n in names))
    return "\n".join(lines)


def add_parser(evsub: Any) -> None:
    """``harvestd eval corn`` on the ``eval`` sub-command table."""
    p = evsub.add_parser(
        "corn",
        help="corn leaf rolling-angle and grasp-point errors against the simulator",
        description="Render simulated maize rows, run the corn profile's methods (the seed's and "
        "ours) on every labelled leaf and print their rolling-angle errors per segment and per "
        "target, and how far their grasp points lie from the leaf.",
    )
    add_scene_options(
        p,
        seed=CornBenchmark.seed,
        scenes=CornBenchmark.scenes,
        grabcut="",
        scene_help="the corn scene's parameters (a YAML mapping, or a service config whose camera.scene "
        "holds it; docs/simulator.md)",
    )
    p.add_argument(
        "--methods",
        default=",".join(CornBenchmark.methods),
        metavar="M,M",
        help="comma-separated methods to run (seed,harvestd)",
    )
    p.add_argument(
        "--min-px",
        type=int,
        default=CornBenchmark.min_px,
        metavar="PX",
        help="a true segment counts when seen by at least this many pixels (1500)",
    )


def cmd_eval_corn(args: argparse.Namespace) -> int:
    """Run ``harvestd eval corn``; 0, or 2 with a one-line error for a bad argument."""

    def make(**common: Any) -> CornBenchmark:
        methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        return CornBenchmark(min_px=args.min_px, methods=methods, **common)

    return run_benchmark("corn", args, make, run, format_tables, "_per_target")
