"""Ultralytics YOLO ONNX exports through onnxruntime: letterbox, decode, NMS, masks.

Reproduces Ultralytics' own ``predict`` (``retina_masks=True``: masks at the
original image resolution) on the ONNX layouts its exporters write:

* ``v8`` — YOLOv8 / YOLO11 detection ``[1, 4+nc, N]`` and segmentation
  ``[1, 4+nc+nm, N]`` + prototypes ``[1, nm, H/4, W/4]``: boxes ``cx, cy, w, h`` in
  letterboxed pixels, class scores already sigmoid-ed, no objectness.
* ``v5`` — YOLOv5 (and v3 through the YOLOv5 exporter) ``[1, N, 5+nc(+nm)]``:
  ``cx, cy, w, h, objectness, class scores``; a box's score is objectness x class.
* ``end2end`` — NMS-free heads (YOLOv10, YOLO26) ``[1, K, 6(+nm)]``: ``x1, y1, x2, y2,
  score, class``; only the confidence threshold applies.

The layout is read from the output shapes and the ``names`` / ``end2end`` metadata;
class names come from the metadata when the model carries them. Post-processing is
the same as Ultralytics': best class per box above ``conf``, class-aware greedy NMS
at ``iou`` (suppress when IoU > iou), at most ``max_det`` boxes, boxes mapped back
with the per-axis letterbox gain and clipped; mask logits are ``coef @ protos``
resampled exactly as Ultralytics does (an optional x2/x4 bilinear upsample, padding
removed, bilinear to the original size) and kept where > 0 inside the box (pixel
column ``u`` is in the box when ``x1 <= u < x2``). Both bilinear resamplings are
separable linear maps, so each mask is computed only inside its own box, as two small
matrix products per instance: masks come back box-cropped, never as a full-frame stack.
"""

from __future__ import annotations

import functools
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.instances import Instance
from pipeline.onnx_runtime import ModelError, OnnxModel, class_names_from_metadata, open_model

#: per-class coordinate offset that keeps class-aware NMS from mixing classes (Ultralytics' max_wh)
_CLASS_OFFSET = 7680.0
#: Ultralytics' cap on boxes entering NMS
_MAX_NMS = 30000
LAYOUTS = ("v8", "v5", "end2end")


# ----------------------------------------------------------------------- letterbox


@dataclass(frozen=True)
class Letterbox:
    """How an ``(h, w)`` image was placed in an ``(in_h, in_w)`` model input: resized
    to ``(new_h, new_w)`` and padded by ``left`` / ``top`` pixels."""

    h: int
    w: int
    in_h: int
    in_w: int
    new_h: int
    new_w: int
    top: int
    left: int

    @property
    def gain_xy(self) -> tuple[float, float]:
        """Per-axis scale from original to input pixels (rounding makes them differ)."""
        return self.new_w / self.w, self.new_h / self.h

    def boxes_to_image(self, boxes: np.ndarray) -> np.ndarray:
        """``(N, 4)`` xyxy input pixels -> original pixels, clipped to the image."""
        gx, gy = self.gain_xy
        out = (boxes - np.array([self.left, self.top, self.left, self.top], np.float32)) / np.array(
            [gx, gy, gx, gy], np.float32
        )
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, self.w)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, self.h)
        return out


def letterbox_geometry(h: int, w: int, in_h: int, in_w: int, auto_stride: int = 0) -> Letterbox:
    """Ultralytics' LetterBox placement of an ``(h, w)`` image in ``(in_h, in_w)``
    (centred; ``auto_stride`` > 0: pad only to a multiple of it, as for dynamic inputs)."""
    r = min(in_h / h, in_w / w)
    new_w, new_h = max(round(w * r), 1), max(round(h * r), 1)
    dw, dh = in_w - new_w, in_h - new_h
    if auto_stride:
        dw, dh = dw % auto_stride, dh % auto_stride
        in_w, in_h = new_w + dw, new_h + dh
    top, left = round(dh / 2 - 0.1), round(dw / 2 - 0.1)
    return Letterbox(h, w, in_h, in_w, new_h, new_w, top, left)


def letterbox(image: np.ndarray, geom: Letterbox, pad_value: int = 114) -> np.ndarray:
    """``(in_h, in_w, 3)`` uint8: ``image`` (``(h, w, 3)``) resized (bilinear) and padded."""
    if (geom.new_h, geom.new_w) != image.shape[:2]:
        image = cv2.resize(image, (geom.new_w, geom.new_h), interpolation=cv2.INTER_LINEAR)
    out = np.full((geom.in_h, geom.in_w, 3), pad_value, dtype=np.uint8)
    out[geom.top : geom.top + geom.new_h, geom.left : geom.left + geom.new_w] = image
    return out


# ----------------------------------------------------------------------- NMS


def box_iou_one(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """IoU of one xyxy ``box`` (4,) with ``boxes`` (M, 4)."""
    iw = (np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0])).clip(0)
    ih = (np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1])).clip(0)
    inter = iw * ih
    area = (box[2] - box[0]) * (box[3] - box[1])
    areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    return inter / np.maximum(area + areas - inter, 1e-12)


def nms(boxes: np.ndarray, scores: np.ndarray, iou: float, max_det: int = 300) -> np.ndarray:
    """Greedy NMS (torchvision's rule: drop a box whose IoU with a kept one is > ``iou``);
    indices of kept boxes by descending score, at most ``max_det``. One iteration per
    *kept* box, each vectorised over the remaining ones."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size and len(keep) < max_det:
        i = order[0]
        keep.append(int(i))
        if order.size == 1:
            break
        rest = order[1:]
        order = rest[box_iou_one(boxes[i], boxes[rest]) <= iou]
    return np.asarray(keep, dtype=np.int64)


# ----------------------------------------------------------------------- masks


def bilinear_matrix(n_in: int, n_out: int, scale: float | None = None) -> np.ndarray:
    """``(n_out, n_in)`` float32: 1-D bilinear resampling as torch's
    ``interpolate(mode="bilinear", align_corners=False)`` does it (half-pixel centres,
    source index clamped at 0 and ``n_in - 1``); ``scale`` = input / output step
    (default ``n_in / n_out``)."""
    scale = n_in / n_out if scale is None else scale
    dst = np.arange(n_out, dtype=np.float64)
    src = np.maximum((dst + 0.5) * scale - 0.5, 0.0)
    i0 = np.minimum(np.floor(src).astype(np.int64), n_in - 1)
    i1 = np.minimum(i0 + 1, n_in - 1)
    l1 = np.clip(src - i0, 0.0, 1.0)
    m = np.zeros((n_out, n_in), dtype=np.float64)
    rows = np.arange(n_out)
    np.add.at(m, (rows, i0), 1.0 - l1)
    np.add.at(m, (rows, i1), l1)
    return m.astype(np.float32)


@functools.lru_cache(maxsize=16)
def mask_resample_matrices(
    proto_hw: tuple[int, int], image_hw: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray]:
    """``(A_y (h, mh), A_x (w, mw))``: prototype grid -> original image pixels, so that an
    instance's full-resolution mask logits are ``A_y @ (coef @ protos) @ A_x.T``.

    Follows Ultralytics' ``process_mask_native``: the prototypes (stride 4 of the
    letterboxed input) are first upsampled x``f`` (1, 2 or 4: the least that makes the
    padding whole pixels), then the padding is cut off and the rest resized to the image.
    """
    mh, mw = proto_hw
    h, w = image_hw
    gain = min(4 * mh / h, 4 * mw / w)
    pad = (4 * mh - max(round(h * gain), 1)) | (4 * mw - max(round(w * gain), 1))
    f = 4 // math.gcd(4, pad | pad // 2)
    uy = bilinear_matrix(mh, f * mh, 1.0 / f) if f > 1 else np.eye(mh, dtype=np.float32)
    ux = bilinear_matrix(mw, f * mw, 1.0 / f) if f > 1 else np.eye(mw, dtype=np.float32)
    h1, w1 = f * mh, f * mw
    if (h1, w1) == (h, w):
        uy.flags.writeable = ux.flags.writeable = False
        return uy, ux
    g = min(h1 / h, w1 / w)
    pad_w, pad_h = (w1 - max(round(w * g), 1)) / 2, (h1 - max(round(h * g), 1)) / 2
    top, left = round(pad_h - 0.1), round(pad_w - 0.1)
    bottom, right = top + max(round(h * g), 1), left + max(round(w * g), 1)
    ay = bilinear_matrix(bottom - top, h) @ uy[top:bottom]
    ax = bilinear_matrix(right - left, w) @ ux[left:right]
    ay.flags.writeable = ax.flags.writeable = False  # cached: shared by every call
    return ay, ax


def crop_box(box: np.ndarray) -> tuple[int, int, int, int]:
    """Integer end-exclusive ``(x0, y0, x1, y1)`` of the pixels a float xyxy box keeps
    (``x1 <= u < x2``: ``ceil`` of both edges)."""
    x0, y0, x1, y1 = (int(math.ceil(float(v))) for v in box)
    return x0, y0, x1, y1


def decode_masks(
    protos: np.ndarray, coefs: np.ndarray, boxes: np.ndarray, image_hw: tuple[int, int]
) -> tuple[list[np.ndarray | None], np.ndarray]:
    """Box-cropped bool masks of each instance, and their integer boxes.

    ``protos`` (nm, mh, mw), ``coefs`` (N, nm), ``boxes`` (N, 4) float xyxy in original
    pixels (clipped). Returns a list of ``(y1 - y0, x1 - x0)`` bool arrays (None for an
    empty box) and ``(N, 4)`` int boxes ``(x0, y0, x1, y1)``.
    """
    nm, mh, mw = protos.shape
    ay, ax = mask_resample_matrices((mh, mw), image_hw)
    out: list[np.ndarray | None] = []
    ibox = np.zeros((len(boxes), 4), dtype=np.int64)
    for k in range(len(boxes)):  # one iteration per instance, each two small matmuls
        x0, y0, x1, y1 = crop_box(boxes[k])
        ibox[k] = (x0, y0, x1, y1)
        if x1 <= x0 or y1 <= y0:
            out.append(None)
            continue
        ry, rx = ay[y0:y1], ax[x0:x1]
        cy, cx = np.flatnonzero(ry.any(0)), np.flatnonzero(rx.any(0))
        r0, r1, c0, c1 = cy[0], cy[-1] + 1, cx[0], cx[-1] + 1
        # einsum, not @: these products are small, and a multi-threaded BLAS call costs
        # more in thread wake-ups than the arithmetic (10x on a busy 2-core machine)
        logits = np.einsum("k,kyx->yx", coefs[k], protos[:, r0:r1, c0:c1])
        full = np.einsum("ix,jx->ij", np.einsum("iy,yx->ix", ry[:, r0:r1], logits), rx[:, c0:c1])
        out.append(full > 0)
    return out, ibox


# ----------------------------------------------------------------------- runner


@dataclass
class Detections:
    """What a YOLO model found in one image.

    ``boxes`` (N, 4) float32 xyxy original pixels; ``scores`` (N,); ``class_ids`` (N,)
    model class indices; ``names`` the model's class names (index -> name, after the
    config's class map); ``masks`` None for a detection model, else one box-cropped
    bool mask per instance on ``mask_boxes`` (N, 4) int ``(x0, y0, x1, y1)``
    end-exclusive (``ceil`` of the float box).
    """

    boxes: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray
    names: list[str]
    masks: list[np.ndarray] | None = None
    mask_boxes: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.scores)

    def instances(self) -> list[Instance]:
        """Instances with box-cropped masks (a segmentation model's detections)."""
        if self.masks is None or self.mask_boxes is None:
            raise ValueError(
                "Detections.instances: a detection model has no masks; use a box-prompted segmenter"
            )
        return [
            Instance(self.names[int(c)], float(s), tuple(int(v) for v in b), m)  # type: ignore[arg-type]
            for c, s, b, m in zip(self.class_ids, self.scores, self.mask_boxes, self.masks, strict=True)
        ]


def _dim(d: int | str | None) -> int | None:
    return d if isinstance(d, int) and d > 0 else None


class YoloModel:
    """An Ultralytics YOLO ONNX export (detection or segmentation) on onnxruntime.

    ``imgsz`` is used only when the model's input is dynamic (default: the model's
    ``imgsz`` metadata, else 640); ``class_names`` override the metadata names;
    ``layout`` forces ``v8`` / ``v5`` / ``end2end`` instead of detecting it.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        providers: Sequence[str] = ("cpu",),
        imgsz: int | Sequence[int] | None = None,
        class_names: Sequence[str] | None = None,
        layout: str | None = None,
        threads: int = 0,
    ) -> None:
        self.model: OnnxModel = open_model(path, providers, threads)
        self.path = Path(path)
        m = self.model
        where = f"model {self.path.name}"
        if len(m.inputs) != 1 or len(m.inputs[0].shape) != 4 or _dim(m.inputs[0].shape[1]) not in (3, None):
            raise ModelError(f"{where}: expected one image input [1, 3, H, W]; found {m.describe_io()}")
        self.input = m.inputs[0]
        self.input_dtype = np.float16 if "float16" in self.input.type else np.float32
        self.stride = int(m.metadata.get("stride", 32) or 32)
        h, w = _dim(self.input.shape[2]), _dim(self.input.shape[3])
        self.dynamic = h is None or w is None
        if self.dynamic:
            size = imgsz if imgsz is not None else m.metadata.get("imgsz", 640)
            size = [int(size)] * 2 if isinstance(size, (int, float)) else [int(v) for v in size]
            self.input_hw = (size[0], size[-1])
        else:
            self.input_hw = (int(h), int(w))  # type: ignore[arg-type]

        pred = [o for o in m.outputs if len(o.shape) == 3]
        protos = [o for o in m.outputs if len(o.shape) == 4]
        if len(pred) != 1 or len(protos) > 1:
            raise ModelError(
                f"{where}: expected a prediction output [1, C, N] or [1, N, C] and at most one prototype "
                f"output [1, nm, H/4, W/4]; found {m.describe_io()}"
            )
        self.pred_name = pred[0].name
        self.proto_name = protos[0].name if protos else None
        self.nm = (_dim(protos[0].shape[1]) or 32) if protos else 0
        meta_names = class_names_from_metadata(m.metadata)
        self.layout, self.nc = self._layout(pred[0].shape, meta_names, layout, where)
        names = list(class_names) if class_names is not None else meta_names
        if names is None:
            names = [str(i) for i in range(self.nc)]
        if len(names) != self.nc:
            raise ModelError(f"{where}: {len(names)} class names given for a model with {self.nc} classes")
        self.names = names
        self.task = "segment" if self.proto_name else "detect"

    def _layout(
        self, shape: tuple, names: list[str] | None, forced: str | None, where: str
    ) -> tuple[str, int]:
        a, b = _dim(shape[1]), _dim(shape[2])
        nm = self.nm
        expected = (
            f"expected {self.pred_name} as [1, 4+nc{'+' + str(nm) if nm else ''}, N] (YOLOv8/11), "
            f"[1, N, 5+nc{'+' + str(nm) if nm else ''}] (YOLOv5) or [1, K, 6{'+' + str(nm) if nm else ''}] "
            "(end-to-end)"
        )
        if forced is not None and forced not in LAYOUTS:
            raise ModelError(f"{where}: unknown layout {forced!r} (available: {', '.join(LAYOUTS)})")
        e2e = bool(self.model.metadata.get("end2end", False))
        if forced == "end2end" or (forced is None and e2e):
            if b is None or b != 6 + nm:
                raise ModelError(f"{where}: {expected}; found {self.pred_name} {list(shape)}")
            return "end2end", len(names) if names else 0
        if forced is None and names is not None:  # the class count decides when the model names its classes
            if a == 4 + len(names) + nm:
                return "v8", len(names)
            if b == 5 + len(names) + nm:
                return "v5", len(names)
        if a is None and b is None:
            raise ModelError(f"{where}: {expected}; found {self.pred_name} {list(shape)} (both axes dynamic)")
        # otherwise the anchor axis is the long one (thousands of anchors, tens of channels)
        channels_first = forced == "v8" or (forced is None and (b is None or (a is not None and a < b)))
        c = a if channels_first else b
        if c is None:
            raise ModelError(f"{where}: {expected}; found {self.pred_name} {list(shape)}")
        nc = c - 4 - nm if channels_first else c - 5 - nm
        if nc < 1:
            raise ModelError(
                f"{where}: {expected}; found {self.pred_name} {list(shape)} (no room for classes)"
            )
        return ("v8" if channels_first else "v5"), nc

    # ------------------------------------------------------------------ inference

    def geometry(self, h: int, w: int) -> Letterbox:
        """Where an ``(h, w)`` image goes in this model's input."""
        return letterbox_geometry(h, w, *self.input_hw, auto_stride=self.stride if self.dynamic else 0)

    def preprocess(self, image: np.ndarray) -> tuple[np.ndarray, Letterbox]:
        """``(1, 3, in_h, in_w)`` input tensor (RGB, 0..1) of an ``(h, w, 3)`` uint8 RGB image."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(
                f"YoloModel: expected an (H, W, 3) uint8 RGB image, got {image.dtype} {image.shape}"
            )
        geom = self.geometry(*image.shape[:2])
        lb = letterbox(image, geom)
        x = lb.transpose(2, 0, 1)[None].astype(self.input_dtype) * self.input_dtype(1.0 / 255.0)
        return np.ascontiguousarray(x), geom

    def infer(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray | None, Letterbox]:
        """Raw outputs for an RGB image: prediction ``(1, ., .)``, prototypes or None, geometry."""
        x, geom = self.preprocess(image)
        names = [self.pred_name] + ([self.proto_name] if self.proto_name else [])
        outs = self.model.run({self.input.name: x}, names)
        return outs[0], (outs[1] if self.proto_name else None), geom

    def __call__(
        self,
        image: np.ndarray,
        conf: float = 0.25,
        iou: float = 0.7,
        max_det: int = 300,
        classes: Sequence[int] | None = None,
        agnostic: bool = False,
        multi_label: bool = False,
    ) -> Detections:
        """Detect (and segment) in an ``(H, W, 3)`` uint8 RGB image."""
        pred, protos, geom = self.infer(image)
        return self.postprocess(pred, protos, geom, conf, iou, max_det, classes, agnostic, multi_label)

    def postprocess(
        self,
        pred: np.ndarray,
        protos: np.ndarray | None,
        geom: Letterbox,
        conf: float = 0.25,
        iou: float = 0.7,
        max_det: int = 300,
        classes: Sequence[int] | None = None,
        agnostic: bool = False,
        multi_label: bool = False,
    ) -> Detections:
        """Decode raw outputs: threshold, NMS, boxes to the image, masks (see module doc).

        ``multi_label`` keeps every class above ``conf`` for a box, not only its best (one
        detection per box and class, each NMS-ed within its class): Ultralytics' validator
        scores mAP that way; its predict, and the pipeline, keep the best class only."""
        p = pred[0].astype(np.float32)
        nm = self.nm
        if self.layout == "end2end":
            rows = p[p[:, 4] > conf]
            boxes, scores, cls = rows[:, :4], rows[:, 4], rows[:, 5].astype(np.int64)
            coefs = rows[:, 6 : 6 + nm]
            if classes is not None:
                keep = np.isin(cls, classes)
                boxes, scores, cls, coefs = boxes[keep], scores[keep], cls[keep], coefs[keep]
            boxes, scores, cls, coefs = boxes[:max_det], scores[:max_det], cls[:max_det], coefs[:max_det]
        else:
            if self.layout == "v8":
                p = p.T
                cls_scores = p[:, 4 : 4 + self.nc]
                cand = cls_scores.max(1) > conf
            else:
                obj = p[:, 4]
                cand = obj > conf
                cls_scores = p[:, 5 : 5 + self.nc] * obj[:, None]
            p, cls_scores = p[cand], cls_scores[cand]
            if multi_label:
                # every (box, class) pair above conf, as Ultralytics' validator does
                rows_i, cls = np.nonzero(cls_scores > conf)
                p, scores = p[rows_i], cls_scores[rows_i, cls]
            else:
                cls = cls_scores.argmax(1)
                scores = cls_scores[np.arange(len(cls)), cls]
            ok = scores > conf
            if classes is not None:
                ok &= np.isin(cls, classes)
            p, cls, scores = p[ok], cls[ok], scores[ok]
            if len(scores) > _MAX_NMS:
                top = np.argsort(-scores, kind="stable")[:_MAX_NMS]
                p, cls, scores = p[top], cls[top], scores[top]
            xy, wh = p[:, :2], p[:, 2:4] / 2
            boxes = np.concatenate([xy - wh, xy + wh], axis=1)
            coefs = p[:, p.shape[1] - nm :] if nm else p[:, :0]
            offset = 0.0 if agnostic else _CLASS_OFFSET
            keep = nms(boxes + cls[:, None].astype(np.float32) * offset, scores, iou, max_det)
            boxes, scores, cls, coefs = boxes[keep], scores[keep], cls[keep], coefs[keep]
        boxes = geom.boxes_to_image(boxes.astype(np.float32))
        if protos is None:
            return Detections(boxes, scores.astype(np.float32), cls, self.names)
        masks, ibox = decode_masks(
            protos[0].astype(np.float32), coefs.astype(np.float32), boxes, (geom.h, geom.w)
        )
        # as Ultralytics: drop detections whose cropped mask is empty
        keep_m = [k for k, m in enumerate(masks) if m is not None and m.any()]
        idx = np.asarray(keep_m, dtype=np.int64)
        return Detections(
            boxes[idx],
            scores[idx].astype(np.float32),
            cls[idx],
            self.names,
            [masks[k] for k in keep_m],
            ibox[idx],  # type: ignore[misc]
        )


def apply_class_map(names: Sequence[str], class_map: Mapping[str, str]) -> list[str]:
    """Rename model classes: ``class_map`` keys are model class names or indices (as
    strings), values the pipeline's names; classes not in it keep their name."""
    return [class_map.get(n, class_map.get(str(i), n)) for i, n in enumerate(names)]
