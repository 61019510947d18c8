"""The pipeline: segment -> isolate -> clean -> estimate -> target, each stage timed.

``Pipeline(config).process(frame)`` is a pure function of the frame (no I/O, no
threads): the service calls it from its process loop, the evaluation harness from
its own, with the same result.
"""

from __future__ import annotations

import numpy as np

from drivers.types import RGBDFrame
from pipeline.clean import clean
from pipeline.config import PipelineConfig
from pipeline.isolate import backproject_instance
from pipeline.segment import make_segmenter
from pipeline.target import FrameResult, Target, tool_rotation
from pipeline.tea import estimate_pca
from pipeline.timing import StageTimer


def down_in_camera(frame: RGBDFrame) -> np.ndarray:
    """World "down" in the camera optical frame: from ``T_world_camera`` when the
    frame has it, else the image's +y (a level camera's down)."""
    if frame.T_world_camera is None:
        return np.array([0.0, 1.0, 0.0])
    R_wc = frame.T_world_camera[:3, :3]
    return R_wc.T @ np.array([0.0, 0.0, -1.0])


class Pipeline:
    """The configured perception pipeline for one profile."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self.segmenter = make_segmenter(self.config.segmenter)

    def process(self, frame: RGBDFrame) -> FrameResult:
        cfg = self.config
        timer = StageTimer()
        result = FrameResult.empty_for(frame, cfg.profile)
        with timer.stage("segment"):
            depth_m = frame.depth_m()
            instances = self.segmenter.segment(frame.color, depth_m)
        instances.sort(key=lambda i: -i.score)
        down = down_in_camera(frame)
        clouds = []
        with timer.stage("isolate"):
            for inst in instances:
                pts, _ = backproject_instance(depth_m, frame.intrinsics, inst, cfg.depth_range_m)
                if len(pts) >= cfg.min_points:
                    clouds.append((inst, pts))
        with timer.stage("clean"):
            clouds = [
                (inst, clean(pts, cfg.voxel_m, cfg.sor.neighbors, cfg.sor.std_ratio))
                for inst, pts in clouds
            ]
        with timer.stage("estimate"):
            for inst, pts in clouds:
                if len(pts) < cfg.min_points or len(result.targets) >= cfg.max_targets:
                    continue
                pose = estimate_pca(pts, down, cfg.pick_offset_m)
                result.targets.append(
                    Target(
                        class_name=inst.class_name,
                        score=inst.score,
                        box_xyxy=tuple(float(v) for v in inst.box),
                        action="pick",
                        action_point=pose.pick_point,
                        approach=pose.approach,
                        axis=pose.axis,
                        axis_point=pose.axis_point,
                        tool_rotation=tool_rotation(pose.approach, pose.axis),
                        n_points=len(pts),
                        residual_mm=pose.residual_m * 1e3,
                    )
                )
        result.timings_ms = timer.total()
        return result
