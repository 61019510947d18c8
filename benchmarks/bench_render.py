"""Speed of the simulated tea camera on this machine: scene build, one Open3D cast,
the full render (cast + lookups + shading), the sensor model, ``SimCamera.read()``
end to end, and ground truth. Prints median and 95th percentile per stage, in ms.

    python benchmarks/bench_render.py [--frames 40] [--width 848 --height 480] [--jitter]

``--jitter`` moves the camera every frame, so the rays are rebuilt each time (the
default static view builds them once).
"""

from __future__ import annotations

import argparse
import itertools
import os
import time
from collections.abc import Callable

import numpy as np

from sim_drivers.camera import SimCamera, frame_rng


def _time(fn: Callable[[], object], n: int) -> np.ndarray:
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn()
        out[i] = time.perf_counter() - t0
    return out * 1e3


def _row(label: str, ms: np.ndarray) -> str:
    return (
        f"{label:<34s} median {np.median(ms):7.1f} ms   p95 {np.percentile(ms, 95):7.1f} ms   (n={len(ms)})"
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitter", action="store_true", help="move the camera every frame")
    args = ap.parse_args(argv)

    jitter = {"jitter_m": 0.002, "jitter_deg": 0.5} if args.jitter else {}
    cam = SimCamera(
        seed=args.seed, width=args.width, height=args.height, realtime=False, cache_frames=1, **jitter
    )
    t0 = time.perf_counter()
    scene = cam.scene
    build_ms = (time.perf_counter() - t0) * 1e3
    renderer, K, n = cam.renderer, cam.intrinsics, args.frames
    print(
        f"tea scene seed {args.seed}: {len(scene.meshes)} meshes, {renderer.n_triangles} triangles, "
        f"{len(scene.targets)} shoots, {K.width}x{K.height}, cpus {os.cpu_count()}, "
        f"load {os.getloadavg()[0]:.2f}, jitter {'on' if args.jitter else 'off'}"
    )
    print(f"{'scene build (once)':<34s} {build_ms:7.1f} ms")

    poses = [cam.path(i) for i in range(n)]
    for i in range(3):  # warm up caches and Open3D's thread pool
        renderer.render(K, poses[i])
    frame = itertools.count()
    cast = _time(lambda: renderer.cast(K, poses[next(frame) % n]), n)
    frame = itertools.count()
    render = _time(lambda: renderer.render(K, poses[next(frame) % n]), n)
    buffers = renderer.render(K, poses[0])
    frame = itertools.count()
    sensor = _time(
        lambda: cam.sensor.measure(buffers.depth_m, buffers.color, frame_rng(0, next(frame), 0)), n
    )
    cam.open()
    read = _time(cam.read, n)
    frame = itertools.count(n)  # frames not read yet: ground truth renders them
    truth = _time(lambda: cam.ground_truth(next(frame)), n)
    cam.close()
    print(_row("open3d cast", cast))
    print(_row("render (cast + ids + shading)", render))
    print(_row("sensor model (noise, holes, ...)", sensor))
    print(_row("SimCamera.read() end to end", read))
    print(_row("ground_truth(seq) incl. render", truth))
    print(_row("ground_truth(seq) cached", _time(lambda: cam.ground_truth(2 * n - 1), 5)))


if __name__ == "__main__":
    main()
