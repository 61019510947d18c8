"""What recording (``service.record``) and replay (camera ``replay``) cost, on this machine.

    python benchmarks/bench_record.py [--frames 30] [--width 848 --height 480] [--json]

Simulated tea frames (D405 noise; made before any clock starts) are written with
``drivers.recording.RecordingWriter`` into a temporary session, as the service's
recording thread does (PNG encoding of colour and depth, the files, the index line),
then read back with ``sim_drivers.replay.ReplayCamera`` (the PNG decoding and the
frame's checks). Prints the median and 95th percentile per frame in ms, and the bytes
a frame takes on disk. The recording runs in its own thread in the service: its time
is CPU taken from the pipeline, never time the pipeline waits.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.recording import RecordingWriter  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402
from sim_drivers.replay import ReplayCamera  # noqa: E402


def _ms(x: list[float]) -> dict[str, float]:
    a = np.asarray(x) * 1e3
    return {"p50_ms": round(float(np.median(a)), 2), "p95_ms": round(float(np.percentile(a, 95)), 2)}


def run(frames: int, width: int, height: int) -> dict:
    cam = SimCamera(profile="tea", seed=0, width=width, height=height, realtime=False)
    made = []
    for k in range(frames):
        made.append(cam.frame_at(k))
        print(f"\rframes made {k + 1}/{frames}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        w = RecordingWriter(Path(tmp) / "session", {"name": "d405", "type": "sim"})
        write_s = []
        for f in made:
            t0 = time.perf_counter()
            w.write(f)
            write_s.append(time.perf_counter() - t0)
        w.close()
        size = sum(p.stat().st_size for p in w.path.iterdir())
        read_s = []
        with ReplayCamera(path=str(w.path)) as replay:
            for f in made:
                t0 = time.perf_counter()
                g = replay.read(1.0)
                read_s.append(time.perf_counter() - t0)
                assert np.array_equal(g.depth, f.depth) and np.array_equal(g.color, f.color)
    return {
        "frames": frames,
        "size": [width, height],
        "write": _ms(write_s),
        "read": _ms(read_s),
        "mb_per_frame": round(size / frames / 1e6, 3),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    r = run(args.frames, args.width, args.height)
    if args.json:
        print(json.dumps(r))
        return 0
    print(f"record and replay, {args.width}x{args.height} simulated D405 tea frames, {args.frames} frames")
    rows = (("write", "write (PNG encode + files + index line)"), ("read", "replay read (PNG decode)"))
    for name, what in rows:
        print(f"  {what:42s} p50 {r[name]['p50_ms']:7.2f} ms  p95 {r[name]['p95_ms']:7.2f} ms")
    print(f"  on disk {r['mb_per_frame']:.3f} MB a frame (colour, depth, its index line)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
