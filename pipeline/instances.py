"""Instances as segmenters return them: a class, a score, a box and a box-cropped mask.

Masks are kept cropped to their box (never a full-frame ``(N, H, W)`` stack): for 50
instances on 848x480 that is ~7x cheaper to isolate (../shared/NOTES.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Instance:
    """One segmented object.

    ``box`` is ``(x0, y0, x1, y1)`` integer pixels, end-exclusive; ``mask`` is a
    ``(y1 - y0, x1 - x0)`` bool array of the object's pixels inside the box.
    """

    class_name: str
    score: float
    box: tuple[int, int, int, int]
    mask: np.ndarray

    def __post_init__(self) -> None:
        x0, y0, x1, y1 = self.box
        if not (0 <= x0 < x1 and 0 <= y0 < y1):
            raise ValueError(f"Instance.box: empty or negative box {self.box}")
        if self.mask.shape != (y1 - y0, x1 - x0) or self.mask.dtype != bool:
            raise ValueError(
                f"Instance.mask: expected bool {(y1 - y0, x1 - x0)}, got {self.mask.dtype} {self.mask.shape}"
            )

    @property
    def area(self) -> int:
        return int(self.mask.sum())

    def full_mask(self, height: int, width: int) -> np.ndarray:
        """The mask pasted into an ``(height, width)`` bool image (for evaluation)."""
        out = np.zeros((height, width), dtype=bool)
        x0, y0, x1, y1 = self.box
        out[y0:y1, x0:x1] = self.mask
        return out


def mask_iou(a: Instance, b: Instance) -> float:
    """IoU of two instances' masks (each box-cropped; compared where their boxes meet)."""
    x0, y0 = max(a.box[0], b.box[0]), max(a.box[1], b.box[1])
    x1, y1 = min(a.box[2], b.box[2]), min(a.box[3], b.box[3])
    if x0 >= x1 or y0 >= y1:
        return 0.0
    ma = a.mask[y0 - a.box[1] : y1 - a.box[1], x0 - a.box[0] : x1 - a.box[0]]
    mb = b.mask[y0 - b.box[1] : y1 - b.box[1], x0 - b.box[0] : x1 - b.box[0]]
    inter = int(np.count_nonzero(ma & mb))
    union = a.area + b.area - inter
    return inter / union if union else 0.0


def suppress_duplicates(instances: list[Instance], max_iou: float) -> tuple[list[Instance], int]:
    """Greedy mask NMS across classes: best score first, an instance whose mask's IoU
    with one already kept is above ``max_iou`` is dropped. A detector's box NMS runs per
    class and compares boxes; one object seen as two classes, or as two boxes whose
    masks are the same pixels, comes out twice, and a picking pipeline would publish it
    as two targets. Returns the kept instances (in score order) and how many were dropped."""
    kept: list[Instance] = []
    for inst in sorted(instances, key=lambda i: -i.score):
        if all(mask_iou(inst, k) <= max_iou for k in kept):
            kept.append(inst)
    return kept, len(instances) - len(kept)
