"""Golden detections for tests/test_yolo.py, made once by Ultralytics' own predict.

Run with the *training* environment (ultralytics is not a runtime dependency)::

    /work/trainvenv/bin/python tools/make_golden.py \\
        --model pipeline/models/harvestd-seg-n.onnx --images tests/data/golden/*.jpg

For every image it runs ``YOLO(model).predict(..., retina_masks=True)`` (masks at the
original resolution) on the same ONNX file harvestd runs, and writes
``tests/data/golden/golden.json``: per image the boxes (xyxy, original pixels),
scores, class ids and masks as COCO-style uncompressed RLE (column-major run
lengths, starting with a run of zeros), plus the thresholds used. The images are read
with OpenCV (BGR, as Ultralytics expects); harvestd's test feeds the same pixels as RGB.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import cv2
import numpy as np


def rle_encode(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE of an ``(H, W)`` bool mask (column-major, zeros first)."""
    flat = mask.T.reshape(-1).astype(np.uint8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    runs = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        runs = [0, *runs]
    return {"size": [int(mask.shape[0]), int(mask.shape[1])], "counts": runs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, required=True)
    ap.add_argument("--images", type=Path, nargs="+", required=True)
    ap.add_argument("--out", type=Path, default=Path("tests/data/golden/golden.json"))
    ap.add_argument("--conf", type=float, default=0.25)
    ap.add_argument("--iou", type=float, default=0.7)
    ap.add_argument("--work", type=Path, default=Path("/tmp/harvestd-golden"))
    args = ap.parse_args(argv)

    os.environ["YOLO_OFFLINE"] = "1"
    os.environ.setdefault("YOLO_CONFIG_DIR", str(args.work / "ultralytics-config"))
    import ast

    import onnxruntime
    import ultralytics
    from ultralytics import YOLO

    meta = onnxruntime.InferenceSession(str(args.model)).get_modelmeta().custom_metadata_map
    imgsz = ast.literal_eval(meta.get("imgsz", "640"))  # the size harvestd's runner letterboxes to
    model = YOLO(str(args.model), task="segment")
    out = {
        "generator": f"ultralytics {ultralytics.__version__} predict(retina_masks=True)",
        "model": args.model.name,
        "model_sha256": hashlib.sha256(args.model.read_bytes()).hexdigest(),
        "conf": args.conf,
        "iou": args.iou,
        "imgsz": imgsz,
        "images": {},
    }
    for path in args.images:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        r = model.predict(
            bgr, imgsz=imgsz, conf=args.conf, iou=args.iou, retina_masks=True, device="cpu", verbose=False
        )[0]
        boxes = r.boxes.xyxy.cpu().numpy().astype(float)
        masks = (
            r.masks.data.cpu().numpy() > 0.5 if r.masks is not None else np.zeros((0, *bgr.shape[:2]), bool)
        )
        out["images"][path.name] = {
            "height": int(bgr.shape[0]),
            "width": int(bgr.shape[1]),
            "boxes": boxes.round(4).tolist(),
            "scores": r.boxes.conf.cpu().numpy().astype(float).round(6).tolist(),
            "classes": r.boxes.cls.cpu().numpy().astype(int).tolist(),
            "masks": [rle_encode(m) for m in masks],
        }
        print(f"{path.name}: {len(boxes)} detections", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out) + "\n")
    print(f"wrote {args.out} ({args.out.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
