"""``harvestd eval replay SESSION``: what this pipeline makes of a recorded session,
against what the robot published when it recorded it.

A session that ``service.record`` wrote (drivers/recording.py) holds the frames the
robot's pipeline was given and, beside each, the targets message it published
(``targets.jsonl``) and the config it ran (``config.yaml``). This runs a pipeline (the
session's config, or ``--config FILE``: a new model, a changed setting) over the
frames and compares, frame by frame, its targets with the recorded ones: each recorded
target is matched to the nearest new one of the same frame within ``--match-mm`` of
its action point; for a match, how far the action point moved and how far the pose
axis turned, and whether the class changed; the targets left over are *gone* (the
robot published them, this pipeline does not) or *new*. No ground truth is needed: it
says what a change does on field data, not whether it is right.

Exact agreement (every shift 0) is expected with the same config on the same machine
when the session kept every frame (``service.record.every_s: 0``) or the pipeline has
no memory between frames (one view); with a fusion window over several views and
frames left out of the recording, the fused shoots differ by the views they hold.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers.errors import ConfigError
from drivers.recording import RecordingError, open_recording

#: recorded targets are drawn red, this pipeline's blue (BGR)
RECORDED_BGR = (40, 40, 230)
NOW_BGR = (230, 120, 30)
#: the length of a target's axis as drawn, metres (from the action point, both ways)
AXIS_DRAWN_M = 0.015

#: the figures of the report, in the order printed
SUMMARY_KEYS = (
    "frames",
    "frames_rejected",
    "frames_compared",
    "targets_recorded",
    "targets_now",
    "matched",
    "gone",
    "new",
    "class_changed",
)


def match_targets(
    recorded: list[dict[str, Any]], now: list[dict[str, Any]], match_m: float
) -> tuple[list[tuple[int, int, float, float]], list[int], list[int]]:
    """Greedy matching of two frames' targets by action point, nearest pairs first.

    Returns ``(pairs, gone, new)``: ``pairs`` as ``(i_recorded, j_now, shift_m,
    axis_deg)`` (the axes compared as lines: their sign is not a pose's), ``gone`` the
    recorded targets without a match, ``new`` the new ones without one."""
    if not recorded or not now:
        return [], list(range(len(recorded))), list(range(len(now)))
    a = np.array([t["action_point"] for t in recorded], dtype=np.float64)
    b = np.array([t["action_point"] for t in now], dtype=np.float64)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    pairs: list[tuple[int, int, float, float]] = []
    used_a: set[int] = set()
    used_b: set[int] = set()
    for flat in np.argsort(d, axis=None):
        i, j = divmod(int(flat), len(now))
        if d[i, j] > match_m:
            break
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        u = np.asarray(recorded[i]["axis"], dtype=np.float64)
        v = np.asarray(now[j]["axis"], dtype=np.float64)
        cos = abs(float(u @ v)) / max(float(np.linalg.norm(u) * np.linalg.norm(v)), 1e-12)
        pairs.append((i, j, float(d[i, j]), float(np.degrees(np.arccos(min(cos, 1.0))))))
    gone = [i for i in range(len(recorded)) if i not in used_a]
    new = [j for j in range(len(now)) if j not in used_b]
    return pairs, gone, new


def draw_frame(frame: Any, recorded: list[dict[str, Any]], now: list[dict[str, Any]]) -> np.ndarray:
    """``(H, W, 3)`` BGR: the frame's colour, dimmed, with each recorded target (red) and
    each of this pipeline's (blue): its action point and its pose axis, 15 mm either
    way, projected with the frame's intrinsics (the targets are in the camera frame)."""
    import cv2

    img = np.ascontiguousarray((frame.color[..., ::-1].astype(np.float32) * 0.6).astype(np.uint8))
    k = frame.intrinsics

    def uv(p: np.ndarray) -> tuple[int, int] | None:
        if not (np.all(np.isfinite(p)) and p[2] > 1e-3):
            return None
        return round(k.fx * p[0] / p[2] + k.cx), round(k.fy * p[1] / p[2] + k.cy)

    for targets, color, radius in ((recorded, RECORDED_BGR, 5), (now, NOW_BGR, 3)):
        for t in targets:
            p = np.asarray(t["action_point"], dtype=np.float64)
            a = np.asarray(t["axis"], dtype=np.float64)
            ends = [uv(p - AXIS_DRAWN_M * a), uv(p + AXIS_DRAWN_M * a)]
            if None not in ends:
                cv2.line(img, ends[0], ends[1], color, 1, cv2.LINE_8)
            c = uv(p)
            if c is not None:
                cv2.circle(img, c, radius, color, 1, cv2.LINE_8)
    h = img.shape[0]
    for i, (text, color) in enumerate((("recorded", RECORDED_BGR), ("now", NOW_BGR))):
        cv2.putText(img, text, (8, h - 10 - 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.45, color, 1, cv2.LINE_AA)
    return img


def _spread(values: list[float], scale: float, unit: str) -> dict[str, Any]:
    if not values:
        return {"n": 0}
    x = np.asarray(values) * scale
    return {
        "n": len(values),
        f"median_{unit}": round(float(np.median(x)), 4),
        f"p95_{unit}": round(float(np.percentile(x, 95)), 4),
        f"max_{unit}": round(float(np.max(x)), 4),
    }


def _config(session: Path, path: str | None) -> tuple[Any, str]:
    from service.config import load

    if path is not None:
        return load(path), path
    kept = session / "config.yaml"
    if kept.is_file():
        return load(kept), f"{kept} (the session's)"
    return load(None), "the embedded default (the session kept no config.yaml)"


def run(
    session: str,
    config: str | None = None,
    match_mm: float = 20.0,
    log: Any = None,
    out: str | None = None,
    pictures: int = 10,
) -> dict[str, Any]:
    """Replay ``session`` through a pipeline and compare (module docstring); the
    JSON-ready report. With ``out``, a picture (:func:`draw_frame`) of each of the
    ``pictures`` frames that differ most (of the first frame, if none differs) is
    written there as ``seq<seq>.png``. ``RecordingError`` / ``ConfigError`` for what
    cannot run."""
    from pipeline.core import Pipeline

    if not match_mm > 0:
        raise ConfigError("--match-mm", f"must be a positive distance, got {match_mm}")
    rec = open_recording(session)
    cfg, source = _config(rec.path, config)
    try:
        pipeline = Pipeline(cfg.pipeline)
    except (ValueError, FileNotFoundError) as e:  # e.g. the robot's model file, not on this machine
        raise ConfigError("pipeline", f"{e} (config {source}; --config FILE runs another)") from None
    counts = dict.fromkeys(SUMMARY_KEYS, 0)
    shifts: list[float] = []
    turns: list[float] = []
    frames_out: list[dict[str, Any]] = []
    now_of: dict[int, list[dict[str, Any]]] = {}  # this pipeline's targets by seq, for pictures
    t0 = time.perf_counter()
    for k, entry in enumerate(rec.entries):
        counts["frames"] += 1
        try:
            frame = rec.load(entry)
        except RecordingError as e:
            counts["frames_rejected"] += 1
            frames_out.append({"seq": entry.seq, "rejected": str(e)})
            continue
        now = pipeline.process(frame).to_message(cfg.robot, cfg.camera.name, 0)["targets"]
        counts["targets_now"] += len(now)
        if out is not None:
            now_of[entry.seq] = now
        row: dict[str, Any] = {"seq": entry.seq, "now": len(now)}
        was = rec.targets.get(entry.seq)
        if was is not None:
            pairs, gone, new = match_targets(was["targets"], now, match_mm / 1e3)
            counts["frames_compared"] += 1
            counts["targets_recorded"] += len(was["targets"])
            counts["matched"] += len(pairs)
            counts["gone"] += len(gone)
            counts["new"] += len(new)
            changed = sum(1 for i, j, _, _ in pairs if was["targets"][i]["class"] != now[j]["class"])
            counts["class_changed"] += changed
            shifts += [s for _, _, s, _ in pairs]
            turns += [a for _, _, _, a in pairs]
            row.update(
                recorded=len(was["targets"]),
                gone=len(gone),
                new=len(new),
                class_changed=changed,
                max_shift_mm=round(max((s for _, _, s, _ in pairs), default=0.0) * 1e3, 3),
            )
        frames_out.append(row)
        if log:
            log(f"frame {k + 1}/{len(rec.entries)} (seq {entry.seq}): {len(now)} targets")
    drawn: list[str] = []
    if out is not None:
        drawn = _write_pictures(rec, frames_out, now_of, Path(out), pictures)
    return {
        "session": str(rec.path),
        "config": source,
        "pictures": drawn,
        "match_mm": match_mm,
        "recorded_targets_kept": bool(rec.targets),
        "lines_skipped": rec.skipped,
        **counts,
        "action_point_shift": _spread(shifts, 1e3, "mm"),
        "axis_turn": _spread(turns, 1.0, "deg"),
        "seconds": round(time.perf_counter() - t0, 2),
        "frames_detail": frames_out,
    }


def _differing(frames: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The frames where a target is gone or new, or moved over 1 mm: most first."""
    worst = [f for f in frames if f.get("gone") or f.get("new") or f.get("max_shift_mm", 0) > 1.0]
    worst.sort(key=lambda f: (f.get("gone", 0) + f.get("new", 0), f.get("max_shift_mm", 0)), reverse=True)
    return worst


def _write_pictures(
    rec: Any, frames: list[dict[str, Any]], now_of: dict[int, list], out: Path, n: int
) -> list[str]:
    import cv2

    chosen = _differing(frames)[:n] or [f for f in frames if "rejected" not in f][:1]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RecordingError(f"--out {out}: {e.strerror or e}") from None
    by_seq = {e.seq: e for e in rec.entries}
    written = []
    for f in chosen:
        frame = rec.load(by_seq[f["seq"]])
        was = rec.targets.get(f["seq"], {"targets": []})["targets"]
        path = out / f"seq{f['seq']}.png"
        if not cv2.imwrite(str(path), draw_frame(frame, was, now_of[f["seq"]])):
            raise RecordingError(f"--out {out}: cannot write {path.name}")
        written.append(str(path))
    return written


def format_report(r: dict[str, Any]) -> str:
    lines = [
        f"session {r['session']}",
        f"config  {r['config']}",
        f"frames  {r['frames']} ({r['frames_rejected']} rejected), {r['seconds']} s",
    ]
    if not r["recorded_targets_kept"]:
        lines.append(
            f"targets now {r['targets_now']} (the session kept no targets.jsonl: nothing to compare)"
        )
        return "\n".join(lines)
    lines.append(
        f"targets recorded {r['targets_recorded']}, now {r['targets_now']} on the {r['frames_compared']} "
        f"frames compared: {r['matched']} matched within {r['match_mm']:g} mm, {r['gone']} gone, "
        f"{r['new']} new, {r['class_changed']} of a changed class"
    )
    s, a = r["action_point_shift"], r["axis_turn"]
    if s["n"]:
        lines.append(
            f"action point moved  median {s['median_mm']:.2f} mm, p95 {s['p95_mm']:.2f}, "
            f"max {s['max_mm']:.2f}"
        )
        lines.append(
            f"pose axis turned    median {a['median_deg']:.2f} deg, p95 {a['p95_deg']:.2f}, "
            f"max {a['max_deg']:.2f}"
        )
    worst = _differing(r["frames_detail"])
    if worst:
        lines.append("frames that differ most (seq: recorded -> now, gone / new, largest shift):")
        for f in worst[:10]:
            lines.append(
                f"  {f['seq']}: {f['recorded']} -> {f['now']}, {f['gone']} / {f['new']}, "
                f"{f['max_shift_mm']:.1f} mm"
            )
    if r["pictures"]:
        lines.append(f"pictures (recorded red, now blue): {', '.join(r['pictures'])}")
    return "\n".join(lines)


def add_parser(evsub: Any) -> None:
    """``harvestd eval replay`` on the ``eval`` sub-command table."""
    p = evsub.add_parser(
        "replay",
        help="a recorded session through this pipeline, against the targets published when it was recorded",
        description="Run a pipeline (the session's config, or --config FILE) over the frames of a "
        "session that service.record wrote, and compare its targets frame by frame with those the "
        "robot published then: matched, gone and new targets, how far the action points moved and the "
        "pose axes turned. No ground truth: what a change does on field data.",
    )
    p.add_argument(
        "session", metavar="SESSION", help="the session folder (<service.record.dir>/<stamp>-<camera>)"
    )
    p.add_argument("--config", metavar="FILE", help="the service config whose pipeline runs (the session's)")
    p.add_argument(
        "--match-mm",
        type=float,
        default=20.0,
        metavar="MM",
        help="a target's match within this distance (20)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="write a picture of each of the frames that differ most there (recorded targets red, now blue)",
    )
    p.add_argument("--pictures", type=int, default=10, metavar="N", help="how many pictures with --out (10)")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")


def cmd_eval_replay(args: argparse.Namespace) -> int:
    """Run ``harvestd eval replay``; 0, or 2 with one line for what cannot run."""

    def log(text: str) -> None:
        if not args.json:
            print(f"\r{text}", end="", file=sys.stderr, flush=True)

    try:
        if args.pictures < 1:
            raise ConfigError("--pictures", f"must be at least 1, got {args.pictures}")
        report = run(args.session, args.config, args.match_mm, log, args.out, args.pictures)
    except RecordingError as e:  # a ConfigError goes on to the CLI's one line
        print(f"harvestd: {e}", file=sys.stderr)
        return 2
    if not args.json:
        print(file=sys.stderr)
        print(format_report(report))
    else:
        print(json.dumps(report))
    return 0
