"""The pipeline: segment -> isolate -> [fuse] -> clean -> estimate -> target, each stage timed.

``Pipeline(config).process(frame)`` has no I/O and no threads: the service calls it
from its process loop, the evaluation harness from its own, with the same result.
With ``fuse.views == 1`` (the default) it is a pure function of the frame; with
``fuse.views = N`` it keeps a :class:`~pipeline.fuse.FusionWindow` of the last N
frames, and each shoot is estimated from its points of every view in the window
(world frame, from the frames' ``T_world_camera``; a frame without a pose is
processed on its own). ``estimator`` picks ``pca`` or one of the tea methods of
:mod:`pipeline.tea` (default ``harvestd``); targets are always in the frame's
optical frame.
"""

from __future__ import annotations

import functools
import itertools
import logging
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from drivers.types import RGBDFrame
from pipeline.clean import clean, largest_cluster, voxel_down
from pipeline.config import PipelineConfig
from pipeline.corn import CornLeafError, estimate_corn_leaf
from pipeline.flower import MIN_POINTS as FLOWER_MIN_POINTS
from pipeline.flower import FlowerPoseError, estimate_flower
from pipeline.fuse import FusionWindow, ViewPiece, patch_points, seen_through, to_camera, to_world
from pipeline.instances import Instance
from pipeline.isolate import backproject_instance, flying_pixels
from pipeline.metrics import angle_error_deg
from pipeline.plan import look_again_pose, wants_look_again
from pipeline.pose_risk import PoseRisk, load_configured, pose_figures, views_score
from pipeline.segment import BUNDLED_MODELS, make_segmenter
from pipeline.target import FrameResult, Target, tool_rotation
from pipeline.tea import TeaPose, estimate, estimate_pca, stem_seen, to_tea_pose, with_axis
from pipeline.timing import StageTimer


def down_in_camera(frame: RGBDFrame) -> np.ndarray:
    """World "down" in the camera optical frame: from ``T_world_camera`` when the
    frame has it, else the image's +y (a level camera's down)."""
    if frame.T_world_camera is None:
        return np.array([0.0, 1.0, 0.0])
    R_wc = frame.T_world_camera[:3, :3]
    return R_wc.T @ np.array([0.0, 0.0, -1.0])


def estimate_pose(
    method: str,
    points_camera: np.ndarray,
    down_camera: np.ndarray,
    pick_offset_m: float,
    surroundings_camera: np.ndarray | None = None,
    harvestd: dict | None = None,
    seen_through: Callable[[np.ndarray], np.ndarray] | None = None,
    risk: PoseRisk | None = None,
    det_score: float | None = None,
) -> tuple[TeaPose, dict]:
    """A shoot's :class:`TeaPose` in the camera frame by ``method`` (``pca`` or a
    :data:`pipeline.tea.METHODS` name), and the method's details. ``harvestd`` also
    reads ``surroundings_camera`` (the depth points round the shoot, not its own),
    ``seen_through`` (camera-frame points -> how many views saw through each; None: no
    such test) and its parameters ``harvestd`` (:func:`harvestd_params`; None: its
    defaults); with ``risk`` its details carry ``pose_risk``, the score of the pose's
    own figures and of ``det_score``, the segmenter's confidence in the shoot's instance
    (:mod:`pipeline.pose_risk`)."""
    if method == "pca":
        return estimate_pca(points_camera, down_camera, pick_offset_m), {"method": "pca"}
    extra = (
        {"canopy": surroundings_camera, "seen_through": seen_through, **(harvestd or {})}
        if method == "harvestd"
        else {}
    )
    up = -np.asarray(down_camera, dtype=np.float64)
    line = estimate(method, points_camera, up, **extra)
    info = {"method": method, **line.info}
    if risk is not None and method == "harvestd":
        info["pose_risk"] = risk.risk(pose_figures(line, points_camera, up, det_score))
    return to_tea_pose(line, pick_offset_m), info


def harvestd_params(cfg: PipelineConfig) -> dict:
    """The keyword parameters ``pipeline.tea.fit_harvestd`` takes from a pipeline config:
    the crop's priors (``cfg.harvestd``) and how far a hidden stem may turn out of the
    space the views saw through (``cfg.see_through.max_turn_deg``)."""
    return {**cfg.harvestd.model_dump(), "hidden_turn_max_deg": cfg.see_through.max_turn_deg}


_log = logging.getLogger(__name__)

#: world "down" (the frames' poses put z up)
DOWN_WORLD = np.array([0.0, 0.0, -1.0])


#: world points (and ``view=``: that view alone) -> how many of the window's views saw
#: through each point (:meth:`pipeline.fuse.FusionWindow.seen_through`, the config's
#: tolerance)
SeenThrough = Callable[..., np.ndarray]


def window_seen_through(window: FusionWindow, cfg: PipelineConfig) -> SeenThrough | None:
    """The window's see-through test with ``cfg.see_through``'s tolerance (world points;
    ``view=``: that view alone), or None when the test is off."""
    st = cfg.see_through
    if st.tol_m <= 0 or st.max_turn_deg <= 0:
        return None
    return functools.partial(window.seen_through, tol_m=st.tol_m, radius_px=st.radius_px)


def _own_axes(
    pieces: list[ViewPiece], cfg: PipelineConfig, seen: SeenThrough | None = None
) -> list[np.ndarray]:
    """The own pose's axis (world) of each piece with at least
    ``cfg.fuse.view_spread_min_points`` points: cleaned and posed on its own with the
    configured estimator, its surroundings and (``seen``) its own view's free space, as
    a single-view pipeline would pose it, once (kept on the piece while the window holds
    it). Pieces that cleaning leaves too small, or the estimator cannot pose, have
    none."""
    floor = cfg.fuse.view_spread_min_points
    axes = []
    for piece in pieces:
        if floor <= 0 or len(piece.points) < floor:
            continue
        if not piece.own_posed:
            piece.own_posed = True
            own = clean(piece.points, cfg.voxel_m, cfg.sor.neighbors, cfg.sor.std_ratio)
            if len(own) >= max(cfg.min_points, 10):
                harvestd = harvestd_params(cfg)
                mine = None if seen is None else functools.partial(seen, view=piece.view)
                try:
                    pose, _ = estimate_pose(
                        cfg.estimator, own, DOWN_WORLD, cfg.pick_offset_m, piece.surroundings, harvestd, mine
                    )
                    piece.own_axis = pose.axis
                except ValueError:  # a piece the estimator cannot pose (too flat, too few apices)
                    pass
        if piece.own_axis is not None:
            axes.append(piece.own_axis)
    return axes


def view_check(
    pieces: list[ViewPiece],
    axis_world: np.ndarray,
    cfg: PipelineConfig,
    seen: SeenThrough | None = None,
    line: tuple[np.ndarray, np.ndarray] | None = None,
    info: dict | None = None,
) -> tuple[np.ndarray | None, float | None]:
    """What a fused shoot's views say alone about its pose (world frame):
    ``(axis, spread)``. Each view's piece with enough points is posed on its own
    (:func:`_own_axes`). Where two or more were, and they agree with each other within
    ``cfg.fuse.view_consensus_agree_deg`` while the fused ``axis_world`` lies more than
    ``view_consensus_min_deg`` (median) from them, ``axis`` is their mean, for the
    target to take; else None. ``spread`` is the median angle (degrees) between the
    views' own axes and the axis the target keeps (``quality.view_spread_deg``); None
    with fewer than two views posed. ``seen``: the window's see-through test (world
    points), which each view's own pose reads for its own view. With it, ``line`` (the
    fused pose's ``(D, C)``, world) and ``info`` (the fused pose's details) saying its
    hidden stem was turned out of seen space, a consensus whose line puts C back (C
    projected onto it, as :func:`pipeline.tea.with_axis` does) where a view saw through
    is refused: the consensus may not undo that turn.

    A fused pose that its views' own poses leave by tens of degrees is a gross error:
    of the 18 tuning shoots the arm took on the bundled model's masks (three views) with
    a spread over 30 deg, 11 were posed more than 7.5 deg off and 9 more than 30 deg; and
    where the views agree closely among themselves and not with the fused pose, they
    are the better pose (docs/tea-pose.md, "The views' own poses")."""
    own = _own_axes(pieces, cfg, seen)
    if len(own) < 2:
        return None, None
    axis = np.asarray(axis_world, dtype=np.float64)
    spread = float(np.median(angle_error_deg(np.array(own), axis)))
    f = cfg.fuse
    if f.view_consensus_min_deg > 0 and spread > f.view_consensus_min_deg:
        pairs = [float(angle_error_deg(a, b)) for a, b in itertools.combinations(own, 2)]
        if max(pairs) <= f.view_consensus_agree_deg:
            mean = np.sum(own, axis=0)
            mean /= np.linalg.norm(mean)
            if seen is not None and line is not None and "hidden_turned_deg" in (info or {}):
                D, C = (np.asarray(x, dtype=np.float64) for x in line)
                if np.asarray(seen((D + float((C - D) @ mean) * mean)[None]))[0] > 0:
                    return None, spread  # the views agree on a C some view saw through
            return mean, float(np.median(angle_error_deg(np.array(own), mean)))
    return None, spread


@dataclass
class _Posed:
    """One instance posed in :meth:`Pipeline.process`, before its target is made:
    ``pieces`` (the track's) and ``T_wc`` (the pose world <- frame it came back with) for
    a fused shoot of two views or more, ``checked`` (view spread, axis taken from the
    views) once :func:`view_check` ran."""

    inst: Instance
    pts: np.ndarray
    n_views: int
    agreement: float | None
    pieces: list[ViewPiece] | None
    T_wc: np.ndarray | None
    pose: TeaPose
    info: dict
    checked: tuple[float | None, bool] | None = None


def warn_foreign_masks(cfg: PipelineConfig) -> str | None:
    """Log (and return) a warning when a shipped pose-risk score will read masks it was
    not fitted on: ``bundled`` scores were fitted on the bundled YOLO model's masks
    (``tools/fit_pose_risk.py``), and another segmenter's masks fail in other ways (with
    GrabCut's masks of simulated tea the arm client would take poses at 11.6° mean, with
    the bundled model's at 4.0°; docs/models.md). None when the scores and the masks go
    together."""
    seg = cfg.segmenter
    own = seg.type == "yolo" and getattr(seg, "model", None) in BUNDLED_MODELS
    fields = [f for f in ("pose_risk", "pose_risk_fused") if getattr(cfg, f) == "bundled"]
    if own or not fields:
        return None
    what = f"{seg.type} ({seg.model})" if seg.type == "yolo" else seg.type
    msg = (
        f"pipeline.{' and pipeline.'.join(fields)}: the bundled score was fitted on the bundled "
        f"model's masks, and the segmenter is {what}, whose masks may fail in other ways: fit a "
        "score on them (python tools/fit_pose_risk.py --config FILE [--views 3] --write PATH) "
        "or set it to null"
    )
    _log.warning(msg)
    return msg


class Pipeline:
    """The configured perception pipeline for one profile (see the module docstring)."""

    def __init__(self, config: PipelineConfig | None = None) -> None:
        self.config = config or PipelineConfig()
        self.segmenter = make_segmenter(self.config.segmenter, self.config.profile)
        self.window = FusionWindow(self.config.fuse.for_segmenter(self.config.segmenter.type))
        # the scores of quality.pose_risk, one view and fused (tea's harvestd only)
        harvestd = self.config.estimator == "harvestd" and self.config.profile == "tea"
        #: instances that gave no target (too few depth points, or cleaned points; the
        #: flower profile's also: no height line for their class, a cloud with no pose),
        #: the cap ``max_targets`` aside; the service's status counter ``poses_rejected``
        self.poses_rejected = 0
        self._unknown_classes: set[str] = set()
        self._warned_no_pose = False
        self._warned_wide = False
        #: corn: the estimator's settings (``pipeline.corn``'s; a study may put others here)
        self.corn_params = self.config.corn.params() if self.config.profile == "corn" else None
        self.risk = load_configured(self.config.pose_risk) if harvestd else None
        self.risk_fused = load_configured(self.config.pose_risk_fused, fused=True) if harvestd else None
        if harvestd:
            warn_foreign_masks(self.config)

    def _fused(self, frame: RGBDFrame, depth_m: np.ndarray, clouds: list) -> list:
        """``(inst, fused raw cloud in the camera frame, n_views, surroundings (camera),
        mask agreement, the track's pieces (world) or None with one view, the pose world
        <- this frame its points went with)`` of every instance, its points from the
        window's views moved into this frame."""
        cfg = self.config
        T = frame.T_world_camera
        patches = colors = None
        if cfg.fuse.icp.enabled:
            icp = cfg.fuse.icp
            rgb = frame.color if icp.method == "colored" else None
            found = [
                patch_points(
                    depth_m,
                    frame.intrinsics,
                    inst.box,
                    pts.mean(axis=0),
                    icp.patch_radius_m,
                    cfg.depth_range_m,
                    rgb,
                )
                for inst, pts in clouds
            ]
            patches, colors = [p for p, _ in found], [c for _, c in found]
        ids = self.window.add_view(
            [pts for _, pts in clouds],
            T,
            patches_camera=patches,
            patch_colors=colors,
            surroundings_camera=[self._surroundings(depth_m, frame, inst, pts) for inst, pts in clouds],
            depth_m=depth_m,
            intrinsics=frame.intrinsics,
            masks=[(inst.box, inst.mask) for inst, _ in clouds],
            scores=[inst.score for inst, _ in clouds],
        )
        out = []
        for (inst, _), tid in zip(clouds, ids, strict=True):
            track = self.window.track(tid)
            # back into this frame with the pose its own points went out with (registration
            # may have corrected the reported one): this view's points come back where the
            # camera saw them, the other views' beside them
            here = track.pieces[-1].T_world_camera
            around = track.surroundings()
            around = None if around is None else to_camera(around, here)
            points, agreement = self.window.voted_points(tid)
            pieces = track.pieces if len(track.pieces) > 1 else None
            out.append((inst, to_camera(points, here), track.n_views, around, agreement, pieces, here))
        return out

    def _seen_through(
        self,
        window_seen: SeenThrough | None,
        depth_m: np.ndarray,
        frame: RGBDFrame,
        T_world_camera: np.ndarray | None,
    ) -> Callable[[np.ndarray], np.ndarray] | None:
        """For harvestd: camera-frame points -> how many views saw through each: the
        window's views (``window_seen``) for a fused shoot (``T_world_camera`` its
        pose), this frame's depth alone for one view (None); None when the test is off
        (``window_seen`` None)."""
        if window_seen is None:
            return None
        if T_world_camera is None:
            st = self.config.see_through
            views = [(depth_m, frame.intrinsics, np.eye(4))]
            return lambda x: seen_through(x, views, st.tol_m, st.radius_px)
        return lambda x: window_seen(to_world(x, T_world_camera))

    def _look_again(self, p: _Posed, down: np.ndarray, trusted: bool) -> np.ndarray | None:
        """Where to look at ``p`` again (this frame), if its pose wants it
        (:func:`pipeline.plan.wants_look_again`; ``trusted``: its ``quality.stem_seen``):
        from its C, opposite the views that saw it (this camera alone with one view; with
        several, each piece's camera)."""
        cfg = self.config
        if cfg.look_again_elevation_deg is None or not wants_look_again(p.info, trusted):
            return None
        eyes = np.zeros((1, 3))
        if p.pieces is not None:
            eyes = to_camera(np.array([q.T_world_camera[:3, 3] for q in p.pieces]), p.T_wc)
        try:
            return look_again_pose(p.pose.stem_point, eyes, -down, cfg.look_again_elevation_deg)
        except ValueError:  # a pose it cannot place a view for (not finite): the target goes out without one
            return None

    def _target(self, p: _Posed, down: np.ndarray) -> Target:
        """The published target of one posed instance, from its final pose (``down``: the
        frame's, for where to look again)."""
        cfg, pose, info, inst = self.config, p.pose, p.info, p.inst
        stem_m = info.get("stem_length_m")
        seen = None
        if stem_m is not None:
            seen = bool(stem_seen(stem_m, cfg.min_stem_length_m, info.get("c_to_b_m"), cfg.min_c_to_b_m))
        extras = {"stem_point": pose.stem_point, **info}
        if p.checked is not None:
            extras["axis_from_views"] = p.checked[1]
        return Target(
            class_name=inst.class_name,
            score=inst.score,
            box_xyxy=tuple(float(v) for v in inst.box),
            action="pick",
            action_point=pose.pick_point,
            approach=pose.approach,
            axis=pose.axis,
            axis_point=pose.axis_point,
            tool_rotation=tool_rotation(pose.approach, pose.axis),
            n_points=len(p.pts),
            n_views=p.n_views,
            residual_mm=pose.residual_m * 1e3,
            stem_length_mm=None if stem_m is None else stem_m * 1e3,
            stem_seen=seen,
            c_to_b_mm=None if "c_to_b_m" not in info else 1e3 * info["c_to_b_m"],
            stem_continued_mm=None if stem_m is None else 1e3 * info.get("stem_continued_m", 0.0),
            mask_agreement=p.agreement,
            view_spread_deg=None if p.checked is None else p.checked[0],
            pose_risk=info.get("pose_risk"),
            look_again=None if seen is None else self._look_again(p, down, seen),
            extras=extras,
        )

    def _flower_targets(self, fused: list, down: np.ndarray | None) -> list[Target]:
        """The flower profile's targets (``pipeline.flower``, the seed's PCA pose and
        plucking point) of the cleaned clouds, best-scored first; an instance that gives
        none is counted in :attr:`poses_rejected`."""
        cfg = self.config
        fc = cfg.flower
        out: list[Target] = []
        for inst, pts, n_views, *_ in fused:
            if len(out) >= cfg.max_targets:
                break
            line = fc.heights.get(inst.class_name)
            if line is None:
                if inst.class_name not in self._unknown_classes:
                    self._unknown_classes.add(inst.class_name)
                    _log.warning(
                        "flower: class %r has no height line (pipeline.flower.heights has %s): not published",
                        inst.class_name,
                        ", ".join(sorted(fc.heights)) or "none",
                    )
                self.poses_rejected += 1
                continue
            pts = largest_cluster(pts, fc.cluster_m, fc.cluster_min_points)
            if len(pts) < max(cfg.min_points, FLOWER_MIN_POINTS):
                self.poses_rejected += 1
                continue
            try:
                pose = estimate_flower(
                    pts, down, (line.a, line.b_mm), fc.top_radius_frac, fc.top_radius_min_m
                )
            except FlowerPoseError as e:
                _log.debug("flower: %s %.2f at %s: no pose: %s", inst.class_name, inst.score, inst.box, e)
                self.poses_rejected += 1
                continue
            out.append(
                Target(
                    class_name=inst.class_name,
                    score=inst.score,
                    box_xyxy=tuple(float(v) for v in inst.box),
                    action="pluck",
                    action_point=pose.plucking_point,
                    approach=pose.approach,
                    axis=pose.axis,
                    axis_point=pose.top,
                    tool_rotation=tool_rotation(pose.approach, pose.axis),
                    n_points=pose.n_points,
                    n_views=n_views,
                    residual_mm=pose.residual_m * 1e3,
                    diameter_mm=pose.diameter_m * 1e3,
                    pluck_depth_mm=pose.height_m * 1e3,
                    extras={"method": "pca", "pose": pose, "instance": inst, "points": pts},
                )
            )
        return out

    def _corn_targets(self, fused: list, T_world_camera: np.ndarray | None) -> list[Target]:
        """The corn profile's targets (``pipeline.corn``: a target per leaf segment, its
        grasp point and rolling angle), best-scored leaves first; a leaf that gives no
        segment, or any leaf of a frame without a camera pose (the rolling angle is the
        robot frame's), is counted in :attr:`poses_rejected`."""
        cfg = self.config
        if T_world_camera is None:
            if fused and not self._warned_no_pose:
                self._warned_no_pose = True
                _log.warning(
                    "corn: a frame carries no camera pose, and rolling angles are measured in the "
                    "robot frame: its leaves are not published (service.camera_pose: fixed with "
                    "arm_client.T_base_camera for a camera on the robot's body, arm for one on the arm)"
                )
            self.poses_rejected += len(fused)
            return []
        R = np.asarray(T_world_camera, dtype=np.float64)[:3, :3]
        params = self.corn_params
        out: list[Target] = []
        for inst, pts, n_views, *_ in fused:
            if len(out) >= cfg.max_targets:
                break
            try:
                leaf = estimate_corn_leaf(pts, R, params)
            except CornLeafError as e:
                _log.debug(
                    "corn: %s %.2f at %s: no rolling angle: %s", inst.class_name, inst.score, inst.box, e
                )
                self.poses_rejected += 1
                continue
            if not leaf.segments:
                self.poses_rejected += 1
                continue
            for j, seg in enumerate(leaf.segments[: cfg.max_targets - len(out)]):
                approach = -seg.normal  # onto the face the camera sees
                out.append(
                    Target(
                        class_name=inst.class_name,
                        score=inst.score,
                        box_xyxy=tuple(float(v) for v in inst.box),
                        action="grasp",
                        action_point=seg.grasp_point,
                        approach=approach,
                        axis=seg.axis,
                        axis_point=seg.grasp_point,
                        tool_rotation=tool_rotation(approach, seg.axis),
                        n_points=seg.n_points,
                        n_views=n_views,
                        residual_mm=seg.residual_m * 1e3,
                        rolling_angle_deg=seg.rolling_angle_deg,
                        rolling_sd_deg=seg.sd_deg,
                        leaf_segments=len(leaf.segments),
                        extras={
                            "method": cfg.corn.method,
                            "leaf": leaf,
                            "segment_index": j,
                            "instance": inst,
                        },
                    )
                )
        return out

    def _surroundings(
        self, depth_m: np.ndarray, frame: RGBDFrame, inst, pts: np.ndarray
    ) -> np.ndarray | None:
        """The depth points round an instance that are not its own (camera frame, 2 mm
        voxels), for ``harvestd``; None when it is not the estimator or it is off."""
        cfg = self.config
        if cfg.profile != "tea" or cfg.estimator != "harvestd" or cfg.surroundings_m <= 0:
            return None
        around, _ = patch_points(
            depth_m,
            frame.intrinsics,
            inst.box,
            pts.mean(axis=0),
            cfg.surroundings_m,
            cfg.depth_range_m,
            None,
            inst.mask,
        )
        return voxel_down(around, 0.002)

    def _too_wide(self, inst: Instance, pts: np.ndarray, frame: RGBDFrame) -> bool:
        """Whether ``inst``'s box spans more than ``pipeline.max_extent_m`` (or the
        profile's) at the median depth of its points: no one organ (said once)."""
        K, limit = frame.intrinsics, self.config.extent_limit_m
        if limit is None:
            return False
        x0, y0, x1, y1 = inst.box
        z = float(np.median(pts[:, 2]))
        extent = max((x1 - x0) / K.fx, (y1 - y0) / K.fy) * z
        if extent <= limit:
            return False
        if not self._warned_wide:
            self._warned_wide = True
            _log.warning(
                "%s: an instance (%s %.2f, box %s) spans %.2f m at %.2f m, more than "
                "pipeline.max_extent_m (%.2f m): not posed, counted in poses_rejected (a mask "
                "of more than one %s; said once)",
                self.config.profile,
                inst.class_name,
                inst.score,
                inst.box,
                extent,
                z,
                limit,
                {"tea": "shoot", "flower": "flower", "corn": "leaf"}[self.config.profile],
            )
        return True

    def forget_views(self) -> None:
        """Empty the fusion window: the scene changed (a pick took a shoot), and the
        views taken before show what is no longer there. Not while ``process`` runs."""
        self.window.reset()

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
            fp = cfg.flying_pixels
            if fp.min_support > 0:  # after segmentation: the segmenter sees the depth as it came
                depth_m = depth_m.copy()
                depth_m[flying_pixels(depth_m, fp.tol_m, fp.tol_rel, fp.min_support)] = np.nan
            whole_box = cfg.profile == "corn" and cfg.corn.points_from == "box"
            for inst in instances:
                # corn's seed takes every depth point in the leaf's box, not only its mask's
                src = (
                    Instance(inst.class_name, inst.score, inst.box, np.ones_like(inst.mask))
                    if whole_box
                    else inst
                )
                pts, _ = backproject_instance(depth_m, frame.intrinsics, src, cfg.depth_range_m)
                if len(pts) >= cfg.min_points and not self._too_wide(inst, pts, frame):
                    clouds.append((inst, pts))
                else:
                    self.poses_rejected += 1
        if cfg.fuse.views > 1 and frame.T_world_camera is not None:
            with timer.stage("fuse"):
                fused = self._fused(frame, depth_m, clouds)
        else:
            with timer.stage("isolate"):  # the surroundings are isolated too
                fused = [
                    (inst, pts, 1, self._surroundings(depth_m, frame, inst, pts), None, None, None)
                    for inst, pts in clouds
                ]
        if cfg.profile == "corn":  # the seed evens the points and lets DBSCAN find what is apart
            with timer.stage("clean"):
                fused = [(inst, voxel_down(pts, cfg.corn.voxel_m), *rest) for inst, pts, *rest in fused]
            with timer.stage("estimate"):
                result.targets = self._corn_targets(fused, frame.T_world_camera)
            result.timings_ms = timer.total()
            return result
        with timer.stage("clean"):
            fused = [
                (inst, clean(pts, cfg.voxel_m, cfg.sor.neighbors, cfg.sor.std_ratio), *rest)
                for inst, pts, *rest in fused
            ]
        if cfg.profile == "flower":
            with timer.stage("estimate"):
                # without a pose, "down" is a level camera's guess: the axis is signed
                # away from the camera instead (pipeline.flower.estimate_flower)
                known = frame.T_world_camera is not None
                result.targets = self._flower_targets(fused, down if known else None)
            result.timings_ms = timer.total()
            return result
        posed: list[_Posed] = []
        with timer.stage("estimate"):
            harvestd = harvestd_params(cfg)
            window_seen = window_seen_through(self.window, cfg) if cfg.estimator == "harvestd" else None
            for inst, pts, n_views, around, agreement, pieces, T_wc in fused:
                if len(posed) >= cfg.max_targets:
                    break
                if len(pts) < max(cfg.min_points, 10):
                    self.poses_rejected += 1
                    continue
                free = self._seen_through(window_seen, depth_m, frame, T_wc)
                # a fused pose's score reads the mean of its views' detection scores
                risk, score = (self.risk, inst.score)
                if pieces is not None:
                    risk, score = self.risk_fused, views_score(pieces)
                pose, info = estimate_pose(
                    cfg.estimator, pts, down, cfg.pick_offset_m, around, harvestd, free, risk, score
                )
                posed.append(_Posed(inst, pts, n_views, agreement, pieces, T_wc, pose, info))
        if any(p.pieces is not None for p in posed):
            with timer.stage("views"):  # each view's own pose of the fused shoots
                for p in posed:
                    if p.pieces is None:
                        continue
                    R_wc = p.T_wc[:3, :3]
                    line = tuple(to_world(np.stack([p.pose.axis_point, p.pose.stem_point]), p.T_wc))
                    axis, spread = view_check(p.pieces, R_wc @ p.pose.axis, cfg, window_seen, line, p.info)
                    if axis is not None:  # the views agree, and not with the fused cloud
                        p.pose = with_axis(p.pose, R_wc.T @ axis, p.pts, cfg.pick_offset_m)
                    p.checked = (spread, axis is not None)
        with timer.stage("estimate"):
            result.targets = [self._target(p, down) for p in posed]
        result.timings_ms = timer.total()
        return result
