"""Speed of the simulated tea camera on this machine: scene build, one Open3D cast,
the full render (cast + lookups + shading), the sensor model, ``SimCamera.read()``
end to end, and ground truth. Prints median and 95th percentile per stage, in ms.

    python benchmarks/bench_render.py [--frames 40] [--width 848 --height 480] [--jitter]
                                      [--path static|arc|sweep] [--views 8]

``--jitter`` moves the camera every frame, so the rays are rebuilt each time (the
default static view builds them once). ``--path arc`` takes ``--views`` views on an arc
(the renderer keeps the last two poses, so each render there is a new pose; the camera
keeps its renders per pose, so its reads then cost only the sensor model); ``--path
sweep`` moves along the row, a new pose every frame. "render, new pose each frame"
minus "render, one pose" is what a new pose costs besides its cast: rays, the side of
every triangle seen, the corner colours with highlights.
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


def _nudge(i: int) -> np.ndarray:
    """A small distinct camera motion (0.1 mm steps along x), so a pose is new."""
    T = np.eye(4)
    T[0, 3] = 1e-4 * (i + 1)
    return T


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jitter", action="store_true", help="move the camera every frame")
    ap.add_argument("--path", choices=("static", "arc", "sweep"), default="static")
    ap.add_argument("--views", type=int, default=8, help="views of --path arc")
    args = ap.parse_args(argv)

    jitter = {"jitter_m": 0.002, "jitter_deg": 0.5} if args.jitter else {}
    path = {"type": args.path}
    if args.path == "arc":
        path.update(n_views=args.views, span_deg=90.0)
    cam = SimCamera(
        seed=args.seed,
        width=args.width,
        height=args.height,
        realtime=False,
        cache_frames=1,
        path=path,
        **jitter,
    )
    t0 = time.perf_counter()
    scene = cam.scene
    build_ms = (time.perf_counter() - t0) * 1e3
    renderer, K, n = cam.renderer, cam.intrinsics, args.frames
    print(
        f"tea scene seed {args.seed}: {len(scene.meshes)} meshes, {renderer.n_triangles} triangles, "
        f"{len(scene.targets)} shoots, {K.width}x{K.height}, cpus {os.cpu_count()}, "
        f"load {os.getloadavg()[0]:.2f}, path {args.path}"
        f"{f' ({args.views} views)' if args.path == 'arc' else ''}, jitter {'on' if args.jitter else 'off'}"
    )
    print(f"{'scene build (once)':<34s} {build_ms:7.1f} ms")

    poses = [cam.path(i) for i in range(n)]
    for i in range(3):  # warm up caches and Open3D's thread pool
        renderer.render(K, poses[i])
    # fresh poses, never seen by the renderer: what a moving camera pays per pose
    fresh = [cam.path(i) @ _nudge(i) for i in range(n)]
    frame = itertools.count()
    setup = _time(lambda: renderer.prepare(K, fresh[next(frame)]), n)
    fresh = [cam.path(i) @ _nudge(n + i) for i in range(n)]
    frame = itertools.count()
    moving = _time(lambda: renderer.render(K, fresh[next(frame)]), n)
    one = _time(lambda: renderer.render(K, poses[0]), n)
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
    print(_row("new pose: rays + triangle sides", setup))
    print(_row("render, one pose", one))
    print(_row("render, new pose each frame", moving))
    print(_row("open3d cast (path poses)", cast))
    print(_row("render (path poses)", render))
    print(_row("sensor model (noise, holes, ...)", sensor))
    print(_row("SimCamera.read() end to end", read))
    print(_row("ground_truth(seq) incl. render", truth))
    print(_row("ground_truth(seq) cached", _time(lambda: cam.ground_truth(2 * n - 1), 5)))


if __name__ == "__main__":
    main()
