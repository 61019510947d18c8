"""Box-prompted segmentation with a SAM-style ONNX pair: image encoder + prompt decoder.

For users who bring Segment Anything weights (no package ships them). The decoder is
the official export (``segment_anything/scripts/export_onnx_model.py``), inputs
``image_embeddings [1, 256, 64, 64]``, ``point_coords [1, N, 2]``, ``point_labels
[1, N]``, ``mask_input [1, 1, 256, 256]``, ``has_mask_input [1]``, ``orig_im_size
[2]``, outputs ``masks [1, M, H, W]`` (logits at the original size), ``iou_predictions
[1, M]``, ``low_res_masks [1, M, 256, 256]``. The encoder is any export of SAM's image
encoder with one input ``[1, 3, S, S]`` (S = 1024 for SAM) and the embeddings as
its first output: the image is resized so its longer side is S (SAM's
``ResizeLongestSide``), normalised with SAM's pixel mean / std and padded at the
bottom and right.

A box prompt is two points, the top-left and bottom-right corners, labelled 2 and 3,
in the resized image's coordinates. With several masks (``multimask_output``) the one
with the highest predicted IoU is kept; a mask is its logits > 0.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import cv2
import numpy as np

from pipeline.instances import Instance
from pipeline.onnx_runtime import ModelError, open_model

#: SAM's normalisation (RGB, 0..255)
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], dtype=np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], dtype=np.float32)

DECODER_INPUTS = (
    "image_embeddings",
    "point_coords",
    "point_labels",
    "mask_input",
    "has_mask_input",
    "orig_im_size",
)
DECODER_OUTPUTS = ("masks", "iou_predictions", "low_res_masks")


def resized_shape(h: int, w: int, long_side: int) -> tuple[int, int]:
    """SAM's ``ResizeLongestSide.get_preprocess_shape``: ``(new_h, new_w)``."""
    scale = long_side / max(h, w)
    return int(h * scale + 0.5), int(w * scale + 0.5)


def box_to_prompt(box: Sequence[float], h: int, w: int, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    """``point_coords (1, 2, 2)`` and ``point_labels (1, 2)`` for an xyxy ``box`` in
    original pixels: its corners scaled into the resized image, labels 2 and 3."""
    nh, nw = resized_shape(h, w, long_side)
    x0, y0, x1, y1 = (float(v) for v in box)
    coords = np.array([[[x0 * nw / w, y0 * nh / h], [x1 * nw / w, y1 * nh / h]]], dtype=np.float32)
    return coords, np.array([[2.0, 3.0]], dtype=np.float32)


class SamModel:
    """A SAM-style encoder / decoder pair on onnxruntime.

    ``encode(image)`` once per frame, then ``segment_box(box)`` per prompt; or
    ``segment(image, boxes)`` for both.
    """

    def __init__(
        self,
        encoder: str | os.PathLike,
        decoder: str | os.PathLike,
        providers: Sequence[str] = ("cpu",),
        threads: int = 0,
    ) -> None:
        self.encoder = open_model(encoder, providers, threads)
        self.decoder = open_model(decoder, providers, threads)
        enc_in = self.encoder.inputs
        if len(enc_in) != 1 or len(enc_in[0].shape) != 4 or not isinstance(enc_in[0].shape[2], int):
            raise ModelError(
                f"sam.encoder {self.encoder.path.name}: expected one image input [1, 3, S, S] "
                f"with a fixed S; found {self.encoder.describe_io()}"
            )
        self.image_size = int(enc_in[0].shape[2])
        names_in = [t.name for t in self.decoder.inputs]
        names_out = [t.name for t in self.decoder.outputs]
        missing_in = [n for n in DECODER_INPUTS if n not in names_in]
        missing_out = [n for n in DECODER_OUTPUTS[:2] if n not in names_out]
        if missing_in or missing_out:
            raise ModelError(
                f"sam.decoder {self.decoder.path.name}: expected the official SAM decoder export with inputs "
                f"{', '.join(DECODER_INPUTS)} and outputs {', '.join(DECODER_OUTPUTS)}; found "
                f"{self.decoder.describe_io()}"
            )
        self._embeddings: np.ndarray | None = None
        self._hw: tuple[int, int] = (0, 0)

    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """``(1, 3, S, S)`` float32 encoder input of an ``(H, W, 3)`` uint8 RGB image."""
        h, w = image.shape[:2]
        nh, nw = resized_shape(h, w, self.image_size)
        resized = cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR).astype(np.float32)
        x = np.zeros((self.image_size, self.image_size, 3), dtype=np.float32)
        x[:nh, :nw] = (resized - PIXEL_MEAN) / PIXEL_STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None])

    def encode(self, image: np.ndarray) -> np.ndarray:
        """Run the encoder on an RGB image and keep its embeddings for the prompts."""
        x = self.preprocess(image)
        self._embeddings = self.encoder.run({self.encoder.inputs[0].name: x})[0]
        self._hw = (int(image.shape[0]), int(image.shape[1]))
        return self._embeddings

    def segment_box(self, box: Sequence[float]) -> tuple[np.ndarray, float]:
        """Full-frame ``(H, W)`` bool mask and predicted IoU for an xyxy ``box`` prompt
        (after :meth:`encode`); the best of the decoder's masks by predicted IoU."""
        if self._embeddings is None:
            raise RuntimeError("SamModel.segment_box: call encode(image) first")
        h, w = self._hw
        coords, labels = box_to_prompt(box, h, w, self.image_size)
        feeds = {
            "image_embeddings": self._embeddings.astype(np.float32),
            "point_coords": coords,
            "point_labels": labels,
            "mask_input": np.zeros((1, 1, 256, 256), dtype=np.float32),
            "has_mask_input": np.zeros(1, dtype=np.float32),
            "orig_im_size": np.array([h, w], dtype=np.float32),
        }
        masks, iou = self.decoder.run(feeds, ["masks", "iou_predictions"])
        k = int(np.argmax(iou[0]))
        return masks[0, k] > 0.0, float(iou[0, k])

    def segment(
        self, image: np.ndarray, boxes: np.ndarray, names: Sequence[str], scores: np.ndarray
    ) -> list[Instance]:
        """Instances for prompt ``boxes`` (N, 4) xyxy: each mask cropped to its own
        bounding box; an empty mask drops the prompt."""
        self.encode(image)
        out: list[Instance] = []
        for box, name, score in zip(boxes, names, scores, strict=True):
            mask, _ = self.segment_box(box)
            rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
            if not len(rows):
                continue
            y0, y1, x0, x1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
            out.append(
                Instance(str(name), float(score), (int(x0), int(y0), int(x1), int(y1)), mask[y0:y1, x0:x1])
            )
        return out
