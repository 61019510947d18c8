"""Parameters of the perception pipeline, validated (pydantic, unknown keys refused).

The service embeds :class:`PipelineConfig` as the ``pipeline:`` section of its YAML;
the pipeline itself only ever sees the validated object.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

if TYPE_CHECKING:
    from pipeline.corn import CornParams


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ShootColour(_Strict):
    """The colour of young shoot tissue in HSV (OpenCV ranges: H 0-179, S and V 0-255),
    and the depth jump that separates two surfaces: what the colour segmenter finds
    shoots by, and what a model's mask may grow into (``YoloSegmenterConfig.grow``)."""

    hue: tuple[int, int] = (30, 50)
    min_saturation: int = Field(50, ge=0, le=255)
    min_value: int = Field(80, ge=0, le=255)
    #: mature leaves are bluer *and* darker: above ``value_knee_hue`` the brightness
    #: a pixel needs rises by ``value_slope`` per hue step
    value_knee_hue: int = Field(44, ge=0, le=179)
    value_slope: float = Field(15.0, ge=0)
    #: depth jump (metres) between neighbouring pixels that separates two instances
    depth_edge_m: float = Field(0.006, gt=0)


class ColorSegmenterConfig(ShootColour):
    """Weight-free segmenter: young-tissue colour + valid depth + connected components."""

    type: Literal["color"] = "color"
    #: hysteresis: darker, greyer pixels (stems, shaded buds) join an instance when
    #: they connect to a strong pixel without crossing a depth edge
    weak_min_saturation: int = Field(40, ge=0, le=255)
    weak_min_value: int = Field(50, ge=0, le=255)
    #: smallest instance kept, in pixels at 848x480 (scaled with image area)
    min_area_px: int = Field(80, ge=1)
    morph_kernel_px: int = Field(3, ge=1, le=15)


class MaskGrowConfig(ShootColour):
    """A model's mask grown into the shoot-coloured pixels round it
    (``pipeline.isolate.grow_into``): the masks are decoded at a quarter of the model's
    input, and the thin stems they miss are young tissue beside them. A pixel joins
    when it is shoot-coloured (``min_saturation``, ``min_value``: by default the colour
    segmenter's weak window, which takes in the darker, greyer stems), no other
    mask's, and within ``px`` steps of the mask through such pixels, each step between
    two pixels within ``depth_edge_m`` of each other in depth (``edges: step``)."""

    min_saturation: int = Field(40, ge=0, le=255)
    min_value: int = Field(50, ge=0, le=255)
    depth_edge_m: float = Field(0.004, gt=0)
    #: steps (8-connected pixels) the mask may grow; 0: masks as the model made them
    px: int = Field(3, ge=0, le=20)
    #: the classes grown (pipeline names): the colour above is tea's young tissue
    classes: tuple[str, ...] = ("tea_Y", "tea_I", "tea_V", "tea_shoot")
    #: what a depth jump stops: ``step``, a step between two pixels further apart in
    #: depth than ``depth_edge_m`` (a thin stem in front of the canopy is continuous
    #: along itself, and every pixel of it is next to the jump to the canopy);
    #: ``pixel`` (before 25 December), any step onto a pixel next to such a jump, as
    #: ``pipeline.segment.depth_edges`` marks them
    edges: Literal["pixel", "step"] = "step"


#: ``model: bundled`` names the model shipped in ``pipeline/models`` (docs/models.md)
BUNDLED_MODEL = "bundled"


class DetectorConfig(_Strict):
    """An Ultralytics YOLO ONNX export (detection or segmentation; layout, classes and
    input size read from the model). ``model`` is a path, ``bundled`` or ``bundled-int8``
    (the bundled model quantized for CPUs: 1.1-1.4x faster here, docs/models.md)."""

    model: str = BUNDLED_MODEL
    #: score threshold and NMS IoU, as Ultralytics' predict (conf 0.25, iou 0.7)
    conf: float = Field(0.25, ge=0, le=1)
    iou: float = Field(0.7, ge=0, le=1)
    max_det: int = Field(300, ge=1)
    #: input size for models with a dynamic input (fixed-size models use their own)
    imgsz: int | tuple[int, int] | None = None
    #: onnxruntime execution providers in order of preference: tensorrt, cuda, cpu
    #: (unavailable ones are skipped with a warning; cpu is always the last resort)
    providers: tuple[str, ...] = ("cpu",)
    threads: int = Field(0, ge=0, description="intra-op threads (0: onnxruntime's default)")
    #: rename model classes: model class name or index -> pipeline class name
    class_map: dict[str, str] = Field(default_factory=dict)
    #: keep only these classes (pipeline names, after class_map); None keeps all
    classes: tuple[str, ...] | None = None
    #: force the output layout instead of detecting it
    layout: Literal["v8", "v5", "end2end"] | None = None
    #: keep every class above ``conf`` for a box, not only its best (Ultralytics'
    #: validator's protocol, used by ``harvestd eval seg``; a picking pipeline keeps false:
    #: one object, one instance)
    multi_label: bool = False


class MaskRefineConfig(_Strict):
    """What every mask-making segmenter but the colour one does to its masks: the mask
    NMS, then (with depth) the trim and the growth (``pipeline.segment.refine_masks``)."""

    #: first, of masks overlapping above this IoU (any classes) only the best-scored stays
    #: (``pipeline.instances.suppress_duplicates``): the detector's per-class box NMS lets
    #: one shoot through as two classes or two boxes, and each would be a target.
    #: None: every mask
    mask_nms_iou: float | None = Field(0.5, gt=0, le=1)
    #: with depth: drop mask pixels more than ``trim_behind_m`` behind the nearest
    #: masked pixel within ``trim_behind_px`` (a coarse mask's spill onto what lies
    #: behind; ``pipeline.isolate.trim_behind``); 0 px: no trim
    trim_behind_px: int = Field(5, ge=0, le=50)
    trim_behind_m: float = Field(0.02, gt=0)
    #: ... but only where the surface it sees goes on outside the mask: an unmasked
    #: pixel in the window within ``trim_shared_m`` of its depth. A pixel behind that
    #: nothing outside shares is the shoot's own part behind a nearer one (a stem under
    #: the bud) and stays; 0 drops every pixel behind
    trim_shared_m: float = Field(0.002, ge=0)
    #: then (with depth) each mask grown into the shoot-coloured pixels round it
    grow: MaskGrowConfig = MaskGrowConfig()


class YoloSegmenterConfig(DetectorConfig, MaskRefineConfig):
    """Instance segmentation with a YOLO-seg ONNX (default: the bundled model), its
    masks refined (:class:`MaskRefineConfig`)."""

    type: Literal["yolo"] = "yolo"


class GrabCutSegmenterConfig(MaskRefineConfig):
    """Boxes from a detector, a mask per box from GrabCut seeded by box and depth (no
    weights), the masks refined as a model's (:class:`MaskRefineConfig`)."""

    type: Literal["grabcut"] = "grabcut"
    detector: DetectorConfig = DetectorConfig()
    iterations: int = Field(4, ge=1, le=20)
    margin: float = Field(0.25, ge=0, le=2)
    depth_band_m: float = Field(0.03, gt=0)
    behind_m: float = Field(0.05, gt=0)
    #: sure foreground: this central fraction of the box where depth is within seed_band_m
    seed: float = Field(0.6, gt=0, le=1)
    seed_band_m: float = Field(0.012, gt=0)
    #: the object's depth: this quantile of the depths in the box's central 40 % (a thin
    #: shoot fills a fifth of it, and the median is the background's)
    depth_quantile: float = Field(0.25, ge=0, le=1)
    min_area_px: int = Field(4, ge=1)


class SamSegmenterConfig(MaskRefineConfig):
    """Boxes from a detector, a mask per box from a SAM-style encoder + decoder ONNX
    pair, the masks refined as a model's (:class:`MaskRefineConfig`)."""

    type: Literal["sam"] = "sam"
    encoder: str
    decoder: str
    detector: DetectorConfig = DetectorConfig()
    providers: tuple[str, ...] = ("cpu",)
    threads: int = Field(0, ge=0)


SegmenterConfig = Annotated[
    ColorSegmenterConfig | YoloSegmenterConfig | GrabCutSegmenterConfig | SamSegmenterConfig,
    Field(discriminator="type"),
]


class SORConfig(_Strict):
    """Statistical outlier removal (tea seed, Eq. 7)."""

    neighbors: int = Field(20, ge=2)
    std_ratio: float = Field(2.0, gt=0)


class HarvestdConfig(_Strict):
    """The ``harvestd`` tea estimator's priors a user may set from the crop
    (``pipeline.tea.fit_harvestd`` steps 1 and 6c, docs/tea-pose.md steps 1 and 9); the
    defaults are the simulator's and the estimator's own."""

    #: a stem seen over less than this is continued down the bud's axis to this length
    #: (the cultivar's typical stem, from the canopy to where bud and leaf part); 0: off
    bud_stem_m: float = Field(0.018, ge=0, le=0.1)
    #: a branch leaning further than this from vertical is not taken for the bud
    bud_max_tilt_deg: float = Field(55.0, gt=0, le=180)
    #: a stem traced through the surroundings that leaves the bud's axis by more than
    #: this is refused (a twig, another shoot's stem); 0: no check
    trace_bud_max_deg: float = Field(35.0, ge=0, le=180)
    #: a piece of the shoot's cloud cut off from its largest piece (by an occluder, or a
    #: stretch no view saw) is joined to it when its gap is at most this, or at most
    #: ``link_foot_max_m`` when it lies wholly below the rest (the stem's foot past a
    #: hidden stretch); a farther piece, or one as far beside or above, is dropped: on the
    #: model's masks it is a neighbour's leaf or bud, or the canopy the mask spilled onto
    #: (docs/tea-pose.md step 1)
    link_max_m: float = Field(0.03, gt=0, le=0.2)
    link_foot_max_m: float = Field(0.04, ge=0, le=0.2)


class FlowerLine(_Strict):
    """A species' plucking depth: ``h = a * d + b_mm`` (d, h in millimetres), below the
    top centre for every diameter (``a``, ``b_mm`` >= 0, not both 0)."""

    a: float = Field(ge=0)
    b_mm: float = Field(ge=0)

    @model_validator(mode="after")
    def _below_the_top(self) -> FlowerLine:
        if self.a == 0 and self.b_mm == 0:
            raise ValueError("a and b_mm are both 0: the plucking point would be the flower's top")
        return self


def _seed_upper_lines() -> dict[str, FlowerLine]:
    from pipeline.flower import SEED_UPPER_MM

    return {k: FlowerLine(a=a, b_mm=b) for k, (a, b) in SEED_UPPER_MM.items()}


class FlowerConfig(_Strict):
    """The flower profile's pose and plucking point (``pipeline.flower``, the flower
    seed's method; docs/flower.md)."""

    #: per class, the plucking point's depth below the flower's top centre along its main
    #: axis, ``h = a * d + b_mm`` from the diameter ``d``: the seed's Table 4 (the upper
    #: bound of the 85 % interval, so the cut stays below the calyx) for marigold,
    #: snapdragon and pansy, and the lines given here added to them or put in their place.
    #: A class the segmenter gives that has no line is published without a target (counted
    #: in ``poses_rejected``); a class not to pluck is left out of the segmenter's
    #: ``classes``
    heights: dict[str, FlowerLine] = Field(default_factory=_seed_upper_lines)
    #: before the pose, the cloud's largest DBSCAN cluster (``pipeline.clean.largest_cluster``:
    #: points within ``cluster_m`` of ``cluster_min_points`` others, chained): a streak of
    #: flying pixels off the head's rim, or a piece of a neighbour in the mask, lies apart
    #: from the head; 0: off (the seed poses the whole cloud)
    cluster_m: float = Field(0.003, ge=0)
    cluster_min_points: int = Field(5, ge=1)
    #: the top centre: the median depth of the points within ``max(top_radius_min_m,
    #: top_radius_frac * d)`` of the axis through the flower's centre
    top_radius_frac: float = Field(0.1, gt=0, le=1)
    top_radius_min_m: float = Field(0.002, ge=0)

    @field_validator("heights", mode="before")
    @classmethod
    def _over_the_seed_s(cls, given: Any) -> Any:
        if not isinstance(given, dict):
            return given  # the field's own validation says what is wrong
        return {**_seed_upper_lines(), **given}


class CornConfig(_Strict):
    """The corn profile's rolling angles and grasp points (``pipeline.corn``, the corn
    seed's steps; docs/corn.md)."""

    #: ``harvestd`` (ours: the mask's points, twists and noise tails dropped, a segment's
    #: angle its own points' median) or ``seed`` (the seed's steps as it gives them: the
    #: box's points, one cluster, each mixture component's mean); ``pipeline.corn.METHODS``
    method: Literal["seed", "harvestd"] = "harvestd"
    #: the leaf's depth points: ``box`` (every point in its box, the seed), ``mask`` (its
    #: mask's); null: the method's
    points: Literal["box", "mask"] | None = None
    #: the voxel grid the points are evened on (the leaf is 50-90 cm long: 4 mm keeps a
    #: leaf seen whole to a few thousand points)
    voxel_m: float = Field(0.004, ge=0)
    #: DBSCAN's radius and core count (the leaf's clusters, and each component's)
    cluster_m: float = Field(0.012, gt=0)
    cluster_min_points: int = Field(10, ge=1)
    #: a point's normal: from its neighbours within this radius, at most this many
    normal_radius_m: float = Field(0.02, gt=0)
    normal_max_nn: int = Field(30, ge=3)
    #: G-means stops at this many groups (a leaf's segments and its twists)
    max_segments: int = Field(6, ge=1, le=12)
    #: the fewest points (after the voxel grid) of a G-means split's side and of a segment
    min_segment_points: int = Field(80, ge=3)
    #: G-means' critical value of the adjusted Anderson-Darling statistic (1.8692: alpha 1e-4)
    gmeans_critical: float = Field(1.8692, gt=0)
    #: harvestd: a mixture component wider than this (standard deviation, degrees) is a
    #: twist or noise, not a segment; null: every component is
    max_sd_deg: float | None = Field(15.0, gt=0)
    #: harvestd: components whose means are closer than this (degrees) are one segment
    merge_deg: float = Field(8.0, ge=0, le=90)
    #: the seed's reference vector, robot (world) frame: rolling angle = arccos(n . r)
    reference_axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    #: the robot frame's up: the normals are the upper face's
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)

    @model_validator(mode="after")
    def _axes(self) -> CornConfig:
        r, u = self.reference_axis, self.up
        nr, nu = math.hypot(*r), math.hypot(*u)
        if not (math.isfinite(nr) and nr > 0):
            raise ValueError(f"reference_axis must be a non-zero vector, got {list(r)}")
        if not (math.isfinite(nu) and nu > 0):
            raise ValueError(f"up must be a non-zero vector, got {list(u)}")
        if abs(sum(a * b for a, b in zip(r, u, strict=True))) / (nr * nu) > 0.99:
            raise ValueError(
                "reference_axis is along up: the rolling angle is measured from a horizontal "
                "vector across the row (the seed's [0, 1, 0] with z up)"
            )
        return self

    @model_validator(mode="after")
    def _scales(self) -> CornConfig:
        if self.voxel_m > 0:
            for name in ("cluster_m", "normal_radius_m"):
                if getattr(self, name) <= self.voxel_m:
                    raise ValueError(
                        f"{name} ({getattr(self, name)} m) must be larger than voxel_m ({self.voxel_m} m): "
                        "on a grid that coarse no point has a neighbour within it"
                    )
        return self

    @property
    def points_from(self) -> str:
        """``box`` or ``mask``: ``points``, or the method's."""
        from pipeline.corn import METHOD_POINTS

        return self.points or METHOD_POINTS[self.method]

    def params(self) -> CornParams:
        """The :class:`pipeline.corn.CornParams` of this config (the method's settings
        over these numbers; the points are voxelled before, so ``voxel_m`` is 0 there)."""
        from pipeline.corn import CornParams, method_params

        base = CornParams(
            voxel_m=0.0,
            cluster_m=self.cluster_m,
            cluster_min_points=self.cluster_min_points,
            normal_radius_m=self.normal_radius_m,
            normal_max_nn=self.normal_max_nn,
            max_segments=self.max_segments,
            min_segment_points=self.min_segment_points,
            gmeans_critical=self.gmeans_critical,
            max_sd_deg=self.max_sd_deg,
            merge_deg=self.merge_deg,
            reference_axis=self.reference_axis,
            up=self.up,
        )
        return method_params(self.method, base)


class FlyingPixelConfig(_Strict):
    """Image-space flying-pixel rejection before isolation (``pipeline.isolate.flying_pixels``):
    a pixel is dropped when fewer than ``min_support`` of its 8 neighbours have a depth
    within ``max(tol_m, tol_rel * z)`` of its own. ``min_support: 0`` turns it off."""

    min_support: int = Field(1, ge=0, le=8)
    tol_m: float = Field(0.003, gt=0)
    tol_rel: float = Field(0.01, ge=0)


class IcpConfig(_Strict):
    """Registration of a view to the window when reported poses are noisy."""

    enabled: bool = False
    #: ``view``: one correction per view, the union of its instances' local patches
    #: registered to the union of the window's, coarse to fine (``view_correspondences_m``),
    #: before association; ``patch``: each instance's patch to its own track's, after it
    scope: Literal["view", "patch"] = "view"
    #: point_to_plane ICP, or Open3D's coloured ICP (uses the frame's colours)
    method: Literal["point_to_plane", "colored"] = "point_to_plane"
    #: the patch: every depth point within this radius of the shoot's centroid
    patch_radius_m: float = Field(0.04, gt=0)
    voxel_m: float = Field(0.002, gt=0)
    #: ``patch``: the correspondence distance; ``view``: the distances of its coarse-to-fine
    #: runs, each starting where the last ended (a 1 deg error is 5 mm at 0.3 m)
    max_correspondence_m: float = Field(0.01, gt=0)
    view_correspondences_m: tuple[Annotated[float, Field(gt=0)], ...] = Field(
        (0.03, 0.015, 0.006), min_length=1
    )
    max_iterations: int = Field(30, ge=1)
    #: accept a correction only with this share of matched points, and this small (moved
    #: at the registered points' centre): a reported pose off by 2 mm / 1 deg per axis
    #: (1 sigma) moves a patch 0.3 m ahead by about 8 mm (RMS), two views apart 12 mm
    min_fitness: float = Field(0.5, ge=0, le=1)
    max_correction_m: float = Field(0.03, gt=0)
    max_correction_deg: float = Field(5.0, gt=0)


class MaskVoteConfig(_Strict):
    """The views' masks vote on each fused point (``pipeline/fuse.py``, ``mask_vote``)."""

    #: drop a point of one view that more of the shoot's other views see (their depth at
    #: its pixel within ``depth_tol_m`` of its own) outside their mask grown by
    #: ``dilate_px`` than inside it: the canopy a mask took past the shoot's edge. The
    #: share kept is published as ``quality.mask_agreement``. ``auto``: on, except with
    #: the colour segmenter, whose masks miss most stems in every view (the vote would
    #: take out the stem one view held: docs/tea-pose.md)
    enabled: bool | Literal["auto"] = "auto"
    depth_tol_m: float = Field(0.002, gt=0)
    dilate_px: int = Field(3, ge=0, le=20)
    #: a view's whole piece of a shoot dropped when the vote takes more than this share
    #: of its points and the shoot has at least ``piece_drop_min_pieces`` pieces (a mask
    #: that took in a neighbour's leaf is wrong along the rest of the shoot too, where no
    #: other view can tell); 0: off, the vote point by point alone
    piece_drop_share: float = Field(0.10, ge=0, lt=1)
    piece_drop_min_pieces: int = Field(2, ge=2)

    def resolved(self, segmenter_type: str | None) -> MaskVoteConfig:
        """This config with ``auto`` decided for masks from ``segmenter_type`` (None:
        ground-truth masks)."""
        if self.enabled != "auto":
            return self
        return self.model_copy(update={"enabled": segmenter_type != "color"})


class SeeThroughConfig(_Strict):
    """harvestd: where a stem no view saw may go (``pipeline.fuse.seen_through``,
    docs/tea-pose.md step 9). A stem continued down its bud's axis, or put under a
    hanging leaf, is a prior; a view whose depth lies behind that line saw through it,
    so the stem is not there, and the line turns into the space the views did not see
    -- where the stem hid (the mean of the clear directions within ``max_turn_deg``)."""

    #: a point is seen through when a view's depth at its pixel, and at every pixel within
    #: ``radius_px`` (each must have depth), lies more than this behind it; 0: off
    tol_m: float = Field(0.003, ge=0)
    radius_px: int = Field(1, ge=0, le=5)
    #: the most the hidden stem turns from its prior, degrees
    max_turn_deg: float = Field(40.0, ge=0, le=90)


class FuseConfig(_Strict):
    """Multi-view fusion (``pipeline/fuse.py``): a window of the last ``views`` frames."""

    #: 1: every frame on its own; N: each shoot's points from the last N frames, world frame
    views: int = Field(1, ge=1, le=64)
    #: a frame taken within ``same_view_m`` and ``same_view_deg`` of a view in the window
    #: (by the poses the frames carry) replaces that view instead of pushing the oldest
    #: out: a camera that stands still (on an arm that waits, or looks again) keeps its
    #: other places' views. None: off (every frame a view; a path that never stands still)
    same_view_m: float | None = Field(None, gt=0)
    same_view_deg: float = Field(3.0, gt=0, le=180)
    #: association: centroids this close are candidates, scored by the share of the
    #: new points within ``overlap_radius_m`` of the track's; at least ``min_overlap``
    max_centroid_m: float = Field(0.03, gt=0)
    overlap_radius_m: float = Field(0.004, gt=0)
    min_overlap: float = Field(0.2, ge=0, le=1)
    icp: IcpConfig = IcpConfig()
    mask_vote: MaskVoteConfig = MaskVoteConfig()
    #: each view of a fused shoot with at least this many points (as the view saw it,
    #: before the mask vote) is also posed on its own, and the median angle between those
    #: poses and the target's is published as ``quality.view_spread_deg`` (two such views
    #: at least); a fused pose far from what each view says alone is a gross error
    #: (docs/tea-pose.md, "The views' own poses"). Fewer points than this and a view's own
    #: pose is noise (small shoots far away: 40-250 per view). 0: off
    view_spread_min_points: int = Field(250, ge=0)
    #: ... and where those views' own poses agree with each other within
    #: ``view_consensus_agree_deg`` (every pair) but the fused pose lies more than
    #: ``view_consensus_min_deg`` (median) from them, the target takes their mean axis
    #: through the fused D (extras ``axis_from_views``): the fused cloud's C was wrong
    #: (docs/tea-pose.md, "The views' own poses"). ``view_consensus_min_deg`` 0: off
    view_consensus_min_deg: float = Field(7.0, ge=0, le=180)
    view_consensus_agree_deg: float = Field(3.0, gt=0, le=180)

    def for_segmenter(self, segmenter_type: str | None) -> FuseConfig:
        """This config with the mask vote's ``auto`` decided for masks from
        ``segmenter_type`` (None: ground-truth masks)."""
        return self.model_copy(update={"mask_vote": self.mask_vote.resolved(segmenter_type)})


#: per profile, the widest an instance may span (``PipelineConfig.max_extent_m``; None:
#: no limit). The widest on the tuning scenes (tea 0-17, flower 0-19, corn 0-5; the
#: simulator's masks and the bundled model's): tea 0.076 m, flower 0.064 m, corn 0.575 m,
#: and a whole-frame mask of the corn view is 0.98 m at most (848 px / fx 434 x the
#: D405's 0.50 m): no limit tells it from a leaf across the view
MAX_EXTENT_M: dict[str, float | None] = {"tea": 0.25, "flower": 0.25, "corn": None}


class PipelineConfig(_Strict):
    #: ``tea`` (bud-leaf shoots: the pose line D->C and the picking point), ``flower``
    #: (edible flowers: the PCA pose and the plucking point, ``flower:``; one view) or
    #: ``corn`` (leaves: rolling angles and grasp points, ``corn:``; one view, and frames
    #: that carry the camera's pose)
    profile: Literal["tea", "flower", "corn"] = "tea"
    #: default: the bundled YOLO-seg model (docs/models.md); ``type: color`` needs no model
    segmenter: SegmenterConfig = YoloSegmenterConfig()
    depth_range_m: tuple[float, float] = (0.07, 0.50)
    voxel_m: float = Field(0.001, ge=0, description="0 disables down-sampling")
    sor: SORConfig = SORConfig()
    flying_pixels: FlyingPixelConfig = FlyingPixelConfig()
    #: harvestd: the depth points within this radius of a shoot that are not its own
    #: (the canopy under it) let it put C where the stem meets the surface; 0: off
    surroundings_m: float = Field(0.03, ge=0)
    min_points: int = Field(30, ge=3)
    #: an instance whose box spans more than this (metres, at the median depth of its
    #: points) is no one shoot, flower or leaf -- a mask of the canopy, a segmenter gone
    #: wrong -- and is not posed (counted in ``poses_rejected``; cleaning and posing a
    #: whole-frame mask took 3 s and published a target); null: the profile's
    #: (:data:`MAX_EXTENT_M`: tea and flower 0.25 m; corn none, since one leaf can be as
    #: wide as the view, and its points go on a 4 mm grid before anything else)
    max_extent_m: float | None = Field(None, gt=0)
    max_targets: int = Field(20, ge=1)
    #: tea pose method: ``pca`` (principal axis), or a pipeline.tea method (docs/tea-pose.md)
    estimator: Literal["pca", "lsq", "pso-wls", "harvestd"] = "harvestd"
    harvestd: HarvestdConfig = HarvestdConfig()
    flower: FlowerConfig = FlowerConfig()
    corn: CornConfig = CornConfig()
    see_through: SeeThroughConfig = SeeThroughConfig()
    fuse: FuseConfig = FuseConfig()
    #: picking point: this far up the stem from its lowest point, metres
    pick_offset_m: float = Field(0.005, ge=0)
    #: harvestd: a target whose stem (along the shoot, from C up to where bud and leaf
    #: part) is shorter than this is published with ``quality.stem_seen: false`` -- its
    #: foot was hidden and its C is likely the bottom of the bud or leaf; 0: never
    min_stem_length_m: float = Field(0.010, ge=0)
    #: harvestd: a target whose C lies nearer than this to the bud's apex B (straight)
    #: is published with ``quality.stem_seen: false`` too -- a stem seen and a whole bud
    #: do not fit in less (the simulator's buds are 15-25 mm, the stem seen at least
    #: ``min_stem_length_m``): the mask stopped short of the stem and C is on the bud.
    #: Set it from the crop (smaller shoots: lower); 0: never
    min_c_to_b_m: float = Field(0.022, ge=0)
    #: harvestd, one view: the score that gives a target's ``quality.pose_risk`` (the
    #: chance it is more than 7.5 deg off, from the pose's own figures;
    #: ``pipeline/pose_risk.py``): ``bundled`` (``pipeline/models/harvestd-pose-risk.json``,
    #: fitted for the bundled model by ``tools/fit_pose_risk.py``), a path, or null: off
    pose_risk: str | None = "bundled"
    #: harvestd, several views fused: the score of a fused target's ``quality.pose_risk``
    #: (the same figures fitted on fused poses, the detection score the views' mean):
    #: ``bundled`` (``pipeline/models/harvestd-pose-risk-fused.json``, ``tools/fit_pose_risk.py
    #: --views 3``), a path, or null: off
    pose_risk_fused: str | None = "bundled"
    #: harvestd: a target whose stem was continued down the bud's axis or is not trusted
    #: carries ``look_again``, a camera pose for one more view of it
    #: (``pipeline.plan.look_again_pose``: opposite the views that saw it, at their mean
    #: distance, this many degrees above C's horizontal plane, looking at C); null: none
    look_again_elevation_deg: float | None = Field(45.0, gt=0, le=90)

    @property
    def extent_limit_m(self) -> float | None:
        """``max_extent_m``, or the profile's (None: no limit)."""
        return self.max_extent_m if self.max_extent_m is not None else MAX_EXTENT_M[self.profile]

    @model_validator(mode="after")
    def _check_range(self) -> PipelineConfig:
        lo, hi = self.depth_range_m
        if not 0 <= lo < hi:
            raise ValueError(f"depth_range_m must be 0 <= near < far, got {self.depth_range_m}")
        if self.profile in ("flower", "corn"):
            what = {"flower": "flowers", "corn": "corn leaves"}[self.profile]
            if self.fuse.views > 1:
                raise ValueError(
                    f"fuse.views: the {self.profile} profile poses each view alone, expected 1, "
                    f"got {self.fuse.views}"
                )
            if self.segmenter.type == "color":
                raise ValueError(
                    f"segmenter.type: color finds tea's young tissue, not {what}; "
                    f"the {self.profile} profile takes yolo, grabcut or sam"
                )
        return self
