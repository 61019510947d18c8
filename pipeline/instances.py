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
