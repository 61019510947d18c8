"""Recipe of the bundled segmentation model: simulator export -> crops -> train -> ONNX.

Run it with the *training* environment (torch + ultralytics + onnx + onnxslim, the
``train`` extra), never the runtime one; Ultralytics is AGPL-3.0 and only ever a
training tool here (see ``docs/models.md``). Steps:

1. ``export`` — ``harvestd sim export`` (run with the runtime environment's
   ``harvestd``, given by ``--harvestd``) writes a YOLO-seg + COCO dataset of fresh
   simulated scenes. Skip it with ``--data`` pointing at existing exports.
2. ``crops`` — every image is resized by ``--scale`` (default 640/848: the scale at
   which a 848x480 frame enters a 640-wide letterbox, so the model learns objects at
   the size it will see them) and cut into ``--crop`` x ``--crop`` tiles; each COCO
   mask is resized and cropped with its tile and written back as one YOLO polygon.
   Training at 320 px on tiles costs a quarter of training at 640 px on whole frames
   for the same objects at the same scale.
3. ``train`` — Ultralytics ``yolov8n-seg.yaml`` from scratch (no pretrained weights,
   offline), for a wall-clock budget ``--hours`` (Ultralytics fits its epochs and
   learning-rate schedule to it).
4. ``onnx`` — export with a dynamic input (default size ``--imgsz`` 640: a 848x480
   frame is letterboxed to 640x384), opset 17, simplified; copied to
   ``pipeline/models/<name>.onnx`` with a ``<name>.json`` card (classes, input size,
   data, recipe, wall times).

Example (about an hour on 2 CPU cores)::

    /work/trainvenv/bin/python tools/train_seg.py --harvestd /work/venv/bin/harvestd \\
        --profiles tea --n 560 --hours 0.9 --work /tmp/harvestd-train

On a GPU machine add ``--device 0 --workers 8 --batch 64`` (and a budget in hours for
many more epochs): the recipe is the same, only faster.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
MODELS = REPO / "pipeline" / "models"


def decode_rle(rle: dict, height: int, width: int) -> np.ndarray:
    """A COCO RLE (uncompressed ``counts`` list, column-major) as an ``(H, W)`` bool mask."""
    counts = np.asarray(rle["counts"], dtype=np.int64)
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    flat = np.repeat(values, counts)
    return flat.reshape(width, height).T


def join_pieces(pieces: list[np.ndarray]) -> np.ndarray:
    """One polygon through several contours: each further piece is spliced in at the
    nearest vertex by a zero-width cut (Ultralytics takes one polygon per line)."""
    poly = pieces[0]
    for piece in pieces[1:]:
        d = np.abs(piece[:, None, :] - poly[None, :, :]).sum(-1)
        j, m = np.unravel_index(int(np.argmin(d)), d.shape)
        loop = np.roll(piece, -int(j), axis=0)
        poly = np.concatenate([poly[: m + 1], loop, loop[:1], poly[m : m + 1], poly[m + 1 :]])
    return poly


def mask_to_polygon(mask: np.ndarray) -> np.ndarray | None:
    """``(K, 2)`` float pixel-edge polygon of a bool mask (pieces joined), or None."""
    found, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    pieces = sorted((c.reshape(-1, 2) for c in found if len(c) >= 1), key=lambda c: -cv2.contourArea(c))
    if not pieces:
        return None
    poly = join_pieces(pieces).astype(np.float64) + 0.5
    return poly if len(poly) >= 3 else None


def tile_origins(length: int, crop: int) -> list[int]:
    """Tile starts covering ``[0, length)`` with tiles of ``crop``, evenly overlapped."""
    if length <= crop:
        return [0]
    n = int(np.ceil(length / crop))
    return [int(round(v)) for v in np.linspace(0, length - crop, n)]


def parse_repeat(items: list[str] | None, names: list[str] | None = None) -> dict[str, int]:
    """``["tea_V=3", ...]`` as ``{"tea_V": 3}``; a bad item exits with its reason."""
    out: dict[str, int] = {}
    for item in items or []:
        name, sep, k = item.partition("=")
        if not sep or not k.isdigit() or int(k) < 1:
            raise SystemExit(f"--repeat {item!r}: expected CLASS=K with K a whole number >= 1")
        if names is not None and name not in names:
            raise SystemExit(f"--repeat {item!r}: unknown class {name!r}; classes are {', '.join(names)}")
        out[name] = int(k)
    return out


def make_crops(
    exports: list[Path],
    out: Path,
    scale: float,
    crop: int,
    min_keep: float,
    repeat: dict[str, int] | None = None,
) -> dict:
    """Write a YOLO-seg dataset of tiles under ``out`` from COCO exports; returns counts.

    ``repeat`` oversamples rare classes: a *train* tile holding an instance of class
    ``name`` is written ``repeat[name]`` times in all (the largest factor of its classes
    wins), so a class that is scarce in the simulator is seen as often as it needs."""
    repeat = repeat or {}
    if out.exists():
        shutil.rmtree(out)
    names = None
    counts = {"train": 0, "val": 0, "instances": 0, "repeated": 0}
    for export in exports:
        manifest = json.loads((export / "export.json").read_text())
        names = names or manifest["classes"]
        if manifest["classes"] != names:
            raise SystemExit(f"{export}: class list differs from the first export's")
        for split in ("train", "val"):
            ann_path = export / "annotations" / f"instances_{split}.json"
            if not ann_path.exists():
                continue
            coco = json.loads(ann_path.read_text())
            by_image: dict[int, list] = {}
            for a in coco["annotations"]:
                by_image.setdefault(a["image_id"], []).append(a)
            (out / "images" / split).mkdir(parents=True, exist_ok=True)
            (out / "labels" / split).mkdir(parents=True, exist_ok=True)
            for img in coco["images"]:
                H, W = img["height"], img["width"]
                bgr = cv2.imread(str(export / "images" / split / img["file_name"]))
                w, h = max(round(W * scale), 1), max(round(H * scale), 1)
                small = cv2.resize(bgr, (w, h), interpolation=cv2.INTER_LINEAR)
                masks = []
                for a in by_image.get(img["id"], []):
                    m = decode_rle(a["segmentation"], H, W).astype(np.float32)
                    masks.append(
                        (a["category_id"] - 1, cv2.resize(m, (w, h), interpolation=cv2.INTER_LINEAR) > 0.5)
                    )
                for ty in tile_origins(h, crop):
                    for tx in tile_origins(w, crop):
                        tile = small[ty : ty + crop, tx : tx + crop]
                        lines = []
                        for cls, m in masks:
                            total = int(m.sum())
                            part = m[ty : ty + crop, tx : tx + crop]
                            kept = int(part.sum())
                            if total == 0 or kept < 6 or kept < min_keep * total:
                                continue
                            poly = mask_to_polygon(part)
                            if poly is None:
                                continue
                            th, tw = part.shape
                            xy = poly / np.array([tw, th])
                            lines.append(f"{cls} " + " ".join(f"{v:.5f}" for v in xy.clip(0, 1).ravel()))
                        stem = f"{export.name}_{Path(img['file_name']).stem}_{ty}_{tx}"
                        held = {names[int(line.split(" ", 1)[0])] for line in lines}
                        copies = max([repeat.get(n, 1) for n in held] + [1]) if split == "train" else 1
                        label = "\n".join(lines) + ("\n" if lines else "")
                        for r in range(copies):
                            name = stem if r == 0 else f"{stem}_r{r}"
                            cv2.imwrite(str(out / "images" / split / f"{name}.png"), tile)
                            (out / "labels" / split / f"{name}.txt").write_text(label)
                        counts[split] += copies
                        counts["repeated"] += copies - 1
                        counts["instances"] += len(lines) * copies
    names_yaml = "\n".join(f"  {i}: {n}" for i, n in enumerate(names))
    (out / "data.yaml").write_text(
        f'path: "{out}"\ntrain: images/train\nval: images/val\nnames:\n{names_yaml}\n'
    )
    counts["names"] = names
    return counts


def offline_ultralytics(work: Path) -> None:
    """Make Ultralytics run with no network: settings in ``work``, integrations off."""
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_CONFIG_DIR"] = str(work / "ultralytics-config")
    from ultralytics import settings

    settings.update({k: False for k in settings if k in _INTEGRATIONS})
    settings.update({"sync": False})


_INTEGRATIONS = (
    "clearml",
    "comet",
    "dvc",
    "hub",
    "mlflow",
    "neptune",
    "raytune",
    "tensorboard",
    "wandb",
)


def init_from_onnx(onnx_path: Path, arch: str, names: list[str], images: list[Path], out: Path) -> Path:
    """An Ultralytics checkpoint ``out`` with the weights of an earlier *exported* model.

    Ultralytics' export folds each BatchNorm into its convolution (``w' = w g / s``,
    ``b' = beta - mu g / s``), so the ONNX holds one weight and one bias per conv and
    the original ``g``, ``s`` are gone. A BatchNorm that merely passes the folded conv
    through (``g = s``, ``mu = 0``) is right at inference but not in training, where
    it normalises by the batch's own statistics. So the statistics are measured
    again: the folded network runs (eval mode) on ``images`` (a few training tiles),
    each conv's output before its bias gives the per-channel mean ``m`` and variance
    ``v``, and the BatchNorm is set to ``running_mean = m, running_var = v,
    weight = sqrt(v + eps), bias = b' + m`` — the same function at inference, and close to it on a
    training batch. The tensors are matched by name (``model.<i>...conv.weight``).
    """
    import onnx
    import torch
    from onnx import numpy_helper
    from ultralytics.nn.tasks import SegmentationModel

    inits = {i.name: numpy_helper.to_array(i) for i in onnx.load(str(onnx_path)).graph.initializer}
    model = SegmentationModel(arch, nc=len(names), verbose=False)
    model.names = dict(enumerate(names))
    convs = {}
    with torch.no_grad():
        for name, mod in model.named_modules():
            if isinstance(mod, (torch.nn.Conv2d, torch.nn.ConvTranspose2d)) and f"{name}.weight" in inits:
                w = torch.from_numpy(inits[f"{name}.weight"].copy())
                if w.shape != mod.weight.shape:
                    raise ValueError(
                        f"{onnx_path}: {name}.weight is {tuple(w.shape)}, expected {tuple(mod.weight.shape)}"
                    )
                mod.weight.copy_(w)
                b = torch.from_numpy(inits[f"{name}.bias"].copy()) if f"{name}.bias" in inits else None
                if mod.bias is not None:
                    mod.bias.copy_(b)
                elif b is not None:
                    convs[name] = (mod, b)
        missing = [
            n
            for n, m in model.named_modules()
            if isinstance(m, (torch.nn.Conv2d, torch.nn.ConvTranspose2d))
            and f"{n}.weight" not in inits
            and m.weight.requires_grad
        ]
        if missing:
            raise ValueError(f"{onnx_path}: no weights for {missing[:5]} (a different architecture?)")
        # the folded network: each BN after a folded conv becomes identity + bias
        parents = dict(model.named_modules())
        bns = {}
        for name, (conv, b) in convs.items():
            bn = parents[name.rsplit(".", 1)[0]].bn
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
            bn.weight.fill_(1.0)
            bn.bias.copy_(b)
            bns[name] = (conv, bn, b)
        sums = {n: [0.0, 0.0, 0] for n in bns}

        def hook(name):
            def f(_m, _i, y):
                s = sums[name]
                s[0] = s[0] + y.sum(dim=(0, 2, 3)).double()
                s[1] = s[1] + (y.double() ** 2).sum(dim=(0, 2, 3))
                s[2] += y.shape[0] * y.shape[2] * y.shape[3]

            return f

        handles = [conv.register_forward_hook(hook(n)) for n, (conv, _, _) in bns.items()]
        model.eval()
        for p in images:
            img = cv2.imread(str(p))[:, :, ::-1]
            img = img[: img.shape[0] // 32 * 32, : img.shape[1] // 32 * 32].copy()  # the net's stride
            x = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
            model(x)
        for h in handles:
            h.remove()
        for name, (_conv, bn, b) in bns.items():
            s0, s1, n = sums[name]
            m = s0 / n
            v = torch.clamp(s1 / n - m**2, min=1e-12).float()
            bn.running_mean.copy_(m.float())
            bn.running_var.copy_(v)
            bn.weight.copy_(torch.sqrt(v + bn.eps))
            bn.bias.copy_(b + m.float())
    # train_args.task: Ultralytics reads a checkpoint's task from it (else "detect")
    torch.save({"model": model, "train_args": {"task": "segment"}, "epoch": -1, "date": None}, out)
    return out


def export_and_install(best: Path, work: Path, args: argparse.Namespace) -> Path:
    """Export ``best`` (an Ultralytics .pt) to ONNX and, unless ``--no-install``, copy it
    into pipeline/models with its JSON card (from ``work/train_log.json``)."""
    from ultralytics import YOLO

    offline_ultralytics(work)
    t3 = time.monotonic()
    onnx_path = Path(
        YOLO(str(best)).export(
            format="onnx", imgsz=args.imgsz, opset=17, simplify=True, dynamic=True, batch=1, device="cpu"
        )
    )
    log = json.loads((work / "train_log.json").read_text())
    log["onnx_s"] = time.monotonic() - t3
    print(f"onnx: {onnx_path} ({onnx_path.stat().st_size / 1e6:.1f} MB)", flush=True)
    if args.no_install:
        return onnx_path
    MODELS.mkdir(parents=True, exist_ok=True)
    shutil.copy(onnx_path, MODELS / f"{args.name}.onnx")
    card = {
        "name": args.name,
        "architecture": log["args"]["model"],
        "task": "segment",
        "imgsz": args.imgsz,
        "dynamic_input": True,
        "classes": log["crops"]["names"],
        "trained_on": [
            {k: e[k] for k in ("profile", "n", "seed", "split_sizes", "class_counts")} for e in log["exports"]
        ],
        "recipe": {
            k: log["args"].get(k)
            for k in ("scale", "crop", "min_keep", "repeat", "hours", "batch", "model", "init", "lr0")
        },
        "train_tiles": log["crops"]["train"],
        "wall_s": {k: round(log[k], 1) for k in ("export_s", "crops_s", "train_s", "onnx_s")},
        "trained_utc": log["finished_utc"],
        "licence": "weights trained with Ultralytics (AGPL-3.0); see docs/models.md",
    }
    (MODELS / f"{args.name}.json").write_text(json.dumps(card, indent=2) + "\n")
    print(f"installed {MODELS / args.name}.onnx", flush=True)
    return onnx_path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--work", type=Path, default=Path("/tmp/harvestd-train"), help="scratch folder")
    ap.add_argument(
        "--data", type=Path, nargs="*", help="existing `harvestd sim export` folders (skips export)"
    )
    ap.add_argument("--harvestd", default="harvestd", help="the runtime environment's harvestd command")
    ap.add_argument("--profiles", nargs="+", default=["tea"], help="profiles to export (or 'all')")
    ap.add_argument("--n", type=int, default=560, help="images per exported profile")
    ap.add_argument("--seed", type=int, default=0, help="export seed (eval uses 1_000_000 and up)")
    ap.add_argument("--scale", type=float, default=640 / 848, help="image scale before cropping")
    ap.add_argument("--crop", type=int, default=320, help="tile size, also the training imgsz")
    ap.add_argument("--min-keep", type=float, default=0.3, help="least fraction of a mask a tile must hold")
    ap.add_argument(
        "--repeat",
        nargs="*",
        metavar="CLASS=K",
        help="write train tiles holding CLASS K times in all (oversample a rare class)",
    )
    ap.add_argument("--model", default="yolov8n-seg.yaml", help="Ultralytics architecture (from scratch)")
    ap.add_argument("--hours", type=float, default=0.9, help="training wall-clock budget")
    ap.add_argument(
        "--init",
        default=None,
        help="continue from these weights instead of from scratch: an Ultralytics .pt, or an exported"
        " .onnx of the same architecture (e.g. the bundled model; its BatchNorms are rebuilt)",
    )
    ap.add_argument("--lr0", type=float, default=0.002, help="initial learning rate (AdamW)")
    ap.add_argument("--warmup-epochs", type=float, default=1.0)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument(
        "--device",
        default="cpu",
        help="torch device: cpu (default), or a CUDA index such as 0 (the GPU machine)",
    )
    ap.add_argument("--workers", type=int, default=0, help="data-loading processes (0: in the trainer)")
    ap.add_argument(
        "--imgsz", type=int, default=640, help="ONNX export size (dynamic input, letterbox long side)"
    )
    ap.add_argument("--export-only", action="store_true", help="only export + install --work's best.pt")
    ap.add_argument("--name", default="harvestd-seg-n", help="bundled model name")
    ap.add_argument("--no-install", action="store_true", help="do not copy into pipeline/models")
    args = ap.parse_args(argv)

    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    log: dict = {"started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "args": vars(args).copy()}
    log["args"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in log["args"].items()}
    log["args"]["data"] = [str(p) for p in args.data] if args.data else None

    if args.export_only:
        export_and_install(work / "runs" / "seg" / "weights" / "best.pt", work, args)
        return 0

    t0 = time.monotonic()
    exports = [p.resolve() for p in args.data] if args.data else []
    if not exports:
        for i, profile in enumerate(args.profiles):
            dest = work / f"export-{profile}"
            cmd = [
                args.harvestd,
                "sim",
                "export",
                "--profile",
                profile,
                "--n",
                str(args.n),
                "--seed",
                str(args.seed + 100_000 * i),
                "--out",
                str(dest),
                "--split",
                "0.93,0.07,0",
                "--workers",
                "2",
                "--quiet",
                "--overwrite",
            ]
            print("+", " ".join(cmd), flush=True)
            subprocess.run(cmd, check=True)
            exports.append(dest)
    log["export_s"] = time.monotonic() - t0

    t1 = time.monotonic()
    names = json.loads((exports[0] / "export.json").read_text())["classes"]
    repeat = parse_repeat(args.repeat, names)
    crops = make_crops(exports, work / "crops", args.scale, args.crop, args.min_keep, repeat)
    log["crops"] = crops
    log["crops_s"] = time.monotonic() - t1
    print("crops:", crops, flush=True)

    offline_ultralytics(work)
    from ultralytics import YOLO

    init = args.init
    if init and init.endswith(".onnx"):
        tiles = sorted((work / "crops" / "images" / "train").glob("*.png"))
        calib = [tiles[i] for i in np.linspace(0, len(tiles) - 1, min(64, len(tiles))).astype(int)]
        init = str(init_from_onnx(Path(init), args.model, names, calib, work / "init.pt"))
        print(f"init: {args.init} -> {init} (BatchNorm statistics from {len(calib)} train tiles)", flush=True)
    t2 = time.monotonic()
    model = YOLO(init or args.model)
    model.train(
        data=str(work / "crops" / "data.yaml"),
        imgsz=args.crop,
        batch=args.batch,
        time=args.hours,
        epochs=1000,
        device=args.device,
        workers=args.workers,
        amp=False,  # its check downloads weights; offline it can fail, and fp32 is fast enough on a GPU
        pretrained=bool(args.init),
        cache=True,
        plots=False,
        project=str(work / "runs"),
        name="seg",
        exist_ok=True,
        seed=0,
        deterministic=False,
        optimizer="AdamW",
        lr0=args.lr0,
        cos_lr=False,
        warmup_epochs=args.warmup_epochs,
        close_mosaic=2,
        nbs=args.batch,
        scale=0.3,
        translate=0.1,
        fliplr=0.5,
        flipud=0.0,
        mosaic=1.0,
        patience=1000,
        verbose=False,
    )
    log["train_s"] = time.monotonic() - t2
    log["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    log["exports"] = [json.loads((e / "export.json").read_text()) for e in exports]
    best = work / "runs" / "seg" / "weights" / "best.pt"

    (work / "train_log.json").write_text(json.dumps(log, indent=2, default=str) + "\n")
    export_and_install(best, work, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
