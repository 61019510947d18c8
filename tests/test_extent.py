"""``pipeline.max_extent_m``: a mask wider than one organ (a segmenter gone wrong, a mask
of the canopy) is counted and not posed, before its points are cleaned."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from pipeline.config import MAX_EXTENT_M, PipelineConfig
from pipeline.core import Pipeline
from pipeline.instances import Instance
from service.eval_cli import FixedSegmenter
from service.eval_tea import truth_instances
from sim_drivers.camera import SimCamera


@pytest.mark.parametrize(("profile", "cls"), [("tea", "tea_Y"), ("flower", "pansy")])
def test_a_whole_frame_mask_is_counted_not_posed_and_said_once(profile, cls, caplog):
    cam = SimCamera(profile=profile, seed=31, realtime=False, width=424, height=240)
    frame, truth = cam.frame_at(0), cam.ground_truth(0)
    h, w = frame.depth_m().shape
    whole = Instance(cls, 0.9, (0, 0, w, h), np.ones((h, w), bool))
    own = [i for i, _ in truth_instances(truth)]
    p = Pipeline(PipelineConfig(profile=profile))
    p.segmenter = FixedSegmenter()
    p.segmenter.instances = own
    alone = p.process(frame)
    before = p.poses_rejected
    p.segmenter.instances = [whole, *own]
    with caplog.at_level(logging.WARNING, logger="pipeline.core"):
        with_it = p.process(frame)
        p.process(frame)
    # the whole frame is refused, counted each time, and the organs' targets are as before
    assert p.poses_rejected - before == 2 * (1 + before)
    assert [t.box_xyxy for t in with_it.targets] == [t.box_xyxy for t in alone.targets]
    assert not any(t.box_xyxy == (0.0, 0.0, float(w), float(h)) for t in with_it.targets)
    said = [r.getMessage() for r in caplog.records if "max_extent_m" in r.getMessage()]
    assert len(said) == 1 and f"{MAX_EXTENT_M[profile]:.2f} m" in said[0]
    # with the limit raised above the frame's width, the same mask is posed
    wide = Pipeline(PipelineConfig(profile=profile, max_extent_m=5.0))
    wide.segmenter = FixedSegmenter()
    wide.segmenter.instances = [whole]
    assert len(wide.process(frame).targets) == 1


def test_the_profiles_limits_leave_their_organs_room():
    assert PipelineConfig().extent_limit_m == 0.25
    assert PipelineConfig(profile="flower").extent_limit_m == 0.25
    assert PipelineConfig(profile="corn").extent_limit_m is None
    with pytest.raises(ValueError, match="max_extent_m"):
        PipelineConfig(max_extent_m=0)


def test_corn_has_no_limit_by_default_and_takes_one():
    cam = SimCamera(profile="corn", seed=41, realtime=False, width=424, height=240)
    frame = cam.frame_at(0)
    h, w = frame.depth_m().shape
    whole = Instance("corn_leaf", 0.9, (0, 0, w, h), np.ones((h, w), bool))
    # a leaf can cross the whole view: by default nothing is refused for its width
    assert PipelineConfig(profile="corn").extent_limit_m is None
    p = Pipeline(PipelineConfig(profile="corn", max_extent_m=0.5))
    p.segmenter = FixedSegmenter()
    p.segmenter.instances = [whole]
    assert p.process(frame).targets == [] and p.poses_rejected == 1
