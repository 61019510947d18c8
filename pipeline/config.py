"""Parameters of the perception pipeline, validated (pydantic, unknown keys refused).

The service embeds :class:`PipelineConfig` as the ``pipeline:`` section of its YAML;
the pipeline itself only ever sees the validated object.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ColorSegmenterConfig(_Strict):
    """Weight-free segmenter: young-tissue colour + valid depth + connected components."""

    type: Literal["color"] = "color"
    #: HSV window of young shoots (OpenCV ranges: H 0-179, S and V 0-255)
    hue: tuple[int, int] = (30, 50)
    min_saturation: int = Field(50, ge=0, le=255)
    min_value: int = Field(80, ge=0, le=255)
    #: mature leaves are bluer *and* darker: above ``value_knee_hue`` the brightness
    #: a pixel needs rises by ``value_slope`` per hue step
    value_knee_hue: int = Field(44, ge=0, le=179)
    value_slope: float = Field(15.0, ge=0)
    #: hysteresis: darker, greyer pixels (stems, shaded buds) join an instance when
    #: they connect to a strong pixel without crossing a depth edge
    weak_min_saturation: int = Field(40, ge=0, le=255)
    weak_min_value: int = Field(50, ge=0, le=255)
    #: depth jump (metres) between neighbouring pixels that separates two instances
    depth_edge_m: float = Field(0.006, gt=0)
    #: smallest instance kept, in pixels at 848x480 (scaled with image area)
    min_area_px: int = Field(80, ge=1)
    morph_kernel_px: int = Field(3, ge=1, le=15)


class SORConfig(_Strict):
    """Statistical outlier removal (tea seed, Eq. 7)."""

    neighbors: int = Field(20, ge=2)
    std_ratio: float = Field(2.0, gt=0)


class PipelineConfig(_Strict):
    profile: Literal["tea"] = "tea"
    segmenter: ColorSegmenterConfig = ColorSegmenterConfig()
    depth_range_m: tuple[float, float] = (0.07, 0.50)
    voxel_m: float = Field(0.001, ge=0, description="0 disables down-sampling")
    sor: SORConfig = SORConfig()
    min_points: int = Field(30, ge=3)
    max_targets: int = Field(20, ge=1)
    estimator: Literal["pca"] = "pca"
    #: picking point: this far up the stem from its lowest point, metres
    pick_offset_m: float = Field(0.005, ge=0)

    @model_validator(mode="after")
    def _check_range(self) -> PipelineConfig:
        lo, hi = self.depth_range_m
        if not 0 <= lo < hi:
            raise ValueError(f"depth_range_m must be 0 <= near < far, got {self.depth_range_m}")
        return self
