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


def shoot_with_its_stem_behind():
    """The shoot of :func:`shoot_with_spill` over a canopy at 0.40 m, with a stem at
    0.36 m in the middle of its lowest 10 rows: 21-35 mm behind the shoot's pixels
    round it (seen below the bud, further back), 40 mm in front of the canopy. The
    mask's spill columns see the canopy; the stem's pixels see the stem."""
    z, inst = shoot_with_spill()
    z[z == np.float32(0.36)] = 0.40
    z[30:, 13:17] = 0.36
    return z, inst


def test_a_pixel_behind_that_nothing_outside_the_mask_shares_is_the_shoots_own_and_stays():
    z, inst = shoot_with_its_stem_behind()
    old = trim_behind(z, inst, 5, 0.02)  # every pixel behind goes: the stem too
    assert not old.mask[30:, 13:17].any()
    new = trim_behind(z, inst, 5, 0.02, shared_m=0.002)
    assert new.mask[30:, 13:17].all()  # the canopy outside is 30 mm further: not the stem's depth
    assert not new.mask[:, [10, 11, 18, 19]].any()  # the spill sees the canopy, as outside does
    assert new.mask[:, 12:18].sum() == inst.mask[:, 12:18].sum()
    # the same stem with the canopy raised to its depth beside it: now the surface goes on
    # outside the mask, and the stem's pixels are taken for background
    z2 = z.copy()
    z2[30:, :10] = z2[30:, 20:] = 0.36
    assert not trim_behind(z2, inst, 5, 0.02, shared_m=0.002).mask[30:, 13:17].any()


def test_the_shared_test_reads_outside_the_box_and_stops_at_the_frame_edge():
    z, inst = shoot_with_spill()
    # the mask fills its box: the only pixels outside it are beyond the box
    full = Instance("tea_Y", 0.9, (10, 0, 20, 40), inst.mask[:, 10:20])
    big = np.full((40, 40), 0.36, np.float32)
    big[:, :30] = z
    out = trim_behind(big, full, 5, 0.02, shared_m=0.002)
    assert not out.mask[:, [0, 1, 8, 9]].any() and out.mask[:, 2:8].all()
    # at the frame's edge (no pixels beyond it): no agreement there, nothing breaks
    edge = Instance("tea_Y", 0.9, (0, 0, 10, 40), inst.mask[:, 10:20])
    zz = z[:, 10:20].copy()
    out = trim_behind(zz, edge, 5, 0.02, shared_m=0.002)
    assert out.mask[:, 2:8].all()  # the shoot
    assert out.mask[:, [0, 1, 8, 9]].all()  # the spill has no outside to agree with: kept


def test_the_yolo_config_turns_the_shared_test_on_by_default():
    assert YoloSegmenterConfig().trim_shared_m == 0.002
    with pytest.raises(ValueError):
        YoloSegmenterConfig(trim_shared_m=-0.001)
