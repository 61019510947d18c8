"""What the real drivers cost the host per frame and per scan, on this machine.

    python benchmarks/bench_drivers.py [--frames 60] [--width 848 --height 480] [--scans 200]

- **RealSense**: simulated tea frames are written to a ``.db3`` recording first
  (``sim_drivers.rs_recording``, before any clock starts), then read back through
  ``drivers.realsense.RealSenseCamera`` in non-real-time playback: the real
  librealsense pipeline, its frame queue, the driver's pairing and the copies out of
  librealsense's buffers into an ``RGBDFrame``. Once with ``align: auto`` (depth already
  registered to colour, no ``rs.align``) and once with ``align: always``. A recording
  also decompresses its frames, which a live camera does not, so this is an upper
  bound on the driver's share of a live frame.
- **Hokuyo**: ``--scans`` simulated UTM-30LX scans (1081 beams) are streamed by
  ``sim_drivers.scip_emulator`` on a pty and read raw (``--scans`` / 40 s), then each
  message is decoded by the driver's own ``decode_scan`` and ``ranges_to_m``: the
  reader thread's work per scan, of which it does 40 a second.

Prints the median and 95th percentile in ms.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def _row(label: str, ms: np.ndarray) -> str:
    med, p95 = np.median(ms), np.percentile(ms, 95)
    return f"{label:<46s} median {med:8.3f} ms   p95 {p95:8.3f} ms   (n={len(ms)})"


def bench_realsense(frames: int, width: int, height: int) -> list[str]:
    from drivers.realsense import RealSenseCamera
    from sim_drivers.rs_recording import record

    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tea.db3"
        cfg = {"profile": "tea", "seed": 0, "width": width, "height": height}
        t0 = time.perf_counter()
        summary = record(path, cfg, frames, pace=False)
        lines.append(
            f"recording: {summary.n_frames} frames {width}x{height}, {summary.bytes / 1e6:.1f} MB, "
            f"written in {time.perf_counter() - t0:.1f} s (rendering included)"
        )
        for align in ("auto", "always"):
            cam = RealSenseCamera(name="bench", playback=str(path), realtime=False, align=align)
            ms = []
            with cam:
                for _ in range(frames):
                    t0 = time.perf_counter()
                    cam.read(5.0)
                    ms.append((time.perf_counter() - t0) * 1e3)
                aligned_by = cam.info().get("aligned_by")
            # The first read waits for the playback to start: reported apart.
            lines.append(_row(f"realsense read, align {align} ({aligned_by}), first", np.array(ms[:1])))
            lines.append(_row(f"realsense read, align {align} ({aligned_by}), rest", np.array(ms[1:])))
    return lines


def bench_hokuyo(scans: int) -> list[str]:
    import serial

    from drivers.hokuyo import ScanFormat, decode_scan, ranges_to_m
    from sim_drivers.lidar import SimLidar
    from sim_drivers.scip_emulator import ScipEmulator

    # The stream as the device sends it: an MD command to the emulator on a pty, and its
    # scan messages (echo, status, timestamp, data lines, an empty line) read raw.
    lidar = SimLidar(name="bench", profile="corn", seed=0, realtime=False)
    emu = ScipEmulator(lidar, max_scans=scans + 1).start()
    p = emu.params
    fmt = ScanFormat(int(p["AMIN"]), int(p["AMAX"]), 1, False)
    messages: list[list[bytes]] = []
    try:
        with serial.Serial(emu.slave_path, timeout=0.5) as port:
            port.write(fmt.command(0) + b"\n")  # 0: until QT (SCIP counts go to 99 only)
            buf = b""
            deadline = time.monotonic() + scans / 40.0 + 10.0
            while len(messages) < scans + 1 and time.monotonic() < deadline:
                buf += port.read(4096)
                *done, buf = buf.split(b"\n\n")
                messages += [m.split(b"\n") for m in done]
    finally:
        emu.close()
    scans_seen = [m for m in messages if len(m) > 3]  # the first reply is the command's "00"
    ms = []
    for lines in scans_seen:
        t0 = time.perf_counter()
        _, mm, _ = decode_scan(lines, fmt)
        ranges_to_m(mm, int(p["DMIN"]), int(p["DMAX"]))
        ms.append((time.perf_counter() - t0) * 1e3)
    ms = np.array(ms)
    return [
        _row(f"hokuyo decode, {fmt.n_values} beams (MD)", ms),
        f"  at 40 scans/s: {np.median(ms) * 40 / 10:.2f} % of one core",
    ]


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=848)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--scans", type=int, default=200)
    args = ap.parse_args(argv)
    for line in bench_realsense(args.frames, args.width, args.height) + bench_hokuyo(args.scans):
        print(line, flush=True)


if __name__ == "__main__":
    main()
