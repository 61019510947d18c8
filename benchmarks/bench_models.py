"""onnxruntime CPU latency of the bundled segmentation model (or any YOLO ONNX), pre-
and post-processing included, at the model's input size and at 640 px.

    python benchmarks/bench_models.py [--model bundled|PATH] [--runs 30] [--threads 2]
                                      [--conf 0.25] [--sizes 848x480 640x640@640 424x240]

Each size is a simulated tea frame resized to W x H and letterboxed to the model's
input size (the bundled model's: 768, so 848x480, the D405 stream, goes in as
768x448); ``WxH@S`` letterboxes that size to S instead (``640x640@640`` fills a full
640x640 input: the default second row). ``--imgsz S`` changes the size of the rows
without ``@``. Per size it prints median and 95th percentile of: letterbox + tensor
(pre), onnxruntime (infer), decode + NMS + masks (post), and the whole call; and the
number of instances found.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import cv2
import numpy as np

from pipeline.segment import model_path
from pipeline.yolo import YoloModel


def _time(fn: Callable[[], object], n: int) -> tuple[np.ndarray, object]:
    out = np.empty(n)
    result = None
    for i in range(n):
        t0 = time.perf_counter()
        result = fn()
        out[i] = time.perf_counter() - t0
    return out * 1e3, result


def _row(label: str, ms: np.ndarray) -> str:
    return f"  {label:<10} p50 {np.median(ms):7.1f} ms   p95 {np.percentile(ms, 95):7.1f} ms"


def sim_frame() -> np.ndarray:
    """A simulated 848x480 tea frame (RGB)."""
    from sim_drivers.camera import SimCamera

    return SimCamera(name="bench", profile="tea", seed=7, realtime=False).frame_at(0).color


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="bundled")
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--threads", type=int, default=0, help="onnxruntime intra-op threads (0: default)")
    ap.add_argument("--conf", type=float, default=0.25)
    ap.add_argument("--imgsz", type=int, default=None, help="letterbox size of a dynamic-input model")
    ap.add_argument("--sizes", nargs="+", default=["848x480", "640x640@640"], metavar="WxH[@S]")
    args = ap.parse_args()

    models: dict[int | None, YoloModel] = {}

    def model_for(imgsz: int | None) -> YoloModel:
        if imgsz not in models:
            models[imgsz] = YoloModel(model_path(args.model), threads=args.threads, imgsz=imgsz)
        return models[imgsz]

    model = model_for(args.imgsz)
    frame = sim_frame()
    print(
        f"model {model.path.name} ({model.layout}, {model.task}, {model.nc} classes, "
        f"input {'dynamic ' if model.dynamic else ''}{model.input_hw}), {args.runs} runs, "
        f"threads {args.threads or 'default'}, conf {args.conf}"
    )
    for size in args.sizes:
        size, _, at = size.partition("@")
        model = model_for(int(at) if at else args.imgsz)
        w, h = (int(v) for v in size.split("x"))
        image = (
            cv2.resize(frame, (w, h), interpolation=cv2.INTER_AREA) if (w, h) != frame.shape[1::-1] else frame
        )
        tag = f" (@{at})" if at else ""
        bench_size(model, image, args.conf, args.runs, tag)


def bench_size(model: YoloModel, image: np.ndarray, conf: float, runs: int, tag: str = "") -> None:
    """Time one frame size: pre, infer, post and the whole call, and print them."""
    h, w = image.shape[:2]
    geom = model.geometry(h, w)
    for _ in range(3):
        model(image, conf=conf)  # warm-up
    pre, (x, g) = _time(lambda: model.preprocess(image), runs)
    names = [model.pred_name] + ([model.proto_name] if model.proto_name else [])
    infer, outs = _time(lambda: model.model.run({model.input.name: x}, names), runs)
    post, det = _time(
        lambda: model.postprocess(outs[0], outs[1] if len(outs) > 1 else None, g, conf=conf), runs
    )
    total, det = _time(lambda: model(image, conf=conf), runs)
    print(f"{w}x{h} -> input {geom.in_w}x{geom.in_h}{tag}: {len(det)} instances")
    for label, ms in (("pre", pre), ("infer", infer), ("post", post), ("total", total)):
        print(_row(label, ms))


if __name__ == "__main__":
    main()
