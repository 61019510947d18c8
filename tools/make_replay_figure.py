"""The record-and-replay figure of the README (docs/img/replay.png).

    python tools/make_replay_figure.py [--out docs/img/replay.png]

Records a short session as the service would (three frames of simulated tea scene 0
through the embedded default's pipeline: each frame, the targets message published
for it and the config, in a temporary folder), replays it with ``harvestd eval
replay``'s comparison with ``pipeline.estimator: pso-wls`` (the seed's method) instead
of ours, and draws the frame that differs most: the recorded targets red, the replayed
ones blue, each as its action point and its pose axis 15 mm either way. The middle of
the frame is cut out and enlarged twice.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import cv2
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.recording import CONFIG, RecordingWriter, open_recording  # noqa: E402
from pipeline.core import Pipeline  # noqa: E402
from service import eval_replay  # noqa: E402
from service.config import dump_text, load  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402


def record(folder: Path, frames: int = 3) -> Path:
    """A session of ``frames`` frames, as ``service.record`` writes it."""
    cfg = load(None)
    cam = SimCamera(profile="tea", seed=0, realtime=False)
    pipeline = Pipeline(cfg.pipeline)
    w = RecordingWriter(folder / "session", {"name": cfg.camera.name, "type": "sim"})
    w.write_text(CONFIG, dump_text(cfg))
    for seq in range(0, 10 * frames, 10):
        frame = cam.frame_at(seq)
        w.write(frame)
        w.write_targets(pipeline.process(frame).to_message(cfg.robot, cfg.camera.name, 0))
    w.close()
    return w.path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "replay.png"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        session = record(Path(tmp))
        data = yaml.safe_load((session / CONFIG).read_text())
        data["pipeline"]["estimator"] = "pso-wls"
        changed = Path(tmp) / "pso-wls.yaml"
        changed.write_text(yaml.safe_dump(data))
        r = eval_replay.run(str(session), str(changed), out=str(Path(tmp) / "pics"), pictures=1)
        print(eval_replay.format_report(r).split("\npictures")[0])
        img = cv2.imread(r["pictures"][0])
        seq = int(r["pictures"][0].rsplit("seq", 1)[1].removesuffix(".png"))
        rec = open_recording(session)
    h, w = img.shape[:2]
    crop = img[h // 8 : h // 8 + h // 2, w // 4 : w // 4 + w // 2]
    big = cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    for i, (text, color) in enumerate(
        (("recorded (ours)", eval_replay.RECORDED_BGR), ("replayed: pso-wls", eval_replay.NOW_BGR))
    ):
        cv2.putText(big, text, (12, 28 + 26 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.75, color, 2, cv2.LINE_AA)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(args.out, big):
        print(f"cannot write {args.out}", file=sys.stderr)
        return 1
    print(f"wrote {args.out} (frame seq {seq}, one of {len(rec.entries)}; {big.shape[1]}x{big.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
