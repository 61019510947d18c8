"""The procedural tea scene: a hedge-pruned tea row (Yinghong No. 9-like) with
one-bud-one-leaf shoots standing out of it, and its ground truth.

World frame (= robot base frame in the simulator): z up, metres. The canopy top is a
gentle dome around z = 0, the row runs along x, centred at ``row_center_xy``
(default (0, 0.45)). The canopy is a few hundred dark, glossy old leaves and some
brown branches over a dense dark foliage mass; on top stand ``n_shoots`` shoots, each
a thin curved stem, a pointed silvery bud at its top and one young leaf splayed away
from the bud. The keypoints of the tea seed's Fig. 1 are exact from the geometry:

- ``A``: the young leaf's apex (its midrib's end),
- ``B``: the bud's apex,
- ``C``: the lowest point of the stem's axis, where it leaves the canopy (the cut),
- ``D = (A + B + C) / 3``; the pose line runs from ``D`` to ``C``.

Colours (8-bit RGB of a surface lit from above; shading and noise move them):
old leaves (35-70, 70-105, 25-45), branches ~(95, 65, 40), foliage interior
~(33, 56, 23) and darker, young leaf ~(125, 185, 70), bud ~(175, 205, 120) with a broad
sheen, stem ~(120, 150, 70), soil ~(92, 69, 48). The shoots are lighter and yellower
than anything in the canopy, so a colour + depth rule can separate them.

The classes of the seed are decided per frame from what the camera sees (see
:class:`TeaLabelRules`): ``tea_V`` when the stem is (nearly) hidden, ``tea_I`` when
bud and leaf overlap in the view, else ``tea_Y``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import open3d as o3d
from scipy.ndimage import find_objects
from scipy.spatial.transform import Rotation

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
    ring_triangles,
    transform_points,
)

CLASSES = ("tea_Y", "tea_I", "tea_V")

# palette, albedo 0..1 (see the module docstring for what 8-bit values they give)
OLD_LEAF_RGB = (0.20, 0.345, 0.135)
FOLIAGE_RGB = (0.13, 0.22, 0.09)
BRANCH_RGB = (0.37, 0.255, 0.155)
SOIL_RGB = (0.36, 0.27, 0.19)
LEAF_RGB = (0.49, 0.725, 0.275)
BUD_RGB = (0.686, 0.804, 0.47)
STEM_RGB = (0.47, 0.59, 0.275)


# --------------------------------------------------------------------------- params


@dataclass(frozen=True)
class TeaSceneParams:
    """Parameters of the tea scene (the ``scene:`` mapping of a ``sim`` camera).

    Lengths are metres unless the name says ``_mm``; ``(lo, hi)`` pairs are uniform
    ranges that each shoot or leaf draws from.
    """

    n_shoots: int = 18
    n_old_leaves: int = 360
    n_branches: int = 36
    row_length_m: float = 0.8
    row_width_m: float = 0.5
    row_center_xy: tuple[float, float] = (0.0, 0.45)
    #: x, y extent (centred on the row) in which shoots stand
    shoot_area_m: tuple[float, float] = (0.44, 0.26)
    min_shoot_spacing_m: float = 0.035
    stem_length_mm: tuple[float, float] = (15.0, 40.0)
    stem_diameter_mm: tuple[float, float] = (2.0, 3.0)
    #: the stem's growth direction is within this angle of vertical
    max_growth_tilt_deg: float = 35.0
    bud_length_mm: tuple[float, float] = (15.0, 25.0)
    bud_diameter_mm: tuple[float, float] = (4.0, 6.0)
    leaf_length_mm: tuple[float, float] = (25.0, 45.0)
    leaf_width_mm: tuple[float, float] = (12.0, 22.0)
    #: angle between the bud's axis and the young leaf's midrib
    leaf_splay_deg: tuple[float, float] = (15.0, 60.0)
    old_leaf_length_mm: tuple[float, float] = (50.0, 90.0)
    #: relative per-instance colour jitter (1 sigma)
    color_jitter: float = 0.05

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, prefix: str = "camera.scene") -> TeaSceneParams:
        """Validated parameters from a config mapping; ``ConfigError("<prefix>.<key>", ...)``."""
        return params_from_dict(cls, d, prefix, "tea scene parameter")

    def _validate(self, prefix: str) -> None:
        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"{prefix}.{key}", problem)

        for key, (lo, hi) in {"n_shoots": (1, 60), "n_old_leaves": (0, 3000), "n_branches": (0, 500)}.items():
            if not lo <= getattr(self, key) <= hi:
                raise bad(key, f"must be in {lo}..{hi}, got {getattr(self, key)}")
        for key in ("row_length_m", "row_width_m"):
            if getattr(self, key) <= 0:
                raise bad(key, f"must be positive, got {getattr(self, key)}")
        for key in ("min_shoot_spacing_m", "color_jitter"):
            if getattr(self, key) < 0:
                raise bad(key, f"must not be negative, got {getattr(self, key)}")
        if not 0 <= self.max_growth_tilt_deg <= 80:
            raise bad("max_growth_tilt_deg", f"must be in [0, 80], got {self.max_growth_tilt_deg}")
        ax, ay = self.shoot_area_m
        if not (0 < ax <= self.row_length_m and 0 < ay <= self.row_width_m):
            raise bad("shoot_area_m", f"must be positive and fit inside the row, got [{ax}, {ay}]")
        for key in (
            "stem_length_mm",
            "stem_diameter_mm",
            "bud_length_mm",
            "bud_diameter_mm",
            "leaf_length_mm",
            "leaf_width_mm",
            "leaf_splay_deg",
            "old_leaf_length_mm",
        ):
            lo, hi = getattr(self, key)
            if not 0 < lo <= hi:
                raise bad(key, f"expected 0 < lo <= hi, got [{lo}, {hi}]")
        if self.leaf_splay_deg[1] > 90:
            raise bad("leaf_splay_deg", f"must be at most 90 degrees, got {self.leaf_splay_deg[1]}")


@dataclass(frozen=True)
class TeaLabelRules:
    """How a shoot's class is decided from one view.

    A shoot with fewer than ``min_visible_px`` visible pixels gets no class (it is
    not a target in that frame). Otherwise it is ``tea_V`` if its stem shows fewer
    than ``max(stem_min_px, stem_min_fraction * stem silhouette)`` pixels, ``tea_I``
    if at least ``overlap_fraction`` of the smaller of bud and leaf silhouettes lies
    on the other (one hides the other), else ``tea_Y``.
    """

    min_visible_px: int = 30
    stem_min_px: int = 6
    stem_min_fraction: float = 0.2
    overlap_fraction: float = 0.5


# --------------------------------------------------------------------------- truth types


@dataclass(frozen=True)
class Keypoints:
    """The seed's keypoints of one shoot, each ``(3,)`` (a frame's coordinates, metres)
    or ``(2,)`` (pixels ``(u, v)``): leaf apex ``A``, bud apex ``B``, stem bottom ``C``,
    centroid ``D``."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    @classmethod
    def from_abc(cls, A: np.ndarray, B: np.ndarray, C: np.ndarray) -> Keypoints:
        A, B, C = (np.asarray(p, dtype=np.float64) for p in (A, B, C))
        return cls(A, B, C, (A + B + C) / 3.0)

    @property
    def direction(self) -> np.ndarray:
        """Unit vector of the pose line, from ``D`` towards ``C``."""
        v = self.C - self.D
        return v / np.linalg.norm(v)

    def as_array(self) -> np.ndarray:
        """``(4, k)`` rows A, B, C, D."""
        return np.stack([self.A, self.B, self.C, self.D])

    def transformed(self, T: np.ndarray) -> Keypoints:
        """The same points under the ``(4, 4)`` transform ``T``."""
        A, B, C, D = transform_points(T, self.as_array())
        return Keypoints(A, B, C, D)


@dataclass(frozen=True)
class ShootGeometry:
    """One shoot as built, world frame. ``stem_axis`` is ``(K, 3)`` from ``C`` up to the
    stem top; ``bud_axis``, ``leaf_axis`` are unit directions (base to apex)."""

    instance_id: int
    keypoints: Keypoints
    stem_axis: np.ndarray
    bud_axis: np.ndarray
    leaf_axis: np.ndarray
    stem_length_m: float
    stem_diameter_m: float
    bud_length_m: float
    bud_diameter_m: float
    leaf_length_m: float
    leaf_width_m: float
    splay_deg: float
    growth_tilt_deg: float


@dataclass(frozen=True)
class ShootTruth:
    """What is true about one shoot in one frame.

    Attributes:
        instance_id: its id in ``FrameTruth.instance_ids`` (1-based).
        class_name: ``"tea_Y"``, ``"tea_I"``, ``"tea_V"``, or None when it is seen by
            fewer than ``TeaLabelRules.min_visible_px`` pixels (not a target here).
        world, camera: keypoints in the world and camera optical frame, metres;
            ``.direction`` is the unit pose line D->C in that frame.
        uv: keypoints projected into the image, pixels (whether seen or hidden).
        box_xyxy: box of the visible mask in pixel-edge coordinates
            ``(u_min, v_min, u_max + 1, v_max + 1)`` (pixel ``u`` spans ``[u, u+1)``,
            as COCO and YOLO boxes), None if no pixel is visible.
        visible_px: visible pixels per part, ``{"stem", "bud", "leaf"}``.
        silhouette_px: pixels each part would cover with nothing in front of it.
        bud_leaf_overlap: share of the smaller of the bud and leaf silhouettes that
            lies on the other, 0..1.
    """

    instance_id: int
    class_name: str | None
    world: Keypoints
    camera: Keypoints
    uv: Keypoints
    box_xyxy: tuple[int, int, int, int] | None
    visible_px: dict[str, int]
    silhouette_px: dict[str, int]
    bud_leaf_overlap: float

    @property
    def n_visible_px(self) -> int:
        return int(sum(self.visible_px.values()))


# --------------------------------------------------------------------------- geometry


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit ``a``."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(ref - (ref @ a) * a)


def _rotate(v: np.ndarray, axis: np.ndarray, angle_rad: float) -> np.ndarray:
    return Rotation.from_rotvec(_unit(axis) * angle_rad).apply(v)


@dataclass(frozen=True, eq=False)
class CanopySurface:
    """The canopy top ``z = height(x, y)`` (world, metres): a dome across the row, a
    few gentle bumps, and a steep fall-off past the row's ends.

    ``bumps`` is ``(k, 4)``: amplitude m, kx rad/m, ky rad/m, phase rad.
    """

    center_xy: tuple[float, float]
    length_m: float
    width_m: float
    dome_m: float
    bumps: np.ndarray

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Canopy height at world ``(x, y)`` (any matching shapes), metres."""
        x = np.asarray(x, dtype=np.float64) - self.center_xy[0]
        y = np.asarray(y, dtype=np.float64) - self.center_xy[1]
        h = -self.dome_m * np.square(y / (0.5 * self.width_m))
        amp, kx, ky, phase = self.bumps.T
        h = h + np.sum(amp * np.sin(x[..., None] * kx + y[..., None] * ky + phase), axis=-1)
        return h - 0.5 * np.maximum(np.abs(x) - 0.5 * self.length_m, 0.0)

    def occlusion(self, points: np.ndarray) -> np.ndarray:
        """Light reaching ``(N, 3)`` world points, 0.2..1: 1 on and above the canopy top,
        falling with depth below it (the bush shades its own interior)."""
        below = self.height(points[:, 0], points[:, 1]) - points[:, 2]
        return 0.2 + 0.8 * np.exp(-np.maximum(below, 0.0) / 0.025)


def leaf_grid(
    length: np.ndarray,
    width: np.ndarray,
    fold: np.ndarray,
    curl_per_m: np.ndarray,
    shape: tuple[float, float],
    n_s: int,
    n_t: int,
    centred: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """Leaf blades in their own frame, batched over ``N`` leaves.

    x runs along the midrib (base to apex), y across, z out of the upper face. The
    half-width at fraction ``s`` of the length is ``width/2 * s^a (1-s)^b`` normalised
    to 1 at its widest (``shape = (a, b)``: elliptic with a pointed apex); ``fold``
    raises the margins by ``fold * |y|`` (a cupped blade) and ``curl_per_m`` bends the
    midrib away from the upper face, ``z -= curl/2 * x^2``.

    Returns ``(vertices (N, n_s * n_t, 3), apex (N, 3))``; the grid is row-major
    (``s`` slow, ``t`` fast), ``centred`` puts the origin mid-blade instead of at the base.
    """
    a, b = shape
    s = np.linspace(0.0, 1.0, n_s)
    t = np.linspace(-1.0, 1.0, n_t)
    profile = s**a * (1.0 - s) ** b
    profile /= profile.max()
    S, T = np.meshgrid(s, t, indexing="ij")
    P = np.repeat(profile, n_t).reshape(n_s, n_t)
    L = np.asarray(length, dtype=np.float64)[:, None, None]
    x = S[None] * L - (0.5 * L if centred else 0.0)
    y = T[None] * P[None] * 0.5 * np.asarray(width, dtype=np.float64)[:, None, None]
    k = np.asarray(curl_per_m, dtype=np.float64)[:, None, None]
    z = np.asarray(fold, dtype=np.float64)[:, None, None] * np.abs(y) - 0.5 * k * np.square(x)
    verts = np.stack([x, y, z], axis=-1).reshape(len(L), n_s * n_t, 3)
    apex = verts[:, (n_s - 1) * n_t + n_t // 2]
    return verts, apex


def tube(
    axis: np.ndarray, radii: np.ndarray, n_sides: int = 6, cap_top: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """A tube around a ``(K, 3)`` polyline with ``(K,)`` radii; ``(vertices, triangles)``.

    The rings share one reference direction, fine for the gently curved stems and twigs
    here. With ``cap_top`` the last ring is closed by a fan.
    """
    tangents = np.gradient(axis, axis=0)
    tangents = _unit(tangents)
    ref = _perpendicular(_unit(axis[-1] - axis[0]))
    n = _unit(ref - (tangents @ ref)[:, None] * tangents)
    b = np.cross(tangents, n)
    ang = np.linspace(0.0, 2 * np.pi, n_sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * n[:, None] + np.sin(ang)[None, :, None] * b[:, None]
    verts = (axis[:, None] + radii[:, None, None] * ring).reshape(-1, 3)
    k = len(axis)
    tris = ring_triangles(k, n_sides)
    if cap_top:
        centre = len(verts)
        verts = np.vstack([verts, axis[-1]])
        last = (k - 1) * n_sides + np.arange(n_sides)
        tris = np.vstack([tris, np.stack([last, np.roll(last, -1), np.full(n_sides, centre)], -1)])
    return verts, tris


def spindle(
    base: np.ndarray,
    axis: np.ndarray,
    length: float,
    radius: float,
    flatten: float = 0.8,
    n_s: int = 12,
    n_sides: int = 10,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A tea bud: a closed, pointed body of revolution (slightly flattened) from ``base``
    along unit ``axis``; widest at ~35 % of its length. Returns ``(vertices,
    triangles, apex)`` with the apex an exact vertex."""
    s = np.linspace(0.0, 1.0, n_s)
    profile = (s + 0.12) ** 0.6 * (1.0 - s) ** 0.85
    profile /= profile.max()
    centre = base[None] + (s * length)[:, None] * axis[None]
    r = radius * profile
    u = _perpendicular(axis)
    w = np.cross(axis, u)
    ang = np.linspace(0.0, 2 * np.pi, n_sides, endpoint=False)
    ring = np.cos(ang)[:, None] * u[None] + flatten * np.sin(ang)[:, None] * w[None]
    verts = (centre[:, None] + r[:, None, None] * ring[None]).reshape(-1, 3)
    tris = ring_triangles(n_s, n_sides)
    # close the base with a fan; the apex ring (r = 0) closes itself
    bottom = len(verts)
    verts = np.vstack([verts, base])
    first = np.arange(n_sides)
    tris = np.vstack([tris, np.stack([np.roll(first, -1), first, np.full(n_sides, bottom)], -1)])
    return verts, tris, centre[-1].copy()


def _jitter(rng: np.random.Generator, rgb: tuple[float, float, float], sigma: float, brightness=(1.0, 1.0)):
    c = np.asarray(rgb) * rng.uniform(*brightness) * (1.0 + sigma * rng.standard_normal(3))
    return tuple(float(v) for v in np.clip(c, 0.0, 1.0))


# --------------------------------------------------------------------------- building


def build_tea_scene(seed: int, params: TeaSceneParams | None = None) -> Scene:
    """The tea row for ``seed``; the same seed and parameters give the same scene."""
    p = params or TeaSceneParams()
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0x7EA])))
    cx, cy = p.row_center_xy
    L, W = p.row_length_m, p.row_width_m
    n_bumps = 5
    bumps = np.column_stack(
        [
            rng.uniform(0.002, 0.006, n_bumps),
            rng.uniform(-40, 40, n_bumps),
            rng.uniform(-40, 40, n_bumps),
            rng.uniform(0, 2 * np.pi, n_bumps),
        ]
    )
    canopy = CanopySurface((cx, cy), L, W, 0.03, bumps)
    meshes: list[Mesh] = []

    # soil and the dense interior of the bush
    soil = np.array(
        [[cx - 2, cy - 2, -0.35], [cx + 2, cy - 2, -0.35], [cx + 2, cy + 2, -0.35], [cx - 2, cy + 2, -0.35]]
    )
    meshes.append(Mesh(soil, [[0, 1, 2], [0, 2, 3]], Part.SOIL, Material(SOIL_RGB), category="soil"))
    nx, ny = int(L / 0.01) + 1, int(W / 0.01) + 1
    gx, gy = np.meshgrid(
        np.linspace(cx - L / 2, cx + L / 2, nx), np.linspace(cy - W / 2, cy + W / 2, ny), indexing="ij"
    )
    lumps = cv2.GaussianBlur(rng.standard_normal(gx.shape), (0, 0), 1.5)  # lumps ~3 cm across
    gz = canopy.height(gx, gy) - 0.035 + 0.012 * lumps / lumps.std()
    meshes.append(
        Mesh(
            np.stack([gx, gy, gz], -1).reshape(-1, 3),
            grid_triangles(nx, ny),
            Part.FOLIAGE,
            Material(FOLIAGE_RGB, specular=0.05, shininess=20.0),
            category="foliage",
        )
    )

    # branches: brown twigs inside the canopy, a few reaching up to the surface
    for _ in range(p.n_branches):
        x0, y0 = cx + rng.uniform(-L / 2, L / 2), cy + rng.uniform(-W / 2, W / 2) * 0.9
        start = np.array([x0, y0, canopy.height(x0, y0) - rng.uniform(0.012, 0.06)])
        az, el = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(-10, 35))
        d = np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        length = rng.uniform(0.04, 0.12)
        bend = _perpendicular(d) * rng.uniform(-0.1, 0.1) * length
        s = np.linspace(0, 1, 7)
        axis = start + s[:, None] * length * d + (s**2)[:, None] * bend
        r = rng.uniform(0.0012, 0.0028) * (1 - 0.4 * s)
        # twigs stay inside the bush: lower any part that would poke out of its top
        ceiling = canopy.height(axis[:, 0], axis[:, 1]) - 0.004
        axis[:, 2] = np.minimum(axis[:, 2], ceiling)
        v, t = tube(axis, r, n_sides=6)
        mat = Material(_jitter(rng, BRANCH_RGB, p.color_jitter, (0.8, 1.15)), specular=0.03, shininess=10.0)
        meshes.append(Mesh(v, t, Part.BRANCH, mat, category="branch"))

    # old leaves, all at once
    n = p.n_old_leaves
    if n:
        lengths = rng.uniform(*p.old_leaf_length_mm, n) / 1000.0
        widths = lengths * rng.uniform(0.36, 0.46, n)
        n_s, n_t = 15, 5
        local, _ = leaf_grid(
            lengths, widths, rng.uniform(0.05, 0.35, n), rng.uniform(0, 12, n), (0.6, 0.75), n_s, n_t, True
        )
        yaw = rng.uniform(0, 2 * np.pi, n)
        pitch = np.radians(rng.normal(-4, 12, n))
        roll = np.radians(rng.normal(0, 18, n))
        R = Rotation.from_euler("ZYX", np.column_stack([yaw, pitch, roll])).as_matrix()
        x = cx + rng.uniform(-L / 2 + 0.02, L / 2 - 0.02, n)
        y = cy + rng.uniform(-W / 2 + 0.02, W / 2 - 0.02, n)
        z = canopy.height(x, y) - np.minimum(rng.exponential(0.009, n), 0.04)
        verts = np.einsum("nij,nvj->nvi", R, local) + np.column_stack([x, y, z])[:, None]
        tris = grid_triangles(n_s, n_t)
        brightness = rng.uniform(0.75, 1.2, n)
        tint = 1.0 + p.color_jitter * rng.standard_normal((n, 3))
        albedo = np.clip(np.asarray(OLD_LEAF_RGB) * brightness[:, None] * tint, 0, 1)
        spec = rng.uniform(0.10, 0.22, n)
        for k in range(n):
            mat = Material(tuple(albedo[k]), specular=float(spec[k]), shininess=45.0, translucency=0.2)
            meshes.append(Mesh(verts[k], tris, Part.OLD_LEAF, mat, category="old_leaf"))

    # shoots stand on the canopy: find its top under each with a downward ray
    canopy_rc = o3d.t.geometry.RaycastingScene()
    for m in meshes[1:]:
        canopy_rc.add_triangles(
            o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32))
        )
    targets: list[ShootGeometry] = []
    placed: list[np.ndarray] = []
    ax, ay = p.shoot_area_m
    for _ in range(200 * p.n_shoots):
        if len(targets) == p.n_shoots:
            break
        xy = np.array([cx + rng.uniform(-ax / 2, ax / 2), cy + rng.uniform(-ay / 2, ay / 2)])
        if placed and np.min(np.linalg.norm(np.array(placed) - xy, axis=1)) < p.min_shoot_spacing_m:
            continue
        ray = np.array([[xy[0], xy[1], 0.3, 0.0, 0.0, -1.0]], dtype=np.float32)
        t_hit = float(canopy_rc.cast_rays(o3d.core.Tensor(ray))["t_hit"].numpy()[0])
        base_z = 0.3 - t_hit
        if not np.isfinite(t_hit) or base_z < canopy.height(*xy) - 0.015:
            continue  # a gap in the canopy: no shoot grows out of the dark
        shoot = _build_shoot(rng, p, len(targets) + 1, np.array([xy[0], xy[1], base_z]), canopy)
        if shoot is None:
            continue
        geometry, shoot_meshes = shoot
        targets.append(geometry)
        meshes.extend(shoot_meshes)
        placed.append(xy)

    return Scene(
        profile="tea",
        seed=int(seed),
        meshes=meshes,
        targets=targets,
        light_dir=np.array([0.25, -0.35, 1.0]),
        occlusion=canopy.occlusion,
        look_at=np.array([cx, cy, 0.0]),
        params=p,
    )


def _build_shoot(
    rng: np.random.Generator, p: TeaSceneParams, instance_id: int, C: np.ndarray, canopy: CanopySurface
) -> tuple[ShootGeometry, list[Mesh]] | None:
    """One shoot rooted at ``C``; None if no leaf pose keeps it out of the canopy."""
    tilt = np.radians(p.max_growth_tilt_deg) * np.sqrt(rng.uniform())
    azimuth = rng.uniform(0, 2 * np.pi)
    growth = np.array([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), np.cos(tilt)])
    stem_len = rng.uniform(*p.stem_length_mm) / 1000.0
    stem_r = rng.uniform(*p.stem_diameter_mm) / 2000.0
    side = _perpendicular(growth)
    side = _rotate(side, growth, rng.uniform(0, 2 * np.pi))
    bend = rng.uniform(-0.15, 0.15) * stem_len
    s = np.linspace(0.0, 1.0, 8)
    stem_axis = C + np.outer(s * stem_len, growth) + np.outer(s**2 * bend, side)
    top = stem_axis[-1]
    top_dir = _unit(stem_len * growth + 2 * bend * side)

    bud_len = rng.uniform(*p.bud_length_mm) / 1000.0
    bud_r = rng.uniform(*p.bud_diameter_mm) / 2000.0
    bud_axis = _rotate(top_dir, _perpendicular(top_dir), np.radians(rng.uniform(-8, 8)))
    bud_base = top - 0.5 * stem_r * bud_axis
    bud_v, bud_t, B = spindle(bud_base, bud_axis, bud_len, bud_r, flatten=rng.uniform(0.7, 0.9))

    leaf_len = rng.uniform(*p.leaf_length_mm) / 1000.0
    leaf_w = min(rng.uniform(*p.leaf_width_mm) / 1000.0, 0.7 * leaf_len)
    attach = C + (0.88 * stem_len) * growth + (0.88**2 * bend) * side
    for _ in range(12):
        splay = np.radians(rng.uniform(*p.leaf_splay_deg))
        q = _rotate(_perpendicular(bud_axis), bud_axis, rng.uniform(0, 2 * np.pi))
        u = np.cos(splay) * bud_axis + np.sin(splay) * q
        lateral = _unit(np.cross(bud_axis, q))
        lateral = _rotate(lateral, u, np.radians(rng.normal(0, 20)))
        normal = np.cross(u, lateral)
        local, apex = leaf_grid(
            np.array([leaf_len]),
            np.array([leaf_w]),
            np.array([rng.uniform(0.1, 0.4)]),
            np.array([rng.uniform(0, 25)]),
            (0.5, 0.8),
            15,
            7,
            False,
        )
        R = np.column_stack([u, lateral, normal])
        petiole = attach + 0.8 * stem_r * q
        leaf_v = local[0] @ R.T + petiole
        A = apex[0] @ R.T + petiole
        surface = canopy.height(leaf_v[:, 0], leaf_v[:, 1])
        if A[2] > canopy.height(A[0], A[1]) + 0.004 and np.all(leaf_v[:, 2] > surface - 0.006):
            break
    else:
        return None
    if B[2] < canopy.height(B[0], B[1]) + 0.01:
        return None

    radii = stem_r * (1.0 - 0.3 * s)
    stem_v, stem_t = tube(stem_axis, radii, n_sides=6)
    meshes = [
        Mesh(
            stem_v,
            stem_t,
            Part.STEM,
            Material(_jitter(rng, STEM_RGB, p.color_jitter), 0.05, 20.0, 0.2),
            instance_id,
            "shoot",
        ),
        Mesh(
            bud_v,
            bud_t,
            Part.BUD,
            Material(_jitter(rng, BUD_RGB, p.color_jitter), 0.30, 6.0, 0.3),
            instance_id,
            "shoot",
        ),
        Mesh(
            leaf_v,
            grid_triangles(15, 7),
            Part.LEAF,
            Material(_jitter(rng, LEAF_RGB, p.color_jitter, (0.92, 1.08)), 0.10, 25.0, 0.35),
            instance_id,
            "shoot",
        ),
    ]
    geometry = ShootGeometry(
        instance_id=instance_id,
        keypoints=Keypoints.from_abc(A, B, C),
        stem_axis=stem_axis,
        bud_axis=bud_axis,
        leaf_axis=u,
        stem_length_m=stem_len,
        stem_diameter_m=2 * stem_r,
        bud_length_m=bud_len,
        bud_diameter_m=2 * bud_r,
        leaf_length_m=leaf_len,
        leaf_width_m=leaf_w,
        splay_deg=float(np.degrees(splay)),
        growth_tilt_deg=float(np.degrees(tilt)),
    )
    return geometry, meshes


# --------------------------------------------------------------------------- per-frame truth


def tea_frame_truth(
    scene: Scene, renderer: Renderer, buffers: RenderBuffers, seq: int, rules: TeaLabelRules | None = None
) -> FrameTruth:
    """Ground truth of a render of a tea scene: ids, parts, keypoints, classes."""
    rules = rules or TeaLabelRules()
    K, T = buffers.intrinsics, buffers.T_world_camera
    T_camera_world = np.linalg.inv(T)
    n = max((g.instance_id for g in scene.targets), default=0)  # a cut shoot leaves a gap
    inst, part = buffers.instance_ids, buffers.part_ids
    parts = {"stem": Part.STEM, "bud": Part.BUD, "leaf": Part.LEAF}
    visible = {name: np.bincount(inst[part == pid], minlength=n + 1) for name, pid in parts.items()}
    sil = {name: renderer.silhouette(K, T, pid) for name, pid in parts.items()}
    sil_px = {name: np.bincount(img.ravel(), minlength=n + 1) for name, img in sil.items()}
    both = (sil["bud"] > 0) & (sil["bud"] == sil["leaf"])
    overlap_px = np.bincount(sil["bud"][both], minlength=n + 1)
    boxes = find_objects(inst, max_label=n)

    truths = []
    for g in scene.targets:
        k = g.instance_id
        vis = {name: int(c[k]) for name, c in visible.items()}
        sil_k = {name: int(c[k]) for name, c in sil_px.items()}
        smaller = min(sil_k["bud"], sil_k["leaf"])
        overlap = float(overlap_px[k] / smaller) if smaller else 0.0
        if sum(vis.values()) < rules.min_visible_px:
            cls = None
        elif vis["stem"] < max(rules.stem_min_px, rules.stem_min_fraction * sil_k["stem"]):
            cls = "tea_V"
        elif overlap >= rules.overlap_fraction:
            cls = "tea_I"
        else:
            cls = "tea_Y"
        box = boxes[k - 1]
        box_xyxy = None if box is None else (box[1].start, box[0].start, box[1].stop, box[0].stop)
        cam = g.keypoints.transformed(T_camera_world)
        uv = Keypoints(*project(K, cam.as_array()))
        truths.append(ShootTruth(k, cls, g.keypoints, cam, uv, box_xyxy, vis, sil_k, overlap))

    depth = buffers.depth_m.copy()
    depth[~np.isfinite(depth)] = np.nan
    return FrameTruth(
        seq=seq,
        T_world_camera=T,
        intrinsics=K,
        depth_m=depth,
        instance_ids=inst,
        part_ids=part,
        targets=tuple(truths),
    )


PROFILE = SceneProfile(
    name="tea",
    params_from_dict=TeaSceneParams.from_dict,
    build=build_tea_scene,
    truth=tea_frame_truth,
)
