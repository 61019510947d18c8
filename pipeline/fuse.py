"""Multi-view fusion: one shoot's points from several views in one world-frame cloud.

Each view's instance clouds (camera optical frame) are moved into the world frame with
the pose the frame carries (``T_world_camera``: in the field the arm's forward
kinematics times the hand-eye calibration, on the simulator the path's reported
pose). :class:`FusionWindow` keeps the last ``views`` views and associates every new
instance with a *track* (the same shoot seen before) by 3D proximity: a candidate
track's centroid must be within ``max_centroid_m`` and the share of the new points
that lie within ``overlap_radius_m`` of the track's points decides, greedily, best
first (one instance per track per view). A new instance nobody claims starts a track.

When the reported poses are noisy (``icp.enabled``), the views are registered on
their *local patches*: every depth point around a shoot, canopy included, which has far
more structure than a 3 mm stem. With ``icp.scope == "view"`` (the default) the whole
view is registered once, before association (``FusionWindow._register_view``): the union of its
patches against the union of the window's earlier views', point-to-plane ICP (or
Open3D's coloured ICP) coarse to fine. A reported pose's error is one rigid motion of
the whole view, and the union pins it far better than any one patch; corrected first,
the view's shoots also find their tracks. With ``icp.scope == "patch"`` each instance's
patch is registered to the patches its track has gathered, after association
(:func:`refine_patch`). Either correction is accepted only when the fit is good and
small (a wrong ICP minimum would move a shoot by centimetres). Every piece keeps the
pose its points went into the world with, so the fused cloud can be taken back into
the frame it came from.

Pure numpy + Open3D; the window is the only state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from drivers.types import Intrinsics
from pipeline.config import FuseConfig, IcpConfig


def to_world(points: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    """``(N, 3)`` camera-frame points in the world frame of the ``(4, 4)`` pose."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    return np.asarray(points, dtype=np.float64) @ T[:3, :3].T + T[:3, 3]


def to_camera(points: np.ndarray, T_world_camera: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points in the camera frame of the ``(4, 4)`` pose."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    return (np.asarray(points, dtype=np.float64) - T[:3, 3]) @ T[:3, :3]


def turn_deg(R: np.ndarray) -> float:
    """The angle of the rotation ``R`` (3x3), degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def patch_points(
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    box: tuple[int, int, int, int],
    centre: np.ndarray,
    radius_m: float,
    depth_range_m: tuple[float, float],
    color: np.ndarray | None = None,
    exclude: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None]:
    """The local patch of a shoot: every valid depth point, camera frame, within
    ``radius_m`` of ``centre`` (the shoot's centroid, camera frame), read from the
    instance's ``box`` grown by the radius' size in pixels at the centroid's depth.
    Returns ``(points (N, 3) metres, colours (N, 3) floats 0..1 or None)``, the
    colours read from ``color`` (``(H, W, 3)`` uint8) when it is given. ``exclude``, a
    bool mask the shape of ``box`` (the instance's own mask), leaves those pixels out:
    what remains is the shoot's surroundings (canopy, old leaves)."""
    H, W = depth_m.shape
    z0 = max(float(centre[2]), 1e-3)
    grow = int(np.ceil(radius_m * intrinsics.fx / z0))
    x0, y0, x1, y1 = box
    x0, y0, x1, y1 = max(x0 - grow, 0), max(y0 - grow, 0), min(x1 + grow, W), min(y1 + grow, H)
    near, far = depth_range_m
    cz = float(centre[2])  # a point within the radius is within it in depth too (a margin
    near, far = max(near, cz - radius_m - 1e-4), min(far, cz + radius_m + 1e-4)  # for float32 z)
    # Nor can a pixel hold one whose ray passes the sphere by more than the radius across:
    # the columns and rows of the window that can are read, the same points in the same
    # order (a sub-window keeps the row-major order), a few times fewer pixels.
    if near > 0 and far >= near:
        cols = _reach(centre[0], radius_m, near, far, intrinsics.fx, intrinsics.cx)
        rows = _reach(centre[1], radius_m, near, far, intrinsics.fy, intrinsics.cy)
        x0, x1 = max(x0, cols[0]), min(x1, cols[1])
        y0, y1 = max(y0, rows[0]), min(y1, rows[1])
        if x1 <= x0 or y1 <= y0:
            return np.zeros((0, 3)), None if color is None else np.zeros((0, 3))
    z = depth_m[y0:y1, x0:x1]
    with np.errstate(invalid="ignore"):
        ok = (z >= near) & (z <= far)
    if exclude is not None:
        bx0, by0, bx1, by1 = box
        mx0, my0 = max(bx0, x0), max(by0, y0)  # the mask's part inside the window
        mx1, my1 = min(bx1, x1), min(by1, y1)
        if mx1 > mx0 and my1 > my0:
            inside = exclude[my0 - by0 : my1 - by0, mx0 - bx0 : mx1 - bx0]
            ok[my0 - y0 : my1 - y0, mx0 - x0 : mx1 - x0] &= ~inside
    vs, us = np.nonzero(ok)
    zz = z[vs, us].astype(np.float64)
    x = (us + x0 - intrinsics.cx) * zz / intrinsics.fx
    y = (vs + y0 - intrinsics.cy) * zz / intrinsics.fy
    pts = np.stack([x, y, zz], axis=1)
    near = np.sum((pts - centre) ** 2, axis=1) <= radius_m * radius_m
    rgb = None if color is None else color[vs[near] + y0, us[near] + x0].astype(np.float64) / 255.0
    return pts[near], rgb


def _reach(c: float, r: float, near: float, far: float, f: float, c_px: float) -> tuple[int, int]:
    """The pixel range ``[lo, hi)`` along one image axis whose rays can pass within
    ``r`` of a point at ``c`` (camera metres along that axis) at a depth in
    ``[near, far]`` (``near`` > 0): ``|u - c_px| * z / f - c|`` within ``r`` needs
    ``u`` between ``c_px + f (c - r) / z`` and ``c_px + f (c + r) / z`` for some such
    ``z``, so between the extremes of those over ``z = near, far``; a pixel of margin
    for rounding."""
    ends = [c_px + f * (c + s) / z for s in (-r, r) for z in (near, far)]
    return int(np.floor(min(ends))) - 1, int(np.ceil(max(ends))) + 2


def _cloud(points: np.ndarray, colors: np.ndarray | None, voxel_m: float) -> o3d.geometry.PointCloud:
    pc = o3d.geometry.PointCloud()
    pc.points = o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(colors, dtype=np.float64))
    if voxel_m > 0:
        pc = pc.voxel_down_sample(voxel_m)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * max(voxel_m, 1e-3), max_nn=20))
    return pc


def _icp(
    src: o3d.geometry.PointCloud,
    tgt: o3d.geometry.PointCloud,
    config: IcpConfig,
    distances_m: tuple[float, ...],
    colored: bool,
) -> tuple[np.ndarray, dict]:
    """ICP of the cloud ``src`` to ``tgt`` (both world, with normals; colours when
    ``colored``) from the identity, one run per correspondence distance, each from where
    the last ended; a run with a distance over 5 voxels works on both clouds voxelled
    at a fifth of it (a coarse run needs no fine points). The correction comes back only
    when the last run's fitness reaches ``min_fitness`` and it moves the source by at
    most ``max_correction_m`` / ``max_correction_deg``."""
    info: dict = {"accepted": False, "fitness": 0.0, "rmse_m": 0.0}
    if len(src.points) < 30 or len(tgt.points) < 30:
        return np.eye(4), info
    reg = o3d.pipelines.registration
    criteria = reg.ICPConvergenceCriteria(max_iteration=config.max_iterations)
    T = np.eye(4)
    try:
        for d in distances_m:
            s, t = src, tgt
            if d / 5 > config.voxel_m:
                s, t = src.voxel_down_sample(d / 5), tgt.voxel_down_sample(d / 5)
                s.normalize_normals()
                t.normalize_normals()
            if colored:
                est = reg.TransformationEstimationForColoredICP()
                result = reg.registration_colored_icp(s, t, d, T, est, criteria)
            else:
                est = reg.TransformationEstimationPointToPlane()
                result = reg.registration_icp(s, t, d, T, est, criteria)
            T = np.asarray(result.transformation, dtype=np.float64)
    except RuntimeError as e:  # Open3D raises when no point has a correspondence
        info["error"] = str(e).strip()
        return np.eye(4), info
    centre = np.asarray(src.get_center())
    moved = float(np.linalg.norm(T[:3, :3] @ centre + T[:3, 3] - centre))
    angle = turn_deg(T[:3, :3])
    info.update(
        fitness=float(result.fitness), rmse_m=float(result.inlier_rmse), moved_m=moved, angle_deg=angle
    )
    ok = result.fitness >= config.min_fitness and moved <= config.max_correction_m
    ok = ok and angle <= config.max_correction_deg
    if not ok:
        return np.eye(4), info
    info["accepted"] = True
    return T, info


def _register(
    source: np.ndarray,
    target: np.ndarray,
    config: IcpConfig,
    distances_m: tuple[float, ...],
    source_colors: np.ndarray | None,
    target_colors: np.ndarray | None,
) -> tuple[np.ndarray, dict]:
    """:func:`_icp` of two point arrays, voxelled with normals (and colours when
    coloured ICP can use them); the identity for fewer than 30 points either side."""
    if len(source) < 30 or len(target) < 30:
        return np.eye(4), {"accepted": False, "fitness": 0.0, "rmse_m": 0.0}
    colored = config.method == "colored" and source_colors is not None and target_colors is not None
    src = _cloud(source, source_colors if colored else None, config.voxel_m)
    tgt = _cloud(target, target_colors if colored else None, config.voxel_m)
    return _icp(src, tgt, config, distances_m, colored)


def refine_patch(
    source: np.ndarray,
    target: np.ndarray,
    config: IcpConfig,
    source_colors: np.ndarray | None = None,
    target_colors: np.ndarray | None = None,
) -> tuple[np.ndarray, dict]:
    """Register a view's local patch ``source`` ``(N, 3)`` (world frame, with the
    reported pose) to a track's patch ``target`` ``(M, 3)`` (world frame).

    Point-to-plane ICP from the identity (the reported pose is the initial guess), or
    Open3D's coloured ICP when ``config.method == "colored"`` and both colour arrays
    (``(N, 3)`` / ``(M, 3)`` floats 0..1) are given, with ``max_correspondence_m``. The
    correction is kept only if the fitness (share of source points with a
    correspondence) reaches ``min_fitness`` and it moves the patch by at most
    ``max_correction_m`` / ``max_correction_deg``; otherwise the identity comes back.

    Returns ``(T (4, 4) correction to apply to the source's world points, info)``.
    """
    return _register(source, target, config, (config.max_correspondence_m,), source_colors, target_colors)


def grow_mask(
    box: tuple[int, int, int, int], mask: np.ndarray, px: int
) -> tuple[tuple[int, int, int, int], np.ndarray]:
    """A box-cropped mask grown by ``px`` pixels (4-connected steps), with its box."""
    if px <= 0:
        return tuple(int(v) for v in box), np.asarray(mask, dtype=bool)
    grown = binary_dilation(np.pad(np.asarray(mask, dtype=bool), px), iterations=px)
    x0, y0, x1, y1 = (int(v) for v in box)
    return (x0 - px, y0 - px, x1 + px, y1 + px), grown


def _pixels(
    points_world: np.ndarray,
    T_world_camera: np.ndarray,
    K: Intrinsics,
    shape: tuple[int, int],
    margin: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Where ``(N, 3)`` world points land in a view's image of ``shape`` ``(H, W)``:
    ``ok`` ``(N,)`` (in front of the camera and at least ``margin`` pixels inside the
    image), the pixel columns and rows ``iu``, ``iv`` of those points, and every point's
    camera-frame depth ``z`` ``(N,)``."""
    c = to_camera(points_world, T_world_camera)
    z = c[:, 2]
    H, W = shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(c[:, 0] * K.fx / z + K.cx)
        v = np.rint(c[:, 1] * K.fy / z + K.cy)
        ok = (z > 0) & (u >= margin) & (u < W - margin) & (v >= margin) & (v < H - margin)
    return ok, u[ok].astype(np.intp), v[ok].astype(np.intp), z


def mask_vote(
    pieces: list[ViewPiece], views: dict[int, tuple[np.ndarray, Intrinsics]], depth_tol_m: float
) -> list[np.ndarray]:
    """Which points of each piece the shoot's other views agree are the shoot's.

    Each piece's world points are projected into every other view of the same track
    that has its depth image (``views``: view -> ``(depth_m (H, W), intrinsics)``) and
    the piece's grown mask (``vote_box`` / ``vote_mask``). Where that view's depth at
    the pixel is within ``depth_tol_m`` of the point's own depth, the view sees the
    point and votes: inside its mask, or outside. Occluded points (a nearer surface),
    pixels with no depth and points out of the image do not vote. A point is dropped
    when more views vote outside than inside: a segmenter's mask that spills past the
    shoot's edge takes canopy that the other views see beside the shoot, outside their
    masks. Returns one bool keep-array per piece (all True for a piece nobody votes on).
    """
    keep = []
    for pi in pieces:
        pts = pi.points
        inside = np.zeros(len(pts), dtype=np.int32)
        outside = np.zeros(len(pts), dtype=np.int32)
        for pj in pieces:
            if pj.view == pi.view or pj.vote_mask is None or pj.view not in views:
                continue
            depth, K = views[pj.view]
            ok, iu, iv, z = _pixels(pts, pj.T_world_camera, K, depth.shape)
            with np.errstate(invalid="ignore"):
                seen = np.abs(depth[iv, iu] - z[ok]) < depth_tol_m  # NaN depth: False
            x0, y0, x1, y1 = pj.vote_box
            m = pj.vote_mask
            inb = seen & (iu >= x0) & (iu < x1) & (iv >= y0) & (iv < y1)
            inm = np.zeros(len(iu), dtype=bool)
            inm[inb] = m[iv[inb] - y0, iu[inb] - x0]
            idx = np.flatnonzero(ok)
            inside[idx] += inm
            outside[idx] += seen & ~inm
        keep.append(outside <= inside)
    return keep


def drop_pieces(keep: list[np.ndarray], share: float, min_pieces: int = 2) -> list[np.ndarray]:
    """The point vote's keep-arrays (:func:`mask_vote`, one per piece) with every piece
    the vote took more than ``share`` of dropped whole, where there are at least
    ``min_pieces`` pieces: a mask that took in a neighbour's leaf, or the canopy past the
    shoot's edge, in one view is wrong about the rest of its points too -- those along
    the shoot, where no other view's mask can tell -- and the other views hold the shoot
    without it. Never every piece: where each would go, the point vote stands.
    ``share`` 0: the keep-arrays as they are."""
    if share <= 0 or len(keep) < min_pieces:
        return keep
    whole = [len(k) > 0 and float((~k).mean()) > share for k in keep]
    if all(whole):
        return keep
    return [np.zeros_like(k) if w else k for k, w in zip(keep, whole, strict=True)]


def seen_through(
    points_world: np.ndarray,
    views: list[tuple[np.ndarray, Intrinsics, np.ndarray]],
    tol_m: float,
    radius_px: int = 1,
) -> np.ndarray:
    """``(N,)`` int: for each world point, how many of ``views`` (``(depth_m (H, W),
    intrinsics, T_world_camera)``) saw through it: the point projects into the image in
    front of the camera, and the view's depth at that pixel and at every pixel within
    ``radius_px`` (a square) is more than ``tol_m`` behind the point -- the ray went past
    it to something farther, so nothing opaque stands there. A nearer surface (the point
    is hidden), a pixel without depth in the square (a hole: a thin stem the sensor
    missed, a flying pixel filtered out, is not free space), or a point outside the
    image counts as not seen through: only free space the view observed counts.
    ``radius_px`` keeps a stem one or two pixels wide, or a pose a pixel off, from
    reading as free space."""
    pts = np.atleast_2d(np.asarray(points_world, dtype=np.float64))
    count = np.zeros(len(pts), dtype=np.int32)
    r = int(radius_px)
    for depth, K, T in views:
        ok, iu, iv, z = _pixels(pts, T, K, depth.shape, r)
        if not ok.any():
            continue
        nearest = np.full(len(iu), np.inf, dtype=np.float64)
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                d = depth[iv + dy, iu + dx].astype(np.float64)
                nearest = np.minimum(nearest, np.where(d > 0, d, -np.inf))  # NaN, 0: no depth
        count[np.flatnonzero(ok)] += nearest > z[ok] + tol_m
    return count


def agreement(keep: np.ndarray | None) -> float | None:
    """The share of the points a mask vote kept (``keep``: the point vote's, from :meth:`FusionWindow.votes`),
    or None where nothing was voted on."""
    return float(keep.mean()) if keep is not None and len(keep) else None


@dataclass
class ViewPiece:
    """One instance seen in one view, world frame: ``points`` ``(N, 3)``, optional
    ``patch`` ``(P, 3)`` (its local patch, for registration) with ``patch_colors``,
    optional ``surroundings`` ``(S, 3)`` (the patch without the instance's own pixels,
    for the estimator), ``key``: whatever the caller wants back, and
    ``T_world_camera``: the pose its points were moved into the world with (the reported
    one, or as registration corrected it); ``vote_box`` / ``vote_mask``: the instance's
    mask grown by ``mask_vote.dilate_px`` and its box, for :func:`mask_vote`;
    ``own_axis``: the piece's own pose's axis (world), set the first time the pipeline
    needs it (:func:`pipeline.core.view_check`; None: not posed yet, or, with
    ``own_posed``, it could not be); ``score``: the segmenter's confidence in the
    instance, where the caller gave it."""

    view: int
    points: np.ndarray
    key: object = None
    patch: np.ndarray | None = None
    patch_colors: np.ndarray | None = None
    surroundings: np.ndarray | None = None
    T_world_camera: np.ndarray | None = None
    vote_box: tuple[int, int, int, int] | None = None
    vote_mask: np.ndarray | None = None
    own_axis: np.ndarray | None = None
    own_posed: bool = False
    score: float | None = None


@dataclass
class Track:
    """The same shoot over the window: its pieces, newest last."""

    track_id: int
    pieces: list[ViewPiece] = field(default_factory=list)

    @property
    def n_views(self) -> int:
        return len({p.view for p in self.pieces})

    def points(self) -> np.ndarray:
        """``(N, 3)`` every piece's points, world frame."""
        return np.concatenate([p.points for p in self.pieces])

    def centroid(self) -> np.ndarray:
        return self.points().mean(axis=0)

    def surroundings(self) -> np.ndarray | None:
        """``(M, 3)`` world: the depth points round the shoot that are not its own
        (every piece that has them), or None."""
        parts = [p.surroundings for p in self.pieces if p.surroundings is not None]
        return np.concatenate(parts) if parts else None


class FusionWindow:
    """The last ``config.views`` views and the tracks their instances form. With
    ``config.same_view_m`` a view taken from (nearly) the pose of one in the window
    replaces it: the window holds distinct views (an eye-in-hand camera that stood
    still, then looked again from elsewhere, fuses the two places, not copies of one).

    ``add_view(pieces_camera, T_world_camera)`` moves one view's instance clouds into
    the world, (optionally) registers each to its track and returns the track of
    every instance; ``track(track_id)`` gives the fused cloud. ``config.views == 1``
    makes every view its own (single-view) fusion.
    """

    def __init__(self, config: FuseConfig | None = None) -> None:
        self.config = config or FuseConfig()
        self.tracks: dict[int, Track] = {}
        self._next_track = 0
        self._view = -1
        #: the window's views, oldest first: (view, its pose as given to add_view)
        self._live: list[tuple[int, np.ndarray]] = []
        #: views a revisit replaced (``same_view_m``), in all
        self.replaced = 0
        self.icp_log: list[dict] = []
        #: view -> its registration cloud (``icp.scope == "view"``), the window's views only
        self._view_clouds: dict[int, o3d.geometry.PointCloud] = {}
        #: view -> (depth image, intrinsics) for the mask vote and :meth:`seen_through`,
        #: the window's views only
        self._view_depth: dict[int, tuple[np.ndarray, Intrinsics]] = {}
        #: view -> its pose: the reported one, or as ``icp.scope: view`` corrected it (a
        #: shoot's patch correction, ``scope: patch``, stays on its piece)
        self._view_pose: dict[int, np.ndarray] = {}
        #: the mask vote's running count: points it looked at and points it dropped
        self.vote_counts: dict[str, int] = {"points": 0, "dropped": 0}

    def reset(self) -> None:
        self.tracks.clear()
        self._view_clouds.clear()
        self._view_depth.clear()
        self._view_pose.clear()
        self._live.clear()
        self._view = -1

    def _same_view(self, A: np.ndarray, B: np.ndarray) -> bool:
        """Whether poses ``A`` and ``B`` are the same view by ``same_view_m`` / ``_deg``."""
        cfg = self.config
        if cfg.same_view_m is None or np.linalg.norm(A[:3, 3] - B[:3, 3]) > cfg.same_view_m:
            return False
        return turn_deg(A[:3, :3].T @ B[:3, :3]) <= cfg.same_view_deg

    def _expire(self, T_new: np.ndarray) -> None:
        """Make room for a view at ``T_new``: drop the window's views taken from the same
        place (``same_view_m``), then the oldest, so that ``views - 1`` remain."""
        T_new = np.asarray(T_new, dtype=np.float64)
        kept = [(v, T) for v, T in self._live if not self._same_view(T, T_new)]
        self.replaced += len(self._live) - len(kept)
        kept = kept[max(0, len(kept) - (self.config.views - 1)) :]
        live = {v for v, _ in kept}
        self._live = kept
        for store in (self._view_clouds, self._view_depth, self._view_pose):
            for v in [v for v in store if v not in live]:
                del store[v]
        for t in list(self.tracks.values()):
            t.pieces = [p for p in t.pieces if p.view in live]
            if not t.pieces:
                del self.tracks[t.track_id]

    def associate(self, clouds: list[np.ndarray]) -> list[int | None]:
        """The existing track of each world-frame cloud, or None (greedy on overlap).

        A pair is a candidate when the centroids are within ``max_centroid_m``; its
        score is the share of the cloud's points within ``overlap_radius_m`` of the
        track's points; pairs scoring at least ``min_overlap`` are taken best first,
        each track and each cloud once."""
        cfg = self.config
        tracks = list(self.tracks.values())
        out: list[int | None] = [None] * len(clouds)
        if not tracks or not clouds:
            return out
        tc = np.stack([t.centroid() for t in tracks])
        cc = np.stack([c.mean(axis=0) for c in clouds])
        dist = np.linalg.norm(cc[:, None, :] - tc[None, :, :], axis=2)
        ci, ti = np.nonzero(dist <= cfg.max_centroid_m)
        if len(ci) == 0:
            return out
        trees = {int(j): cKDTree(tracks[j].points()) for j in np.unique(ti)}
        score = np.array(
            [
                np.mean(trees[int(j)].query(clouds[i], distance_upper_bound=cfg.overlap_radius_m)[0] < np.inf)
                for i, j in zip(ci, ti, strict=True)
            ]
        )
        order = np.argsort(-score, kind="stable")
        used_c, used_t = set(), set()
        for k in order:
            i, j = int(ci[k]), int(ti[k])
            if score[k] < cfg.min_overlap:
                break
            if i in used_c or j in used_t:
                continue
            used_c.add(i)
            used_t.add(j)
            out[i] = tracks[j].track_id
        return out

    def add_view(
        self,
        clouds_camera: list[np.ndarray],
        T_world_camera: np.ndarray,
        keys: list | None = None,
        patches_camera: list[np.ndarray | None] | None = None,
        patch_colors: list[np.ndarray | None] | None = None,
        surroundings_camera: list[np.ndarray | None] | None = None,
        depth_m: np.ndarray | None = None,
        intrinsics: Intrinsics | None = None,
        masks: list[tuple[tuple[int, int, int, int], np.ndarray]] | None = None,
        scores: list[float | None] | None = None,
    ) -> list[int]:
        """Add one view: ``clouds_camera`` the ``(N_i, 3)`` instance clouds in its
        optical frame, ``T_world_camera`` its ``(4, 4)`` pose; optional ``keys`` (one
        per cloud, kept on the pieces), local ``patches_camera`` (``(P_i, 3)``, for ICP)
        and their colours, and ``surroundings_camera`` (``(S_i, 3)``, the depth points
        round each instance that are not its own, moved by the same registration).
        With ``icp.scope == "view"`` the view is registered to the window first and
        ``T_world_camera`` corrected; each piece keeps the pose its points were moved
        with (``ViewPiece.T_world_camera``). With ``mask_vote.enabled``, the view's
        ``depth_m`` (the image the clouds came from), its ``intrinsics`` and each
        instance's ``(box, box-cropped mask)`` in ``masks`` let the views vote on each
        other's points (:meth:`points`). ``scores``: each instance's detection score, kept
        on its piece. Returns the track id of every cloud."""
        self._view += 1
        self._expire(T_world_camera)
        self._live.append((self._view, np.asarray(T_world_camera, dtype=np.float64)))
        n = len(clouds_camera)
        keys = keys if keys is not None else list(range(n))
        patches_camera = patches_camera or [None] * n
        patch_colors = patch_colors or [None] * n
        surroundings_camera = surroundings_camera or [None] * n
        scores = scores or [None] * n
        vote = self.config.mask_vote
        voting = vote.enabled and self.config.views > 1 and depth_m is not None
        voting = voting and intrinsics is not None and masks is not None
        if voting and len(masks) != n:
            raise ValueError(f"add_view: {len(masks)} masks for {n} clouds")
        if depth_m is not None and intrinsics is not None:
            # a copy: a driver may hand the same buffer to the next frame
            self._view_depth[self._view] = (np.array(depth_m, dtype=np.float32), intrinsics)
        icp = self.config.icp
        if icp.enabled and icp.scope == "view" and self.config.views > 1:
            T_world_camera = self._register_view(patches_camera, patch_colors, T_world_camera)
        if self._view in self._view_depth:
            self._view_pose[self._view] = np.asarray(T_world_camera, dtype=np.float64)
        world = [to_world(c, T_world_camera) for c in clouds_camera]
        owners = self.associate(world) if self.config.views > 1 else [None] * n
        ids = []
        for i, (pts, owner) in enumerate(zip(world, owners, strict=True)):
            T_piece = np.asarray(T_world_camera, dtype=np.float64)
            patch = None if patches_camera[i] is None else to_world(patches_camera[i], T_world_camera)
            around = surroundings_camera[i]
            around = None if around is None else to_world(around, T_world_camera)
            if owner is not None and icp.enabled and icp.scope == "patch" and patch is not None:
                target = [p.patch for p in self.tracks[owner].pieces if p.patch is not None]
                target_colors = [p.patch_colors for p in self.tracks[owner].pieces if p.patch is not None]
                if target:
                    tc = None if any(c is None for c in target_colors) else np.concatenate(target_colors)
                    T, info = refine_patch(
                        patch, np.concatenate(target), self.config.icp, patch_colors[i], tc
                    )
                    info["scope"] = "patch"
                    self.icp_log.append(info)
                    pts = pts @ T[:3, :3].T + T[:3, 3]
                    patch = patch @ T[:3, :3].T + T[:3, 3]
                    if around is not None:
                        around = around @ T[:3, :3].T + T[:3, 3]
                    T_piece = T @ T_piece
            if owner is None:
                owner = self._next_track
                self._next_track += 1
                self.tracks[owner] = Track(owner)
            box, grown = grow_mask(*masks[i], vote.dilate_px) if voting else (None, None)
            piece = ViewPiece(self._view, pts, keys[i], patch, patch_colors[i], around, T_piece, box, grown)
            piece.score = scores[i]
            self.tracks[owner].pieces.append(piece)
            ids.append(owner)
        return ids

    def _register_view(
        self,
        patches_camera: list[np.ndarray | None],
        patch_colors: list[np.ndarray | None],
        T_world_camera: np.ndarray,
    ) -> np.ndarray:
        """The view's pose corrected by registering it as a whole to the window's earlier
        views (the reported pose where there is nothing to register, or the fit is
        refused); one ``icp_log`` entry when there was something to register.

        The union of the view's local patches (world frame, reported pose) against the
        union of the earlier views'. A reported pose's error is one rigid motion for the
        whole view, and the union (the canopy round every shoot) has far more structure
        than any one patch. Coarse to fine over ``icp.view_correspondences_m`` (an error
        of 1 deg is 5 mm at 0.3 m: too far for a fine run to start from), point-to-plane
        or coloured as ``icp.method``, accepted as :func:`refine_patch`'s. Each view's
        cloud (voxelled, with normals, where registration put it) is kept for the views
        after it: built once, not once per later view."""
        T_world_camera = np.asarray(T_world_camera, dtype=np.float64)
        mine = [(p, c) for p, c in zip(patches_camera, patch_colors, strict=True) if p is not None]
        mine = [(p, c) for p, c in mine if len(p)]
        if not mine:
            return T_world_camera
        icp = self.config.icp
        colors = None if any(c is None for _, c in mine) else np.concatenate([c for _, c in mine])
        colored = icp.method == "colored" and colors is not None
        src = _cloud(
            np.concatenate([to_world(p, T_world_camera) for p, _ in mine]),
            colors if colored else None,
            icp.voxel_m,
        )
        theirs = [c for c in self._view_clouds.values() if c.has_colors() == colored]
        T = np.eye(4)
        if theirs:
            tgt = o3d.geometry.PointCloud()
            for c in theirs:
                tgt += c
            T, info = _icp(src, tgt, icp, icp.view_correspondences_m, colored)
            info["scope"] = "view"
            self.icp_log.append(info)
            src.transform(T)
        self._view_clouds[self._view] = src
        return T @ T_world_camera

    def points(self, track_id: int) -> np.ndarray:
        """``(N, 3)`` world: the track's fused points, those the views' masks vote out
        (:func:`mask_vote`) left out when ``mask_vote.enabled`` and the views came with
        their depth and masks; else ``track(track_id).points()``."""
        return self.voted_points(track_id)[0]

    def votes(self, track_id: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Both ``(N,)`` keep-arrays over ``track(track_id).points()``: the point vote's
        (:func:`mask_vote`, whose mean is the agreement) and the points kept (then
        :func:`drop_pieces` with ``mask_vote.piece_drop_share``); None where nothing is
        voted on (one view, the vote off, or no view came with its depth and masks)."""
        track = self.tracks[track_id]
        voters = [p for p in track.pieces if p.vote_mask is not None and p.view in self._view_depth]
        v = self.config.mask_vote
        if not v.enabled or len(track.pieces) < 2 or not voters:
            return None
        point = mask_vote(track.pieces, self._view_depth, v.depth_tol_m)
        keep = np.concatenate(drop_pieces(point, v.piece_drop_share, v.piece_drop_min_pieces))
        self.vote_counts["points"] += len(keep)
        self.vote_counts["dropped"] += int((~keep).sum())
        return np.concatenate(point), keep

    def voted_points(self, track_id: int) -> tuple[np.ndarray, float | None]:
        """:meth:`points` and the share of the fused points the point vote kept (its
        *agreement*: 1.0 when the views' masks agree on every point; a piece dropped
        whole does not lower it further), or None where nothing was voted on (one view,
        or the vote off)."""
        points, votes = self.tracks[track_id].points(), self.votes(track_id)
        if votes is None:
            return points, None
        return points[votes[1]], agreement(votes[0])

    def track(self, track_id: int) -> Track:
        return self.tracks[track_id]

    def seen_through(
        self, points_world: np.ndarray, tol_m: float, radius_px: int = 1, view: int | None = None
    ) -> np.ndarray:
        """``(N,)`` int: how many of the window's views (``view``: that one alone, as
        ``ViewPiece.view``) saw through each world point (:func:`seen_through`; the
        views that came with their depth image and intrinsics, each with its view pose:
        the reported one, or as ``icp.scope: view`` corrected it)."""
        views = [
            (d, K, self._view_pose[v])
            for v, (d, K) in self._view_depth.items()
            if v in self._view_pose and (view is None or v == view)
        ]
        return seen_through(points_world, views, tol_m, radius_px)
