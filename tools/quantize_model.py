"""Make the int8 variant of the bundled model: ``pipeline/models/harvestd-seg-n-int8.onnx``
(config ``model: bundled-int8``), for CPUs, where it runs 1.4-1.7x faster.

    python tools/quantize_model.py [--model pipeline/models/harvestd-seg-n.onnx]
                                   [--out pipeline/models/harvestd-seg-n-int8.onnx]
                                   [--frames 16] [--seed 0] [--calibrate percentile]

onnxruntime static quantization (QDQ, int8 weights per channel, uint8 activations,
their ranges the 99.999th percentile seen in calibration), calibrated on ``--frames``
simulated frames of each profile (tea, flower, corn; scene seeds from ``--seed``, the
training range, not the evaluation's 1,000,000 and up),
preprocessed exactly as the runtime does (``YoloModel.preprocess``: the 848x480 frame
letterboxed to the model's size, 768x448 for the bundled one). The segmentation
head's decoding (the DFL, the sigmoids, the concatenation of boxes in pixels with
scores in 0..1) and its last 1x1 convolutions stay float: quantized with one scale,
the concatenated output loses every score. Only onnxruntime is needed (no torch, no
Ultralytics). On a GPU use TensorRT on the float model instead (``providers:
[tensorrt, ...]``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quant_pre_process,
    quantize_static,
)

from pipeline.yolo import YoloModel
from sim_drivers.camera import SimCamera

MODELS = Path(__file__).resolve().parent.parent / "pipeline" / "models"
PROFILES = ("tea", "flower", "corn")
#: the segmentation head; inside it only the convolution blocks are quantized
HEAD = "/model.22/"
QUANTIZED_IN_HEAD = ("/cv2.", "/cv3.", "/cv4.", "/proto/")
#: the last 1x1 convs of the box / class / mask-coefficient branches stay float
LAST_CONV = re.compile(r"cv[234]\.\d+\.2")


def calibration_inputs(model_path: Path, frames: int, seed: int) -> tuple[str, list[np.ndarray]]:
    """The model's input name and ``frames`` preprocessed frames per profile."""
    model = YoloModel(model_path)
    tensors = []
    for i, profile in enumerate(PROFILES):
        for k in range(frames):
            cam = SimCamera(name="calib", profile=profile, seed=seed + 100_000 * i + k, realtime=False)
            tensors.append(model.preprocess(cam.frame_at(0).color)[0])
    return model.input.name, tensors


def float_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of the head's nodes that stay float (see the module docstring)."""
    head = [n.name for n in model.graph.node if n.name.startswith(HEAD)]
    return [n for n in head if not any(k in n for k in QUANTIZED_IN_HEAD) or LAST_CONV.search(n)]


class _Reader(CalibrationDataReader):
    def __init__(self, name: str, tensors: list[np.ndarray]) -> None:
        self._it = iter([{name: t} for t in tensors])

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._it, None)


CALIBRATION = {
    "minmax": CalibrationMethod.MinMax,
    "entropy": CalibrationMethod.Entropy,
    "percentile": CalibrationMethod.Percentile,
}


def quantize(model_path: Path, out: Path, frames: int, seed: int, method: str = "percentile") -> dict:
    t0 = time.monotonic()
    name, tensors = calibration_inputs(model_path, frames, seed)
    t1 = time.monotonic()
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(model_path), str(pre), skip_symbolic_shape=True)
        keep_float = float_nodes(onnx.load(str(pre)))
        quantize_static(
            str(pre),
            str(out),
            _Reader(name, tensors),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=keep_float,
            calibrate_method=CALIBRATION[method],
        )
    YoloModel(out)  # the runtime accepts it (layout, classes, input) or this raises
    return {
        "calibration_frames": len(tensors),
        "calibration": {
            "profiles": list(PROFILES),
            "frames_per_profile": frames,
            "seed": seed,
            "method": method,
        },
        "float_nodes_in_head": len(keep_float),
        "render_s": round(t1 - t0, 1),
        "quantize_s": round(time.monotonic() - t1, 1),
        "mb": round(out.stat().st_size / 1e6, 1),
    }


def write_card(model_path: Path, out: Path, info: dict) -> Path:
    """The int8 model's card next to it: what it was made from (the float model's
    SHA-256: a test checks the pair still belongs together), and how."""
    card = {
        "name": out.stem,
        "quantized_from": model_path.name,
        "source_sha256": hashlib.sha256(model_path.read_bytes()).hexdigest(),
        "method": "onnxruntime quantize_static, QDQ, int8 weights per channel, uint8 activations",
        "made_by": "tools/quantize_model.py",
        "onnxruntime": onnxruntime.__version__,
        **{k: info[k] for k in ("calibration", "float_nodes_in_head")},
        "licence": "as the float model (see docs/models.md)",
    }
    path = out.with_suffix(".json")
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=MODELS / "harvestd-seg-n.onnx")
    ap.add_argument("--out", type=Path, default=MODELS / "harvestd-seg-n-int8.onnx")
    ap.add_argument("--frames", type=int, default=16, help="calibration frames per profile")
    ap.add_argument("--seed", type=int, default=0, help="first calibration scene seed")
    ap.add_argument(
        "--calibrate",
        choices=sorted(CALIBRATION),
        default="percentile",
        help="activation ranges: percentile (99.999 %%, onnxruntime's default; tea mask mAP@50 "
        "61.0 against minmax's 57.2, fp32 62.2), minmax, entropy",
    )
    args = ap.parse_args(argv)
    if args.frames < 1:
        ap.error("--frames must be >= 1")
    print(f"{args.model} -> {args.out}", flush=True)
    info = quantize(args.model, args.out, args.frames, args.seed, args.calibrate)
    print(info)
    print(f"card: {write_card(args.model, args.out, info)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
