"""``harvestd eval tea``: the tea seed's pose-error tables (its Tables 5 and 6) for every
tea pose method side by side, on a fixed simulated benchmark.

For each scene seed the simulated camera (sensor noise of ``--sensor``, D405 by
default) takes ``--views`` views on an arc round the row (the middle view is the
camera's static view, 0.30 m above the row tilted 20 deg; the others 40 deg of
azimuth apart at the same distance and elevation); each frame carries the pose an arm
would report (``--pose-noise-mm`` / ``--pose-noise-deg`` make it wrong). Instance masks
are the ground truth's (``--masks gt``) or the configured segmenter's (``--masks
model``: ``make_segmenter(pipeline.segmenter)``, each instance matched to a true shoot
by mask IoU >= 0.5, one to one, best first). The pipeline section is the embedded
default's, or that of the service config ``--config`` names. Its own stages do the
rest: flying-pixel rejection and isolation, the
:class:`~pipeline.fuse.FusionWindow` (world frame with the reported poses,
association across views by 3D proximity; with ``--icp`` each view registered to the
window before association, or with ``--icp-scope patch`` each shoot's local patch to its
track after it),
cleaning (voxel + SOR as configured). Every method of
:data:`pipeline.tea.METHODS` then estimates the pose line of the same fused clouds;
``harvestd`` also reads the shoot's fused surroundings (the depth points within
``surroundings_m`` that are not its own), as it does in the pipeline.

A shoot is in the benchmark when the simulator labels it in at least one view (seen
by >= 30 pixels); it is posed when a track of the fusion is matched to it and its
cleaned cloud has enough points; ``recall`` is posed / shoots. Errors against the
simulator's keypoints: the directed angle (Eq. 18) and the line-to-line distance
(Eq. 19), as max, mean, median and median absolute deviation (Eqs. 20-21) with a
bootstrap 95 % interval of the mean (``pipeline.metrics.summarize``).

Beside the seed's figures, each method's C and picking point (``pipeline.pick_offset_m``
up the line from C, as the pipeline publishes it) against the true ones, and the picks
farther than the simulator's cutter reaches (``CUT_RADIUS_M``) from the true stem:
Eq. 19 does not see C moved along the line. The fusion's tracks that are no shoot's
own (a shoot's second track, a track whose pieces matched no shoot) are posed too and
counted with what the arm would take of them (``extra_targets``): the pipeline
publishes them as targets.

Scenarios reproduce the seed's failure cases (its Figs. 12-13) by taking depth away
from the shoots in every view: ``stem-missing`` (no depth on any stem),
``partial`` (about half of each bud and each leaf gone, cut by a random line),
``far`` (shoots 0.6x the size, camera 0.40 m above the row).

``--look-again`` gives each shoot whose harvestd pose wants it
(:func:`pipeline.plan.wants_look_again`: its stem continued down the bud's axis, or not
trusted) one more view, where :func:`pipeline.plan.look_again_pose` puts it from the
pose and the reported poses of the views that saw the shoot (opposite them, at
``--look-again-elevation``, looking at C): the simulator renders it there
(:meth:`~sim_drivers.camera.SimCamera.look_from`), and the shoot is fused again from its
scene's views and that one. Every method poses the new cloud; the other shoots are
as they were (docs/tea-pose.md, "Looking again").

``--scene FILE`` renders another crop: tea scene parameters (stem, bud and leaf sizes,
the stems' lean, ...; :class:`~sim_drivers.tea.TeaSceneParams`) over the profile's, to
see what harvestd's priors, set from that crop or left at the defaults, make of it
(docs/tea-pose.md, "Set harvestd for your crop").

Scene seeds :data:`EVAL_SEED` up are used by nothing else (harvestd's parameters
were chosen on seeds 0-17; the tests use 31-34 and the method benchmark 100-111).
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pipeline.clean import clean, voxel_down
from pipeline.config import FuseConfig, PipelineConfig
from pipeline.core import harvestd_params, view_check, warn_foreign_masks, window_seen_through
from pipeline.fuse import FusionWindow, ViewPiece, agreement, patch_points
from pipeline.instances import Instance
from pipeline.isolate import backproject_instance, flying_pixels
from pipeline.metrics import ErrorSummary, angle_error_deg, line_distance, summarize
from pipeline.pose_risk import PoseRisk, load_configured, pose_figures, views_score
from pipeline.tea import METHODS, estimate, stem_seen, to_tea_pose, with_axis
from service.config import load as load_config
from sim_drivers.harvest import CUT_RADIUS_M, distance_to_stem, picking_point

#: first scene seed of the benchmark
EVAL_SEED = 2000
#: scenes in the default benchmark (18 shoots each)
EVAL_SCENES = 12
SCENARIOS = ("none", "stem-missing", "partial", "far")
#: the seed's Tables 5 and 6 for its own method and its baseline (for the printout)
SEED_TABLES = {
    "angle_deg": {"pso-wls": (7.76, 3.41, 3.69, 1.42), "lsq": (20.97, 10.58, 10.06, 2.90)},
    "distance_mm": {"pso-wls": (8.60, 2.83, 2.57, 0.81), "lsq": (19.75, 7.15, 6.69, 1.99)},
}
STEM, BUD, LEAF = 1, 2, 3
#: a model mask "holds a neighbour" when more than this share of its pixels are not its
#: shoot's and most of those are another shoot's (summed over the shoot's views)
MERGED_FOREIGN_SHARE = 0.10


@dataclass
class MaskPixels:
    """How a segmenter's masks of one true shoot cover it, summed over the views where a
    mask was matched to it (``--masks model``): pixel counts against the simulator's
    instance and part images."""

    views: int = 0
    area: int = 0  # mask pixels
    shoot: int = 0  # the shoot's own pixels in view (any part)
    shoot_found: int = 0  # ... inside the mask
    stem: int = 0  # the shoot's stem pixels in view
    stem_found: int = 0  # ... inside the mask
    other_shoots: int = 0  # mask pixels on another shoot
    rest: int = 0  # mask pixels on anything else (canopy, branches, soil, nothing)

    def add(self, other: MaskPixels) -> None:
        for k, v in asdict(other).items():
            setattr(self, k, getattr(self, k) + v)

    @property
    def foreign(self) -> int:
        return self.other_shoots + self.rest

    @property
    def merged(self) -> bool:
        """The mask holds part of a neighbouring shoot: more than
        :data:`MERGED_FOREIGN_SHARE` of it foreign, most of that another shoot's."""
        return self.foreign > MERGED_FOREIGN_SHARE * self.area and self.other_shoots > self.rest


def mask_pixels(inst: Instance, shoot: int, ids: np.ndarray, parts: np.ndarray) -> MaskPixels:
    """:class:`MaskPixels` of one instance mask matched to true shoot ``shoot`` (one view);
    ``ids`` and ``parts`` the view's instance-id and part-id images (0: no shoot)."""
    own = ids == shoot
    stem = own & (parts == STEM)
    x0, y0, x1, y1 = inst.box
    m = inst.mask
    i, own_in = ids[y0:y1, x0:x1][m], own[y0:y1, x0:x1][m]
    return MaskPixels(
        views=1,
        area=int(m.sum()),
        shoot=int(own.sum()),
        shoot_found=int(own_in.sum()),
        stem=int(stem.sum()),
        stem_found=int(stem[y0:y1, x0:x1][m].sum()),
        other_shoots=int(np.count_nonzero((i > 0) & ~own_in)),
        rest=int(np.count_nonzero(i == 0)),
    )


@dataclass(frozen=True)
class Benchmark:
    """What a run measures; ``asdict`` of it is the JSON's ``benchmark`` object."""

    seed: int = EVAL_SEED
    scenes: int = EVAL_SCENES
    views: int = 3
    masks: str = "gt"
    sensor: str = "d405"
    scenario: str = "none"
    pose_noise_mm: float = 0.0
    pose_noise_deg: float = 0.0
    icp: bool = False
    #: ``view``: one registration per view; ``patch``: one per shoot (``IcpConfig.scope``)
    icp_scope: str = "view"
    #: where the errors are taken: ``world`` (the truth's frame: a wrong reported pose of
    #: the first view counts); ``camera``: each shoot's last view's, as the pipeline
    #: publishes it (the fused line taken back with the pose its own points went out
    #: with, the truth with that view's true pose). The same with exact poses
    frame: str = "world"
    #: ``configured``: ``PipelineConfig().segmenter``; or a segmenter type with its defaults
    segmenter: str = "configured"
    view_spacing_deg: float = 40.0
    #: the views' tilt from straight down, degrees; None: the profile's (20)
    tilt_deg: float | None = None
    #: image size; None: the sensor's mode nearest 848 px wide (the D405's 848x480)
    width: int | None = None
    height: int | None = None
    #: a service config whose ``pipeline`` section (and ``arm_client.min_mask_agreement``,
    #: ``max_view_spread_deg``)
    #: the run uses; None: the embedded default. Views and ICP come from the benchmark
    config: str | None = None
    #: the simulated crop: tea scene parameters (``TeaSceneParams``, docs/simulator.md)
    #: over the profile's (and over ``far``'s sizes); empty: the profile's own
    scene: dict[str, Any] = field(default_factory=dict)
    #: one more view, planned from the pose (``pipeline.plan.look_again_pose``), for each
    #: shoot whose stem harvestd continued or does not trust
    look_again: bool = False
    #: that view's elevation above C's horizontal plane, degrees
    look_again_elevation_deg: float = 45.0


@dataclass
class FusedShoot:
    """One true shoot's fused cloud (world frame) as the pipeline built it."""

    seed: int
    shoot: int
    points: np.ndarray  # (N, 3) raw fused points, world
    D: np.ndarray  # (3,) truth, world
    direction: np.ndarray  # (3,) truth D->C, world
    n_views: int
    C: np.ndarray  # (3,) truth, world
    surroundings: np.ndarray | None = None  # (M, 3) world: depth points round the shoot, not its own
    #: the simulator saw its stem in at least one view (tea_Y or tea_I there, not tea_V)
    stem_seen: bool = True
    #: the share of its fused points the views' masks agreed on (the mask vote), or None
    mask_agreement: float | None = None
    #: (K, 3) world: the fused points the mask vote took out (None: no vote)
    voted_out: np.ndarray | None = None
    #: (J, 3) world: those of ``voted_out`` the point vote kept, gone with their view's
    #: whole piece (``mask_vote.piece_drop_share``; None: no vote)
    piece_dropped: np.ndarray | None = None
    #: the track's pieces (each view's points and surroundings, world), which the pipeline
    #: poses one by one for ``quality.view_spread_deg``; None with one view
    pieces: list[ViewPiece] | None = None
    #: world points -> how many of the scene's views saw through each (the pipeline's
    #: ``see_through`` test, with its config); None: off
    seen_through: Callable[[np.ndarray], np.ndarray] | None = None
    #: how the segmenter's masks covered it (``--masks model``); None: ground-truth masks
    mask_pixels: MaskPixels | None = None
    #: the segmenter's confidence in its instance where one view saw it (ground-truth
    #: masks: 1.0), for ``quality.pose_risk``; None with several views
    det_score: float | None = None
    #: ``--look-again`` gave it one more view, planned from its pose (pipeline.plan)
    looked_again: bool = False
    #: (K, 3) truth, world: its stem's centre line from C up (None: not known)
    stem_axis: np.ndarray | None = None
    #: (3,) truth, world: its picking point, ``pipeline.pick_offset_m`` up that line
    #: from C (:func:`sim_drivers.harvest.picking_point`; None: not known)
    pick: np.ndarray | None = None
    #: None: the track the benchmark took for its shoot; else a track it did not take,
    #: which the pipeline publishes too: ``"duplicate"`` (another track of ``shoot``) or
    #: ``"unmatched"`` (no piece matched a shoot; ``shoot`` 0, the truth NaN)
    extra: str | None = None
    #: (extras) every stem of its scene, (K, 3) centre lines, in its world
    scene_stems: list[np.ndarray] | None = None

    @property
    def risk_det_score(self) -> float | None:
        """The detection score its ``quality.pose_risk`` reads, as the pipeline's: its
        own with one view, its views' mean when fused."""
        return self.det_score if self.pieces is None else views_score(self.pieces)

    def view_checked(
        self, line: Any, cfg: PipelineConfig
    ) -> tuple[np.ndarray, np.ndarray | None, float | None]:
        """Its harvestd ``line``'s direction as the pipeline publishes it, after the view
        check of a fused shoot (``cfg`` poses the views, with harvestd), with the
        check's ``(axis, spread)`` (None, None: one view)."""
        if self.pieces is None:
            return line.direction, None, None
        ends = (line.point, line.stem_point)
        axis, spread = view_check(self.pieces, line.direction, cfg, self.seen_through, ends, line.info)
        return (line.direction if axis is None else axis), axis, spread


def camera_config(b: Benchmark, seed: int) -> dict[str, Any]:
    """The ``sim`` camera of one benchmark scene."""
    path = {
        "type": "arc",
        "n_views": b.views,
        "span_deg": b.view_spacing_deg * (b.views - 1),
        "pose_noise_m": b.pose_noise_mm * 1e-3,
        "pose_noise_deg": b.pose_noise_deg,
    }
    width, height = b.width, b.height
    if width is None or height is None:
        from sim_drivers.sensors import sensor_models

        model = sensor_models().get(b.sensor)
        modes = sorted(model.modes) if model else [(848, 480)]
        width, height = min(modes, key=lambda m: abs(m[0] - 848))
    cfg: dict[str, Any] = {
        "seed": seed,
        "sensor": b.sensor,
        "width": width,
        "height": height,
        "realtime": False,
        "path": path,
    }
    if b.tilt_deg is not None:
        cfg["tilt_deg"] = b.tilt_deg
    if b.scenario == "far":
        cfg["camera_height_m"] = 0.40
        cfg["scene"] = {
            "stem_length_mm": [9.0, 24.0],
            "stem_diameter_mm": [1.5, 2.0],
            "bud_length_mm": [9.0, 15.0],
            "bud_diameter_mm": [2.5, 3.6],
            "leaf_length_mm": [15.0, 27.0],
            "leaf_width_mm": [7.0, 13.0],
        }
    if b.scene:
        cfg["scene"] = {**cfg.get("scene", {}), **b.scene}
    return cfg


def apply_scenario(scenario: str, depth_m: np.ndarray, truth: Any, rng: np.random.Generator) -> None:
    """Take depth away from the shoots for a failure scenario, in place (NaN)."""
    inst, part = truth.instance_ids, truth.part_ids
    if scenario == "stem-missing":
        depth_m[(inst > 0) & (part == STEM)] = np.nan
    elif scenario == "partial":
        v, u = np.nonzero((inst > 0) & ((part == BUD) | (part == LEAF)))
        theta = rng.uniform(0, 2 * np.pi, inst.max() + 1)
        k = inst[v, u]
        s = u * np.cos(theta[k]) + v * np.sin(theta[k])
        group = k * 4 + part[v, u]  # one cut per bud and per leaf
        mean = np.bincount(group, s, minlength=group.max() + 1) / np.maximum(np.bincount(group), 1)
        gone = s > mean[group]
        depth_m[v[gone], u[gone]] = np.nan


def truth_instances(truth: Any) -> list[tuple[Instance, int]]:
    """Ground-truth masks of the labelled shoots of a view, with their shoot ids."""
    from scipy.ndimage import find_objects

    boxes = find_objects(truth.instance_ids)
    out = []
    for t in truth.labelled():
        sl = boxes[t.instance_id - 1]
        box = (sl[1].start, sl[0].start, sl[1].stop, sl[0].stop)
        out.append((Instance(t.class_name, 1.0, box, truth.instance_ids[sl] == t.instance_id), t.instance_id))
    return out


def match_instances(instances: list[Instance], truth: Any, min_iou: float = 0.5) -> list[int | None]:
    """The true shoot each predicted instance is (mask IoU >= ``min_iou``, one to one,
    best first) among the view's labelled shoots; None for the others."""
    ids = truth.instance_ids
    labelled = {t.instance_id for t in truth.labelled()}
    area = np.bincount(ids.ravel(), minlength=len(truth.targets) + 1)
    pairs = []
    for i, inst in enumerate(instances):
        x0, y0, x1, y1 = inst.box
        inter = np.bincount(ids[y0:y1, x0:x1][inst.mask], minlength=len(area))
        for k in np.flatnonzero(inter[1:]) + 1:
            if int(k) in labelled:
                iou = inter[k] / (inst.area + area[k] - inter[k])
                if iou >= min_iou:
                    pairs.append((float(iou), i, int(k)))
    out: list[int | None] = [None] * len(instances)
    taken: set[int] = set()
    for _, i, k in sorted(pairs, reverse=True):
        if out[i] is None and k not in taken:
            out[i] = k
            taken.add(k)
    return out


@dataclass
class _View:
    """What one view of a scene gives the fusion window: ``add_view``'s arguments, and
    what the truth says of it."""

    args: tuple
    true_pose: np.ndarray
    shoots: set[int]  # the shoots the simulator labels in it
    stem_seen: set[int]  # ... and of those, the ones whose stem it shows (not tea_V)


def _view(
    b: Benchmark,
    seed: int,
    seq: int,
    frame: Any,
    truth: Any,
    pcfg: PipelineConfig,
    segmenter: Any,
    pixels: dict[int, MaskPixels] | None,
) -> _View:
    """One view's instance clouds as the pipeline isolates them (ground-truth or
    segmenter masks), with their surroundings and, with ICP, patches; ``pixels`` (model
    masks) gathers how the masks cover each shoot."""
    depth_m = frame.depth_m()
    apply_scenario(b.scenario, depth_m, truth, np.random.default_rng([seed, seq, 0x7EA]))
    if b.masks == "gt":
        pairs = truth_instances(truth)
    else:
        found = segmenter.segment(frame.color, depth_m)
        pairs = list(zip(found, match_instances(found, truth), strict=True))
        for inst, key in pairs:
            if key is not None and pixels is not None:
                pixels.setdefault(key, MaskPixels()).add(
                    mask_pixels(inst, key, truth.instance_ids, truth.part_ids)
                )
    fp = pcfg.flying_pixels
    if fp.min_support > 0:  # as Pipeline.process: after segmentation, before isolation
        depth_m[flying_pixels(depth_m, fp.tol_m, fp.tol_rel, fp.min_support)] = np.nan
    clouds, keys = [], []
    for inst, key in pairs:
        pts, _ = backproject_instance(depth_m, frame.intrinsics, inst, pcfg.depth_range_m)
        if len(pts) >= pcfg.min_points:
            clouds.append((inst, pts))
            keys.append(key)
    around = [
        voxel_down(
            patch_points(
                depth_m,
                frame.intrinsics,
                i.box,
                p.mean(axis=0),
                pcfg.surroundings_m,
                pcfg.depth_range_m,
                None,
                i.mask,
            )[0],
            0.002,
        )
        if pcfg.surroundings_m > 0
        else None
        for i, p in clouds
    ]
    patches = None
    if b.icp:
        radius = pcfg.fuse.icp.patch_radius_m
        patches = [
            patch_points(depth_m, frame.intrinsics, i.box, p.mean(axis=0), radius, pcfg.depth_range_m)[0]
            for i, p in clouds
        ]
    args = (
        [p for _, p in clouds],
        frame.T_world_camera,
        keys,
        patches,
        None,
        around,
        depth_m,
        frame.intrinsics,
        [(i.box, i.mask) for i, _ in clouds],
        [i.score for i, _ in clouds],
    )
    labelled = truth.labelled()
    return _View(
        args,
        truth.T_world_camera,
        {t.instance_id for t in labelled},
        {t.instance_id for t in labelled if t.class_name != "tea_V"},
    )


def _window(b: Benchmark, pcfg: PipelineConfig, views: list[_View]) -> FusionWindow:
    """A fusion window (the pipeline's, ``b``'s ICP) that took ``views`` in order."""
    icp = pcfg.fuse.icp.model_copy(update={"enabled": b.icp, "scope": b.icp_scope})
    window = FusionWindow(FuseConfig(**{**pcfg.fuse.model_dump(), "views": len(views), "icp": icp}))
    for v in views:
        window.add_view(*v.args)
    return window


def _fused_shoots(
    b: Benchmark,
    seed: int,
    targets: Any,
    window: FusionWindow,
    views: list[_View],
    pcfg: PipelineConfig,
    pixels: dict[int, MaskPixels],
    only: int | None = None,
    extras: list[FusedShoot] | None = None,
) -> list[tuple[FusedShoot, Any]]:
    """Each true shoot's fused cloud (``only``: that shoot's alone), from the track
    with the most points among those whose pieces most often matched it; with the track.
    ``extras`` (a list; not with ``only``) gets the window's other tracks, which the
    pipeline publishes as targets too: a shoot's other tracks (``extra="duplicate"``,
    with that shoot's truth) and those none of whose pieces matched a shoot
    (``"unmatched"``: a false detection, or a mask of IoU < 0.5 with every shoot; truth
    NaN); each with the scene's stems (``scene_stems``)."""
    best: dict[int, tuple[int, Any]] = {}
    rest: list[tuple[int | None, Any]] = []
    for track in window.tracks.values():
        votes = Counter(p.key for p in track.pieces if p.key is not None)
        if not votes:
            rest.append((None, track))
            continue
        k = votes.most_common(1)[0][0]
        if only is not None and k != only:
            continue
        n = sum(len(p.points) for p in track.pieces)
        if k not in best:
            best[k] = (n, track)
        elif n > best[k][0]:
            rest.append((k, best[k][1]))
            best[k] = (n, track)
        else:
            rest.append((k, track))
    free = window_seen_through(window, pcfg)
    stem_seen = set().union(*(v.stem_seen for v in views))

    def fused(k: int | None, track: Any, extra: str | None = None) -> FusedShoot:
        raw, votes = track.points(), window.votes(track.track_id)
        point, keep = (None, None) if votes is None else votes  # the point vote, what stays
        points = raw if keep is None else raw[keep]
        # the truth in the world the fused cloud is in: as is, or (frame camera) as the
        # track's last view saw it, moved out with the pose that view's points went with
        M = np.eye(4)
        if b.frame == "camera":
            last = track.pieces[-1]
            M = last.T_world_camera @ np.linalg.inv(views[last.view].true_pose)
        move = lambda x: x @ M[:3, :3].T + M[:3, 3]  # noqa: E731
        nan = np.full(3, np.nan)
        kp = None if k is None else targets[k - 1].keypoints
        fs = FusedShoot(
            seed,
            0 if k is None else k,
            points,
            nan if kp is None else move(kp.D),
            nan if kp is None else M[:3, :3] @ kp.direction,
            track.n_views,
            nan if kp is None else move(kp.C),
            track.surroundings(),
            k in stem_seen,
            agreement(point),
            None if keep is None else raw[~keep],
            None if keep is None else raw[point & ~keep],
            track.pieces if len(track.pieces) > 1 else None,
            free,
            (pixels.get(k, MaskPixels()) if k is not None else None) if b.masks == "model" else None,
            track.pieces[0].score if len(track.pieces) == 1 else None,
        )
        if k is not None:
            fs.stem_axis = move(targets[k - 1].stem_axis)
            fs.pick = picking_point(fs.stem_axis, pcfg.pick_offset_m)
        if extra is not None:
            fs.extra, fs.scene_stems = extra, [move(g.stem_axis) for g in targets]
        return fs

    if extras is not None and only is None:
        extras += [fused(k, track, "unmatched" if k is None else "duplicate") for k, track in rest]
    return [(fused(k, track), track) for k, (_, track) in sorted(best.items())]


def _look_again(
    b: Benchmark,
    seed: int,
    cam: Any,
    fused: list[tuple[FusedShoot, Any]],
    views: list[_View],
    pcfg: PipelineConfig,
    segmenter: Any,
    pixels: dict[int, MaskPixels],
) -> list[FusedShoot]:
    """``--look-again``: each shoot whose harvestd pose :func:`pipeline.plan.wants_look_again`
    takes one more view (:func:`pipeline.plan.look_again_pose` from its C and the
    reported poses of the views that saw it, rendered where the arm was sent), fused
    with the scene's views; the others as they were."""
    from pipeline.plan import look_again_pose, wants_look_again

    up = np.array([0.0, 0.0, 1.0])
    hp = harvestd_params(pcfg)
    out = []
    extra = b.views  # the planned views' frame numbers follow the path's
    for s, track in fused:
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        if len(pts) < max(pcfg.min_points, 10):
            out.append(s)
            continue
        line = estimate("harvestd", pts, up, canopy=s.surroundings, seen_through=s.seen_through, **hp)
        seen = stem_seen(
            line.info.get("stem_length_m", 0.0),
            pcfg.min_stem_length_m,
            line.info.get("c_to_b_m"),
            pcfg.min_c_to_b_m,
        )
        if not wants_look_again(line.info, bool(seen)):
            out.append(s)
            continue
        eyes = np.array([p.T_world_camera[:3, 3] for p in track.pieces])
        T = look_again_pose(line.stem_point, eyes, up, b.look_again_elevation_deg)
        frame, truth = cam.look_from(T, extra)
        extra += 1
        more = [*views, _view(b, seed, frame.seq, frame, truth, pcfg, segmenter, None)]
        again = _fused_shoots(b, seed, cam.scene.targets, _window(b, pcfg, more), more, pcfg, pixels, s.shoot)
        if again:
            again[0][0].looked_again = True
            out.append(again[0][0])
        else:  # the new view's piece took the track elsewhere: keep what the views gave
            out.append(s)
    return out


def scene_shoots(
    b: Benchmark, seed: int, pcfg: PipelineConfig, segmenter: Any, extras: list[FusedShoot] | None = None
) -> tuple[list[FusedShoot], int]:
    """Every true shoot's fused cloud in one scene, and how many shoots it has;
    ``extras`` (a list) gets the scene's other tracks (:func:`_fused_shoots`)."""
    from sim_drivers.camera import SimCamera

    cam = SimCamera(**camera_config(b, seed))
    pixels: dict[int, MaskPixels] = {}  # shoot -> its model masks' coverage, over the views
    views = [
        _view(b, seed, seq, cam.frame_at(seq), cam.ground_truth(seq), pcfg, segmenter, pixels)
        for seq in range(b.views)
    ]
    n_shoots = len(set().union(*(v.shoots for v in views)))
    fused = _fused_shoots(
        b, seed, cam.scene.targets, _window(b, pcfg, views), views, pcfg, pixels, extras=extras
    )
    if b.look_again:
        return _look_again(b, seed, cam, fused, views, pcfg, segmenter, pixels), n_shoots
    return [s for s, _ in fused], n_shoots


def measure(
    fused: list[FusedShoot],
    pcfg: PipelineConfig,
    risk: PoseRisk | None = None,
    risk_fused: PoseRisk | None = None,
    methods: tuple[str, ...] = METHODS,
) -> tuple[dict[str, dict], int]:
    """Per method: per-shoot angle (deg), distance (mm) and time (ms) arrays on the
    same cleaned clouds; and how many shoots had a cloud to pose. ``risk``,
    ``risk_fused``: the scores of the pipeline's ``quality.pose_risk`` for harvestd's
    one-view and fused shoots (None: none). An ``extra`` track's errors are those
    against its shoot (a duplicate) or NaN (unmatched), and ``stem_nearest_mm`` how far
    its picking point is from the nearest stem of its scene."""
    up = np.array([0.0, 0.0, 1.0])
    harvestd = harvestd_params(pcfg)
    own = pcfg.model_copy(update={"estimator": "harvestd"})
    clouds = []
    for s in fused:
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        if len(pts) >= max(pcfg.min_points, 10):
            clouds.append((s, pts))
    seen = np.array([s.stem_seen for s, _ in clouds], dtype=bool)
    out = {}
    for method in methods:
        ang, dist, ms, stem, c_to_b, spread, turned, hidden, risky = [], [], [], [], [], [], [], [], []
        c_mm, pick_mm, cuts, nearest = [], [], [], []
        for s, pts in clouds:
            t0 = time.perf_counter()
            extra = (
                {"canopy": s.surroundings, "seen_through": s.seen_through, **harvestd}
                if method == "harvestd"
                else {}
            )
            line = estimate(method, pts, up, **extra)
            ms.append(1e3 * (time.perf_counter() - t0))
            direction, axis, views = line.direction, None, None
            score = None
            if method == "harvestd":  # the pipeline's view check and quality.pose_risk
                direction, axis, views = s.view_checked(line, own)
                score = risk if s.pieces is None else risk_fused
            turned.append(axis is not None)
            hidden.append("hidden_turned_deg" in line.info)
            risky.append(
                np.nan if score is None else score.risk(pose_figures(line, pts, up, s.risk_det_score))
            )
            spread.append(views)
            known = bool(np.isfinite(s.direction).all())  # not an unmatched track
            ang.append(float(angle_error_deg(direction, s.direction)) if known else np.nan)
            d_mm = 1e3 * float(line_distance(line.point, direction, s.D, s.direction)) if known else np.nan
            dist.append(d_mm)
            # C and the picking point as the pipeline publishes them (with_axis where the view
            # check turned the line about D)
            pose = to_tea_pose(line, pcfg.pick_offset_m)
            if axis is not None:
                pose = with_axis(pose, axis, pts, pcfg.pick_offset_m)
            C, pick = pose.stem_point, pose.pick_point
            c_mm.append(1e3 * float(np.linalg.norm(C - s.C)) if known else np.nan)
            stems = s.scene_stems or []
            nearest.append(1e3 * min((distance_to_stem(a, pick) for a in stems), default=np.nan))
            pick_mm.append(np.nan if s.pick is None else 1e3 * float(np.linalg.norm(pick - s.pick)))
            cuts.append(s.stem_axis is not None and distance_to_stem(s.stem_axis, pick) <= CUT_RADIUS_M)
            stem.append(line.info.get("stem_length_m", np.nan))
            c_to_b.append(line.info.get("c_to_b_m", np.nan))
        out[method] = {
            "angle_deg": np.array(ang),
            "distance_mm": np.array(dist),
            "time_ms": np.array(ms),
            # how far its C and its picking point are from the true ones (Eq. 19's distance
            # does not see C moved along the line), and whether the simulator's cutter there
            # would cut the shoot (its stem's centre line within CUT_RADIUS_M)
            "c_mm": np.array(c_mm, dtype=np.float64),
            "pick_mm": np.array(pick_mm, dtype=np.float64),
            "pick_cuts": np.array(cuts, dtype=bool),
            # (extra tracks) the picking point's distance to the nearest stem of its scene
            "stem_nearest_mm": np.array(nearest, dtype=np.float64),
            "extra": np.array([s.extra or "" for s, _ in clouds]),
            "stem_seen": seen,
            "mask_agreement": np.array(
                [np.nan if s.mask_agreement is None else s.mask_agreement for s, _ in clouds], float
            ),
            # the method's own verdict (harvestd): the pipeline's quality.stem_seen
            "stem_length_m": np.array(stem, dtype=np.float64),
            "c_to_b_m": np.array(c_to_b, dtype=np.float64),
            # quality.view_spread_deg (multi-view harvestd); NaN: none (one view, or < 2 posed)
            "view_spread_deg": np.array([np.nan if x is None else x for x in spread], dtype=np.float64),
            # the views' own poses agreed, and not with the fused one: their axis was taken
            "axis_from_views": np.array(turned, dtype=bool),
            # a hidden stem's prior that a view saw through, turned out of that space
            "hidden_turned": np.array(hidden, dtype=bool),
            # quality.pose_risk (harvestd); NaN: none
            "pose_risk": np.array(risky, dtype=np.float64),
            # --look-again gave it one more view
            "looked_again": np.array([s.looked_again for s, _ in clouds], dtype=bool),
            # its model masks held part of a neighbouring shoot (MaskPixels.merged); gt: False
            "merged": np.array([s.mask_pixels is not None and s.mask_pixels.merged for s, _ in clouds], bool),
        }
    return out, len(clouds)


def mask_report(fused: list[FusedShoot], r: dict[str, np.ndarray], arm: np.ndarray) -> dict[str, Any]:
    """``masks`` of the JSON (``--masks model``): how the segmenter's masks of the tracked
    shoots covered them (pixels summed over shoots and views), and harvestd's error on the
    posed shoots whose masks held part of a neighbour (``r`` harvestd's per-shoot arrays,
    ``arm`` those the arm takes) and on the rest."""
    px = MaskPixels()
    for s in fused:
        px.add(s.mask_pixels or MaskPixels())
    merged = r["merged"]
    share = lambda a, b: a / b if b else None  # noqa: E731
    return {
        "views": px.views,
        "shoot_px_found": share(px.shoot_found, px.shoot),
        "stem_px_found": share(px.stem_found, px.stem),
        "foreign_px": share(px.foreign, px.area),
        "foreign_px_other_shoots": share(px.other_shoots, px.foreign),
        "merged_foreign_share": MERGED_FOREIGN_SHARE,
        "merged": _subset(r, merged),
        "not_merged": _subset(r, ~merged),
        "merged_arm_takes": _subset(r, merged & arm),
    }


def _extra_report(
    r: dict[str, np.ndarray],
    tracks: int,
    min_stem_m: float,
    min_agreement: float,
    min_c_to_b_m: float,
    max_view_spread_deg: float | None,
    max_pose_risk: float | None,
) -> dict[str, Any]:
    """``extra_targets`` of the JSON: the fused tracks the benchmark's shoots did not take
    (``r`` harvestd's per-track arrays of the posed ones; ``tracks`` all of them), which
    the pipeline publishes as targets too, and those of them the arm would take (as
    :func:`_method_report`'s ``arm_takes``) with where their picking points are: within
    the cutter's reach of some stem or of none (``cut_nothing``)."""
    kind = r["extra"]
    out: dict[str, Any] = {
        "tracks": tracks,
        "posed": int(len(kind)),
        "unmatched": int(np.count_nonzero(kind == "unmatched")),
        "duplicates": int(np.count_nonzero(kind == "duplicate")),
    }
    takes = np.zeros(len(kind), bool)
    if len(kind):
        takes = _arm_takes(r, min_stem_m, min_agreement, min_c_to_b_m, max_view_spread_deg, max_pose_risk)
    near = r["stem_nearest_mm"][takes]
    out["arm_takes"] = {
        "n": int(np.count_nonzero(takes)),
        "unmatched": int(np.count_nonzero(takes & (kind == "unmatched"))),
        "duplicates": int(np.count_nonzero(takes & (kind == "duplicate"))),
        # no stem of the scene within the cutter's reach of the picking point
        "cut_nothing": int(np.count_nonzero(~(near <= 1e3 * CUT_RADIUS_M))),
        "stem_nearest_mm": (
            {"median": float(np.median(near)), "max": float(np.max(near))} if len(near) else None
        ),
    }
    return out


def _stats(e: ErrorSummary) -> dict[str, Any]:
    return {"max": e.max, "mean": e.mean, "median": e.median, "mad": e.mad, "mean_ci95": list(e.ci95_mean)}


def _method_report(
    r: dict[str, np.ndarray],
    recall: float,
    min_stem_m: float,
    min_agreement: float,
    min_c_to_b_m: float = 0.0,
    max_view_spread_deg: float | None = None,
    max_pose_risk: float | None = None,
) -> dict[str, Any]:
    """One method's entry of the JSON; with no shoot posed (a segmenter that found
    nothing) the statistics are None and ``n`` is 0, so the report still comes out.
    A method that measures the stem (harvestd) also gets ``flagged``: its shoots split
    by its own verdict, as the pipeline publishes it (``quality.stem_seen``), and
    ``arm_takes``: the trusted shoots whose mask agreement (``quality.mask_agreement``,
    multi-view) reaches ``min_agreement`` (the arm client's ``min_mask_agreement``) and
    whose view spread (``quality.view_spread_deg``, multi-view) is at most
    ``max_view_spread_deg`` (the arm client's; None: no limit) and whose pose risk
    (``quality.pose_risk``) is at most ``max_pose_risk`` (likewise) — what the
    arm would act on; ``views_disagree``: the trusted shoots of good agreement that the
    spread alone refuses; ``pose_risky``: those of good agreement and spread that the
    pose risk refuses."""
    n = len(r["angle_deg"])
    empty = {"max": None, "mean": None, "median": None, "mad": None, "mean_ci95": None}
    t = r["time_ms"]
    flagged = {}
    if n and np.isfinite(r["stem_length_m"]).all():
        trusted, agreed, spread_over, risk_over = _verdicts(
            r, min_stem_m, min_agreement, min_c_to_b_m, max_view_spread_deg, max_pose_risk
        )
        flagged = {
            "flagged": {
                "min_stem_length_mm": 1e3 * min_stem_m,
                "min_c_to_b_mm": 1e3 * min_c_to_b_m,
                "stem_seen": _subset(r, trusted),
                "stem_unseen": _subset(r, ~trusted),
                "min_mask_agreement": min_agreement,
                "max_view_spread_deg": max_view_spread_deg,
                "max_pose_risk": max_pose_risk,
                # NaN (no vote, no views posed: one view; no risk: its score off) passes, as the arm
                # client lets it
                "arm_takes": _subset(r, agreed & ~spread_over & ~risk_over),
                "views_disagree": _subset(r, agreed & spread_over),
                "pose_risky": _subset(r, agreed & ~spread_over & risk_over),
            }
        }
    if n and r["axis_from_views"].any():
        # the shoots whose axis the views' consensus gave (multi-view): their errors are in
        # the figures above, as the pipeline publishes them
        flagged["axis_from_views"] = _subset(r, r["axis_from_views"])
    if n and r["hidden_turned"].any():
        flagged["hidden_turned"] = _subset(r, r["hidden_turned"])
    return {
        "n": n,
        "recall": recall,
        "angle_deg": _stats(summarize(r["angle_deg"])) if n else empty,
        "distance_mm": _stats(summarize(r["distance_mm"])) if n else empty,
        # not the seed's: C and the picking point against the true ones, and the picks whose
        # cutter would miss the stem (farther than CUT_RADIUS_M from its centre line)
        "c_mm": _stats(summarize(r["c_mm"])) if n else empty,
        "pick_mm": _stats(summarize(r["pick_mm"])) if n else empty,
        "n_pick_misses": int(np.count_nonzero(~r["pick_cuts"])),
        "time_ms": {"median": float(np.median(t)), "p95": float(np.percentile(t, 95))} if n else None,
        "n_angle_over_7.5_deg": int(np.count_nonzero(r["angle_deg"] > 7.5)),
        "by_stem": {
            name: _subset(r, sel) for name, sel in (("seen", r["stem_seen"]), ("hidden", ~r["stem_seen"]))
        },
        **flagged,
    }


def _verdicts(
    r: dict[str, np.ndarray],
    min_stem_m: float,
    min_agreement: float,
    min_c_to_b_m: float,
    max_view_spread_deg: float | None,
    max_pose_risk: float | None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per shoot, as the pipeline and the arm client judge it: trusted (the stem
    verdict), trusted with good mask agreement, view spread over its limit, pose risk over
    its limit. NaN (no vote, no views posed: one view; no risk: its score off) passes, as the arm
    client lets it. The arm takes ``agreed & ~spread_over & ~risk_over`` (:func:`_arm_takes`)."""
    n = len(r["angle_deg"])
    trusted = stem_seen(r["stem_length_m"], min_stem_m, r.get("c_to_b_m"), min_c_to_b_m)
    agreed = trusted & ~(r["mask_agreement"] < min_agreement)
    spread = r.get("view_spread_deg", np.full(n, np.nan))
    spread_over = np.zeros(n, bool) if max_view_spread_deg is None else spread > max_view_spread_deg
    risk = r.get("pose_risk", np.full(n, np.nan))
    risk_over = np.zeros(n, bool) if max_pose_risk is None else risk > max_pose_risk
    return trusted, agreed, spread_over, risk_over


def _arm_takes(r: dict[str, np.ndarray], *limits: Any) -> np.ndarray:
    """Per shoot, whether the arm client takes it: :func:`_verdicts`' (same ``limits``)
    ``agreed & ~spread_over & ~risk_over``."""
    _, agreed, spread_over, risk_over = _verdicts(r, *limits)
    return agreed & ~spread_over & ~risk_over


def _subset(r: dict[str, np.ndarray], sel: np.ndarray) -> dict[str, Any]:
    """Angle statistics of the shoots ``sel`` picks (those whose stem the simulator saw
    in some view, or in none, ...), with their picking points' error (median, max) and
    how many of those would cut nothing."""
    a, pick = r["angle_deg"][sel], r["pick_mm"][sel]
    return {
        "n": int(len(a)),
        "angle_deg": _stats(summarize(a)) if len(a) else None,
        "n_angle_over_7.5_deg": int(np.count_nonzero(a > 7.5)),
        "pick_mm": {"median": float(np.median(pick)), "max": float(np.max(pick))} if len(a) else None,
        "n_pick_misses": int(np.count_nonzero(~r["pick_cuts"][sel])),
    }


def run(b: Benchmark, log: Any = None) -> dict[str, Any]:
    """Run the benchmark; the JSON-ready report (``benchmark``, ``methods``, ``counts``)."""
    if b.scenario not in SCENARIOS:
        raise ValueError(f"--scenario: unknown {b.scenario!r} (available: {', '.join(SCENARIOS)})")
    if b.masks not in ("gt", "model"):
        raise ValueError(f"--masks: expected gt or model, got {b.masks!r}")
    if b.views < 1 or b.scenes < 1:
        raise ValueError(f"--views and --scenes must be >= 1, got {b.views} and {b.scenes}")
    if b.frame not in ("world", "camera"):
        raise ValueError(f"--frame: expected world or camera, got {b.frame!r}")
    if not 0.0 < b.look_again_elevation_deg <= 90.0:
        raise ValueError(f"--look-again-elevation: expected (0, 90] deg, got {b.look_again_elevation_deg}")
    if b.icp_scope not in ("view", "patch"):
        raise ValueError(f"--icp-scope: expected view or patch, got {b.icp_scope!r}")
    if b.scene:  # checked here so that its errors name --scene (SimCamera's say camera.scene)
        from sim_drivers.tea import TeaSceneParams

        TeaSceneParams.from_dict(camera_config(b, b.seed)["scene"], "--scene")
    cfg = load_config(b.config)
    pcfg, min_agreement = cfg.pipeline, cfg.arm_client.min_mask_agreement
    max_spread, max_risk = cfg.arm_client.max_view_spread_deg, cfg.arm_client.max_pose_risk
    segmenter, seg_name = None, "ground truth"
    if b.masks == "model":
        from pipeline.config import ColorSegmenterConfig, YoloSegmenterConfig
        from pipeline.segment import make_segmenter

        named = {"color": ColorSegmenterConfig(), "yolo": YoloSegmenterConfig()}
        if b.segmenter != "configured" and b.segmenter not in named:
            raise ValueError(f"--segmenter: expected configured, color or yolo, got {b.segmenter!r}")
        seg_cfg = named.get(b.segmenter, pcfg.segmenter)
        segmenter = make_segmenter(seg_cfg, "tea")  # as the tea pipeline: its classes only
        seg_name = seg_cfg.type + (f" ({seg_cfg.model})" if hasattr(seg_cfg, "model") else "")
    fuse = pcfg.fuse.for_segmenter(seg_cfg.type if b.masks == "model" else None)
    pcfg = pcfg.model_copy(update={"fuse": fuse})
    # as the pipeline: read before the first frame, and a warning for scores fitted on other masks
    risk, risk_fused = load_configured(pcfg.pose_risk), load_configured(pcfg.pose_risk_fused, fused=True)
    if b.masks == "model":
        warn_foreign_masks(pcfg.model_copy(update={"segmenter": seg_cfg}))
    t0 = time.perf_counter()
    fused: list[FusedShoot] = []
    extras: list[FusedShoot] = []
    n_shoots = 0
    for seed in range(b.seed, b.seed + b.scenes):
        shoots, n = scene_shoots(b, seed, pcfg, segmenter, extras)
        fused += shoots
        n_shoots += n
        if log:
            log(f"scene {seed}: {len(shoots)} of {n} shoots tracked ({time.perf_counter() - t0:.1f} s)")
    results, n_posed = measure(fused, pcfg, risk, risk_fused)
    extra = measure(extras, pcfg, risk, risk_fused, ("harvestd",))[0]["harvestd"]
    methods = {}
    for name, r in results.items():
        methods[name] = _method_report(
            r,
            n_posed / max(n_shoots, 1),
            pcfg.min_stem_length_m,
            min_agreement,
            pcfg.min_c_to_b_m,
            max_spread,
            max_risk,
        )
    masks = None
    h = results.get("harvestd")
    if b.masks == "model" and h is not None and len(h["angle_deg"]):
        takes = _arm_takes(h, pcfg.min_stem_length_m, min_agreement, pcfg.min_c_to_b_m, max_spread, max_risk)
        masks = mask_report(fused, h, takes)
    return {
        "benchmark": {
            **asdict(b),
            "width": camera_config(b, b.seed)["width"],
            "height": camera_config(b, b.seed)["height"],
            "segmenter_used": seg_name,
            "pick_offset_mm": 1e3 * pcfg.pick_offset_m,
            "cut_radius_mm": 1e3 * CUT_RADIUS_M,
        },
        "methods": methods,
        "extra_targets": _extra_report(
            extra, len(extras), pcfg.min_stem_length_m, min_agreement, pcfg.min_c_to_b_m, max_spread, max_risk
        ),
        "counts": {
            "shoots": n_shoots,
            "tracked": len(fused),
            "posed": n_posed,
            "mean_views_per_shoot": float(np.mean([s.n_views for s in fused])) if fused else 0.0,
            "looked_again": sum(s.looked_again for s in fused),
            "seconds": round(time.perf_counter() - t0, 2),
        },
        **({"masks": masks} if masks is not None else {}),
        "_per_shoot": results,
    }


def _crop_value(v: Any) -> str:
    return "-".join(f"{x:g}" for x in v) if isinstance(v, (list, tuple)) else f"{v:g}"


def format_tables(report: dict[str, Any]) -> str:
    """The seed's Tables 5 and 6, one column per method (and the seed's own figures)."""
    b, methods, c = report["benchmark"], report["methods"], report["counts"]
    names = list(methods)
    masks = f"model masks ({b['segmenter']} segmenter)" if b["masks"] == "model" else "gt masks"
    head = (
        f"tea pose: scenes {b['seed']}..{b['seed'] + b['scenes'] - 1}, {b['views']} view(s), "
        f"{masks}, {b['sensor']}, scenario {b['scenario']}"
        + (
            f", pose noise {b['pose_noise_mm']} mm / {b['pose_noise_deg']} deg"
            if b["pose_noise_mm"] or b["pose_noise_deg"]
            else ""
        )
        + (f", ICP ({b.get('icp_scope', 'patch')})" if b["icp"] else "")
        + (", errors in the camera frame" if b.get("frame") == "camera" else "")
        + (
            f", looking again at {b.get('look_again_elevation_deg', 45.0):g} deg elevation"
            if b.get("look_again")
            else ""
        )
        + (
            ", crop " + ", ".join(f"{k} {_crop_value(v)}" for k, v in b["scene"].items())
            if b.get("scene")
            else ""
        )
        + f"\n{c['shoots']} shoots, {c['tracked']} tracked, {c['posed']} posed "
        f"({c['mean_views_per_shoot']:.2f} views per shoot), {c['seconds']:.0f} s"
        + (
            f"\n{c.get('looked_again', 0)} shoots looked at again (one more view each)"
            if b.get("look_again")
            else ""
        )
    )
    lines = [head]
    if not all(methods[n]["n"] for n in names):
        return head + "\nno shoot was posed (recall 0): no tables"
    for key, title, unit in (
        ("angle_deg", "Table 5: angle error", "deg"),
        ("distance_mm", "Table 6: line-to-line distance error", "mm"),
    ):
        lines.append(f"\n{title} ({unit})")
        lines.append(
            f"{'':<14s}" + "".join(f"{n:>12s}" for n in names) + f"{'seed lsq':>12s}{'seed wls':>12s}"
        )
        seed = SEED_TABLES[key]
        for i, stat in enumerate(("max", "mean", "median", "mad")):
            row = "".join(f"{methods[n][key][stat]:12.2f}" for n in names)
            lines.append(f"{stat:<14s}{row}{seed['lsq'][i]:12.2f}{seed['pso-wls'][i]:12.2f}")
        cis = [methods[n][key]["mean_ci95"] for n in names]
        ci = "".join(f"{f'{lo:.2f}-{hi:.2f}':>12s}" for lo, hi in cis)
        lines.append(f"{'mean 95% CI':<14s}{ci}")
    cut_mm = b.get("cut_radius_mm", 10.0)
    lines.append(f"\nthe picking point ({b.get('pick_offset_mm', 5.0):g} mm up from C): error (mm)")
    lines.append(f"{'':<14s}" + "".join(f"{n:>12s}" for n in names))
    for stat in ("max", "mean", "median", "mad"):
        lines.append(f"{stat:<14s}" + "".join(f"{methods[n]['pick_mm'][stat]:12.2f}" for n in names))
    lines.append(f"{'C, median':<14s}" + "".join(f"{methods[n]['c_mm']['median']:12.2f}" for n in names))
    lines.append(
        f"{'misses':<14s}"
        + "".join(f"{methods[n]['n_pick_misses']:12d}" for n in names)
        + f"  (no stem within {cut_mm:g} mm of the picking point)"
    )
    lines.append("")
    lines.append(f"{'n':<14s}" + "".join(f"{methods[n]['n']:12d}" for n in names))
    lines.append(f"{'recall':<14s}" + "".join(f"{methods[n]['recall']:12.3f}" for n in names))
    lines.append(f"{'> 7.5 deg':<14s}" + "".join(f"{methods[n]['n_angle_over_7.5_deg']:12d}" for n in names))
    for part in ("seen", "hidden"):
        subs = [methods[n]["by_stem"][part] for n in names]
        cells = []
        for x in subs:
            a = x["angle_deg"]
            cells.append(f"{a['mean']:.2f}/{a['max']:.1f}" if a else "-")
        lines.append(
            f"{'stem ' + part:<14s}"
            + "".join(f"{c:>12s}" for c in cells)
            + f"  (angle mean/max deg, {subs[0]['n']} shoots)"
        )
    for n in names:
        f = methods[n].get("flagged")
        if not f:
            continue
        stem_mm, c_to_b_mm = f["min_stem_length_mm"], f.get("min_c_to_b_mm", 0.0)
        rule = {
            "stem_seen": f"stem >= {stem_mm:g} mm and C to B >= {c_to_b_mm:g} mm",
            "stem_unseen": f"stem < {stem_mm:g} mm or C to B < {c_to_b_mm:g} mm",
        }
        for verdict in ("stem_seen", "stem_unseen"):
            x = f[verdict]
            a = x["angle_deg"]
            stats = f"mean {a['mean']:.2f}, max {a['max']:.1f} deg" if a else "-"
            lines.append(
                f"{n} says {verdict.replace('_', ' ')} ({rule[verdict]}): {x['n']} shoots, {stats}, "
                f"{x['n_angle_over_7.5_deg']} over 7.5 deg"
            )
        x, out = f["arm_takes"], f.get("views_disagree")
        a = x["angle_deg"]
        stats = f"mean {a['mean']:.2f}, max {a['max']:.1f} deg" if a else "-"
        spread, max_risk = f.get("max_view_spread_deg"), f.get("max_pose_risk")
        limit = "" if spread is None else f", view spread <= {spread:g} deg"
        limit += "" if max_risk is None else f", pose risk <= {max_risk:g}"
        pick = x.get("pick_mm")
        picks = (
            f"; picking point median {pick['median']:.1f}, max {pick['max']:.1f} mm, "
            f"{x['n_pick_misses']} would cut nothing"
            if pick
            else ""
        )
        lines.append(
            f"the arm takes (stem seen, mask agreement >= {f['min_mask_agreement']:g}{limit}): "
            f"{x['n']} shoots, {stats}, {x['n_angle_over_7.5_deg']} over 7.5 deg{picks}"
        )
        if out and out["n"]:
            a = out["angle_deg"]
            lines.append(
                f"  refused for the views' own poses (view spread > {spread:g} deg): {out['n']} shoots, "
                f"mean {a['mean']:.2f}, max {a['max']:.1f} deg, {out['n_angle_over_7.5_deg']} over 7.5 deg"
            )
        risky = f.get("pose_risky")
        if risky and risky["n"]:
            a = risky["angle_deg"]
            lines.append(
                f"  refused for their own figures (pose risk > {max_risk:g}): {risky['n']} shoots, "
                f"mean {a['mean']:.2f}, max {a['max']:.1f} deg, {risky['n_angle_over_7.5_deg']} over 7.5 deg"
            )
        for key, what in (
            ("axis_from_views", "took the axis of its views' agreeing own poses"),
            ("hidden_turned", "turned a hidden stem out of space a view saw through"),
        ):
            sub = methods[n].get(key)
            if sub and sub["n"]:
                a = sub["angle_deg"]
                lines.append(
                    f"{n} {what} on {sub['n']} shoots: mean {a['mean']:.2f}, max {a['max']:.1f} deg, "
                    f"{sub['n_angle_over_7.5_deg']} over 7.5 deg"
                )
    m = report.get("masks")
    if m:
        pct = lambda x: "-" if x is None else f"{100 * x:.1f} %"  # noqa: E731
        lines.append(
            f"model masks ({m['views']} over the views): shoot pixels found {pct(m['shoot_px_found'])}, "
            f"stem pixels {pct(m['stem_px_found'])}; {pct(m['foreign_px'])} of mask pixels not the shoot's "
            f"({pct(m['foreign_px_other_shoots'])} of them another shoot's)"
        )
        cells = []
        for key in ("merged", "merged_arm_takes", "not_merged"):
            x = m[key]
            a = x["angle_deg"]
            over = x["n_angle_over_7.5_deg"]
            stats = f", mean {a['mean']:.2f}, max {a['max']:.1f} deg, {over} over 7.5" if a else ""
            cells.append(f"{x['n']} shoots{stats}")
        limit = 100 * m["merged_foreign_share"]
        lines.append(
            f"harvestd on masks holding part of a neighbour (> {limit:g} % foreign, mostly another "
            f"shoot's): {cells[0]}; the arm takes {cells[1]}; the rest: {cells[2]}"
        )
    x = report.get("extra_targets")
    if x and x["tracks"]:
        t = x["arm_takes"]
        near = t["stem_nearest_mm"]
        where = (
            f": picking points median {near['median']:.1f}, max {near['max']:.1f} mm from the nearest stem, "
            f"{t['cut_nothing']} of them cutting nothing"
            if near
            else ""
        )
        lines.append(
            f"other tracks, published as targets too: {x['tracks']} ({x['duplicates']} a shoot's second "
            f"track, {x['unmatched']} matching no shoot); the arm takes {t['n']} ({t['duplicates']} "
            f"second, {t['unmatched']} matching none){where}"
        )
    lines.append(f"{'ms median':<14s}" + "".join(f"{methods[n]['time_ms']['median']:12.2f}" for n in names))
    return "\n".join(lines)


# --------------------------------------------------------------------------- CLI


def add_parser(evsub: Any) -> None:
    """``harvestd eval tea`` on the ``eval`` sub-command table."""
    p = evsub.add_parser(
        "tea",
        help="tea pose errors of every method (the seed's Tables 5 and 6)",
        description="Render a fixed simulated benchmark, fuse each shoot's views, pose it with "
        f"every tea method ({', '.join(METHODS)}) and print max / mean / median / MAD of the "
        "angle and line-distance errors with n, a bootstrap 95 % interval of the mean and recall.",
    )
    p.add_argument("--views", type=int, default=3, metavar="N", help="views per scene (3)")
    p.add_argument("--masks", choices=("gt", "model"), default="gt", help="ground-truth or segmenter masks")
    p.add_argument(
        "--segmenter",
        choices=("configured", "color", "yolo"),
        default="configured",
        help="segmenter of --masks model: the pipeline's configured one (default), or color / yolo",
    )
    p.add_argument("--sensor", default="d405", help="sensor model (d405)")
    p.add_argument("--seed", type=int, default=EVAL_SEED, metavar="S", help=f"first scene seed ({EVAL_SEED})")
    p.add_argument("--scenes", type=int, default=EVAL_SCENES, metavar="N", help=f"scenes ({EVAL_SCENES})")
    p.add_argument("--scenario", choices=SCENARIOS, default="none", help="a failure case of the seed")
    p.add_argument("--pose-noise-mm", type=float, default=0.0, help="reported-pose error, 1 sigma per axis")
    p.add_argument("--pose-noise-deg", type=float, default=0.0, help="reported-pose error, 1 sigma per axis")
    p.add_argument("--icp", action="store_true", help="register the views when the reported poses are noisy")
    p.add_argument(
        "--icp-scope",
        choices=("view", "patch"),
        default="view",
        help="with --icp: one registration per view (default), or each shoot's patch to its track",
    )
    p.add_argument(
        "--tilt-deg",
        type=float,
        default=None,
        metavar="DEG",
        help="the views' tilt from straight down (the profile's 20 by default; up to 60: more from the side)",
    )
    p.add_argument(
        "--frame",
        choices=("world", "camera"),
        default="world",
        help="errors in the world frame (default), or in each shoot's last view's camera frame, "
        "as the pipeline publishes targets (differs only when the reported poses are wrong)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="a service config: its pipeline section (and arm_client.min_mask_agreement) instead of "
        "the embedded default's; views and ICP still come from the options above",
    )
    p.add_argument(
        "--scene",
        metavar="FILE",
        help="the simulated crop: a YAML mapping of tea scene parameters (stem_length_mm, "
        "bud_length_mm, leaf_splay_deg, ...; docs/simulator.md), or a service config's camera.scene; "
        "over the profile's own (docs/tea-pose.md, 'Set harvestd for your crop')",
    )
    p.add_argument(
        "--look-again",
        action="store_true",
        help="one more view for each shoot whose stem harvestd continued or does not trust, "
        "planned from its pose: from the side opposite the views, looking at C (pipeline.plan)",
    )
    p.add_argument(
        "--look-again-elevation",
        type=float,
        default=45.0,
        metavar="DEG",
        help="with --look-again: that view's elevation above C's horizontal plane (45; 90 is straight down)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the tables")


def cmd_eval_tea(args: argparse.Namespace) -> int:
    """Run ``harvestd eval tea``; 0, or 2 with a one-line error for a bad argument."""
    from service.eval_cli import run_benchmark

    def make(**common: Any) -> Benchmark:
        return Benchmark(
            views=args.views,
            scenario=args.scenario,
            pose_noise_mm=args.pose_noise_mm,
            pose_noise_deg=args.pose_noise_deg,
            icp=args.icp,
            icp_scope=args.icp_scope,
            frame=args.frame,
            tilt_deg=args.tilt_deg,
            look_again=args.look_again,
            look_again_elevation_deg=args.look_again_elevation,
            **common,
        )

    return run_benchmark("tea", args, make, run, format_tables, "_per_shoot")
