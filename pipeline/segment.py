"""Segmenters: image (+ depth) in, :class:`Instance` list out.

``color`` is the weight-free segmenter: young tea shoots are lighter and yellower
than the mature canopy around them, so a colour window in HSV, restricted to pixels
with valid depth, finds shoot pixels; depth discontinuities then cut shoots that
touch in the image apart, and connected components become instances. It needs no
model file, so the service runs on a fresh install. Model-based segmenters (ONNX)
sit beside it behind the same ``segment(color, depth_m)`` call: ``yolo`` (a YOLO-seg
export, by default the bundled model), and the box-prompted ``grabcut`` and ``sam``,
which take boxes from a YOLO detector (any Ultralytics detection or segmentation
export) and make a mask per box.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from pipeline.config import (
    BUNDLED_MODEL,
    ColorSegmenterConfig,
    DetectorConfig,
    GrabCutSegmenterConfig,
    MaskRefineConfig,
    SamSegmenterConfig,
    ShootColour,
    YoloSegmenterConfig,
)
from pipeline.grabcut import GrabCutParams, GrabCutSegmenter
from pipeline.instances import Instance, suppress_duplicates
from pipeline.isolate import grow_into, trim_behind
from pipeline.onnx_runtime import ModelError

#: the model ``model: bundled`` loads (pipeline/models, package data; docs/models.md)
BUNDLED_MODEL_PATH = Path(__file__).resolve().parent / "models" / "harvestd-seg-n.onnx"
#: every bundled model by its config name: ``bundled-int8`` is the same model quantized
#: for CPUs by ``tools/quantize_model.py``
BUNDLED_MODELS = {
    BUNDLED_MODEL: BUNDLED_MODEL_PATH,
    f"{BUNDLED_MODEL}-int8": BUNDLED_MODEL_PATH.with_name("harvestd-seg-n-int8.onnx"),
}


def young_tissue(
    c: ShootColour, color: np.ndarray, depth_m: np.ndarray, *thresholds: tuple[int, int]
) -> list[np.ndarray]:
    """Per ``(min_saturation, min_value)`` of ``thresholds`` an ``(H, W)`` bool image:
    the pixels of ``color`` (``(H, W, 3)`` uint8 RGB) in ``c``'s hue window, at least
    that saturated and bright (brighter above ``c.value_knee_hue``), with valid depth."""
    hsv = cv2.cvtColor(color, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    rise = c.value_slope * np.maximum(h.astype(np.float32) - c.value_knee_hue, 0)
    hue_ok = (h >= c.hue[0]) & (h <= c.hue[1]) & np.isfinite(depth_m)
    return [hue_ok & (s >= min_s) & (v >= min_v + rise) for min_s, min_v in thresholds]


def depth_edges(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """``(H, W)`` bool: pixels next to a depth jump larger than ``jump_m``."""
    d = np.nan_to_num(depth_m, nan=0.0)
    gx = np.abs(np.diff(d, axis=1, append=d[:, -1:]))
    gy = np.abs(np.diff(d, axis=0, append=d[-1:, :]))
    return (gx > jump_m) | (gy > jump_m)


class ColorSegmenter:
    """Colour + depth + connected components. Class name ``tea_shoot``.

    The score is the fraction of the component's box-neighbourhood pixels that are
    young-tissue coloured and depth-valid: compact, well-measured blobs score high.
    """

    class_name = "tea_shoot"

    def __init__(self, config: ColorSegmenterConfig | None = None) -> None:
        self.config = config or ColorSegmenterConfig()

    def shoot_pixels(self, color: np.ndarray, depth_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(strong, weak)``, each ``(H, W)`` bool: pixels whose colour is surely / possibly
        young tissue and whose depth is valid (``strong`` is a subset of ``weak``)."""
        c = self.config
        weak, strong = young_tissue(
            c, color, depth_m, (c.weak_min_saturation, c.weak_min_value), (c.min_saturation, c.min_value)
        )
        return weak & strong, weak

    def depth_edges(self, depth_m: np.ndarray) -> np.ndarray:
        """:func:`depth_edges` at this segmenter's ``depth_edge_m``."""
        return depth_edges(depth_m, self.config.depth_edge_m)

    def segment(self, color: np.ndarray, depth_m: np.ndarray) -> list[Instance]:
        """Instances in ``color`` (``(H, W, 3)`` uint8 RGB) with ``depth_m`` (metres, NaN = none)."""
        c = self.config
        H, W = depth_m.shape
        strong, weak = self.shoot_pixels(color, depth_m)
        edges = self.depth_edges(depth_m)
        k = np.ones((c.morph_kernel_px, c.morph_kernel_px), np.uint8)
        # seeds: strong pixels, opened so that glints on old leaves do not seed
        seeds = cv2.morphologyEx((strong & ~edges).astype(np.uint8), cv2.MORPH_OPEN, k) > 0
        n, labels = cv2.connectedComponents((weak & ~edges).astype(np.uint8), connectivity=4)
        seeded = np.zeros(n, dtype=bool)
        seeded[labels[seeds]] = True
        seeded[0] = False
        fg8 = seeded[labels].astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(fg8, connectivity=4)
        min_area = max(1, int(round(c.min_area_px * (H * W) / (848 * 480))))
        out: list[Instance] = []
        for lab in range(1, n):  # one iteration per component, not per pixel
            x, y, w, h, area = (int(v) for v in stats[lab])
            if area < min_area:
                continue
            mask = labels[y : y + h, x : x + w] == lab
            score = float(np.clip(area / max(w * h, 1) * 1.6, 0.05, 1.0))
            out.append(Instance(self.class_name, score, (x, y, x + w, y + h), mask))
        return out


def model_path(model: str) -> Path:
    """The ONNX file a config's ``model`` names (``bundled``, ``bundled-int8``: the
    shipped models; anything else is a path)."""
    return BUNDLED_MODELS.get(model) or Path(model).expanduser()


#: the classes each pipeline profile picks (pipeline names). From a model that also
#: knows other classes (the bundled one is trained on every simulated crop) a profile's
#: segmenter keeps only these unless ``classes`` says otherwise: a tea pipeline that
#: took a corn_leaf detection would publish an old leaf as a shoot to cut
PROFILE_CLASSES: dict[str, tuple[str, ...]] = {
    "tea": ("tea_Y", "tea_I", "tea_V", "tea_shoot"),
    "flower": ("marigold", "snapdragon", "pansy"),
    "corn": ("corn_leaf",),
}


class YoloDetector:
    """A configured YOLO ONNX model: boxes, scores and pipeline class names (after
    ``class_map`` and the ``classes`` filter), and masks when it is a seg model. With
    ``config.classes`` unset and ``profile`` given, a model that knows some of the
    profile's classes (:data:`PROFILE_CLASSES`) and others keeps the profile's; a model
    that knows none of them keeps all its classes."""

    def __init__(
        self, config: DetectorConfig, field: str = "pipeline.segmenter", profile: str | None = None
    ) -> None:
        from pipeline.yolo import YoloModel, apply_class_map

        self.config = config
        path = model_path(config.model)
        try:
            self.model = YoloModel(
                path, config.providers, config.imgsz, layout=config.layout, threads=config.threads
            )
        except ModelError as e:
            raise ModelError(f"{field}.model: {e}") from e
        self.names = apply_class_map(self.model.names, config.class_map)
        self.model.names = self.names
        keep = None
        if config.classes is not None:
            unknown = [c for c in config.classes if c not in self.names]
            if unknown:
                raise ModelError(
                    f"{field}.classes: {unknown[0]!r} is not a class of {path.name} "
                    f"(classes: {', '.join(self.names)})"
                )
            keep = [i for i, n in enumerate(self.names) if n in config.classes]
        elif profile in PROFILE_CLASSES:
            own = [i for i, n in enumerate(self.names) if n in PROFILE_CLASSES[profile]]
            if own and len(own) < len(self.names):
                keep = own
        self.keep = keep

    def detect(self, color: np.ndarray):
        """:class:`pipeline.yolo.Detections` for an RGB image."""
        c = self.config
        return self.model(
            color, conf=c.conf, iou=c.iou, max_det=c.max_det, classes=self.keep, multi_label=c.multi_label
        )


def refine_masks(
    found: list[Instance], color: np.ndarray, depth_m: np.ndarray | None, c: MaskRefineConfig
) -> tuple[list[Instance], int]:
    """A segmenter's masks refined (:class:`pipeline.config.MaskRefineConfig`): one of
    each set of duplicates (``mask_nms_iou``), then with a depth image the pixels seen
    behind trimmed and the masks grown into the shoot-coloured pixels round them.
    Returns the masks and how many duplicates were dropped."""
    dropped = 0
    if c.mask_nms_iou is not None:
        found, dropped = suppress_duplicates(found, c.mask_nms_iou)
    if depth_m is None:
        return found, dropped
    found = [trim_behind(depth_m, i, c.trim_behind_px, c.trim_behind_m, c.trim_shared_m) for i in found]
    g = c.grow
    if g.px > 0 and any(i.class_name in g.classes for i in found):
        (strong,) = young_tissue(g, color, depth_m, (g.min_saturation, g.min_value))
        if g.edges == "step":
            found = grow_into(found, strong, g.px, set(g.classes), depth_m, g.depth_edge_m)
        else:
            found = grow_into(found, strong & ~depth_edges(depth_m, g.depth_edge_m), g.px, set(g.classes))
    return found, dropped


class YoloSegmenter:
    """Instance masks from a YOLO-seg ONNX export (box-cropped)."""

    def __init__(self, config: YoloSegmenterConfig | None = None, profile: str | None = None) -> None:
        self.config = config or YoloSegmenterConfig()
        self.detector = YoloDetector(self.config, profile=profile)
        #: masks dropped as another's duplicate (``mask_nms_iou``), since it was made
        self.duplicates_dropped = 0
        if self.detector.model.task != "segment":
            raise ModelError(
                f"pipeline.segmenter.model: {self.detector.model.path.name} is a detection model "
                "(no prototype output); use segmenter type grabcut or sam with detector.model pointing at it"
            )

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        found, dropped = refine_masks(self.detector.detect(color).instances(), color, depth_m, self.config)
        self.duplicates_dropped += dropped
        return found


class BoxPromptSegmenter:
    """Boxes from a YOLO detector, one mask per box from GrabCut or SAM."""

    def __init__(
        self, config: GrabCutSegmenterConfig | SamSegmenterConfig, profile: str | None = None
    ) -> None:
        self.config = config
        self.detector = YoloDetector(config.detector, "pipeline.segmenter.detector", profile)
        #: masks dropped as another's duplicate (``mask_nms_iou``), since it was made
        self.duplicates_dropped = 0
        if isinstance(config, SamSegmenterConfig):
            from pipeline.sam import SamModel

            self.sam: SamModel | None = SamModel(
                model_path(config.encoder), model_path(config.decoder), config.providers, config.threads
            )
            self.grabcut = None
        else:
            self.sam = None
            p = GrabCutParams(
                iterations=config.iterations,
                margin=config.margin,
                depth_band_m=config.depth_band_m,
                behind_m=config.behind_m,
                seed=config.seed,
                seed_band_m=config.seed_band_m,
                depth_quantile=config.depth_quantile,
            )
            self.grabcut = GrabCutSegmenter(p, config.min_area_px)

    def segment(self, color: np.ndarray, depth_m: np.ndarray | None = None) -> list[Instance]:
        det = self.detector.detect(color)
        names = [det.names[int(c)] for c in det.class_ids]
        if self.sam is not None:
            found = self.sam.segment(color, det.boxes, names, det.scores)
        else:
            assert self.grabcut is not None
            found = self.grabcut.segment_boxes(color, depth_m, det.boxes, names, det.scores)
        found, dropped = refine_masks(found, color, depth_m, self.config)
        self.duplicates_dropped += dropped
        return found


def make_segmenter(config, profile: str | None = None):
    """The segmenter a ``pipeline.segmenter`` config section names; ``profile`` (the
    pipeline's) keeps a multi-crop model to that profile's classes (:data:`PROFILE_CLASSES`)."""
    if config.type == "color":
        return ColorSegmenter(config)
    if config.type == "yolo":
        return YoloSegmenter(config, profile)
    if config.type in ("grabcut", "sam"):
        return BoxPromptSegmenter(config, profile)
    raise ValueError(f"pipeline.segmenter.type: unknown segmenter {config.type!r}")
