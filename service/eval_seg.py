"""``harvestd eval seg``: a segmenter's COCO mAP on a held-out simulated test set.

The test set is a ``harvestd sim export`` of fresh scenes (scene seeds from
:data:`TEST_SEED` up, which no training recipe uses: ``tools/train_seg.py`` exports
from seed 0), or an existing export's split given with ``--data``. The segmenter
(by default the bundled YOLO-seg model at ``conf`` 0.001 with every class above it
kept for a box — multi-label NMS — as Ultralytics' validator runs it; ``--single-label``
keeps each box's best class, as the pipeline does) segments every image; box and
mask AP are computed by faster-coco-eval (COCO rules: AP@50, AP@50:95 over 10 IoU
thresholds, 101-point interpolation, at most 100 detections per image), restricted
to the profile's classes. These are the columns of the seed's Table 4: box and mask
mAP@50 and mAP@50-95, and AP@50 per class.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

#: first scene seed of the evaluation exports (training exports start at 0)
TEST_SEED = 1_000_000
#: images in the default test set
TEST_IMAGES = 60


def _quiet(*args: Any, **kwargs: Any) -> None:
    pass


def load_depth_m(path: Path, depth_scale: float) -> np.ndarray:
    """An exported 16-bit depth PNG in metres, NaN where there was no measurement."""
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32)
    depth = raw * np.float32(depth_scale)
    depth[raw == 0] = np.nan
    return depth


def predictions(segmenter: Any, data: Path, split: str, cat_ids: dict[str, int]) -> tuple[list[dict], dict]:
    """COCO result dicts (bbox + RLE segmentation) of ``segmenter`` on every image of
    an export's ``split``, and timing / count figures."""
    from faster_coco_eval.core import mask as coco_mask

    doc = json.loads((data / "annotations" / f"instances_{split}.json").read_text())
    results: list[dict] = []
    seconds, skipped = [], 0
    for img in doc["images"]:
        rgb = cv2.imread(str(data / "images" / split / img["file_name"]))[..., ::-1].copy()
        depth_file = img.get("depth_file")
        depth = load_depth_m(data / depth_file, img.get("depth_scale", 1e-4)) if depth_file else None
        t0 = time.perf_counter()
        instances = segmenter.segment(rgb, depth)
        seconds.append(time.perf_counter() - t0)
        H, W = img["height"], img["width"]
        for inst in instances:
            cat = cat_ids.get(inst.class_name)
            if cat is None:
                skipped += 1
                continue
            rle = coco_mask.encode(np.asfortranarray(inst.full_mask(H, W).astype(np.uint8)))
            if isinstance(rle["counts"], bytes):
                rle["counts"] = rle["counts"].decode("ascii")
            x0, y0, x1, y1 = getattr(inst, "box_xyxy", inst.box)
            results.append(
                {
                    "image_id": img["id"],
                    "category_id": cat,
                    "score": float(inst.score),
                    "segmentation": rle,
                    "bbox": [float(x0), float(y0), float(x1 - x0), float(y1 - y0)],
                }
            )
    stats = {"ms_per_image": 1e3 * float(np.mean(seconds)) if seconds else 0.0, "unmatched_class": skipped}
    return results, stats


def coco_ap(data: Path, split: str, results: list[dict], cat_ids: list[int]) -> dict[str, Any]:
    """Box and mask mAP@50, mAP@50-95 and per-class AP@50 (fractions) of ``results``
    against an export's COCO ground truth, over ``cat_ids`` only."""
    import copy

    from faster_coco_eval import COCO, COCOeval_faster

    gt = COCO(str(data / "annotations" / f"instances_{split}.json"))
    gt.print_function = _quiet
    out: dict[str, Any] = {"class_agnostic": {}}
    per_class: dict[int, dict[str, float]] = {c: {} for c in cat_ids}
    for iou_type, key in (("bbox", "box"), ("segm", "mask")):
        for use_cats in (1, 0):  # 0: class-agnostic (is the object found, whatever its class)
            dt = gt.loadRes(copy.deepcopy(results))
            ev = COCOeval_faster(gt, dt, iou_type, print_function=_quiet)
            ev.params.catIds = list(cat_ids)
            ev.params.useCats = use_cats
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
            figures = {"map50": max(float(ev.stats[1]), 0.0), "map50_95": max(float(ev.stats[0]), 0.0)}
            if not use_cats:
                out["class_agnostic"][key] = figures
                continue
            out[key] = figures
            precision = ev.eval["precision"]  # [T, R, K, A, M]
            for k, c in enumerate(ev.params.catIds):
                p = precision[0, :, k, 0, -1]
                p = p[p > -1]
                per_class[c][f"{key}_ap50"] = float(p.mean()) if p.size else 0.0
    out["per_class"] = per_class
    return out


def make_test_set(profile: str, n: int, seed: int, out: Path, workers: int = 1) -> Path:
    """Export ``n`` fresh scenes of ``profile`` (scene seeds ``seed ..``). The export
    puts them all in its ``train`` split (it needs one); they are held out all the same:
    no training recipe renders these seeds."""
    from sim_drivers.export import export_dataset

    export_dataset(
        profile,
        n,
        out,
        seed=seed,
        split=(1.0, 0.0, 0.0),
        formats=("coco",),
        progress=False,
        workers=workers,
        overwrite=True,
    )
    return out


def evaluate(
    profile: str,
    segmenter: Any,
    n: int = TEST_IMAGES,
    seed: int = TEST_SEED,
    data: str | os.PathLike | None = None,
    split: str = "test",
    workers: int = 1,
    log: Callable[[str], None] = _quiet,
) -> dict[str, Any]:
    """The JSON-ready result of ``harvestd eval seg`` (see :func:`format_table`)."""
    from sim_drivers.classes import PROFILE_CLASSES, coco_category_id

    if profile not in PROFILE_CLASSES:
        raise ValueError(f"profile: unknown profile {profile!r} (available: {', '.join(PROFILE_CLASSES)})")
    names = list(PROFILE_CLASSES[profile])
    cat_of = {name: coco_category_id(name) for name in names}
    with tempfile.TemporaryDirectory(prefix="harvestd-eval-") as tmp:
        if data is None:
            log(f"rendering {n} held-out {profile} scenes (seeds {seed}..{seed + n - 1}) ...")
            root = make_test_set(profile, n, seed, Path(tmp) / "test", workers)
            split = "train"
        else:
            root = Path(data)
        n_images = len(json.loads((root / "annotations" / f"instances_{split}.json").read_text())["images"])
        log(f"segmenting {n_images} images ...")
        results, stats = predictions(segmenter, root, split, cat_of)
        ap = coco_ap(root, split, results, list(cat_of.values()))
    return {
        "profile": profile,
        "n_images": n_images,
        "box": ap["box"],
        "mask": ap["mask"],
        "per_class": {name: ap["per_class"][cat_of[name]] for name in names},
        "class_agnostic": ap["class_agnostic"],
        "ms_per_image": stats["ms_per_image"],
    }


def format_table(result: dict[str, Any], title: str = "") -> str:
    """The seed's Table 4 layout: box / mask mAP@50, mAP@50-95, AP@50 per class (%)."""
    names = list(result["per_class"])
    head = ["", "box mAP50", "box mAP50-95", "mask mAP50", "mask mAP50-95"] + [
        f"{n} AP50 (box/mask)" for n in names
    ]
    b, m = result["box"], result["mask"]
    row = [
        "all",
        f"{100 * b['map50']:.1f}",
        f"{100 * b['map50_95']:.1f}",
        f"{100 * m['map50']:.1f}",
        f"{100 * m['map50_95']:.1f}",
    ]
    row += [
        f"{100 * result['per_class'][n]['box_ap50']:.1f} / {100 * result['per_class'][n]['mask_ap50']:.1f}"
        for n in names
    ]
    rows = [row]
    ag = result.get("class_agnostic")
    if ag:  # the same detections, classes ignored: what the class errors cost
        rows.append(
            ["any class", *(f"{100 * ag[k][m]:.1f}" for k in ("box", "mask") for m in ("map50", "map50_95"))]
            + [""] * len(names)
        )
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
    lines = [
        title
        or f"segmentation on {result['n_images']} held-out simulated {result['profile']} images (COCO, %)",
        "  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)),
    ]
    lines += ["  ".join(cell.rjust(w) for cell, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def add_parser(sub: Any) -> Any:
    """``harvestd eval seg`` on the CLI's sub-command table; returns the ``eval``
    sub-command table (where ``harvestd eval tea``, ``flower``, ``corn`` and ``replay`` go)."""
    ev = sub.add_parser(
        "eval",
        help="evaluate on the simulator: seg (segmentation mAP), tea (pose errors), "
        "flower (pose and plucking point), corn (rolling angles and grasp points); replay (a recorded "
        "session against what was published)",
        description="Evaluation harnesses on held-out simulated data, and on recorded sessions (replay).",
    )
    evsub = ev.add_subparsers(dest="eval_command", metavar="EVALCOMMAND", required=True)
    p = evsub.add_parser(
        "seg",
        help="box and mask mAP of a segmenter on a held-out simulated test set",
        description="Render N held-out scenes of PROFILE (scene seeds S..S+N-1), segment them "
        "and print box and mask mAP@50, mAP@50-95 and AP@50 per class (COCO rules, "
        "faster-coco-eval). Default segmenter: the bundled YOLO-seg model.",
    )
    p.add_argument("--profile", required=True, metavar="P", help="tea, flower or corn")
    p.add_argument("--n", type=int, default=TEST_IMAGES, metavar="N", help=f"test images ({TEST_IMAGES})")
    p.add_argument("--seed", type=int, default=TEST_SEED, metavar="S", help=f"first scene seed ({TEST_SEED})")
    p.add_argument("--data", default=None, metavar="DIR", help="evaluate an existing export instead")
    p.add_argument("--split", default="test", help="split of --data (test)")
    p.add_argument(
        "--segmenter", choices=("yolo", "grabcut"), default="yolo", help="yolo (default) or grabcut"
    )
    p.add_argument("--model", default="bundled", metavar="ONNX", help="YOLO ONNX (default: bundled)")
    p.add_argument("--conf", type=float, default=0.001, help="score threshold (0.001, as Ultralytics val)")
    p.add_argument("--iou", type=float, default=0.7, help="NMS IoU (0.7)")
    p.add_argument("--providers", default="cpu", metavar="P,P", help="execution providers (cpu)")
    p.add_argument(
        "--imgsz",
        default=None,
        metavar="S|HxW",
        help="letterbox size for a dynamic-input model (default: the model's, 768 for the bundled one)",
    )
    p.add_argument(
        "--single-label",
        action="store_true",
        help="keep only the best class of each box, as the pipeline does (default: every class above"
        " --conf, as Ultralytics' validator, whose protocol the seed's mAP figures use)",
    )
    p.add_argument("--workers", type=int, default=1, metavar="K", help="render processes (1)")
    p.add_argument(
        "--trim-behind",
        type=int,
        default=0,
        metavar="PX",
        help="trim mask pixels behind the object within PX (0: the model's own masks, the default;"
        " the pipeline runs with 5)",
    )
    p.add_argument(
        "--grow",
        type=int,
        default=0,
        metavar="PX",
        help="grow tea masks into young-tissue-coloured pixels within PX steps, after the trim"
        " (0: the model's own masks, the default; the pipeline runs with 3)",
    )
    p.add_argument(
        "--mask-nms",
        type=float,
        default=None,
        metavar="IOU",
        help="drop a mask whose IoU with a better-scored one (any class) is above IOU (default: "
        "off, the model's own masks as Ultralytics' validator scores them; the pipeline runs with 0.5)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    return evsub


def cmd_eval(args: Any) -> int:
    """Run ``harvestd eval seg``; 0, or 2 with a one-line error for a bad argument or model."""
    import sys

    from pipeline.config import DetectorConfig, GrabCutSegmenterConfig, MaskGrowConfig, YoloSegmenterConfig
    from pipeline.onnx_runtime import ModelError
    from pipeline.segment import make_segmenter

    def err(msg: str) -> int:
        print(f"harvestd eval seg: {msg}", file=sys.stderr)
        return 2

    if args.n < 1:
        return err(f"--n: expected >= 1, got {args.n}")
    det = {
        "model": args.model,
        "conf": args.conf,
        "iou": args.iou,
        "providers": tuple(args.providers.split(",")),
        "multi_label": not args.single_label,
    }
    if args.imgsz is not None:
        try:
            parts = [int(v) for v in args.imgsz.lower().split("x")]
        except ValueError:
            parts = []
        if len(parts) not in (1, 2) or min(parts) < 32:
            return err(f"--imgsz: expected S or HxW (pixels >= 32), got {args.imgsz!r}")
        det["imgsz"] = parts[0] if len(parts) == 1 else (parts[0], parts[1])
    try:
        # the masks' refinement (pipeline.segment.refine_masks) is the same for both
        refine = {
            "trim_behind_px": args.trim_behind,
            "grow": MaskGrowConfig(px=args.grow),
            "mask_nms_iou": args.mask_nms,
        }
        if args.segmenter == "yolo":
            cfg: Any = YoloSegmenterConfig(**det, **refine)
        else:
            cfg = GrabCutSegmenterConfig(detector=DetectorConfig(**det), **refine)
        segmenter = make_segmenter(cfg)
    except (ModelError, ValueError) as e:
        return err(" ".join(str(e).split()))
    log = (lambda s: None) if args.json else (lambda s: print(s, file=sys.stderr, flush=True))
    try:
        result = evaluate(
            args.profile, segmenter, args.n, args.seed, args.data, args.split, args.workers, log
        )
    except (ValueError, FileNotFoundError) as e:
        return err(" ".join(str(e).split()))
    if args.json:
        print(json.dumps({k: result[k] for k in ("profile", "n_images", "box", "mask", "per_class")}))
    else:
        print(format_table(result))
        size = "" if args.imgsz is None else f", imgsz {args.imgsz}"
        labels = "single-label" if args.single_label else "multi-label (as Ultralytics val)"
        print(f"({result['ms_per_image']:.1f} ms per image, model {args.model}{size}, {labels} NMS)")
    return 0
