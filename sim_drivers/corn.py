"""The procedural corn scene: rows of maize plants at V6-V10 with arching leaves whose
blades twist about the midrib in one to three segments of known rolling angle, and
their ground truth (per-segment rolling angles and grasp points, after the corn seed).

World frame (= robot base frame in the simulator): z up, metres, soil at z = 0. The
rows run along x; the camera's row stands at ``y = row_y_m`` (default 0.38: the robot
drives down the lane centred on y = 0 between two rows 0.76 m apart), further rows
at ``row_y_m + k * row_spacing_m`` beyond it and ``rows_behind`` rows on the other
side of the lane. Each plant is a stalk (2-3 cm across, tapering) with ``n_leaves``
collared leaves alternating on two sides of it in one vertical plane near the row's
direction (maize is distichous), and a whorl of furled young leaves on top. A leaf
leaves its collar at ``leaf_angle_deg`` from the stalk, arches and droops its tip
``tip_droop_deg`` below horizontal; it is 50-90 cm long and 6-10 cm wide, narrow at the
collar, widest near 45 % of its length and pointed.

Rolling angle, as the seed measures it: the angle between the unit normal of the
blade's upper (adaxial) face and the reference vector ``[0, 1, 0]`` of the unified
robot frame, ``phi = arccos(n . y)`` in degrees, 0..180. Here y is the horizontal axis
across the row, pointing from the lane into the camera's row (away from the camera).
A blade lying flat has phi = 90; one twisted about its midrib so that its upper face
turns towards the camera has phi > 90, away from it phi < 90. Because every midrib
runs within ``leaf_azimuth_jitter_deg`` of the row direction (perpendicular to y), phi
is a rotation of the blade about its own midrib. The blade's cross-section is
straight, so within a segment the upper-face normal is exactly
``n = (cos phi / q) y_perp + sqrt(1 - cos^2 phi / q^2) v`` (``y_perp``: y projected
off the midrib tangent, ``q`` its length, ``v`` the upward unit vector perpendicular
to both): every point of the segment's surface has ``n . y = cos phi`` however the
midrib arches. Between segments the blade twists smoothly over ``twist_m``.

Grasp points, as the seed computes them: the average of the points of each segment's
cluster. The truth gives that average over the whole segment surface
(``centroid_world``, area-weighted; off the surface by up to the arch's sagitta) and,
as the grasp point proper, the point of the segment's surface nearest to it
(``grasp_world``), with the face normal there.

Colours (8-bit RGB of a surface lit from above): leaf blades ~(75-90, 130, 40) with a
paler midrib ~(150, 180, 110), stalk ~(115, 150, 65), whorl ~(100, 160, 50), soil
~(110, 85, 60).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property, lru_cache
from typing import Any

import cv2
import numpy as np
from scipy.ndimage import find_objects

from drivers.errors import ConfigError
from sim_drivers.render import RenderBuffers, Renderer
from sim_drivers.scene import (
    FrameTruth,
    Material,
    Mesh,
    Part,
    Scene,
    SceneProfile,
    grid_triangles,
    params_from_dict,
    project,
    transform_points,
)
from sim_drivers.tea import tube

CLASSES = ("corn_leaf",)

#: the seed's reference vector for rolling angles, world (robot) frame
REFERENCE_AXIS = np.array([0.0, 1.0, 0.0])

# palette, albedo 0..1
LEAF_RGB = (0.31, 0.51, 0.16)
MIDRIB_RGB = (0.59, 0.71, 0.43)
STALK_RGB = (0.45, 0.59, 0.26)
WHORL_RGB = (0.40, 0.63, 0.20)
SOIL_RGB = (0.43, 0.335, 0.235)
COLLAR_RGB = (0.56, 0.65, 0.34)
#: the lowest leaves of a V-stage plant are yellowing: their colour moves this far towards
SENESCENT_RGB = (0.52, 0.50, 0.20)
SENESCENCE = (0.5, 0.25)  # of the lowest and the second-lowest leaf

#: blade rows every this many metres of midrib (finer in a twist)
_ROW_STEP_M = 0.03
_TWIST_ROW_STEP_M = 0.01
#: candidate poses tried per leaf to keep it out of the soil and the neighbours' stalks
_TRIES = 8


# --------------------------------------------------------------------------- params


@dataclass(frozen=True)
class CornSceneParams:
    """Parameters of the corn scene (the ``scene:`` mapping of a ``sim`` camera).

    Lengths in metres unless a name says ``_mm``; angles in degrees; ``(lo, hi)``
    pairs are uniform ranges each plant, leaf or segment draws from.

    Attributes:
        n_rows: rows from the camera's row outwards (away from the camera), >= 1.
        rows_behind: rows on the camera's side of the lane (behind it; a LiDAR sees them).
        row_y_m: y of the camera's row; rows are ``row_spacing_m`` apart.
        row_length_m: length of each row along x, centred on x = 0.
        plant_spacing_m: distance between plants along a row.
        plant_jitter_m: each plant is moved up to this along the row (half as much across).
        n_leaves: collared leaves per plant (the V stage), integers.
        stalk_height_m: height of the topmost collar.
        stalk_diameter_mm: stalk diameter at the soil (it tapers by 30 % to the top).
        whorl_height_m: height of the whorl of furled leaves above the top collar.
        leaf_length_m, leaf_width_mm: blade length along the midrib and largest width.
        leaf_angle_deg: angle between the stalk (up) and the midrib at the collar.
        tip_droop_deg: the midrib's direction at the tip, below horizontal.
        leaf_azimuth_jitter_deg: a leaf's vertical plane is within this of the row
            direction (x), at most 30; ``rolling_angle_deg`` must keep 5 degrees clear
            of it (and of 180 minus it), since an upper-face normal perpendicular to a
            midrib that far off x can make no smaller angle with y (module docstring).
        n_segments: segments of constant rolling angle per leaf, integers in 1..3.
        rolling_angle_deg: range of a segment's rolling angle (90 = flat), in [30, 150].
        min_angle_step_deg: consecutive segments differ by at least this.
        min_segment_m: shortest segment along the midrib.
        twist_m: length of midrib over which the blade twists from one segment's
            angle to the next's (it belongs to neither segment).
        look_at_height_m: height of the point in the camera's row a default camera
            looks at (x = 0, y = row_y_m).
        color_jitter: relative per-plant colour jitter (1 sigma).
    """

    n_rows: int = 2
    rows_behind: int = 1
    row_y_m: float = 0.38
    row_spacing_m: float = 0.76
    row_length_m: float = 2.4
    plant_spacing_m: float = 0.18
    plant_jitter_m: float = 0.03
    n_leaves: tuple[int, int] = (6, 10)
    stalk_height_m: tuple[float, float] = (0.35, 0.65)
    stalk_diameter_mm: tuple[float, float] = (20.0, 30.0)
    whorl_height_m: tuple[float, float] = (0.08, 0.18)
    leaf_length_m: tuple[float, float] = (0.50, 0.90)
    leaf_width_mm: tuple[float, float] = (60.0, 100.0)
    leaf_angle_deg: tuple[float, float] = (25.0, 60.0)
    tip_droop_deg: tuple[float, float] = (10.0, 65.0)
    leaf_azimuth_jitter_deg: float = 25.0
    n_segments: tuple[int, int] = (1, 3)
    rolling_angle_deg: tuple[float, float] = (40.0, 140.0)
    min_angle_step_deg: float = 15.0
    min_segment_m: float = 0.10
    twist_m: float = 0.04
    look_at_height_m: float = 0.40
    color_jitter: float = 0.05

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, prefix: str = "camera.scene") -> CornSceneParams:
        """Validated parameters from a config mapping; ``ConfigError("<prefix>.<key>", ...)``."""
        return params_from_dict(cls, d, prefix, "corn scene parameter")

    def _validate(self, prefix: str) -> None:
        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"{prefix}.{key}", problem)

        def within(key: str, lo: float, hi: float) -> None:
            v = getattr(self, key)
            for x in v if isinstance(v, tuple) else (v,):
                if not lo <= x <= hi:
                    raise bad(key, f"must be in [{lo}, {hi}], got {list(v) if isinstance(v, tuple) else v}")
            if isinstance(v, tuple) and v[0] > v[1]:
                raise bad(key, f"expected lo <= hi, got {list(v)}")

        within("n_rows", 1, 6)
        within("rows_behind", 0, 3)
        within("row_y_m", -5.0, 5.0)
        within("row_spacing_m", 0.3, 2.0)
        within("row_length_m", 0.3, 10.0)
        within("plant_spacing_m", 0.08, 1.0)
        within("plant_jitter_m", 0.0, 0.1)
        within("n_leaves", 1, 14)
        within("stalk_height_m", 0.1, 2.5)
        within("stalk_diameter_mm", 5.0, 50.0)
        within("whorl_height_m", 0.0, 0.5)
        within("leaf_length_m", 0.15, 1.2)
        within("leaf_width_mm", 10.0, 150.0)
        within("leaf_angle_deg", 10.0, 80.0)
        within("tip_droop_deg", 0.0, 70.0)
        within("leaf_azimuth_jitter_deg", 0.0, 30.0)
        within("n_segments", 1, 3)
        within("rolling_angle_deg", 30.0, 150.0)
        within("min_angle_step_deg", 0.0, 60.0)
        within("min_segment_m", 0.03, 0.5)
        within("twist_m", 0.01, 0.2)
        within("look_at_height_m", 0.0, 3.0)
        within("color_jitter", 0.0, 0.3)
        lo, hi = self.rolling_angle_deg
        jit = self.leaf_azimuth_jitter_deg
        if lo < jit + 5.0 or hi > 175.0 - jit:
            raise bad(
                "rolling_angle_deg",
                f"must lie within [{jit + 5.0}, {175.0 - jit}] for leaf_azimuth_jitter_deg {jit}, "
                f"got [{lo}, {hi}]",
            )
        if self.n_segments[1] > 1 and hi - lo < 2 * self.min_angle_step_deg:
            raise bad(
                "min_angle_step_deg",
                f"segments {self.min_angle_step_deg} deg apart do not fit in rolling_angle_deg "
                f"[{lo}, {hi}] (needs hi - lo >= 2 * step)",
            )
        if self.min_segment_m > self.leaf_length_m[0]:
            raise bad("min_segment_m", f"longer than the shortest leaf ({self.leaf_length_m[0]} m)")


@dataclass(frozen=True)
class CornLabelRules:
    """A leaf seen by fewer than ``min_visible_px`` pixels gets no class in that frame."""

    min_visible_px: int = 50


# --------------------------------------------------------------------------- truth types


@dataclass(frozen=True)
class CornPlant:
    """One plant as built, world frame: ``base_world`` ``(3,)`` is where the stalk's
    axis meets the soil; ``stalk_mesh_index`` indexes ``Scene.meshes``."""

    plant_id: int
    row: int
    base_world: np.ndarray
    stalk_radius_m: float
    stalk_height_m: float
    whorl_top_m: float
    stalk_mesh_index: int


@dataclass(frozen=True)
class CornSegmentGeometry:
    """One segment of constant rolling angle, world frame.

    Attributes:
        index: 0-based, from the collar towards the tip.
        extent_m: ``(start, end)`` arc length along the midrib from the collar, metres.
        rolling_angle_deg: ``arccos(n . [0, 1, 0])`` of the upper-face normal, degrees.
        centroid_world: ``(3,)`` area-weighted mean of the segment's surface (the seed's
            average of the cluster's points for a fully seen segment).
        grasp_world: ``(3,)`` the point of the segment's surface nearest ``centroid_world``.
        normal_world: ``(3,)`` unit upper-face normal at ``grasp_world``.
        area_m2: one-sided area.
        mesh_indices: the meshes of ``Scene.meshes`` that make it up.
    """

    index: int
    extent_m: tuple[float, float]
    rolling_angle_deg: float
    centroid_world: np.ndarray
    grasp_world: np.ndarray
    normal_world: np.ndarray
    area_m2: float
    mesh_indices: tuple[int, ...]


@dataclass(frozen=True)
class CornLeafGeometry:
    """One collared leaf as built, world frame.

    Attributes:
        instance_id: its id in ``FrameTruth.instance_ids`` (1-based).
        plant: the plant it grows on.
        leaf_index: 1 for the lowest collar of its plant.
        length_m, width_m: blade length along the midrib and largest width.
        leaf_angle_deg: angle between the stalk (up) and the midrib at the collar.
        azimuth_deg: direction of the midrib's vertical plane, from +x counter-clockwise.
        midrib_world: ``(K, 3)`` midrib from the collar to the tip.
        midrib_s_m: ``(K,)`` arc length of each midrib point from the collar.
        segments: its 1-3 segments, from the collar out.
        twist_m: length of each twist between consecutive segments.
    """

    instance_id: int
    plant: CornPlant
    leaf_index: int
    length_m: float
    width_m: float
    leaf_angle_deg: float
    azimuth_deg: float
    midrib_world: np.ndarray
    midrib_s_m: np.ndarray
    segments: tuple[CornSegmentGeometry, ...]
    twist_m: float

    @property
    def plant_id(self) -> int:
        return self.plant.plant_id


@dataclass(frozen=True)
class CornSegmentTruth:
    """One segment in one frame: its geometry's angle and extent, and its points in
    the world and camera optical frame (metres) and the image (pixels ``(u, v)``,
    whether seen or hidden).

    Attributes:
        index, extent_m, rolling_angle_deg: as in :class:`CornSegmentGeometry`.
        grasp_world, grasp_camera, grasp_uv: the grasp point.
        centroid_world, centroid_camera: the surface's mean point.
        normal_world, normal_camera: unit upper-face normal at the grasp point.
        visible_px: pixels at which this segment is seen.
    """

    index: int
    extent_m: tuple[float, float]
    rolling_angle_deg: float
    grasp_world: np.ndarray
    grasp_camera: np.ndarray
    grasp_uv: np.ndarray
    centroid_world: np.ndarray
    centroid_camera: np.ndarray
    normal_world: np.ndarray
    normal_camera: np.ndarray
    visible_px: int


@dataclass(frozen=True)
class CornLeafTruth:
    """What is true about one leaf in one frame.

    Attributes:
        instance_id: its id in ``FrameTruth.instance_ids`` (1-based).
        class_name: ``"corn_leaf"``, or None when seen by fewer than
            ``CornLabelRules.min_visible_px`` pixels (not a target in this frame).
        plant_id, leaf_index: which plant, which collar (1 = lowest).
        segments: per segment, angle, extent and grasp point.
        midrib_world, midrib_camera: ``(K, 3)`` midrib, collar to tip, metres.
        box_xyxy: box of the visible mask in pixel-edge coordinates
            ``(u_min, v_min, u_max + 1, v_max + 1)``, None if no pixel is visible.
        visible_px: pixels at which the leaf is seen (segments and twists).
    """

    instance_id: int
    class_name: str | None
    plant_id: int
    leaf_index: int
    segments: tuple[CornSegmentTruth, ...]
    midrib_world: np.ndarray
    midrib_camera: np.ndarray
    box_xyxy: tuple[int, int, int, int] | None
    visible_px: int

    @property
    def rolling_angles_deg(self) -> tuple[float, ...]:
        return tuple(s.rolling_angle_deg for s in self.segments)


@dataclass(frozen=True)
class CornFrameTruth(FrameTruth):
    """A :class:`FrameTruth` with one more image: ``segment_ids`` ``(H, W)`` int8, the
    0-based segment of the leaf in ``instance_ids`` seen at each pixel, -1 in a twist
    between segments and wherever no leaf is seen (always set by
    :func:`corn_frame_truth`; None only to follow the base class's defaults)."""

    segment_ids: np.ndarray | None = None


# --------------------------------------------------------------------------- blade geometry


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a x b`` over the last axis of ``(..., 3)`` arrays (``np.cross`` costs ~10x more
    on the small arrays built here)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def half_width(sigma: np.ndarray, width_m: float) -> np.ndarray:
    """Half-width of a maize blade at fraction ``sigma`` (0 collar .. 1 tip) of its length,
    metres: ~38 % of the largest at the collar, widest at 43 %, pointed at the tip."""
    sigma = np.clip(sigma, 0.0, 1.0)
    peak = 0.485**0.6 * 0.565**0.7  # the profile's maximum, at sigma = 0.435
    return 0.5 * width_m * (sigma + 0.05) ** 0.6 * (1.0 - sigma) ** 0.7 / peak


def upper_normals(tangents: np.ndarray, rolling_deg: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit normals perpendicular to the ``(N, 3)`` unit midrib tangents whose
    angle to ``REFERENCE_AXIS`` is ``rolling_deg`` ``(N,)``, on the upper side (the one
    whose ``z`` is positive). Needs ``|cos phi| <= |y - (y.t) t|``, which holds when
    the midrib is within ``psi`` of the x-z plane and ``psi <= phi <= 180 - psi``."""
    y = REFERENCE_AXIS
    y_perp = y - (tangents @ y)[:, None] * tangents
    q = np.linalg.norm(y_perp, axis=1)
    y_perp = y_perp / q[:, None]
    v = _cross(tangents, y_perp)
    v *= np.where(v[:, 2] < 0, -1.0, 1.0)[:, None]
    a = np.cos(np.radians(rolling_deg)) / q
    return a[:, None] * y_perp + np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0))[:, None] * v


@dataclass(frozen=True, eq=False)
class Blade:
    """One blade's shape as functions of arc length ``s`` (metres from the collar).

    The midrib leaves ``collar`` (``(3,)`` world) in the vertical plane of ``azimuth_rad``
    at pitch ``pitch0_rad`` above horizontal and bends down to ``pitch_tip_rad`` at the
    tip, ``pitch(s) = pitch0 + (pitch_tip - pitch0) (s / L)^1.6``. The rolling angle is
    ``angles_deg[i]`` on ``[starts[i], ends[i]]`` and twists smoothly in between.
    """

    collar: np.ndarray
    azimuth_rad: float
    length_m: float
    width_m: float
    pitch0_rad: float
    pitch_tip_rad: float
    starts: np.ndarray
    ends: np.ndarray
    angles_deg: np.ndarray

    def _pitch(self, s: np.ndarray) -> np.ndarray:
        sigma = np.clip(s / self.length_m, 0.0, 1.0)
        return self.pitch0_rad + (self.pitch_tip_rad - self.pitch0_rad) * sigma**1.6

    def tangent(self, s: np.ndarray) -> np.ndarray:
        """``(N, 3)`` unit midrib directions at ``(N,)`` arc lengths."""
        p = self._pitch(s)
        return np.stack(
            [np.cos(p) * np.cos(self.azimuth_rad), np.cos(p) * np.sin(self.azimuth_rad), np.sin(p)], -1
        )

    @cached_property
    def _midrib_table(self) -> tuple[np.ndarray, np.ndarray]:
        fine = np.linspace(0.0, self.length_m, max(int(self.length_m / 0.0005), 2) + 1)
        t = self.tangent(fine)
        steps = 0.5 * (t[1:] + t[:-1]) * np.diff(fine)[:, None]
        return fine, self.collar + np.vstack([np.zeros(3), np.cumsum(steps, axis=0)])

    def midrib(self, s: np.ndarray) -> np.ndarray:
        """``(N, 3)`` midrib points at ``(N,)`` arc lengths: the tangent integrated on a
        fine grid (0.5 mm), linearly interpolated."""
        fine, pts = self._midrib_table
        return np.stack([np.interp(s, fine, pts[:, k]) for k in range(3)], -1)

    def rolling_deg(self, s: np.ndarray) -> np.ndarray:
        """``(N,)`` rolling angle at arc lengths ``s``: constant on each segment,
        smoothstep in each twist."""
        s = np.asarray(s, dtype=np.float64)
        phi = np.full(s.shape, self.angles_deg[0])
        for i in range(1, len(self.angles_deg)):
            x = np.clip((s - self.ends[i - 1]) / (self.starts[i] - self.ends[i - 1]), 0.0, 1.0)
            phi = phi + (self.angles_deg[i] - self.angles_deg[i - 1]) * x * x * (3.0 - 2.0 * x)
        return phi

    def frame(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Midrib points, upper-face normals and across-blade directions ``W = n x t``
        (each ``(N, 3)``) at arc lengths ``(N,)``; the surface is ``m + tau W``,
        ``|tau| <= half_width``."""
        t = self.tangent(s)
        n = upper_normals(t, self.rolling_deg(s))
        return self.midrib(s), n, _cross(n, t)

    def rows(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mesh rows at arc lengths ``(R,)``: vertices ``(R, 4, 3)`` at ``tau = -w, -m,
        +m, +w`` (blade edge, midrib edges, blade edge) and their normals ``(R, 4, 3)``."""
        m, n, w = self.frame(s)
        hw = half_width(s / self.length_m, self.width_m)
        hm = np.minimum(0.0015 + 0.0025 * (1.0 - s / self.length_m), 0.3 * hw)
        tau = np.stack([-hw, -hm, hm, hw], -1)
        verts = m[:, None] + tau[..., None] * w[:, None]
        return verts, np.repeat(n[:, None], 4, axis=1)


@lru_cache(maxsize=256)
def _strip_triangles(n_rows: int) -> np.ndarray:
    """Triangles of a two-column vertex grid of ``n_rows`` rows (read-only, shared)."""
    t = grid_triangles(n_rows, 2)
    t.flags.writeable = False
    return t


def _strip_mesh(verts: np.ndarray, normals: np.ndarray, cols: list[tuple[int, int]]):
    """Vertices, normals and triangles of column strips ``cols`` of ``(R, 4, 3)`` rows
    (a strip between columns ``a`` and ``a + 1``)."""
    r = len(verts)
    vs, ns, ts = [], [], []
    for a, b in cols:
        ts.append(_strip_triangles(r) + 2 * r * len(vs))
        vs.append(verts[:, a : b + 1].reshape(-1, 3))
        ns.append(normals[:, a : b + 1].reshape(-1, 3))
    return np.concatenate(vs), np.concatenate(ns), np.concatenate(ts)


def _mesh_centroid(meshes: list[Mesh]) -> tuple[np.ndarray, float]:
    """Area-weighted centroid ``(3,)`` and area of a set of triangle meshes."""
    tri = np.concatenate([m.vertices[m.triangles] for m in meshes])
    area = 0.5 * np.linalg.norm(_cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    return (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum(), float(area.sum())


def _nearest_on_segments(
    blade: Blade, extents: list[tuple[float, float]], points: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each segment ``(start, end)`` (arc lengths) and ``(K, 3)`` point, the point of
    the blade surface between ``start`` and ``end`` nearest to it and its arc length
    (``(K, 3)``, ``(K,)``; sampled every ~1 mm along the midrib, exact across it)."""
    s_parts = [np.linspace(a, b, max(int((b - a) / 0.001), 2) + 1) for a, b in extents]
    which = np.repeat(np.arange(len(extents)), [len(x) for x in s_parts])
    s = np.concatenate(s_parts)
    m, _, w = blade.frame(s)
    hw = half_width(s / blade.length_m, blade.width_m)
    target = points[which]
    tau = np.clip(np.einsum("ij,ij->i", target - m, w), -hw, hw)
    cand = m + tau[:, None] * w
    dist = np.linalg.norm(cand - target, axis=1)
    best = [np.flatnonzero(which == k)[np.argmin(dist[which == k])] for k in range(len(extents))]
    return cand[best], s[best]


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], sigma: float, brightness=(1.0, 1.0)):
    c = np.asarray(rgb) * rng.uniform(*brightness) * (1.0 + sigma * rng.standard_normal(3))
    return tuple(float(v) for v in np.clip(c, 0.0, 1.0))


# --------------------------------------------------------------------------- building


@dataclass
class _Stalk:
    xy: np.ndarray
    radius: float
    top: float


def build_corn_scene(seed: int, params: CornSceneParams | None = None) -> Scene:
    """The corn rows for ``seed``; the same seed and parameters give the same scene."""
    p = params or CornSceneParams()
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0xC0A1])))
    rows = list(range(-p.rows_behind, p.n_rows))
    rows_y = [p.row_y_m + k * p.row_spacing_m for k in rows]
    meshes: list[Mesh] = [_soil(rng, p, rows_y)]
    leaves: list[CornLeafGeometry] = []
    n_plants = max(1, round(p.row_length_m / p.plant_spacing_m))
    plant_id = 0
    for k, y_row in zip(rows, rows_y, strict=True):
        x = -0.5 * p.row_length_m + (np.arange(n_plants) + 0.5) * p.plant_spacing_m
        x = x + rng.uniform(-p.plant_jitter_m, p.plant_jitter_m, n_plants)
        y = y_row + rng.uniform(-0.5 * p.plant_jitter_m, 0.5 * p.plant_jitter_m, n_plants)
        heights = rng.uniform(*p.stalk_height_m, n_plants)
        radii = rng.uniform(*p.stalk_diameter_mm, n_plants) / 2000.0
        whorls = heights + rng.uniform(*p.whorl_height_m, n_plants)
        stalks = [_Stalk(np.array([x[i], y[i]]), radii[i], whorls[i]) for i in range(n_plants)]
        for i in range(n_plants):
            plant_id += 1
            others = [s for j, s in enumerate(stalks) if j != i and abs(s.xy[0] - x[i]) < 1.0]
            _build_plant(rng, p, meshes, leaves, plant_id, k, stalks[i], heights[i], others)

    look = np.array([0.0, p.row_y_m, p.look_at_height_m])
    lidar = np.eye(4)
    lidar[:3, 3] = (0.0, p.row_y_m - 0.5 * p.row_spacing_m, 0.20)  # lane centre, through the stalks
    return Scene(
        profile="corn",
        seed=int(seed),
        meshes=meshes,
        targets=leaves,
        light_dir=np.array([0.35, -0.55, 1.0]),
        occlusion=_occlusion(rows_y, float(np.mean(p.stalk_height_m))),
        look_at=look,
        params=p,
        lidar_pose=lidar,
    )


def _occlusion(rows_y: list[float], height: float):
    ys = np.asarray(rows_y)

    def occlusion(points: np.ndarray) -> np.ndarray:
        """Light reaching ``(N, 3)`` world points, 0.55..1: less low down inside a row.
        The soil gets a uniform 0.85 (a gradient across its 10 cm triangles, baked one
        value per triangle, would show them as facets)."""
        d = np.min(np.abs(points[:, 1:2] - ys[None]), axis=1)
        inside = np.exp(-np.square(d / 0.2))
        low = np.clip(1.0 - points[:, 2] / (1.2 * height), 0.0, 1.0)
        above = np.clip((points[:, 2] - 0.03) / 0.05, 0.0, 1.0)  # 0 on the soil, 1 from 8 cm up
        return above * (1.0 - 0.45 * inside * low) + (1.0 - above) * 0.85

    return occlusion


def _soil(rng: np.random.Generator, p: CornSceneParams, rows_y: list[float]) -> Mesh:
    """Soil: a bumpy grid under and around the rows, on a flat plane out to 200 m."""
    x0, x1 = -0.5 * p.row_length_m - 3.0, 0.5 * p.row_length_m + 3.0
    y0, y1 = min(rows_y) - 2.0, max(rows_y) + 4.0
    nx, ny = int((x1 - x0) / 0.10) + 1, int((y1 - y0) / 0.10) + 1
    gx, gy = np.meshgrid(np.linspace(x0, x1, nx), np.linspace(y0, y1, ny), indexing="ij")
    clods = cv2.GaussianBlur(rng.standard_normal(gx.shape), (0, 0), 2.0)  # undulations ~0.5 m across
    gz = 0.012 * clods / clods.std()
    edge = np.minimum.reduce([gx - x0, x1 - gx, gy - y0, y1 - gy])
    gz = gz * np.clip(edge / 0.5, 0.0, 1.0)  # flat where the grid meets the far plane
    v = np.stack([gx, gy, gz], -1).reshape(-1, 3)
    t = grid_triangles(nx, ny)
    # a flat frame from the grid's edge out to 200 m (no plane under the grid to poke through)
    inner = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    outer = np.array([[-200.0, -200.0, 0.0], [200.0, -200.0, 0.0], [200.0, 200.0, 0.0], [-200.0, 200.0, 0.0]])
    b = len(v)
    v = np.vstack([v, inner, outer])
    i, o = b + np.arange(4), b + 4 + np.arange(4)
    i1, o1 = np.roll(i, -1), np.roll(o, -1)
    t = np.vstack([t, np.stack([o, o1, i1], -1), np.stack([o, i1, i], -1)])
    return Mesh(v, t, Part.SOIL, Material(SOIL_RGB, specular=0.02, shininess=8.0), category="soil")


def _draw_segments(rng: np.random.Generator, p: CornSceneParams, length: float):
    """Segment starts, ends (arc length, metres) and rolling angles (degrees) of one leaf."""
    n = int(rng.integers(p.n_segments[0], p.n_segments[1] + 1))
    while n > 1 and n * p.min_segment_m + (n - 1) * p.twist_m > length:
        n -= 1
    spare = length - n * p.min_segment_m - (n - 1) * p.twist_m
    cores = p.min_segment_m + spare * rng.dirichlet(np.full(n, 2.0)) if n > 1 else np.array([length])
    starts = np.concatenate([[0.0], np.cumsum(cores[:-1] + p.twist_m)])
    ends = starts + cores
    ends[-1] = length  # no rounding gap at the tip
    lo, hi = p.rolling_angle_deg
    step = p.min_angle_step_deg
    angles = [rng.uniform(lo, hi)]
    for _ in range(1, n):
        # uniform over [lo, prev - step] U [prev + step, hi]
        below = max(angles[-1] - step - lo, 0.0)
        above = max(hi - angles[-1] - step, 0.0)
        u = rng.uniform(0.0, below + above)
        angles.append(lo + u if u < below else angles[-1] + step + (u - below))
    return starts, ends, np.array(angles)


def _collisions(
    blade: Blade,
    collars: np.ndarray,
    azimuths: np.ndarray,
    pitch0: np.ndarray,
    pitch_tip: np.ndarray,
    others: list[_Stalk],
) -> np.ndarray:
    """For ``C`` candidate poses of ``blade`` (collars ``(C, 3)``, azimuths, collar and
    tip pitches ``(C,)``, radians), how many of 24 x 3 points of the blade (its midrib
    and both edges, on a coarse 24-row version of it) are in the soil (below 2 cm) or
    inside another plant's stalk or whorl (5 mm margin); ``(C,)`` int."""
    s = np.linspace(0.0, blade.length_m, 24)
    sigma = s / blade.length_m
    p = pitch0[:, None] + (pitch_tip - pitch0)[:, None] * sigma[None] ** 1.6
    cos_p = np.cos(p)
    t = np.stack([cos_p * np.cos(azimuths)[:, None], cos_p * np.sin(azimuths)[:, None], np.sin(p)], -1)
    steps = 0.5 * (t[:, 1:] + t[:, :-1]) * (s[1] - s[0])
    mid = collars[:, None] + np.concatenate([np.zeros((len(p), 1, 3)), np.cumsum(steps, axis=1)], axis=1)
    n = upper_normals(t.reshape(-1, 3), np.tile(blade.rolling_deg(s), len(p))).reshape(t.shape)
    w = _cross(n, t) * half_width(sigma, blade.width_m)[None, :, None]
    pts = np.concatenate([mid, mid + w, mid - w], axis=1)  # (C, 72, 3)
    hits = np.count_nonzero(pts[..., 2] < 0.02, axis=1)  # the soil's clods reach ~2 cm
    if others:
        xy = np.array([o.xy for o in others])
        r = np.array([o.radius for o in others]) + 0.005
        top = np.array([o.top for o in others])
        d = np.linalg.norm(pts[:, :, None, :2] - xy[None, None], axis=3)
        hits += np.count_nonzero((d < r) & (pts[..., 2:3] < top), axis=(1, 2))
    return hits


def _build_plant(
    rng: np.random.Generator,
    p: CornSceneParams,
    meshes: list[Mesh],
    leaves: list[CornLeafGeometry],
    plant_id: int,
    row: int,
    stalk: _Stalk,
    height: float,
    others: list[_Stalk],
) -> None:
    """Append one plant's meshes to ``meshes`` and its leaves to ``leaves``."""
    x, y = stalk.xy
    r0 = stalk.radius

    def radius_at(z: np.ndarray | float) -> np.ndarray | float:
        return r0 * (1.0 - 0.3 * np.clip(np.asarray(z) / height, 0.0, 1.0))

    tone = rng.uniform(0.9, 1.1)
    z = np.linspace(-0.02, height, 12)
    axis = np.column_stack([np.full(12, x), np.full(12, y), z])
    v, t = tube(axis, radius_at(z), n_sides=12, cap_top=False)
    stalk_index = len(meshes)
    stalk_mat = Material(_jitter(rng, STALK_RGB, p.color_jitter, (tone, tone)), 0.06, 20.0, 0.1)
    meshes.append(Mesh(v, t, Part.STALK, stalk_mat, category="stalk"))
    plant = CornPlant(plant_id, row, np.array([x, y, 0.0]), r0, height, stalk.top, stalk_index)

    # the whorl: a furled cone and two young blades standing out of it
    whorl_mat = Material(_jitter(rng, WHORL_RGB, p.color_jitter, (tone, tone)), 0.10, 25.0, 0.3)
    z = np.linspace(height - 0.01, stalk.top, 6)
    axis = np.column_stack([np.full(6, x), np.full(6, y), z])
    v, t = tube(axis, radius_at(height) * np.linspace(1.05, 0.15, 6), n_sides=10, cap_top=True)
    meshes.append(Mesh(v, t, Part.WHORL, whorl_mat, category="whorl"))
    plane = np.radians(rng.uniform(-p.leaf_azimuth_jitter_deg, p.leaf_azimuth_jitter_deg))
    first_side = rng.choice([0.0, np.pi])
    for j in range(2):
        length = rng.uniform(0.10, 0.25)
        az = first_side + j * np.pi + plane
        collar = np.array([x, y, 0.5 * (height + stalk.top)])
        young = Blade(
            collar,
            float(az),
            length,
            0.5 * rng.uniform(*p.leaf_width_mm) / 1000.0,
            np.radians(rng.uniform(72, 85)),
            np.radians(rng.uniform(15, 50)),
            np.array([0.0]),
            np.array([length]),
            np.array([90.0]),
        )
        verts, normals = young.rows(np.linspace(0.0, length, 10))
        v, n, t = _strip_mesh(verts, normals, [(0, 1), (1, 2), (2, 3)])
        meshes.append(Mesh(v, t, Part.WHORL, whorl_mat, category="whorl", normals=n))

    # collared leaves, alternating sides in the plant's plane; lower ones shorter and flatter
    n_leaves = int(rng.integers(p.n_leaves[0], p.n_leaves[1] + 1))
    z1 = rng.uniform(0.03, 0.07)
    frac = np.linspace(0.0, 1.0, n_leaves) if n_leaves > 1 else np.ones(1)
    collar_z = z1 + (height - z1) * frac**1.3
    lengths = np.sort(rng.uniform(*p.leaf_length_m, n_leaves))
    angles = np.sort(rng.uniform(*p.leaf_angle_deg, n_leaves))[::-1]
    leaf_rgb = _jitter(rng, LEAF_RGB, p.color_jitter, (tone, tone))
    jit = np.radians(p.leaf_azimuth_jitter_deg)
    for k in range(n_leaves):
        length = float(lengths[k])
        width = rng.uniform(*p.leaf_width_mm) / 1000.0
        starts, ends, rolls = _draw_segments(rng, p, length)
        # candidate poses, the first as drawn, later ones drooping less; the first that
        # stays clear of the soil and the neighbours' stalks is kept, else the best
        dev = np.clip(0.6 * plane + 0.4 * rng.uniform(-jit, jit, _TRIES), -jit, jit)
        az = first_side + (k % 2) * np.pi + dev
        leaf_angle = np.concatenate([[angles[k]], rng.uniform(*p.leaf_angle_deg, _TRIES - 1)])
        droop = rng.uniform(*p.tip_droop_deg, _TRIES) * (1.0 - np.arange(_TRIES) / _TRIES)
        r = radius_at(collar_z[k])
        collars = np.column_stack(
            [x + 0.8 * r * np.cos(az), y + 0.8 * r * np.sin(az), np.full(_TRIES, collar_z[k])]
        )
        pitch0, pitch_tip = np.radians(90.0 - leaf_angle), np.radians(-droop)
        shape = Blade(collars[0], float(az[0]), length, width, pitch0[0], pitch_tip[0], starts, ends, rolls)
        pick = int(np.argmin(_collisions(shape, collars, az, pitch0, pitch_tip, others)))
        blade = replace(
            shape,
            collar=collars[pick],
            azimuth_rad=float(az[pick]),
            pitch0_rad=float(pitch0[pick]),
            pitch_tip_rad=float(pitch_tip[pick]),
        )
        angle = float(leaf_angle[pick])
        instance_id = len(leaves) + 1
        age = SENESCENCE[k] if k < len(SENESCENCE) else 0.0
        rgb = tuple((1.0 - age) * c + age * o for c, o in zip(leaf_rgb, SENESCENT_RGB, strict=True))
        leaf_mat = Material(_jitter(rng, rgb, 0.3 * p.color_jitter), 0.12, 30.0, 0.35)
        midrib_mat = Material(_jitter(rng, MIDRIB_RGB, 0.3 * p.color_jitter), 0.10, 30.0, 0.35)
        # segment cores and the twists between them, each as a margins mesh and a midrib mesh
        pieces = []
        for i in range(len(rolls)):
            pieces.append((starts[i], ends[i], _ROW_STEP_M))
            if i + 1 < len(rolls):
                pieces.append((ends[i], starts[i + 1], _TWIST_ROW_STEP_M))
        piece_meshes = _leaf_meshes(meshes, blade, pieces, instance_id, leaf_mat, midrib_mat)
        cores = [piece_meshes[2 * i] for i in range(len(rolls))]
        centroids, areas = zip(*[_mesh_centroid([meshes[j] for j in core]) for core in cores], strict=True)
        extents = [(float(a), float(b)) for a, b in zip(starts, ends, strict=True)]
        grasps, s_grasps = _nearest_on_segments(blade, extents, np.array(centroids))
        normals = upper_normals(blade.tangent(s_grasps), rolls)
        segments = [
            CornSegmentGeometry(
                i, extents[i], float(rolls[i]), centroids[i], grasps[i], normals[i], areas[i], cores[i]
            )
            for i in range(len(rolls))
        ]
        s_mid = np.linspace(0.0, length, 61)
        leaves.append(
            CornLeafGeometry(
                instance_id=instance_id,
                plant=plant,
                leaf_index=k + 1,
                length_m=length,
                width_m=float(width),
                leaf_angle_deg=angle,
                azimuth_deg=float(np.degrees(blade.azimuth_rad)),
                midrib_world=blade.midrib(s_mid),
                midrib_s_m=s_mid,
                segments=tuple(segments),
                twist_m=p.twist_m,
            )
        )

    # the collars: pale bands where each leaf's sheath ends on the stalk
    band = Material(_jitter(rng, COLLAR_RGB, p.color_jitter, (tone, tone)), 0.05, 20.0, 0.1)
    for z in collar_z:
        ring_z = np.array([z - 0.005, z + 0.004])
        axis = np.column_stack([np.full(2, x), np.full(2, y), ring_z])
        v, t = tube(axis, 1.12 * radius_at(ring_z), n_sides=12, cap_top=False)
        meshes.append(Mesh(v, t, Part.STALK, band, category="collar"))


def _leaf_meshes(
    meshes: list[Mesh],
    blade: Blade,
    pieces: list[tuple[float, float, float]],
    instance_id: int,
    leaf_mat: Material,
    midrib_mat: Material,
) -> list[tuple[int, int]]:
    """Append each piece ``(start, end, row step)`` of the blade (arc lengths, metres) as
    two meshes, the two margins and the paler midrib strip; returns their indices in
    ``meshes`` per piece."""
    s = [np.linspace(a, b, max(int(np.ceil((b - a) / step)), 1) + 1) for a, b, step in pieces]
    verts, normals = blade.rows(np.concatenate(s))
    bounds = np.cumsum([0] + [len(x) for x in s])
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
        pair = []
        for cols, mat in (([(0, 1), (2, 3)], leaf_mat), ([(1, 2)], midrib_mat)):
            v, n, t = _strip_mesh(verts[lo:hi], normals[lo:hi], cols)
            pair.append(len(meshes))
            meshes.append(Mesh(v, t, Part.LEAF, mat, instance_id, "leaf", normals=n))
        out.append((pair[0], pair[1]))
    return out


# --------------------------------------------------------------------------- per-frame truth


def segment_of_mesh(scene: Scene) -> np.ndarray:
    """``(len(scene.meshes) + 1,)`` int8: the 0-based segment each mesh belongs to, -1
    for twists and non-leaf meshes, and -1 last (so a mesh index of -1, a miss, maps
    to -1)."""
    out = np.full(len(scene.meshes) + 1, -1, dtype=np.int8)
    for leaf in scene.targets:
        for seg in leaf.segments:
            out[list(seg.mesh_indices)] = seg.index
    return out


def corn_frame_truth(
    scene: Scene, renderer: Renderer, buffers: RenderBuffers, seq: int, rules: CornLabelRules | None = None
) -> CornFrameTruth:
    """Ground truth of a render of a corn scene: ids, parts, per-pixel segments, and per
    leaf its class, box, rolling angles and grasp points in world, camera and image."""
    del renderer  # nothing here needs another cast
    rules = rules or CornLabelRules()
    K, T = buffers.intrinsics, buffers.T_world_camera
    T_camera_world = np.linalg.inv(T)
    R_cw = T_camera_world[:3, :3]
    n = len(scene.targets)
    inst = buffers.instance_ids
    seg_ids = segment_of_mesh(scene)[buffers.mesh_index]
    visible = np.bincount(inst.ravel(), minlength=n + 1)
    key = inst.astype(np.int64) * 4 + seg_ids
    seg_visible = np.bincount(key[seg_ids >= 0], minlength=4 * (n + 1))
    boxes = find_objects(inst, max_label=n)

    truths = []
    for g in scene.targets:
        k = g.instance_id
        segments = []
        for s in g.segments:
            grasp_cam = transform_points(T_camera_world, s.grasp_world)
            segments.append(
                CornSegmentTruth(
                    index=s.index,
                    extent_m=s.extent_m,
                    rolling_angle_deg=s.rolling_angle_deg,
                    grasp_world=s.grasp_world,
                    grasp_camera=grasp_cam,
                    grasp_uv=project(K, grasp_cam),
                    centroid_world=s.centroid_world,
                    centroid_camera=transform_points(T_camera_world, s.centroid_world),
                    normal_world=s.normal_world,
                    normal_camera=R_cw @ s.normal_world,
                    visible_px=int(seg_visible[4 * k + s.index]),
                )
            )
        box = boxes[k - 1]
        truths.append(
            CornLeafTruth(
                instance_id=k,
                class_name=CLASSES[0] if visible[k] >= rules.min_visible_px else None,
                plant_id=g.plant_id,
                leaf_index=g.leaf_index,
                segments=tuple(segments),
                midrib_world=g.midrib_world,
                midrib_camera=transform_points(T_camera_world, g.midrib_world),
                box_xyxy=None if box is None else (box[1].start, box[0].start, box[1].stop, box[0].stop),
                visible_px=int(visible[k]),
            )
        )

    depth = buffers.depth_m.copy()
    depth[~np.isfinite(depth)] = np.nan
    return CornFrameTruth(
        seq=seq,
        T_world_camera=T,
        intrinsics=K,
        depth_m=depth,
        instance_ids=inst,
        part_ids=buffers.part_ids,
        targets=tuple(truths),
        segment_ids=seg_ids,
    )


PROFILE = SceneProfile(
    name="corn",
    params_from_dict=CornSceneParams.from_dict,
    build=build_corn_scene,
    truth=corn_frame_truth,
    default_view=(0.20, 60.0),
)
