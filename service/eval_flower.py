"""``harvestd eval flower``: the flower profile's pose and plucking point against the
simulator's truth (docs/flower.md).

Each scene seed renders one view of a simulated greenhouse bench (the D405 at the
flower profile's default view, 0.30 m up, 20 deg tilt). The ripe flowers the simulator
labels in it are the benchmark. Their masks are the simulator's (``--masks gt``) or
the segmenter's (``--masks model``: the configured one, or ``--segmenter yolo|grabcut``;
a mask is a flower's when it covers it at IoU >= 0.5, one to one). Each goes through
the pipeline as the service runs it, with ``pipeline.profile: flower`` (flying pixels,
isolation, voxel + SOR, :func:`pipeline.flower.estimate_flower`), in the camera frame.

Per flower, against the truth (:class:`sim_drivers.flower.FlowerTruth`):

* ``axis_deg``: the angle between the estimated main axis and the true one;
* ``top_mm``: the distance between the top centres;
* ``diameter_mm``: ``d`` estimated minus true (signed; ``abs`` its size);
* ``depth_mm``: the plucking point's depth below the true top centre along the true
  axis, minus the true ``h`` (signed: positive is deeper, down the stem);
* ``lateral_mm``: the plucking point's distance from the true axis line (a cutter that
  closes there must reach the stem);
* ``pluck_mm``: its distance from the true plucking point;
* the same two for the plucking point the seed's *regression lines* would give
  (``depth_fit_mm``, ``pluck_fit_mm``; :data:`pipeline.flower.SEED_FIT_MM`) beside the
  configured lines (by default the seed's upper bounds, which the seed cuts with).

Per species and for all: n, mean, median, 90th percentile and max (of the size, for the
signed ones: their mean is the bias), and recall (flowers posed / flowers labelled).
The default seeds (2000-2019) were not used to choose anything; the bundled model was
trained on flower scenes 200000-200299; tests use 31-34.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pipeline.flower import SEED_FIT_MM, pluck_height_m
from service.eval_cli import FixedSegmenter, add_scene_options, run_benchmark

SPECIES = ("marigold", "snapdragon", "pansy")
#: the per-flower figures, in the order the tables print them
FIGURES = (
    "axis_deg",
    "top_mm",
    "diameter_mm",
    "depth_mm",
    "lateral_mm",
    "pluck_mm",
    "depth_fit_mm",
    "pluck_fit_mm",
)
SIGNED = ("diameter_mm", "depth_mm", "depth_fit_mm")


@dataclass(frozen=True)
class FlowerBenchmark:
    """What ``harvestd eval flower`` renders and how (its JSON's ``benchmark``)."""

    seed: int = 2000
    scenes: int = 20
    masks: str = "gt"
    segmenter: str = "configured"
    sensor: str = "d405"
    config: str | None = None
    #: the flower scene's parameters (``camera.scene``: the species' sizes, ...)
    scene: dict = field(default_factory=dict)


def _pipeline(b: FlowerBenchmark) -> Any:
    from pipeline.config import GrabCutSegmenterConfig, YoloSegmenterConfig
    from pipeline.core import Pipeline
    from service.config import load as load_config

    pcfg = load_config(b.config).pipeline
    update: dict[str, Any] = {"profile": "flower"}
    if pcfg.fuse.views != 1:
        update["fuse"] = pcfg.fuse.model_copy(update={"views": 1})
    named = {"yolo": YoloSegmenterConfig(), "grabcut": GrabCutSegmenterConfig()}
    if b.segmenter != "configured" and b.segmenter not in named:
        raise ValueError(f"--segmenter: expected configured, yolo or grabcut, got {b.segmenter!r}")
    if b.segmenter in named:
        update["segmenter"] = named[b.segmenter]
    elif b.masks == "gt" and pcfg.segmenter.type == "color":  # not run: the truth's masks stand in
        update["segmenter"] = YoloSegmenterConfig()
    # revalidated as a whole: the flower profile's checks see the final config
    pcfg = type(pcfg).model_validate({**pcfg.model_dump(), **{k: _dump(v) for k, v in update.items()}})
    pipeline = Pipeline(pcfg)
    if b.masks == "gt":
        pipeline.segmenter = FixedSegmenter()  # the simulator's masks, set before each frame
    return pipeline


def _dump(v: Any) -> Any:
    return v.model_dump() if hasattr(v, "model_dump") else v


def flower_errors(target: Any, truth: Any) -> dict[str, float]:
    """The per-flower figures (module docstring) of one published ``target``
    (:class:`pipeline.target.Target`, camera frame) against its ``truth``."""
    pose = target.extras["pose"]
    a_true = np.asarray(truth.camera.axis, dtype=np.float64)
    top_true = np.asarray(truth.camera.top, dtype=np.float64)
    pp_true = np.asarray(truth.camera.plucking_point, dtype=np.float64)
    cos = float(np.clip(np.dot(pose.axis, a_true), -1.0, 1.0))

    def placed(pp: np.ndarray) -> tuple[float, float, float]:
        rel = pp - top_true
        along = float(rel @ a_true)
        lateral = float(np.linalg.norm(rel - along * a_true))
        return 1e3 * (along - truth.height_m), 1e3 * lateral, 1e3 * float(np.linalg.norm(pp - pp_true))

    depth, lateral, pluck = placed(pose.plucking_point)
    fit = SEED_FIT_MM.get(target.class_name)
    depth_fit = pluck_fit = float("nan")
    if fit is not None:
        depth_fit, _, pluck_fit = placed(pose.top + pluck_height_m(pose.diameter_m, fit) * pose.axis)
    return {
        "axis_deg": float(np.degrees(np.arccos(cos))),
        "top_mm": 1e3 * float(np.linalg.norm(pose.top - top_true)),
        "diameter_mm": 1e3 * (pose.diameter_m - truth.diameter_m),
        "depth_mm": depth,
        "lateral_mm": lateral,
        "pluck_mm": pluck,
        "depth_fit_mm": depth_fit,
        "pluck_fit_mm": pluck_fit,
    }


def _stats(x: np.ndarray, signed: bool) -> dict[str, float] | None:
    x = x[np.isfinite(x)]
    if not len(x):
        return None
    size = np.abs(x)
    out = {
        "mean": float(x.mean()),
        "median": float(np.median(x)),
        "p90": float(np.percentile(size, 90)),
        "max": float(size.max()),
    }
    if signed:
        out["mean_abs"] = float(size.mean())
    return out


def run(b: FlowerBenchmark, log: Any = None) -> dict[str, Any]:
    """Run the benchmark; the JSON-ready report (``benchmark``, ``species``, ``all``,
    ``counts``) and ``_per_flower`` (the figures of each posed flower, with its species
    and ``seed/instance`` id)."""
    from service.eval_tea import match_instances, truth_instances
    from sim_drivers.camera import SimCamera

    if b.masks not in ("gt", "model"):
        raise ValueError(f"--masks: expected gt or model, got {b.masks!r}")
    if b.scenes < 1:
        raise ValueError(f"--scenes must be >= 1, got {b.scenes}")
    if b.masks == "gt" and b.segmenter != "configured":
        raise ValueError(f"--segmenter {b.segmenter}: with --masks gt no segmenter runs (add --masks model)")
    pipeline = _pipeline(b)
    rows: list[dict[str, Any]] = []
    labelled = {s: 0 for s in SPECIES}
    n_targets = n_unmatched = 0
    t0 = time.perf_counter()
    for seed in range(b.seed, b.seed + b.scenes):
        cam = SimCamera(profile="flower", seed=seed, sensor=b.sensor, realtime=False, scene=b.scene or None)
        frame, truth = cam.frame_at(0), cam.ground_truth(0)
        byid = {t.instance_id: t for t in truth.targets}
        for t in truth.labelled():
            labelled[t.species] = labelled.get(t.species, 0) + 1
        if b.masks == "gt":
            pipeline.segmenter.instances = [inst for inst, _ in truth_instances(truth)]
        result = pipeline.process(frame)
        n_targets += len(result.targets)
        insts = [t.extras["instance"] for t in result.targets]
        ids = match_instances(insts, truth)
        for target, k in zip(result.targets, ids, strict=True):
            if k is None:
                n_unmatched += 1
                continue
            tr = byid[k]
            rows.append({"id": f"{seed}/{k}", "species": tr.species, **flower_errors(target, tr)})
        if log:
            log(
                f"scene {seed}: {len(result.targets)} targets, {len(truth.labelled())} flowers labelled "
                f"({time.perf_counter() - t0:.1f} s)"
            )

    def block(sel: list[dict[str, Any]], n_labelled: int) -> dict[str, Any]:
        return {
            "n": len(sel),
            "recall": len(sel) / n_labelled if n_labelled else None,
            **{f: _stats(np.array([r[f] for r in sel], dtype=np.float64), f in SIGNED) for f in FIGURES},
        }

    return {
        "benchmark": asdict(b),
        "species": {s: block([r for r in rows if r["species"] == s], labelled.get(s, 0)) for s in SPECIES},
        "all": block(rows, sum(labelled.values())),
        "counts": {
            "flowers_labelled": int(sum(labelled.values())),
            "targets": n_targets,
            "targets_unmatched": n_unmatched,
            "poses_rejected": int(pipeline.poses_rejected),
            "seconds": round(time.perf_counter() - t0, 2),
        },
        "_per_flower": rows,
    }


_LABEL = {
    "axis_deg": "main axis, deg",
    "top_mm": "top centre, mm",
    "diameter_mm": "diameter d, mm +",
    "depth_mm": "pluck depth, mm +",
    "lateral_mm": "pluck lateral, mm",
    "pluck_mm": "plucking point, mm",
    "depth_fit_mm": "depth, fit line +",
    "pluck_fit_mm": "point, fit line",
}


def format_tables(report: dict[str, Any]) -> str:
    """The report as text: a row per figure, a column per species and for all; each
    cell mean / median / max (a signed figure, marked +: mean, the bias / mean |x| /
    max |x|)."""
    b, c = report["benchmark"], report["counts"]
    cols = [*report["species"], "all"]
    blocks = [*report["species"].values(), report["all"]]
    lines = [
        f"flower pose, {b['scenes']} scenes from seed {b['seed']}, {b['masks']} masks"
        + ("" if b["masks"] == "gt" else f" ({b['segmenter']} segmenter)")
        + f", {b['sensor']}: {c['flowers_labelled']} flowers labelled, {c['targets']} targets "
        f"({c['targets_unmatched']} no labelled flower's), {c['poses_rejected']} "
        f"instance{'' if c['poses_rejected'] == 1 else 's'} without a target, "
        f"{c['seconds']:.0f} s",
        "each cell: mean / median / max; + signed (positive: larger, deeper): mean / mean |x| / max |x|",
        "",
        f"{'':20}" + "".join(f"{name:>22}" for name in cols),
        f"{'n (recall)':20}"
        + "".join(
            f"{blk['n']:>13} ({'-' if blk['recall'] is None else format(blk['recall'], '.3f')})".rjust(22)
            for blk in blocks
        ),
    ]
    for f in FIGURES:
        cells = []
        for blk in blocks:
            s = blk[f]
            if s is None:
                cells.append("-".rjust(22))
            elif f in SIGNED:
                cells.append(f"{s['mean']:+.1f} / {s['mean_abs']:.1f} / {s['max']:.1f}".rjust(22))
            else:
                cells.append(f"{s['mean']:.1f} / {s['median']:.1f} / {s['max']:.1f}".rjust(22))
        lines.append(f"{_LABEL[f]:20}" + "".join(cells))
    return "\n".join(lines)


def add_parser(evsub: Any) -> None:
    """``harvestd eval flower`` on the ``eval`` sub-command table."""
    p = evsub.add_parser(
        "flower",
        help="flower pose and plucking-point errors against the simulator",
        description="Render simulated greenhouse benches, pose every labelled ripe flower with the "
        "flower profile (the seed's PCA pose, diameter and plucking point) and print its axis, top, "
        "diameter and plucking-point errors per species.",
    )
    add_scene_options(
        p,
        seed=FlowerBenchmark.seed,
        scenes=FlowerBenchmark.scenes,
        grabcut=" (the seed's box-prompted masks)",
        scene_help="the flower scene's parameters (your species' sizes; a YAML mapping, or a service config "
        "whose camera.scene holds it; docs/simulator.md)",
    )


def cmd_eval_flower(args: argparse.Namespace) -> int:
    """Run ``harvestd eval flower``; 0, or 2 with a one-line error for a bad argument."""
    return run_benchmark("flower", args, FlowerBenchmark, run, format_tables, "_per_flower")
