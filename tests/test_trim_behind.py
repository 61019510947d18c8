"""A coarse mask's spill onto what lies behind the object is trimmed by depth; the
object's own tilted surface, a no-depth pixel and an untouched mask stay."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import YoloSegmenterConfig
from pipeline.instances import Instance
from pipeline.isolate import trim_behind


def shoot_with_spill():
    """A 6 px wide shoot 0.30 m away, tilted (depth +1 mm per row), over a canopy at
    0.36 m; the mask is 2 px wider on each side, as a quarter-resolution mask is."""
    z = np.full((40, 30), 0.36, np.float32)
    rows = np.arange(40, dtype=np.float32)[:, None]
    z[:, 12:18] = 0.30 + 0.001 * rows  # 39 mm deeper at the bottom than at the top
    z[5, 14] = np.nan
    mask = np.zeros((40, 30), bool)
    mask[:, 10:20] = True
    return z, Instance("tea_Y", 0.9, (0, 0, 30, 40), mask)


def test_the_spill_goes_and_the_shoot_stays():
    z, inst = shoot_with_spill()
    out = trim_behind(z, inst, 5, 0.02)
    assert out.box == inst.box and out.class_name == "tea_Y" and out.score == 0.9
    assert out.mask[:, 12:18].all()  # the shoot, its NaN pixel included, tilted by 39 mm
    # the spill: canopy pixels 60 mm behind the top, 21 mm behind the bottom row
    assert not out.mask[:, [10, 11, 18, 19]].any()
    # a canopy 15 mm behind the shoot's bottom rows is within tol there: kept
    z2 = z.copy()
    z2[:, 10:12] = 0.30 + 0.001 * np.arange(40, dtype=np.float32)[:, None] + 0.015
    kept = trim_behind(z2, inst, 5, 0.02).mask[:, 10:12]
    assert kept.all()


def test_off_or_nothing_behind_returns_the_mask_unchanged():
    z, inst = shoot_with_spill()
    assert trim_behind(z, inst, 0, 0.02) is inst
    flat = np.full_like(z, 0.3)
    assert trim_behind(flat, inst, 5, 0.02) is inst
    empty = Instance("tea_Y", 0.5, (0, 0, 30, 40), np.zeros((40, 30), bool))
    assert trim_behind(z, empty, 5, 0.02) is empty


def test_a_box_inside_the_frame_reads_its_own_depth():
    z, inst = shoot_with_spill()
    big = np.full((100, 120), 0.36, np.float32)
    big[30:70, 50:80] = z
    moved = Instance("tea_Y", 0.9, (50, 30, 80, 70), inst.mask)
    assert np.array_equal(trim_behind(big, moved, 5, 0.02).mask, trim_behind(z, inst, 5, 0.02).mask)


def test_the_yolo_config_bounds_the_window():
    assert YoloSegmenterConfig().trim_behind_px == 5
    with pytest.raises(ValueError):
        YoloSegmenterConfig(trim_behind_px=-1)
    with pytest.raises(ValueError):
        YoloSegmenterConfig(trim_behind_m=0)
