"""Tea pose methods on simulated shoots: per-shoot time and accuracy, single- and multi-view.

    python benchmarks/bench_tea_methods.py [--seeds 100-105] [--views 3] [--repeat 5]
        [--readings] [--worst N] [--json out.json]

For every scene seed the simulated D405 renders the tea row from ``--views`` poses:
view 0 is the camera's own static view (0.30 m above the row centre, tilted 20 deg),
the others orbit the same point at +-40 deg, +-80 deg of azimuth with a 30 deg tilt,
as an arm stepping round the row would. Each view's noisy depth goes through the
pipeline's isolation (ground-truth instance masks: the segmenter is not measured here)
and cleaning (1 mm voxels, SOR 20 / 2.0). Part labels follow the points through the
voxel grid by nearest neighbour.

- single view: every labelled shoot of view 0, camera frame, "up" from the pose;
- multi-view: each shoot's points from every view where it is labelled, fused in the
  world frame with the rendered poses, cleaned once; "up" is world z.

Errors are against the simulator's keypoints (D->C): the directed angle (Eq. 18) and
the line-to-line distance (Eq. 19), as max / mean / median / MAD with a bootstrap 95 %
interval of the mean ("undir" is the mean undirected angle, which forgives a line
pointing up the shoot); a shoot's time is the fastest of ``--repeat`` runs (the CPU is
shared: the minimum drops the time slices lost to other processes), then the median
and 95th percentile over shoots. A fixed reference workload is timed before and after
(:func:`reference_ms`): the VM's speed drifts by 1.5-2x within a day, and times in
references compare across runs. The last block checks the 3-view targets, accuracy
and per-shoot time.
Scenes 0-17 were used to choose harvestd's defaults and 31-34 are in the tests; the
default seeds are neither.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import find_objects

from pipeline.clean import clean
from pipeline.instances import Instance
from pipeline.isolate import backproject_instance
from pipeline.metrics import angle_error_deg, line_distance, summarize
from pipeline.tea import carry_labels, estimate
from sim_drivers.camera import SimCamera, StaticView

#: the rows of the tables: (label, method, use part labels, parameters)
ROWS = (
    ("lsq", "lsq", False, {}),
    ("pso-wls", "pso-wls", False, {}),
    ("harvestd", "harvestd", False, {}),
    ("harvestd +parts", "harvestd", True, {}),
)
#: readings of the seed's method that docs/tea-pose.md compares (``--readings``)
READINGS = (
    ("wls alpha=0", "pso-wls", False, {"alpha": 0.0}),
    ("pso-wls axis=pca", "pso-wls", False, {"axis": "pca"}),
)
AZIMUTHS_DEG = (0.0, 40.0, -40.0, 80.0, -80.0)
#: the 3-view targets of the tea pose issue
TARGETS = {
    "mean_deg": 3.0,
    "max_deg": 7.5,
    "mean_mm": 2.5,
    "vs_pso_wls": 0.8,
    "pso_wls_ms": 20.0,
    "harvestd_ms": 5.0,
}


def reference_ms(repeat: int = 20) -> float:
    """This machine's speed at the moment, in ms: the fastest of ``repeat`` runs of a
    fixed workload of the same kind as harvestd's (scipy's k-d tree, 9 neighbours of
    each of 1,000 points on a curved sheet, then a Dijkstra run on their graph). The
    VMs this project runs on change speed by 1.5-2x within a day; per-shoot times
    divided by this compare across runs, where the milliseconds alone do not."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(7)
    uv = rng.uniform(0.0, 0.03, (1000, 2))
    pts = np.column_stack([uv, 5.0 * (uv[:, 0] - 0.015) ** 2]) + rng.normal(0, 1e-4, (1000, 3))
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        dist, nb = cKDTree(pts).query(pts, 9)
        rows = np.repeat(np.arange(len(pts)), 8)
        graph = csr_matrix((dist[:, 1:].ravel(), (rows, nb[:, 1:].ravel())), shape=(len(pts), len(pts)))
        dijkstra(graph, directed=False, indices=0)
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


@dataclass
class ShootCloud:
    """One shoot's cleaned cloud with what is true about it, in one frame."""

    seed: int
    instance_id: int
    classes: str  # the shoot's class in each view it is seen in, e.g. "tea_Y tea_I"
    points: np.ndarray  # (N, 3) metres
    parts: np.ndarray  # (N,) part labels
    up: np.ndarray  # (3,)
    D: np.ndarray  # (3,) truth
    direction: np.ndarray  # (3,) truth, D->C


def orbit_pose(target: np.ndarray, height_m: float, tilt_deg: float, azimuth_deg: float) -> np.ndarray:
    """The static view's pose rotated ``azimuth_deg`` about the vertical through ``target``."""
    T = StaticView(tuple(target), height_m, tilt_deg)(0)
    a = np.radians(azimuth_deg)
    Rz = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    out = np.eye(4)
    out[:3, :3] = Rz @ T[:3, :3]
    out[:3, 3] = target + Rz @ (T[:3, 3] - target)
    return out


def view_poses(cam: SimCamera, n_views: int) -> list[np.ndarray]:
    """View 0 is the camera's own; the others orbit its look-at point."""
    target = cam.scene.look_at
    return [cam.path(0)] + [orbit_pose(target, 0.30, 30.0, a) for a in AZIMUTHS_DEG[1:n_views]]


def render_view(cam: SimCamera, T_world_camera: np.ndarray, seq: int):
    """Noisy depth (metres, NaN = none) and ground truth of the scene from one pose."""
    buffers = cam.renderer.render(cam.intrinsics, T_world_camera)
    rng = np.random.default_rng([cam.seed, seq, 0x7EA])
    _, depth = cam.sensor.measure(buffers.depth_m, buffers.color, rng)
    depth_m = depth.astype(np.float32) * np.float32(cam.sensor.depth_scale)
    depth_m[depth == 0] = np.nan
    return depth_m, cam.profile.truth(cam.scene, cam.renderer, buffers, seq)


def view_shoots(cam: SimCamera, depth_m: np.ndarray, truth) -> Iterator[tuple]:
    """``(shoot truth, raw points (N, 3) camera frame, raw part labels (N,))`` of every
    labelled shoot, back-projected through its ground-truth mask."""
    boxes = find_objects(truth.instance_ids)
    for t in truth.labelled():
        sl = boxes[t.instance_id - 1]
        box = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
        inst = Instance(t.class_name, 1.0, box, truth.instance_ids[sl] == t.instance_id)
        pts, px = backproject_instance(depth_m, cam.intrinsics, inst, (0.07, 0.50))
        yield t, pts, truth.part_ids[px[:, 1], px[:, 0]]


def cleaned(raw: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    if len(raw) < 30:
        return None
    pts = clean(raw, 0.001, 20, 2.0)
    if len(pts) < 30:
        return None
    return pts, carry_labels(raw, labels, pts)


def scene_clouds(seed: int, n_views: int) -> tuple[list[ShootCloud], list[ShootCloud]]:
    """The single-view (view 0) and fused multi-view shoot clouds of one scene."""
    cam = SimCamera(seed=seed, realtime=False, cache_frames=1)
    single: list[ShootCloud] = []
    fused: dict[int, list] = {}
    for v, T in enumerate(view_poses(cam, n_views)):
        depth_m, truth = render_view(cam, T, v)
        up_cam = T[:3, :3].T @ np.array([0.0, 0.0, 1.0])
        for t, raw, labels in view_shoots(cam, depth_m, truth):
            if v == 0 and (c := cleaned(raw, labels)) is not None:
                single.append(
                    ShootCloud(
                        seed, t.instance_id, t.class_name, c[0], c[1], up_cam, t.camera.D, t.camera.direction
                    )
                )
            fused.setdefault(t.instance_id, []).append((raw @ T[:3, :3].T + T[:3, 3], labels, t.class_name))
    multi = []
    for k, pieces in sorted(fused.items()):
        c = cleaned(np.concatenate([p[0] for p in pieces]), np.concatenate([p[1] for p in pieces]))
        if c is None:
            continue
        kp = cam.scene.targets[k - 1].keypoints
        classes = " ".join(p[2] for p in pieces)
        multi.append(ShootCloud(seed, k, classes, c[0], c[1], np.array([0.0, 0.0, 1.0]), kp.D, kp.direction))
    return single, multi


def measure(clouds: list[ShootCloud], repeat: int, rows=ROWS) -> dict[str, dict]:
    """Per method: angle (deg) and distance (mm) errors and per-shoot times (ms)."""
    out = {}
    for label, method, use_parts, params in rows:
        ang, undirected, dist, ms = [], [], [], []
        for s in clouds:
            parts = s.parts if use_parts else None
            times = []
            for _ in range(repeat):
                t0 = time.perf_counter()
                line = estimate(method, s.points, s.up, parts, **params)
                times.append(time.perf_counter() - t0)
            ms.append(1e3 * float(np.min(times)))
            ang.append(float(angle_error_deg(line.direction, s.direction)))
            undirected.append(float(angle_error_deg(line.direction, s.direction, directed=False)))
            dist.append(1e3 * float(line_distance(line.point, line.direction, s.D, s.direction)))
        out[label] = {
            "angle_deg": np.array(ang),
            "undirected_deg": np.array(undirected),
            "distance_mm": np.array(dist),
            "time_ms": np.array(ms),
        }
    return out


def table(title: str, results: dict[str, dict], n_points: np.ndarray) -> dict:
    print(f"\n{title}: {len(n_points)} shoots, {int(np.median(n_points))} points median")
    print(
        f"{'method':<16s} {'angle deg: mean [95% CI]':>26s} {'median':>7s} {'max':>6s} {'MAD':>5s}"
        f" {'undir':>6s}"
        f" | {'dist mm: mean':>13s} {'median':>7s} {'max':>6s} {'MAD':>5s} | {'ms: median':>10s} {'p95':>6s}"
    )
    report = {}
    for label, r in results.items():
        a, d = summarize(r["angle_deg"]), summarize(r["distance_mm"])
        t = r["time_ms"]
        ci = f"[{a.ci95_mean[0]:.2f}, {a.ci95_mean[1]:.2f}]"
        print(
            f"{label:<16s} {a.mean:7.2f} {ci:>18s} {a.median:7.2f} {a.max:6.1f} {a.mad:5.2f}"
            f" {r['undirected_deg'].mean():6.2f}"
            f" | {d.mean:13.2f} {d.median:7.2f} {d.max:6.2f} {d.mad:5.2f}"
            f" | {np.median(t):10.2f} {np.percentile(t, 95):6.2f}"
        )
        report[label] = {
            "angle_deg": a.as_dict(),
            "undirected_angle_deg_mean": float(r["undirected_deg"].mean()),
            "n_over_max_target": int(np.count_nonzero(r["angle_deg"] > TARGETS["max_deg"])),
            "distance_mm": d.as_dict(),
            "time_ms": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))},
        }
    return report


def worst(title: str, clouds: list[ShootCloud], results: dict[str, dict], n: int) -> None:
    """The ``n`` shoots harvestd gets most wrong, with the classes they were seen as."""
    a = results["harvestd"]["angle_deg"]
    print(f"worst {n} for harvestd, {title}:")
    for i in np.argsort(-a)[:n]:
        s = clouds[i]
        stem = int(np.count_nonzero(s.parts == 1))
        print(f"  seed {s.seed} shoot {s.instance_id:2d}: {a[i]:5.1f} deg  ({s.classes}; {stem} stem points)")


def check_targets(report: dict) -> dict[str, bool]:
    h, p = report["harvestd"], report["pso-wls"]
    checks = {
        f"harvestd mean angle <= {TARGETS['mean_deg']} deg": h["angle_deg"]["mean"] <= TARGETS["mean_deg"],
        f"harvestd max angle <= {TARGETS['max_deg']} deg": h["angle_deg"]["max"] <= TARGETS["max_deg"],
        f"harvestd mean distance <= {TARGETS['mean_mm']} mm": h["distance_mm"]["mean"] <= TARGETS["mean_mm"],
        f"harvestd mean angle <= {TARGETS['vs_pso_wls']} x pso-wls's": h["angle_deg"]["mean"]
        <= TARGETS["vs_pso_wls"] * p["angle_deg"]["mean"],
    }
    checks[f"pso-wls per shoot <= {TARGETS['pso_wls_ms']:g} ms (median)"] = (
        p["time_ms"]["median"] <= TARGETS["pso_wls_ms"]
    )
    checks[f"harvestd per shoot <= {TARGETS['harvestd_ms']:g} ms (median)"] = (
        h["time_ms"]["median"] <= TARGETS["harvestd_ms"]
    )
    for name, ok in checks.items():
        print(f"  {'PASS' if ok else 'FAIL'}  {name}")
    for label in ("harvestd", "harvestd +parts"):
        r, limit = report[label], TARGETS["max_deg"]
        print(f"  {label}: {r['n_over_max_target']} of {r['angle_deg']['n']} shoots above {limit} deg")
    return checks


def parse_seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="100-105", help="scene seeds, e.g. 100-105 or 3,7,9")
    ap.add_argument("--views", type=int, default=3, choices=range(1, len(AZIMUTHS_DEG) + 1))
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per shoot and method (fastest kept)")
    ap.add_argument("--readings", action="store_true", help="add rows for other readings of pso-wls")
    ap.add_argument("--worst", type=int, default=0, help="list the N shoots harvestd gets most wrong")
    ap.add_argument("--json", help="also write the figures to this file")
    args = ap.parse_args(argv)

    seeds = parse_seeds(args.seeds)
    t0 = time.perf_counter()
    single, multi = [], []
    for seed in seeds:
        s, m = scene_clouds(seed, args.views)
        single += s
        multi += m
    print(
        f"tea pose methods: scenes {args.seeds} ({len(seeds)}), {args.views} views, "
        f"clouds built in {time.perf_counter() - t0:.1f} s; cpus {os.cpu_count()}, "
        f"load {os.getloadavg()[0]:.2f}"
    )
    ref0 = reference_ms()
    report = {"seeds": seeds, "views": args.views}
    for key, title, clouds in (
        ("single_view", "single view (view 0, camera frame)", single),
        ("multi_view", f"{args.views} views fused (world frame)", multi),
    ):
        results = measure(clouds, args.repeat, ROWS + (READINGS if args.readings else ()))
        report[key] = table(title, results, np.array([len(s.points) for s in clouds]))
        if args.worst:
            worst(title, clouds, results, args.worst)
    ref1 = reference_ms()
    h_ms = report["multi_view"]["harvestd"]["time_ms"]["median"]
    p_ms = report["multi_view"]["pso-wls"]["time_ms"]["median"]
    report["reference_ms"] = [ref0, ref1]
    print(
        f"\nmachine reference (a fixed k-NN + Dijkstra on 1,000 points): {ref0:.2f} ms before, "
        f"{ref1:.2f} ms after; {args.views} views per shoot in references: harvestd "
        f"{h_ms / ref0:.2f}-{h_ms / ref1:.2f}, pso-wls {p_ms / ref0:.2f}-{p_ms / ref1:.2f}"
    )
    print(f"\ntargets ({args.views} views):")
    report["targets"] = check_targets(report["multi_view"])
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
