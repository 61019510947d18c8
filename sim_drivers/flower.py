"""The procedural flower scene: a greenhouse bench of potted edible flowers seen from
above (French marigold *Tagetes patula*, snapdragon *Antirrhinum majus*, pansy and
horned pansy *Viola x wittrockiana* / *V. cornuta*, after the flower seed), and its
ground truth: per flower its top centre, main axis, diameter ``d``, height ``h`` and
plucking point.

World frame (= robot base frame in the simulator): z up, metres, the bench top at
z = 0. The bench (``bench_length_m`` along x, ``bench_width_m`` = 1.10 m across, as in
the seed's greenhouse) is centred on ``bench_center_xy``; the floor is 0.70 m below it.
Square pots stand on it in a grid, each holding one plant: a mound of foliage with
species-typical leaves (marigold: dark, finely lobed; snapdragon: narrow, lanceolate,
also up its spike; pansy: rounded, crenate) and its flowers. Species come in blocks of
``patch_pots`` x ``patch_pots`` pots, like a bench of several varieties.

Flowers, each a target instance with ``instance_id`` 1..n:

- marigold: a double pompom head of ~70 ruffled petals laid like tiles on a dome, a
  denser centre, a long green involucre (calyx) under it, upright on its stem;
  orange, gold, lemon or mahogany-and-gold.
- snapdragon: a spike (a stem leaning ``snapdragon_lean_deg``) with green buds at its
  tip and lipped florets spiralling round it below; each floret is one flower (the
  seed's 28 mm snapdragon "flowers", which "lean to one side"): a face of a two-lobed
  upper lip raised like a hood and a three-lobed reflexed lower lip, on it the (often
  yellow) palate bulge that closes the dark slit of the mouth, a corolla tube and a
  small calyx, on a short pedicel out of the spike; its main axis
  is ``snapdragon_tilt_deg`` from the spike's; pink, magenta, red, yellow, white or
  bronze.
- pansy: a flat face of five petals (two upper, two lateral, one lower) with a dark
  blotch on the lower three (sometimes all five), a yellow eye, a short calyx, on a
  long pedicel; purple, violet-blue, yellow, white or purple-over-yellow.

Geometry of every flower, along its unit main axis ``a`` (pointing from the top down
the stem): the top centre ``top`` is where the axis leaves the flower's upper surface
(an exact vertex: the middle of the marigold's centre, of the snapdragon's mouth, of
the pansy's eye, a bud's apex; a marigold's inner petals and a snapdragon's upper lip
rise above it); head and calyx end above depth ``h - gap`` along the axis, and the
stem runs straight along the axis from inside the calyx through the plucking point
``top + h * a`` (the seed: the centre point "translated down along the main vertical
vector by h"; in hand harvest just below the calyx), then bends into the plant. The
diameter ``d`` is that of the smallest circle about the axis that holds the head (the
seed's top-view diameter, Fig. 8b): ``d = 2 * max`` distance of a head vertex from the
axis, exactly.

Sizes follow the seed: diameters uniform in ``marigold_diameter_mm`` (28-44, mean 36),
``snapdragon_diameter_mm`` (22-34, mean 28), and for pansy a triangular distribution on
``pansy_diameter_mm`` (25-60) with its mode a quarter of the way up (most are the small
horned pansy, a tail of large ones up to 60 mm). Heights come from Table 4's
regressions, as read from the seed (d, h in mm)::

    pansy       h = 0.36 d + 26.33    upper bound of the 85 % interval  0.36 d + 43.20
    snapdragon  h = 0.38 d +  5.33                                      0.38 d + 34.57
    marigold    h = 0.66 d +  7.10                                      0.66 d + 37.91

plus a Gaussian residual of ``*_h_sigma_mm`` clipped at ``h_clip_sigma`` sigmas. The
seed does not give the residual spread. Its upper bounds sit 17-31 mm above the fits,
which, read as an 85 % prediction interval, would need sigma = 12-21 mm, more than the
snapdragon's whole 16 mm height; we take a few mm instead (so the seed's upper bound
over-estimates h nearly always, and the evaluation reports by how much).

Ripeness: the seed annotates only flowers 70-80 % open. ``unripe_fraction`` of the
flowers are closed buds (a bud on its calyx; for snapdragon the upper florets of a
spike); they have an instance and full truth but never a class: only ripe flowers are
targets. Density: ``flowers_per_m2`` (3-50, the seed's range) flowers, ripe and unripe,
per m^2 of bench.

Colours (8-bit RGB of a surface lit from above; shading and noise move them):
marigold (245, 110, 5) / (250, 170, 10) / (250, 210, 30) / (155, 35, 15) with gold;
snapdragon (235, 105, 160) and the others above, palate ~(250, 210, 40); pansy
(100, 45, 150) / (90, 75, 190) / (245, 210, 40) / (230, 230, 225), blotch ~(30, 10, 40);
calyx ~(70, 125, 40), stems ~(75, 120, 45), leaves (35-60, 85-115, 25-40), the foliage
mound under them ~(25, 55, 18) and darker with depth (``Scene.occlusion``), pots
terracotta ~(150, 70, 40) or black, soil ~(60, 45, 28), bench galvanised
~(140, 143, 143), all darker in the shade under the plants.
"""

from __future__ import annotations

from dataclasses import dataclass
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
    ring_triangles,
    transform_points,
)

SPECIES = ("marigold", "snapdragon", "pansy")
#: the classes a ripe flower can get (its species)
CLASSES = SPECIES
#: parts that make up a flower's head (its diameter is theirs) and its instance mask
HEAD_PARTS = (Part.PETAL, Part.FLOWER_CENTRE, Part.BUD)
FLOWER_PARTS = (*HEAD_PARTS, Part.CALYX)


@dataclass(frozen=True)
class HeightRegression:
    """One row of the flower seed's Table 4: ``h = slope * d + intercept`` (mm), the
    least-squares fit and the upper boundary of its 85 % interval (same slope)."""

    slope: float
    intercept_mm: float
    upper_intercept_mm: float

    def fit_mm(self, d_mm: np.ndarray | float) -> np.ndarray | float:
        """The fitted height (mm) at diameter ``d_mm``."""
        return self.slope * d_mm + self.intercept_mm

    def upper_mm(self, d_mm: np.ndarray | float) -> np.ndarray | float:
        """The 85 % upper boundary (mm) at diameter ``d_mm``: the seed's estimate of h."""
        return self.slope * d_mm + self.upper_intercept_mm


#: Table 4 of the flower seed, per species
TABLE4: dict[str, HeightRegression] = {
    "pansy": HeightRegression(0.36, 26.33, 43.20),
    "snapdragon": HeightRegression(0.38, 5.33, 34.57),
    "marigold": HeightRegression(0.66, 7.10, 37.91),
}

# palette, albedo 0..1
MARIGOLD_RGB = {
    "orange": ((0.96, 0.40, 0.02), (0.90, 0.30, 0.01)),
    "gold": ((0.98, 0.64, 0.04), (0.95, 0.50, 0.02)),
    "lemon": ((0.98, 0.82, 0.12), (0.96, 0.70, 0.06)),
    "mahogany": ((0.58, 0.12, 0.05), (0.97, 0.62, 0.05)),  # red outer rings, gold centre
}
SNAPDRAGON_RGB = {
    "pink": (0.93, 0.42, 0.64),
    "magenta": (0.78, 0.12, 0.45),
    "red": (0.72, 0.07, 0.12),
    "yellow": (0.97, 0.86, 0.26),
    "white": (0.93, 0.91, 0.84),
    "bronze": (0.94, 0.52, 0.30),
}
PALATE_RGB = (0.98, 0.80, 0.14)
PANSY_RGB = {  # (upper petals, lower petals)
    "purple": ((0.40, 0.16, 0.60), (0.40, 0.16, 0.60)),
    "violet_blue": ((0.36, 0.30, 0.76), (0.36, 0.30, 0.76)),
    "yellow": ((0.97, 0.82, 0.14), (0.97, 0.82, 0.14)),
    "white": ((0.91, 0.91, 0.88), (0.91, 0.91, 0.88)),
    "purple_yellow": ((0.45, 0.17, 0.62), (0.97, 0.80, 0.16)),
}
BLOTCH_RGB = (0.11, 0.035, 0.15)
EYE_RGB = (0.98, 0.84, 0.10)
CALYX_RGB = (0.27, 0.48, 0.15)
STEM_RGB = (0.29, 0.46, 0.17)
BUD_GREEN_RGB = (0.36, 0.55, 0.20)
LEAF_RGB = {"marigold": (0.14, 0.33, 0.10), "snapdragon": (0.23, 0.45, 0.15), "pansy": (0.21, 0.42, 0.13)}
FOLIAGE_RGB = (0.10, 0.21, 0.07)
SOIL_RGB = (0.24, 0.17, 0.11)
POT_RGB = {"terracotta": (0.59, 0.28, 0.15), "black": (0.075, 0.075, 0.08)}
BENCH_RGB = (0.55, 0.56, 0.56)
FLOOR_RGB = (0.42, 0.41, 0.39)

MOUND_SINK_M = 0.02  # the foliage mound's top lies this far under the leaves' layer
FLOOR_DEPTH_M = 0.70  # bench height above the floor (the seed's benches are 70 cm high)
_PETAL_MAT = {"specular": 0.06, "shininess": 12.0, "translucency": 0.35}


# --------------------------------------------------------------------------- params


@dataclass(frozen=True)
class FlowerSceneParams:
    """Parameters of the flower scene (the ``scene:`` mapping of a ``sim`` camera).

    Lengths are metres unless the name says ``_mm``; ``(lo, hi)`` pairs are ranges
    that each flower, plant or pot draws from (uniform unless said otherwise).

    Attributes:
        bench_length_m, bench_width_m: the bench, along x and across (y). The default
            1.6 x 1.1 m (the seed's 110 cm benches) fills the view of the D405 at
            0.3-0.5 m (tilt 20 deg) and of a ~72 x 44 deg lens (ZED 2i, 4 mm, as on
            the seed's cart) at 0.8 m. The 2.1 mm ZED 2i (``sensor: zed2i``, ~100 x 68
            deg) sees more: 2.0 x 1.4 m at 0.5 m (tilt 20), 2.6 x 1.5 m at 0.8 m
            straight down (with ``leaves_per_pot`` 16, ~220k triangles).
        bench_center_xy: where its centre is in the world frame.
        pot_spacing_m, pot_size_m, pot_height_m: the pot grid (centre to centre), the
            pots' top width and height.
        patch_pots: species blocks are ``patch_pots x patch_pots`` pots.
        marigold_share, snapdragon_share, pansy_share: relative share of blocks per
            species (0 leaves a species out; not all 0).
        flowers_per_m2: flowers (ripe and unripe) per m^2 of bench, 3-50.
        unripe_fraction: share of the flowers that are closed buds (not targets).
        marigold_diameter_mm, snapdragon_diameter_mm: uniform ranges of d.
        pansy_diameter_mm: range of a triangular distribution of d, mode at 25 %.
        marigold_h_sigma_mm, snapdragon_h_sigma_mm, pansy_h_sigma_mm: residual of h
            about the Table 4 fit (1 sigma).
        h_clip_sigma: residuals are clipped to this many sigmas.
        marigold_tilt_deg, pansy_tilt_deg: main-axis tilt from vertical.
        snapdragon_tilt_deg: a floret's axis from its spike's axis.
        snapdragon_lean_deg: a spike's lean from vertical.
        leaves_per_pot: leaves of a plant's foliage (snapdragon spikes add their own).
        color_jitter: relative per-instance colour jitter (1 sigma).
    """

    bench_length_m: float = 1.6
    bench_width_m: float = 1.1
    bench_center_xy: tuple[float, float] = (0.0, 0.45)
    pot_spacing_m: float = 0.14
    pot_size_m: float = 0.12
    pot_height_m: float = 0.09
    patch_pots: int = 2
    marigold_share: float = 1.0
    snapdragon_share: float = 1.0
    pansy_share: float = 1.0
    flowers_per_m2: float = 45.0
    unripe_fraction: float = 0.25
    marigold_diameter_mm: tuple[float, float] = (28.0, 44.0)
    snapdragon_diameter_mm: tuple[float, float] = (22.0, 34.0)
    pansy_diameter_mm: tuple[float, float] = (25.0, 60.0)
    marigold_h_sigma_mm: float = 3.5
    snapdragon_h_sigma_mm: float = 2.0
    pansy_h_sigma_mm: float = 3.5
    h_clip_sigma: float = 2.0
    marigold_tilt_deg: tuple[float, float] = (0.0, 18.0)
    pansy_tilt_deg: tuple[float, float] = (0.0, 28.0)
    snapdragon_tilt_deg: tuple[float, float] = (30.0, 50.0)
    snapdragon_lean_deg: tuple[float, float] = (3.0, 20.0)
    leaves_per_pot: int = 34
    color_jitter: float = 0.05

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, prefix: str = "camera.scene") -> FlowerSceneParams:
        """Validated parameters from a config mapping; ``ConfigError("<prefix>.<key>", ...)``."""
        return params_from_dict(cls, d, prefix, "flower scene parameter")

    def _validate(self, prefix: str) -> None:
        def bad(key: str, problem: str) -> ConfigError:
            return ConfigError(f"{prefix}.{key}", problem)

        def within(key: str, lo: float, hi: float) -> None:
            if not lo <= getattr(self, key) <= hi:
                raise bad(key, f"must be in [{lo}, {hi}], got {getattr(self, key)}")

        within("bench_length_m", 0.3, 4.0)
        within("bench_width_m", 0.3, 2.0)
        within("pot_spacing_m", 0.08, 0.30)
        if not 0.06 <= self.pot_size_m <= self.pot_spacing_m:
            raise bad(
                "pot_size_m", f"must be in [0.06, pot_spacing_m={self.pot_spacing_m}], got {self.pot_size_m}"
            )
        within("pot_height_m", 0.04, 0.25)
        within("patch_pots", 1, 50)
        within("flowers_per_m2", 3.0, 50.0)
        within("unripe_fraction", 0.0, 0.9)
        within("h_clip_sigma", 0.5, 4.0)
        within("leaves_per_pot", 0, 60)
        within("color_jitter", 0.0, 0.3)
        shares = [self.marigold_share, self.snapdragon_share, self.pansy_share]
        for species, share in zip(SPECIES, shares, strict=True):
            if share < 0:
                raise bad(f"{species}_share", f"must not be negative, got {share}")
        if sum(shares) <= 0:
            raise bad("marigold_share", "marigold_share, snapdragon_share and pansy_share are all 0")
        for species in SPECIES:
            within(f"{species}_h_sigma_mm", 0.0, 15.0)
        limits = {"marigold": (10.0, 80.0), "snapdragon": (10.0, 60.0), "pansy": (10.0, 90.0)}
        for species, (lo_limit, hi_limit) in limits.items():
            key = f"{species}_diameter_mm"
            lo, hi = getattr(self, key)
            if not lo_limit <= lo <= hi <= hi_limit:
                raise bad(key, f"expected {lo_limit} <= lo <= hi <= {hi_limit}, got [{lo}, {hi}]")
        for key, hi_limit in (
            ("marigold_tilt_deg", 60.0),
            ("pansy_tilt_deg", 60.0),
            ("snapdragon_tilt_deg", 85.0),
            ("snapdragon_lean_deg", 45.0),
        ):
            lo, hi = getattr(self, key)
            if not 0 <= lo <= hi <= hi_limit:
                raise bad(key, f"expected 0 <= lo <= hi <= {hi_limit}, got [{lo}, {hi}]")
        if self.snapdragon_tilt_deg[0] < 30.0:
            raise bad(
                "snapdragon_tilt_deg", "florets closer than 30 degrees to their spike would cut into it"
            )

    @property
    def shares(self) -> np.ndarray:
        """``(3,)`` block shares in :data:`SPECIES` order, summing to 1."""
        s = np.array([self.marigold_share, self.snapdragon_share, self.pansy_share])
        return s / s.sum()


@dataclass(frozen=True)
class FlowerLabelRules:
    """How a flower's class is decided from one view: a ripe flower whose head and
    calyx show at least ``min_visible_px`` pixels is a target of its species' class;
    an unripe one, or one seen less, has no class."""

    min_visible_px: int = 30


# --------------------------------------------------------------------------- truth types


@dataclass(frozen=True)
class FlowerPoints:
    """A flower's pose in one frame (``(3,)`` each, metres): its top centre, its
    plucking point ``top + h * axis`` and the unit main axis (from the top down the stem)."""

    top: np.ndarray
    plucking_point: np.ndarray
    axis: np.ndarray

    def transformed(self, T: np.ndarray) -> FlowerPoints:
        """The same pose under the ``(4, 4)`` transform ``T`` (the axis is only rotated)."""
        top, pp = transform_points(T, np.stack([self.top, self.plucking_point]))
        return FlowerPoints(top, pp, T[:3, :3] @ self.axis)


@dataclass(frozen=True)
class FlowerGeometry:
    """One flower as built, world frame.

    Attributes:
        instance_id: its instance (1-based).
        species: ``"marigold"``, ``"snapdragon"`` or ``"pansy"``; ``variety`` says more
            (``"double"``, ``"floret"``, ``"wittrockiana"``, ``"cornuta"``).
        color: the palette entry of its petals.
        ripe: open enough to pick (only ripe flowers are targets).
        points: top centre, plucking point and main axis.
        diameter_m, height_m: ``d`` and ``h``; ``|plucking_point - top| = h``.
        diameter_full_m: the diameter it has (or will have) open; h follows Table 4
            from it (equal to ``diameter_m`` for a ripe flower).
        stem_radius_m: radius of its stem at the plucking point.
        tilt_deg: angle of the main axis from straight down.
        stem_mesh: index in ``Scene.meshes`` of the stem piece through the plucking
            point (part STEM, not in the instance mask: the seed segments flowers).
        head_meshes: indices of its head meshes (PETAL, FLOWER_CENTRE, BUD).
        plant: index of the pot it grows in.
        stem_axis: ``(K, 3)`` the stem's centre line from inside the calyx down: straight
            along the axis through the plucking point, then on to the plant (the piece a
            cutter must meet: :meth:`sim_drivers.camera.SimCamera.cut`).
    """

    instance_id: int
    species: str
    variety: str
    color: str
    ripe: bool
    points: FlowerPoints
    diameter_m: float
    height_m: float
    diameter_full_m: float
    stem_radius_m: float
    tilt_deg: float
    stem_mesh: int
    head_meshes: tuple[int, ...]
    plant: int
    stem_axis: np.ndarray | None = None


@dataclass(frozen=True)
class FlowerTruth:
    """What is true about one flower in one frame.

    Attributes:
        instance_id: its id in ``FrameTruth.instance_ids`` (1-based).
        species: its species; ``class_name`` is the species for a ripe flower seen by
            at least ``FlowerLabelRules.min_visible_px`` pixels, else None (not a
            target here: unripe, or hidden).
        ripe: open enough to pick.
        world, camera: top centre, plucking point and unit main axis in the world and
            the camera optical frame, metres.
        uv_top, uv_plucking: ``(2,)`` pixel coordinates of the top centre and the
            plucking point (whether seen or hidden).
        diameter_m, height_m: ``d`` and ``h``.
        box_xyxy: box of the visible mask in pixel-edge coordinates
            ``(u_min, v_min, u_max + 1, v_max + 1)``, None if no pixel is visible.
        visible_px: visible pixels per part, ``{"head", "calyx"}``.
        head_silhouette_px: pixels the head would cover with nothing in front of it.
    """

    instance_id: int
    species: str
    class_name: str | None
    ripe: bool
    world: FlowerPoints
    camera: FlowerPoints
    uv_top: np.ndarray
    uv_plucking: np.ndarray
    diameter_m: float
    height_m: float
    box_xyxy: tuple[int, int, int, int] | None
    visible_px: dict[str, int]
    head_silhouette_px: int

    @property
    def n_visible_px(self) -> int:
        return int(sum(self.visible_px.values()))

    @property
    def head_visible_fraction(self) -> float:
        """Share of the head's silhouette that is seen, 0..1."""
        return self.visible_px["head"] / self.head_silhouette_px if self.head_silhouette_px else 0.0

    def keypoints_uv(self) -> dict[str, np.ndarray]:
        """Named image points for overlays: ``top`` and ``pluck``."""
        return {"top": self.uv_top, "pluck": self.uv_plucking}

    def pose_line_uv(self) -> tuple[np.ndarray, np.ndarray]:
        """The main axis drawn from the top centre to the plucking point, pixels."""
        return self.uv_top, self.uv_plucking


# --------------------------------------------------------------------------- geometry helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to unit ``a``."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    return _unit(ref - (ref @ a) * a)


def basis(e: np.ndarray, hint: np.ndarray) -> np.ndarray:
    """``(3, 3)`` rotation whose columns ``(u, w, e)`` are a right-handed frame: ``e``
    the unit of ``e``, ``u`` the part of ``hint`` perpendicular to it."""
    e = _unit(np.asarray(e, dtype=np.float64))
    u = np.asarray(hint, dtype=np.float64) - (np.asarray(hint) @ e) * e
    u = _perpendicular(e) if np.linalg.norm(u) < 1e-9 else _unit(u)
    return np.column_stack([u, np.cross(e, u), e])


def revolve(
    rho: np.ndarray,
    z: np.ndarray,
    n_sides: int,
    squash: tuple[float, float] = (1.0, 1.0),
    close_first: bool = False,
    close_last: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """A surface of revolution about local z: profile ``(rho_k, z_k)``, ``K`` rings of
    ``n_sides`` vertices (x scaled by ``squash[0]``, y by ``squash[1]``); a ring is
    closed by a fan to its centre on the axis with ``close_first`` / ``close_last``
    (so a ray along the axis meets that centre vertex). ``(vertices, triangles)``."""
    rho, z = np.asarray(rho, dtype=np.float64), np.asarray(z, dtype=np.float64)
    ang = np.linspace(0.0, 2 * np.pi, n_sides, endpoint=False)
    verts = np.stack(
        [
            rho[:, None] * np.cos(ang)[None] * squash[0],
            rho[:, None] * np.sin(ang)[None] * squash[1],
            np.broadcast_to(z[:, None], (len(z), n_sides)),
        ],
        axis=-1,
    ).reshape(-1, 3)
    tris = [ring_triangles(len(rho), n_sides)]
    ring = np.arange(n_sides)
    if close_first:
        c = len(verts)
        verts = np.vstack([verts, [0.0, 0.0, z[0]]])
        tris.append(np.stack([ring, np.roll(ring, -1), np.full(n_sides, c)], -1))
    if close_last:
        c = len(verts)
        last = (len(rho) - 1) * n_sides + ring
        verts = np.vstack([verts, [0.0, 0.0, z[-1]]])
        tris.append(np.stack([np.roll(last, -1), last, np.full(n_sides, c)], -1))
    return verts, np.concatenate(tris)


def tube(axis: np.ndarray, radii: np.ndarray, n_sides: int = 6) -> tuple[np.ndarray, np.ndarray]:
    """An open tube around a ``(K, 3)`` polyline with ``(K,)`` radii; its rings follow
    the curve without twisting (each ring's reference direction is the previous one's
    made perpendicular to the local tangent). ``(vertices (K * n_sides, 3), triangles)``."""
    t = _unit(np.gradient(axis, axis=0))
    n = np.empty_like(t)
    n[0] = _perpendicular(t[0])
    for k in range(1, len(t)):
        v = n[k - 1] - (n[k - 1] @ t[k]) * t[k]
        n[k] = v / np.linalg.norm(v)
    b = np.cross(t, n)
    ang = np.linspace(0.0, 2 * np.pi, n_sides, endpoint=False)
    ring = np.cos(ang)[None, :, None] * n[:, None] + np.sin(ang)[None, :, None] * b[:, None]
    verts = (axis[:, None] + radii[:, None, None] * ring).reshape(-1, 3)
    return verts, ring_triangles(len(axis), n_sides)


def blades(
    origin: np.ndarray,
    frame: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    half_width: np.ndarray,
    n_t: int,
    fold: np.ndarray,
    curl_per_m: np.ndarray,
    ruffle: np.ndarray | None = None,
) -> np.ndarray:
    """Batched thin blades (leaves, petals), ``(N, n_s * n_t, 3)`` world vertices on a
    row-major ``n_s x n_t`` grid (``s`` base to tip slow, ``t`` across fast; triangles
    :func:`~sim_drivers.scene.grid_triangles`).

    Blade ``i`` starts at ``origin[i]`` and runs along ``frame[i, :, 0]``, across
    ``frame[i, :, 1]``, its upper face towards ``frame[i, :, 2]`` (``frame`` ``(N, 3, 3)``,
    columns). ``half_width`` ``(n_s,)`` or ``(N, n_s)`` is the half-width at each ``s``
    as a fraction of ``width / 2``; ``fold`` raises the margins by ``fold * |y|``,
    ``curl_per_m`` bends the midrib away from the upper face (``z -= curl / 2 * x^2``),
    ``ruffle`` (metres) waves the tip edge.
    """
    n = len(origin)
    hw = np.broadcast_to(np.asarray(half_width, dtype=np.float64), (n, np.shape(half_width)[-1]))
    n_s = hw.shape[1]
    s = np.linspace(0.0, 1.0, n_s)
    t = np.linspace(-1.0, 1.0, n_t)
    x = s[None, :, None] * length[:, None, None] + 0.0 * t[None, None, :]
    y = t[None, None, :] * hw[:, :, None] * (0.5 * width)[:, None, None]
    z = fold[:, None, None] * np.abs(y) - 0.5 * curl_per_m[:, None, None] * np.square(x)
    if ruffle is not None:
        z = z + ruffle[:, None, None] * np.sin(np.pi * 1.5 * t)[None, None, :] * np.square(s)[None, :, None]
    local = np.stack([x, y, z], axis=-1).reshape(n, n_s * n_t, 3)
    return origin[:, None, :] + np.einsum("nij,nvj->nvi", frame, local)


def _frames(along: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` blade frames (columns along, across, normal) for ``(N, 3)`` unit
    ``along`` directions whose normals lean towards ``up_hint`` ``(N, 3)``."""
    across = _unit(np.cross(up_hint, along))
    normal = np.cross(along, across)
    return np.stack([along, across, normal], axis=-1)


def _jitter(
    rng: np.random.Generator,
    rgb: tuple[float, float, float],
    sigma: float,
    brightness: tuple[float, float] = (1.0, 1.0),
) -> tuple[float, float, float]:
    c = np.asarray(rgb) * rng.uniform(*brightness) * (1.0 + sigma * rng.standard_normal(3))
    return tuple(float(v) for v in np.clip(c, 0.0, 1.0))


def _petal_material(rgb: tuple[float, float, float]) -> Material:
    return Material(rgb, **_PETAL_MAT)


# --------------------------------------------------------------------------- flower heads
#
# Each head is built in its local frame: origin at the top centre, +z out of the top
# (against the main axis), the face or dome spanning x and y. Builders return
# ``[(vertices, triangles, part, role)]`` with the head scaled so that its diameter is
# exactly ``d``; ``role`` names the material the caller gives it.

_Piece = tuple[np.ndarray, np.ndarray, Part, str]


def _scale_to_diameter(pieces: list[_Piece], d: float) -> tuple[list[_Piece], float]:
    """Scale the pieces (head parts and calyx alike) so that the head parts' largest
    distance from the axis is ``d / 2``; returns them and the factor."""
    r_max = max(np.hypot(v[:, 0], v[:, 1]).max() for v, _, part, _ in pieces if part in HEAD_PARTS)
    k = 0.5 * d / r_max
    return [(v * k, t, part, role) for v, t, part, role in pieces], k


def _calyx(top_depth: float, bottom_depth: float, r_top: float, r_bottom: float, n_sides: int = 10) -> _Piece:
    """A green calyx tube from depth ``top_depth`` to ``bottom_depth`` (local z = -depth),
    closed at the bottom."""
    s = np.linspace(0.0, 1.0, 5)
    rho = r_top + (r_bottom - r_top) * s**0.8
    v, t = revolve(rho, -(top_depth + (bottom_depth - top_depth) * s), n_sides, close_last=True)
    return v, t, Part.CALYX, "calyx"


def marigold_head(rng: np.random.Generator, d: float, h: float, gap: float) -> list[_Piece]:
    """A double French marigold: petals laid like tiles on a dome (tips on an
    oblate ellipsoid of radius 1, height 0.55, before scaling), the outer rings spreading,
    over a closed core, with a small dense centre whose top is the origin; the
    involucre below reaches down to depth ``h - gap``."""
    pieces: list[_Piece] = []
    # dome the petal tips lie on, and the core under them (unit head radius)
    a_dome, b_dome = 1.0, 0.55
    n_rings = 5
    theta = np.radians(np.linspace(16.0, 100.0, n_rings)) + np.radians(rng.uniform(-2, 2, n_rings))
    length = np.linspace(0.32, 0.48, n_rings)
    width = np.linspace(0.26, 0.40, n_rings)
    emerge = np.radians(np.linspace(42.0, 18.0, n_rings))  # how steeply petals leave the dome
    counts = np.maximum(5, np.round(2 * np.pi * a_dome * np.sin(theta) / (0.9 * width))).astype(int)
    ring = np.repeat(np.arange(n_rings), counts)
    phi = np.concatenate(
        [
            (np.arange(c) + 0.5 * (i % 2) + rng.uniform(-0.2, 0.2, c)) * 2 * np.pi / c
            for i, c in enumerate(counts)
        ]
    )
    th = theta[ring]
    radial = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
    tip = np.stack(
        [a_dome * np.sin(th) * radial[:, 0], a_dome * np.sin(th) * radial[:, 1], b_dome * (np.cos(th) - 1)],
        -1,
    )
    # meridian tangent (away from the top) and outward normal of the dome at the tip
    tangent = _unit(
        np.cos(th)[:, None] * a_dome * radial - (b_dome * np.sin(th))[:, None] * np.array([0, 0, 1.0])
    )
    normal = _unit(
        np.sin(th)[:, None] * b_dome * radial + (a_dome * np.cos(th))[:, None] * np.array([0, 0, 1.0])
    )
    em = emerge[ring] + np.radians(rng.normal(0, 6, len(ring)))
    along = _unit(np.cos(em)[:, None] * tangent + np.sin(em)[:, None] * normal)
    lengths = length[ring] * rng.uniform(0.85, 1.15, len(ring))
    base = tip - lengths[:, None] * along
    twist = np.radians(rng.normal(0, 18, len(ring)))
    up = _unit(normal + np.tan(twist)[:, None] * np.cross(normal, along))
    frame = _frames(along, up)
    s = np.linspace(0.0, 1.0, 4)
    half_width = 0.35 + 0.65 * np.sin(np.pi * (0.15 + 0.75 * s)) ** 0.6  # spatulate, n_s = 4
    v = blades(
        base,
        frame,
        lengths,
        width[ring] * rng.uniform(0.85, 1.15, len(ring)),
        half_width,
        3,
        rng.uniform(0.15, 0.5, len(ring)),
        rng.uniform(-1.5, 2.5, len(ring)),
        ruffle=rng.uniform(0.02, 0.05, len(ring)),
    )
    tris = grid_triangles(4, 3)
    n_per = 12
    for role, sel in (("petal_inner", ring < 2), ("petal_outer", ring >= 2)):
        idx = np.flatnonzero(sel)
        pieces.append(
            (
                v[idx].reshape(-1, 3),
                (tris[None] + (n_per * np.arange(len(idx)))[:, None, None]).reshape(-1, 3),
                Part.PETAL,
                role,
            )
        )
    # core: closed body under the petals, from just below the centre to the calyx
    th_c = np.radians(np.linspace(20.0, 130.0, 7))
    rho_c = np.concatenate([0.82 * np.sin(th_c), [0.30]])
    z_c = np.concatenate([0.50 * (np.cos(th_c) - 1) - 0.03, [-0.86]])
    v, t = revolve(rho_c, z_c, 10)
    pieces.append((v, t, Part.PETAL, "core"))
    # the centre: a small dense dome whose top is the origin
    th_0 = np.radians(np.linspace(0.0, 80.0, 4))[1:]
    v, t = _close_top(*revolve(0.20 * np.sin(th_0), 0.09 * (np.cos(th_0) - 1), 10, close_first=True))
    pieces.append((v, t, Part.FLOWER_CENTRE, "centre"))
    pieces, k = _scale_to_diameter(pieces, d)
    r_top = 0.30 * k
    pieces.append(_calyx(0.80 * k, h - gap, r_top, max(0.45 * r_top, 0.0022), 10))
    return pieces


def _close_top(v: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Move the fan centre of a ``revolve(..., close_first=True)`` cap (its last
    vertex) to the origin: the top centre is then an exact vertex."""
    v = v.copy()
    v[-1] = 0.0
    return v, t


def snapdragon_face(rng: np.random.Generator, d: float, h: float, gap: float) -> list[_Piece]:
    """A snapdragon floret, two-lipped: a face over a polar grid (local +x towards the
    spike's tip) whose upper lip is a raised hood of two lobes and whose lower lip
    spreads in three reflexed lobes; on the lower lip the palate, a swollen bulge (often
    yellow) that closes the mouth; at the centre the mouth, a dark slit whose middle is
    the origin; behind, a puffy corolla tube down to depth ``h - gap`` on a small calyx."""
    n_r, n_phi = 6, 24
    phi = np.linspace(0.0, 2 * np.pi, n_phi, endpoint=False)
    lobes = np.radians([40.0, -40.0, 145.0, 180.0, 215.0])
    amp = np.array([0.78, 0.78, 1.0, 1.0, 1.0]) * rng.uniform(0.92, 1.08, 5)
    dphi = np.angle(np.exp(1j * (phi[:, None] - lobes[None])))
    outline = 0.62 + 0.38 * np.max(amp[None] * np.exp(-np.square(dphi / np.radians(30.0))), axis=1)
    s = np.linspace(0.0, 1.0, n_r)[1:]
    r = s[:, None] * outline[None]
    upper = np.clip(np.cos(phi), 0, None)[None] ** 0.6
    lower = np.clip(-np.cos(phi), 0, None)[None] ** 0.6
    hood = 0.85 * r - 0.9 * np.square(np.maximum(r - 0.40, 0.0))  # stands up, its rim curls back
    z = -0.03 + hood * upper - 0.35 * np.square(r) * lower * rng.uniform(0.8, 1.2)
    verts = np.stack([r * np.cos(phi)[None], r * np.sin(phi)[None], z], -1).reshape(-1, 3)
    tris = ring_triangles(n_r - 1, n_phi)
    centre = len(verts)
    verts = np.vstack([verts, [0.0, 0.0, -0.03]])
    first = np.arange(n_phi)
    tris = np.vstack([tris, np.stack([first, np.roll(first, -1), np.full(n_phi, centre)], -1)])
    pieces: list[_Piece] = [(verts, tris, Part.PETAL, "petal")]
    # the palate: a bulge on the lower lip, clear of the axis
    th = np.radians(np.linspace(0.0, 90.0, 5))[1:]
    v, t = revolve(np.sin(th), np.cos(th) - 1, 12, close_first=True)
    v = v * np.array([0.27, 0.40, 0.24]) + np.array([-0.33, 0.0, 0.10])
    pieces.append((v, t, Part.PETAL, "palate"))
    # the mouth: a flat dark slit across the centre; its centre vertex is the top centre
    ang = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)
    v = np.vstack([np.stack([0.05 * np.cos(ang), 0.30 * np.sin(ang), np.zeros(12)], -1), [[0.0, 0.0, 0.0]]])
    t = np.stack([np.arange(12), np.roll(np.arange(12), -1), np.full(12, 12)], -1)
    pieces.append((v, t, Part.FLOWER_CENTRE, "throat"))
    pieces, k = _scale_to_diameter(pieces, d)
    # the corolla tube, puffy, from under the face down towards the calyx
    depth_end = h - gap
    q = np.linspace(0.0, 1.0, 5)
    rho = k * (0.62 - 0.30 * q**1.3)
    v, t = revolve(rho, -(0.06 * k + (depth_end - 0.06 * k - 0.002) * q), 10, squash=(0.85, 1.0))
    pieces.append((v, t, Part.PETAL, "petal"))
    pieces.append(_calyx(depth_end - 0.004, depth_end, 0.26 * k, 0.12 * k, 8))
    return pieces


def pansy_face(rng: np.random.Generator, d: float, h: float, gap: float, blotch_all: bool) -> list[_Piece]:
    """A pansy: five rounded petals (each a disc through the centre) in three layers,
    upper two behind, laterals, lower in front; the dark blotch is the inner part of
    the lower three petals' grids (of all five with ``blotch_all``); a yellow eye whose
    top is the origin; a short calyx behind."""
    pieces: list[_Piece] = []
    # (centre direction deg, disc diameter, layer z): local +x is towards the upper petals
    petals = [
        (28.0, 0.98, -0.075),
        (-28.0, 0.98, -0.075),
        (112.0, 0.90, -0.045),
        (-112.0, 0.90, -0.045),
        (180.0, 1.0, -0.02),
    ]
    n_s, n_t = 5, 7
    for i, (phi_c, size, layer) in enumerate(petals):
        phi_c = np.radians(phi_c + rng.normal(0, 3))
        size = size * rng.uniform(0.94, 1.06)
        psi = np.radians(np.linspace(-84.0, 84.0, n_t))
        s_in, s_blotch = 0.12, 0.50 + 0.04 * rng.standard_normal()
        lower = i >= 2
        with_blotch = lower or blotch_all
        # blotch boundary tapers towards the petal's sides
        s_b = s_in + (s_blotch - s_in) * np.cos(psi) ** 0.5
        for role, (a, b) in (
            ("blotch", (np.full(n_t, s_in), s_b)),
            ("lower" if lower else "upper", (s_b, np.ones(n_t))),
        ):
            if role == "blotch" and not with_blotch:
                continue
            if role != "blotch" and not with_blotch:
                a = np.full(n_t, s_in)
            frac = np.linspace(0.0, 1.0, n_s // 2 + 2 if role == "blotch" else n_s)[:, None]
            sgrid = a[None] + (b - a)[None] * frac
            r = sgrid * size * np.cos(psi)[None]
            ang = phi_c + psi[None]
            z = layer - 0.10 * np.square(r) + 0.035 * np.sin(3 * psi)[None] * np.square(r) + 0.03 * r
            v = np.stack([r * np.cos(ang), r * np.sin(ang), z], -1).reshape(-1, 3)
            pieces.append((v, grid_triangles(sgrid.shape[0], n_t), Part.PETAL, role))
    # the eye: small yellow dome, its top at the origin
    th = np.radians(np.linspace(0.0, 90.0, 4))[1:]
    v, t = _close_top(*revolve(0.10 * np.sin(th), 0.03 * (np.cos(th) - 1), 8, close_first=True))
    pieces.append((v, t, Part.FLOWER_CENTRE, "eye"))
    pieces, k = _scale_to_diameter(pieces, d)
    depth = min(0.35 * k, h - gap - 0.002)
    pieces.append(_calyx(0.06 * k, depth, 0.16 * k, max(0.05 * k, 0.0016), 8))
    return pieces


def bud(d_bud: float, length: float, h: float, gap: float, calyx_share: float) -> list[_Piece]:
    """A closed bud: a pointed body (apex at the origin, widest ``d_bud`` a little below
    the middle) of ``length``, its lower ``calyx_share`` clasped by a green calyx that
    reaches down to depth ``h - gap``."""
    s = np.linspace(0.0, 1.0, 9)[1:]
    rho = 0.5 * d_bud * np.sin(np.pi * np.clip(s / 1.1, 0, 1)) ** 0.7 * (1.0 - 0.35 * s)
    v, t = revolve(rho, -length * s, 10, close_first=True, close_last=True)
    v[-2] = 0.0  # first fan centre (added before the last) is the apex
    pieces: list[_Piece] = [(v, t, Part.BUD, "bud")]
    top = length * (1.0 - calyx_share)
    r_top = 0.5 * d_bud * 1.05
    pieces.append(_calyx(top, max(h - gap, length + 0.002), r_top, max(0.35 * r_top, 0.0018), 10))
    return pieces


def _bud_body(d: float, length: float, n_rings: int, n_sides: int) -> tuple[np.ndarray, np.ndarray]:
    """A small closed bud body, apex at the origin, along local -z: ``(vertices, triangles)``."""
    s = np.linspace(0.0, 1.0, n_rings + 1)[1:]
    rho = 0.5 * d * np.sin(np.pi * np.clip(s / 1.1, 0, 1)) ** 0.7 * (1.0 - 0.3 * s)
    v, t = revolve(rho, -length * s, n_sides, close_first=True, close_last=True)
    v[-2] = 0.0
    return v, t


# --------------------------------------------------------------------------- the scene


@dataclass(frozen=True)
class _Plant:
    """A pot and its plant: centre ``(x, y)``, soil height, foliage top height above
    the centre, foliage radius, species."""

    index: int
    xy: np.ndarray
    soil_z: float
    mound_top_z: float
    mound_radius: float
    species: str


class _HeightMap:
    """The foliage top ``z(x, y)`` on a 1 cm grid (max of what is below), for placing
    flowers above it and darkening what lies deep in it."""

    def __init__(self, x0: float, y0: float, nx: int, ny: int, cell: float, floor_z: float) -> None:
        self.x0, self.y0, self.cell = x0, y0, cell
        self.z = np.full((nx, ny), floor_z, dtype=np.float64)
        self.floor_z = floor_z

    def _index(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        i = np.floor((np.asarray(x) - self.x0) / self.cell).astype(int)
        j = np.floor((np.asarray(y) - self.y0) / self.cell).astype(int)
        inside = (i >= 0) & (i < self.z.shape[0]) & (j >= 0) & (j < self.z.shape[1])
        return np.clip(i, 0, self.z.shape[0] - 1), np.clip(j, 0, self.z.shape[1] - 1), inside

    def add(self, points: np.ndarray) -> None:
        i, j, inside = self._index(points[:, 0], points[:, 1])
        np.maximum.at(self.z, (i[inside], j[inside]), points[inside, 2])

    def smooth(self) -> None:
        z = cv2.dilate(self.z.astype(np.float32), np.ones((3, 3), np.uint8))
        self.z = cv2.GaussianBlur(z, (0, 0), 1.2).astype(np.float64)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        i, j, inside = self._index(x, y)
        return np.where(inside, self.z[i, j], self.floor_z)

    def occlusion(self, points: np.ndarray) -> np.ndarray:
        """Light reaching ``(N, 3)`` world points, 0.25..1: 1 at and above the foliage
        top, falling with depth below it."""
        below = self.height(points[:, 0], points[:, 1]) - points[:, 2]
        return 0.25 + 0.75 * np.exp(-np.maximum(below, 0.0) / 0.02)


def build_flower_scene(seed: int, params: FlowerSceneParams | None = None) -> Scene:
    """The flower bench for ``seed``; the same seed and parameters give the same scene."""
    p = params or FlowerSceneParams()
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), 0xF10])))
    cx, cy = p.bench_center_xy
    L, W = p.bench_length_m, p.bench_width_m
    meshes: list[Mesh] = []

    # floor, bench top and its side rails
    f = FLOOR_DEPTH_M
    floor = np.array([[cx - 3, cy - 3, -f], [cx + 3, cy - 3, -f], [cx + 3, cy + 3, -f], [cx - 3, cy + 3, -f]])
    meshes.append(
        Mesh(floor, [[0, 1, 2], [0, 2, 3]], Part.SOIL, Material(FLOOR_RGB, 0.03, 8.0), category="floor")
    )
    meshes.append(_box_mesh((cx, cy), L, W, -0.02, 0.0, Part.BENCH, Material(BENCH_RGB, 0.12, 25.0), "bench"))
    for side in (-1, 1):
        rail_y = cy + side * (W / 2 + 0.01)
        meshes.append(
            _box_mesh(
                (cx, rail_y), L, 0.02, -0.06, 0.03, Part.BENCH, Material(BENCH_RGB, 0.25, 40.0), "bench"
            )
        )

    # the pot grid and its species blocks
    nx, ny = max(1, int(L / p.pot_spacing_m)), max(1, int(W / p.pot_spacing_m))
    gx = cx + (np.arange(nx) - (nx - 1) / 2) * p.pot_spacing_m
    gy = cy + (np.arange(ny) - (ny - 1) / 2) * p.pot_spacing_m
    block_species = _species_blocks(rng, p, -(-nx // p.patch_pots), -(-ny // p.patch_pots))
    pot_rgb = POT_RGB["terracotta" if rng.uniform() < 0.6 else "black"]
    soil_z = p.pot_height_m - 0.012
    plants: list[_Plant] = []
    heights = {"marigold": (0.075, 0.10), "snapdragon": (0.05, 0.075), "pansy": (0.035, 0.055)}
    for i in range(nx):
        for j in range(ny):
            species = SPECIES[block_species[i // p.patch_pots, j // p.patch_pots]]
            xy = np.array([gx[i], gy[j]]) + rng.normal(0, 0.004, 2)
            top = soil_z + rng.uniform(*heights[species])
            radius = 0.5 * p.pot_spacing_m * rng.uniform(0.9, 1.15)
            plants.append(_Plant(len(plants), xy, soil_z, top, radius, species))
    pot_mat = Material(pot_rgb, 0.10, 20.0)
    pot_v, pot_t = _pots(np.array([pl.xy for pl in plants]), p.pot_size_m, p.pot_height_m, soil_z)
    meshes.append(Mesh(pot_v, pot_t, Part.POT, pot_mat, category="pot"))
    soil_v, soil_t = _soil(np.array([pl.xy for pl in plants]), p.pot_size_m - 0.016, soil_z)
    meshes.append(Mesh(soil_v, soil_t, Part.SOIL, Material(SOIL_RGB, 0.02, 8.0), category="soil"))

    # foliage: a lumpy mound per plant, then its leaves
    heightmap = _HeightMap(
        cx - L / 2 - 0.1, cy - W / 2 - 0.1, int((L + 0.2) / 0.01) + 1, int((W + 0.2) / 0.01) + 1, 0.01, -f
    )
    mound_v, mound_t = _mounds(rng, plants)
    meshes.append(Mesh(mound_v, mound_t, Part.FOLIAGE, Material(FOLIAGE_RGB, 0.04, 15.0), category="foliage"))
    leaf_meshes = _foliage_leaves(rng, p, plants)
    for m in leaf_meshes:
        heightmap.add(m.vertices)
    meshes.extend(leaf_meshes)
    heightmap.smooth()

    # flowers
    builder = _FlowerBuilder(rng, p, plants, heightmap, meshes)
    builder.build()

    return Scene(
        profile="flower",
        seed=int(seed),
        meshes=meshes,
        targets=builder.targets,
        light_dir=np.array([0.25, -0.3, 1.0]),
        occlusion=heightmap.occlusion,
        look_at=np.array([cx, cy, soil_z + 0.11]),
        params=p,
    )


def _species_blocks(rng: np.random.Generator, p: FlowerSceneParams, bx: int, by: int) -> np.ndarray:
    """``(bx, by)`` species index per block, drawn by share; a block avoids its left and
    lower neighbours' species where another species has a share."""
    shares = p.shares
    out = np.zeros((bx, by), dtype=int)
    for i in range(bx):
        for j in range(by):
            w = shares.copy()
            for ni, nj in ((i - 1, j), (i, j - 1)):
                if ni >= 0 and nj >= 0 and np.count_nonzero(w) > 1:
                    w[out[ni, nj]] = 0.0
            out[i, j] = rng.choice(3, p=w / w.sum())
    return out


def _box_mesh(
    center_xy: tuple[float, float],
    lx: float,
    ly: float,
    z0: float,
    z1: float,
    part: Part,
    mat: Material,
    category: str,
) -> Mesh:
    """An axis-aligned box (top and four sides)."""
    x0, x1 = center_xy[0] - lx / 2, center_xy[0] + lx / 2
    y0, y1 = center_xy[1] - ly / 2, center_xy[1] + ly / 2
    v = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ]
    )
    t = np.array(
        [
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [1, 2, 6],
            [1, 6, 5],
            [2, 3, 7],
            [2, 7, 6],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return Mesh(v, t, part, mat, category=category)


def _square_ring(xy: np.ndarray, half: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``(P, 4, 3)`` corners of squares of half-width ``half`` at height ``z`` around
    ``(P, 2)`` centres (counter-clockwise)."""
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    c = xy[:, None, :] + corners[None] * np.asarray(half)[..., None, None]
    return np.concatenate([c, np.broadcast_to(np.asarray(z)[..., None, None], (len(xy), 4, 1))], axis=-1)


def _pots(xy: np.ndarray, size: float, height: float, soil_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Square, tapered pots: outer wall, a flat rim, an inner wall down to the soil.
    One mesh for all ``(P, 2)`` centres."""
    rings = np.stack(
        [
            _square_ring(xy, np.full(len(xy), 0.38 * size), np.zeros(len(xy))),  # bottom
            _square_ring(xy, np.full(len(xy), 0.5 * size), np.full(len(xy), height)),  # rim outer
            _square_ring(xy, np.full(len(xy), 0.5 * size - 0.005), np.full(len(xy), height)),  # rim inner
            _square_ring(xy, np.full(len(xy), 0.5 * size - 0.008), np.full(len(xy), soil_z)),  # at the soil
        ],
        axis=1,
    )  # (P, 4 rings, 4 corners, 3)
    tris = ring_triangles(4, 4)
    v = rings.reshape(len(xy), 16, 3)
    t = (tris[None] + 16 * np.arange(len(xy))[:, None, None]).reshape(-1, 3)
    return v.reshape(-1, 3), t


def _soil(xy: np.ndarray, size: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    v = _square_ring(xy, np.full(len(xy), 0.5 * size), np.full(len(xy), z)).reshape(-1, 3)
    t = (np.array([[0, 1, 2], [0, 2, 3]])[None] + 4 * np.arange(len(xy))[:, None, None]).reshape(-1, 3)
    return v, t


def _mounds(rng: np.random.Generator, plants: list[_Plant]) -> tuple[np.ndarray, np.ndarray]:
    """One lumpy dome of foliage per plant, all in one mesh: ``z = soil + H (1 -
    (rho / R)^2)^0.6`` with a few lumps, sinking below the soil at its edge."""
    n_r, n_a = 5, 16
    rho_f = np.linspace(0.0, 1.0, n_r + 1)[1:]
    ang = np.linspace(0.0, 2 * np.pi, n_a, endpoint=False)
    verts, tris = [], []
    base_t = ring_triangles(n_r, n_a)
    first = np.arange(n_a)
    cap = np.stack([first, np.roll(first, -1), np.full(n_a, n_r * n_a)], -1)
    t_one = np.vstack([base_t, cap])
    for pl in plants:
        height = pl.mound_top_z - MOUND_SINK_M - pl.soil_z
        phase = rng.uniform(0, 2 * np.pi, 2)
        wave = 0.10 * np.sin(2 * ang + phase[0]) + 0.08 * np.sin(3 * ang + phase[1])
        lump = 1.0 + wave[None] * rho_f[:, None]
        r = pl.mound_radius * rho_f[:, None] * lump
        z = pl.soil_z - 0.01 + (height + 0.01) * np.clip(1 - np.square(rho_f[:, None]), 0, 1) ** 0.6 * lump
        z[-1] = pl.soil_z - 0.015
        v = np.stack([pl.xy[0] + r * np.cos(ang)[None], pl.xy[1] + r * np.sin(ang)[None], z], -1).reshape(
            -1, 3
        )
        v = np.vstack([v, [pl.xy[0], pl.xy[1], pl.mound_top_z - MOUND_SINK_M]])
        tris.append(t_one + sum(len(x) for x in verts))
        verts.append(v)
    return np.concatenate(verts), np.concatenate(tris)


def _leaf_half_width(species: str, n_s: int) -> np.ndarray:
    """Half-width profile (fraction of the widest) along a leaf of ``species``."""
    s = np.linspace(0.0, 1.0, n_s)
    if species == "marigold":  # pinnate: a narrow rachis with a few lobed leaflets
        shape = np.sin(np.pi * np.clip(s, 0, 1)) ** 0.8
        return shape * (0.30 + 0.70 * np.abs(np.sin(np.pi * 2.5 * s)) ** 1.5) + 0.02
    if species == "pansy":  # ovate with a rounded tip, crenate
        shape = (s + 0.05) ** 0.5 * (1.0 - s) ** 0.45
        shape /= shape.max()
        return shape * (1.0 + 0.07 * np.sin(np.pi * 6 * s)) + 0.02
    shape = (s + 0.02) ** 0.6 * (1.0 - s) ** 0.9  # snapdragon: lanceolate
    return shape / shape.max() + 0.02


_LEAF_SPEC = {  # n_s, n_t, length mm, width mm, leaves per pot (factor)
    "marigold": (9, 3, (40.0, 65.0), (14.0, 22.0), 1.0),
    "snapdragon": (5, 3, (35.0, 60.0), (7.0, 12.0), 0.6),
    "pansy": (5, 3, (28.0, 48.0), (16.0, 26.0), 0.9),
}


def _foliage_leaves(rng: np.random.Generator, p: FlowerSceneParams, plants: list[_Plant]) -> list[Mesh]:
    """Leaves over each plant's mound, lying roughly along it, pointing outward; two
    shades per plant, one mesh each."""
    meshes: list[Mesh] = []
    for species in SPECIES:
        group = [pl for pl in plants if pl.species == species]
        if not group or p.leaves_per_pot == 0:
            continue
        n_s, n_t, length_mm, width_mm, factor = _LEAF_SPEC[species]
        per = max(1, round(p.leaves_per_pot * factor))
        n = per * len(group)
        owner = np.repeat(np.arange(len(group)), per)
        centre = np.array([pl.xy for pl in group])[owner]
        radius = np.array([pl.mound_radius for pl in group])[owner]
        top = np.array([pl.mound_top_z for pl in group])[owner]
        soil = np.array([pl.soil_z for pl in group])[owner]
        rho = radius * np.sqrt(rng.uniform(0.02, 0.75, n))
        az = rng.uniform(0, 2 * np.pi, n)
        # on the mound surface, a little above it
        # in a layer from just above the mound (its top MOUND_SINK_M below the plant's
        # foliage top) up to that top
        dome = np.clip(1 - np.square(rho / radius), 0, 1) ** 0.6
        z = soil + (top - MOUND_SINK_M - soil) * dome + rng.uniform(0.002, MOUND_SINK_M, n)
        length = rng.uniform(*length_mm, n) / 1000.0
        width = rng.uniform(*width_mm, n) / 1000.0
        slope = np.arctan(
            1.2 * (top - MOUND_SINK_M - soil) * rho / np.square(radius)
        )  # the mound's fall there
        pitch = -slope + np.radians(rng.normal(8, 14, n))
        yaw = az + np.radians(rng.normal(0, 25, n))
        along = np.stack([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)], -1)
        roll = np.radians(rng.normal(0, 20, n))
        side = _unit(np.stack([-np.sin(yaw), np.cos(yaw), np.zeros(n)], -1))
        up = np.cross(along, side)
        up = _unit(np.cos(roll)[:, None] * up + np.sin(roll)[:, None] * side)
        frame = _frames(along, up)
        base = np.stack([centre[:, 0] + rho * np.cos(az), centre[:, 1] + rho * np.sin(az), z], -1)
        base -= 0.35 * length[:, None] * along  # the leaf's middle sits on the mound
        v = blades(
            base,
            frame,
            length,
            width,
            _leaf_half_width(species, n_s),
            n_t,
            rng.uniform(0.1, 0.4, n),
            rng.uniform(2.0, 14.0, n),
        )
        tris = grid_triangles(n_s, n_t)
        shade = rng.integers(0, 2, n)
        for k in range(len(group)):
            for s in (0, 1):
                sel = np.flatnonzero((owner == k) & (shade == s))
                if not len(sel):
                    continue
                rgb = _jitter(rng, LEAF_RGB[species], p.color_jitter, (0.8, 1.0) if s == 0 else (1.0, 1.2))
                meshes.append(
                    Mesh(
                        v[sel].reshape(-1, 3),
                        (tris[None] + (n_s * n_t * np.arange(len(sel)))[:, None, None]).reshape(-1, 3),
                        Part.LEAF,
                        Material(rgb, 0.08, 25.0, 0.25),
                        category="leaf",
                    )
                )
    return meshes


class _FlowerBuilder:
    """Places the flowers on the plants and builds their meshes and truth."""

    def __init__(
        self,
        rng: np.random.Generator,
        p: FlowerSceneParams,
        plants: list[_Plant],
        heightmap: _HeightMap,
        meshes: list[Mesh],
    ) -> None:
        self.rng, self.p, self.plants, self.heightmap, self.meshes = rng, p, plants, heightmap, meshes
        self.targets: list[FlowerGeometry] = []
        self._heads: list[tuple[np.ndarray, float]] = []  # (centre, radius) of placed heads

    # ---------------------------------------------------------------- allocation

    def build(self) -> None:
        p, rng = self.p, self.rng
        area = p.bench_length_m * p.bench_width_m
        # as many as the density asks, kept inside the seed's 3-50 per m^2 after rounding
        n_total = int(np.clip(round(p.flowers_per_m2 * area), np.ceil(3.0 * area), np.floor(50.0 * area)))
        weight = {"marigold": 1.0, "snapdragon": 2.2, "pansy": 1.0}
        cap = {"marigold": 3, "snapdragon": 6, "pansy": 3}
        w = np.array([weight[pl.species] for pl in self.plants])
        caps = np.array([cap[pl.species] for pl in self.plants])
        counts = np.zeros(len(self.plants), dtype=int)
        for _ in range(min(n_total, int(caps.sum()))):
            free = w * (counts < caps)
            counts[rng.choice(len(self.plants), p=free / free.sum())] += 1
        unripe = np.zeros(int(counts.sum()), dtype=bool)
        unripe[rng.permutation(len(unripe))[: round(p.unripe_fraction * len(unripe))]] = True
        k, missed = 0, []
        for pl, c in zip(self.plants, counts, strict=True):
            missed += self._place(pl, list(unripe[k : k + c]))
            k += c
        # a flower with no room on its plant goes to another one (a snapdragon's as a new spike)
        for _ in range(6):
            if not missed:
                break
            retry, missed = missed, []
            for flag in retry:
                missed += self._place(self.plants[rng.choice(len(self.plants), p=w / w.sum())], [flag])

    def _place(self, pl: _Plant, unripe_flags: list[bool]) -> list[bool]:
        """Flowers (ripe or not) on plant ``pl``; returns the flags of those with no room."""
        if pl.species == "snapdragon":
            return self._spike(pl, sorted(unripe_flags, reverse=True))  # unripe florets at the top
        return [flag for flag in unripe_flags if not self._single(pl, not flag)]

    # ---------------------------------------------------------------- sizes

    def _diameter(self, species: str) -> tuple[float, str]:
        rng, p = self.rng, self.p
        if species == "pansy":
            lo, hi = p.pansy_diameter_mm
            d = rng.triangular(lo, lo + 0.25 * (hi - lo), hi) if hi > lo else lo
            return d / 1000.0, ("wittrockiana" if d > lo + 0.45 * (hi - lo) else "cornuta")
        lo, hi = getattr(p, f"{species}_diameter_mm")
        return rng.uniform(lo, hi) / 1000.0, ("double" if species == "marigold" else "floret")

    def _height(self, species: str, d: float) -> float:
        """h (m) from Table 4 at diameter ``d`` (m) plus the clipped residual."""
        sigma = getattr(self.p, f"{species}_h_sigma_mm")
        e = float(np.clip(self.rng.standard_normal(), -self.p.h_clip_sigma, self.p.h_clip_sigma)) * sigma
        return float(TABLE4[species].fit_mm(d * 1000.0) + e) / 1000.0

    # ---------------------------------------------------------------- placement

    def _free(self, centre: np.ndarray, radius: float) -> bool:
        return all(np.linalg.norm(centre - c) > 0.9 * (radius + r) for c, r in self._heads)

    def _single(self, pl: _Plant, ripe: bool) -> bool:
        """A marigold or pansy flower of plant ``pl`` on its own stem; False if there
        is no room for it."""
        rng, p = self.rng, self.p
        species = pl.species
        d_full, variety = self._diameter(species)
        h = self._height(species, d_full)
        tilt_range = p.marigold_tilt_deg if species == "marigold" else p.pansy_tilt_deg
        lift = (0.012, 0.05) if species == "marigold" else (0.004, 0.03)
        for _ in range(12):
            rho = pl.mound_radius * 0.75 * np.sqrt(rng.uniform())
            az = rng.uniform(0, 2 * np.pi)
            xy = pl.xy + rho * np.array([np.cos(az), np.sin(az)])
            top_z = float(self.heightmap.height(xy[0:1], xy[1:2])[0]) + rng.uniform(*lift)
            if not ripe:
                top_z -= rng.uniform(0.0, 0.02)
            tilt = np.radians(rng.uniform(*tilt_range))
            lean_az = az + rng.normal(0, 0.8)  # flowers lean outward from the plant
            e = np.array([np.sin(tilt) * np.cos(lean_az), np.sin(tilt) * np.sin(lean_az), np.cos(tilt)])
            top = np.array([xy[0], xy[1], top_z])
            r_head = 0.5 * d_full * (1.0 if ripe else 0.4)
            centre = top - 0.3 * r_head * e
            if self._free(centre, r_head):
                break
        else:
            return False
        self._heads.append((centre, r_head))
        r_stem = rng.uniform(0.0016, 0.0021) if species == "marigold" else rng.uniform(0.0011, 0.0014)
        gap = rng.uniform(0.002, 0.004) if species == "marigold" else rng.uniform(0.004, 0.008)
        if ripe:
            if species == "marigold":
                pieces = marigold_head(rng, d_full, h, gap)
            else:
                pieces = pansy_face(rng, d_full, h, gap, rng.uniform() < 0.3)
        else:
            d_bud = d_full * rng.uniform(0.25, 0.35)
            pieces = bud(d_bud, d_bud * rng.uniform(1.4, 2.0), h, gap, 0.7 if species == "marigold" else 0.4)
        color = _pick(rng, MARIGOLD_RGB if species == "marigold" else PANSY_RGB)
        R = basis(e, np.array([np.cos(lean_az), np.sin(lean_az), 0.0]))
        root = np.array([pl.xy[0], pl.xy[1], pl.soil_z]) + np.append(rng.normal(0, 0.015, 2), 0.0)
        self._add_flower(pl, species, variety, color, ripe, pieces, top, R, d_full, h, gap, r_stem, root)
        return True

    def _spike(self, pl: _Plant, unripe_flags: list[bool]) -> list[bool]:
        """A snapdragon spike of plant ``pl``: a leaning stem with a few leaves, a raceme
        of closed buds at its tip (tinged with the flower colour; not flowers yet), and
        below them its florets, one flower each, the unripe (half-open) ones above the
        ripe. Returns the flags of the florets it had no room for."""
        rng, p = self.rng, self.p
        lean = np.radians(rng.uniform(*p.snapdragon_lean_deg))
        lean_az = rng.uniform(0, 2 * np.pi)
        foliage = pl.mound_top_z - pl.soil_z
        height = foliage + rng.uniform(0.07, 0.13)
        base = np.array([pl.xy[0], pl.xy[1], pl.soil_z]) + np.append(rng.normal(0, 0.01, 2), 0.0)
        direction = np.array([np.sin(lean) * np.cos(lean_az), np.sin(lean) * np.sin(lean_az), np.cos(lean)])
        s = np.linspace(0.0, 1.0, 12)[:, None]
        p1 = base + np.array([0, 0, 0.5 * height])
        axis = (1 - s) ** 2 * base + 2 * s * (1 - s) * p1 + s**2 * (base + height * direction)
        r_main = rng.uniform(0.0020, 0.0026)
        v, t = tube(axis, r_main * (1.0 - 0.45 * s[:, 0]), 6)
        stem_mat = Material(_jitter(rng, STEM_RGB, p.color_jitter), 0.06, 20.0, 0.2)
        self.meshes.append(Mesh(v, t, Part.STEM, stem_mat, category="stem"))
        color = _pick(rng, SNAPDRAGON_RGB)
        rgb = SNAPDRAGON_RGB[color]
        seg = np.linalg.norm(np.diff(axis, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        total = float(arc[-1])

        def at(dist_from_tip: float) -> tuple[np.ndarray, np.ndarray]:
            """Point and unit tangent of the spike's axis ``dist_from_tip`` below its tip."""
            a = float(np.clip(total - dist_from_tip, 0.0, total))
            point = np.array([np.interp(a, arc, axis[:, i]) for i in range(3)])
            k = int(np.clip(np.searchsorted(arc, a), 1, len(axis) - 1))
            return point, _unit(axis[k] - axis[k - 1])

        def outward(tangent: np.ndarray, azimuth: float) -> np.ndarray:
            return _rotate(_unit(np.cross(tangent, [0.0, 0.0, 1.0]) + 1e-9), tangent, azimuth)

        az = rng.uniform(0, 2 * np.pi)
        golden = np.radians(137.5)
        # the raceme of buds: small at the tip, larger and more coloured further down
        n_buds = int(rng.integers(5, 9))
        for k in range(n_buds):
            f = k / max(n_buds - 1, 1)
            point, tangent = at(0.002 + 0.032 * f)
            e = tangent if k == 0 else _unit(tangent + np.tan(np.radians(25 + 15 * f)) * outward(tangent, az))
            az += golden
            size = 0.0032 + 0.0035 * f
            mix = 0.3 + 0.5 * f
            bud_rgb = tuple(float((1 - mix) * g + mix * c) for g, c in zip(BUD_GREEN_RGB, rgb, strict=True))
            bv, bt = _bud_body(size, 1.7 * size, 4, 6)
            R = basis(e, tangent)
            origin = point + (1.7 * size + (0.0 if k == 0 else 0.6 * r_main)) * e
            mat = Material(_jitter(rng, bud_rgb, p.color_jitter), 0.08, 15.0, 0.25)
            self.meshes.append(Mesh(bv @ R.T + origin, bt, Part.BUD, mat, category="spike_bud"))
        # leaves up the lower spike
        n_leaves = int(rng.integers(3, 6))
        dist = rng.uniform(0.05, 0.07) + 0.012 * len(unripe_flags)
        leaf_d = np.linspace(dist, total - 0.02, n_leaves)
        pts, tans = zip(*(at(float(x)) for x in leaf_d), strict=True)
        leaf_az = az + golden * np.arange(n_leaves) + rng.normal(0, 0.3, n_leaves)
        outs = np.array([outward(tg, a) for tg, a in zip(tans, leaf_az, strict=True)])
        tans = np.array(tans)
        elev = np.radians(rng.uniform(35, 60, n_leaves))
        along = _unit(np.cos(elev)[:, None] * tans + np.sin(elev)[:, None] * outs)
        frame = _frames(along, _unit(tans - (np.einsum("ij,ij->i", tans, along))[:, None] * along))
        n_s, n_t, length_mm, width_mm, _ = _LEAF_SPEC["snapdragon"]
        lv = blades(
            np.array(pts) + r_main * outs,
            frame,
            rng.uniform(*length_mm, n_leaves) / 1000.0,
            rng.uniform(*width_mm, n_leaves) / 1000.0,
            _leaf_half_width("snapdragon", n_s),
            n_t,
            rng.uniform(0.2, 0.5, n_leaves),
            rng.uniform(5.0, 20.0, n_leaves),
        )
        tris = grid_triangles(n_s, n_t)
        leaf_mat = Material(
            _jitter(rng, LEAF_RGB["snapdragon"], p.color_jitter, (0.95, 1.15)), 0.08, 25.0, 0.25
        )
        self.meshes.append(
            Mesh(
                lv.reshape(-1, 3),
                (tris[None] + (n_s * n_t * np.arange(n_leaves))[:, None, None]).reshape(-1, 3),
                Part.LEAF,
                leaf_mat,
                category="leaf",
            )
        )
        # florets below the buds
        dist = 0.036 + rng.uniform(0.0, 0.004)
        missed: list[bool] = []
        for i, flag in enumerate(unripe_flags):
            ripe = not flag
            for _ in range(4):
                point, tangent = at(dist)
                if dist > total - foliage + 0.01:
                    return missed + list(unripe_flags[i:])  # no room left above the foliage
                dist += rng.uniform(0.011, 0.015)
                out = outward(tangent, az)
                az += golden
                beta = np.radians(rng.uniform(*p.snapdragon_tilt_deg)) * (1.0 if ripe else 0.6)
                e = _unit(np.cos(beta) * tangent + np.sin(beta) * out)
                d_full, variety = self._diameter("snapdragon")
                h = self._height("snapdragon", d_full)
                pedicel = rng.uniform(0.004, 0.006)
                top = point + (r_main + pedicel + h) * e
                r_head = 0.5 * d_full * (1.0 if ripe else 0.45)
                centre = top - 0.4 * h * e
                if self._free(centre, r_head):
                    break
            else:
                missed.append(flag)
                continue
            self._heads.append((centre, r_head))
            gap = rng.uniform(0.0025, 0.0035)
            if ripe:
                pieces = snapdragon_face(rng, d_full, h, gap)
            else:
                d_bud = d_full * rng.uniform(0.30, 0.38)
                pieces = bud(d_bud, min(h - gap - 0.002, d_bud * 2.0), h, gap, 0.25)
            R = basis(e, tangent)  # local +x (the upper lip) towards the spike's tip
            r_stem = rng.uniform(0.0009, 0.0012)
            self._add_flower(
                pl, "snapdragon", variety, color, ripe, pieces, top, R, d_full, h, gap, r_stem, point, rgb=rgb
            )
        return missed

    # ---------------------------------------------------------------- meshes and truth

    def _add_flower(
        self,
        pl: _Plant,
        species: str,
        variety: str,
        color: str,
        ripe: bool,
        pieces: list[_Piece],
        top: np.ndarray,
        R: np.ndarray,
        d_full: float,
        h: float,
        gap: float,
        r_stem: float,
        root: np.ndarray,
        rgb: tuple[float, float, float] | None = None,
    ) -> None:
        """Meshes of one flower from its local ``pieces`` (rotated by ``R``, placed at
        ``top``), its stem piece through the plucking point and, for a single flower, the
        stem on down to ``root``; records its :class:`FlowerGeometry`."""
        rng, p = self.rng, self.p
        k = len(self.targets) + 1
        e = R[:, 2]
        axis = -e
        mats = _materials(rng, species, color, ripe, p.color_jitter, rgb)
        head_meshes = []
        r_head = 0.0
        for v, t, part, role in pieces:
            if part in HEAD_PARTS:
                r_head = max(r_head, float(np.hypot(v[:, 0], v[:, 1]).max()))
                head_meshes.append(len(self.meshes))
            self.meshes.append(Mesh(v @ R.T + top, t, part, mats[role], k, species))
        pp = top + h * axis
        stem_mat = Material(_jitter(rng, STEM_RGB, p.color_jitter), 0.06, 20.0, 0.2)
        # the stem piece: from inside the calyx, straight along the axis, past the plucking point
        calyx_bottom = max(-float(v[:, 2].min()) for v, _, part, _ in pieces if part == Part.CALYX)
        s = np.linspace(min(calyx_bottom, h - gap) - 0.0015, h + 0.006, 4)
        v, t = tube(top[None] + s[:, None] * axis[None], np.full(4, r_stem), 8)
        stem_mesh = len(self.meshes)
        self.meshes.append(Mesh(v, t, Part.STEM, stem_mat, 0, "flower_stem"))
        # the plant stem on from there: a quadratic curve leaving along the axis
        start = top + (h + 0.004) * axis
        if species == "snapdragon":
            end = root  # the pedicel meets the spike's stem
            ctrl = 0.5 * (start + end)
        else:
            end = root
            ctrl = start + axis * 0.5 * np.linalg.norm(end - start)
        q = np.linspace(0.0, 1.0, 8 if species != "snapdragon" else 3)[:, None]
        curve = (1 - q) ** 2 * start + 2 * q * (1 - q) * ctrl + q**2 * end
        v, t = tube(curve, np.full(len(curve), 0.93 * r_stem), 6)
        self.meshes.append(Mesh(v, t, Part.STEM, stem_mat, 0, "stem"))
        straight = top[None] + np.linspace(s[0], h + 0.004, 4)[:, None] * axis[None]
        stem_axis = np.vstack([straight, curve[1:]])  # curve[0] is the straight piece's end
        diameter = 2.0 * r_head
        tilt = float(np.degrees(np.arccos(np.clip(axis @ np.array([0.0, 0.0, -1.0]), -1.0, 1.0))))
        self.targets.append(
            FlowerGeometry(
                instance_id=k,
                species=species,
                variety=variety,
                color=color,
                ripe=ripe,
                points=FlowerPoints(top.copy(), pp, axis),
                diameter_m=diameter,
                height_m=h,
                diameter_full_m=d_full,
                stem_radius_m=r_stem,
                tilt_deg=tilt,
                stem_mesh=stem_mesh,
                head_meshes=tuple(head_meshes),
                plant=pl.index,
                stem_axis=stem_axis,
            )
        )


def _rotate(v: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """``v`` rotated by ``angle`` (rad) about unit ``axis`` (Rodrigues)."""
    axis = _unit(axis)
    return v * np.cos(angle) + np.cross(axis, v) * np.sin(angle) + axis * (axis @ v) * (1 - np.cos(angle))


def _pick(rng: np.random.Generator, palette: dict[str, Any]) -> str:
    names = list(palette)
    return names[int(rng.integers(len(names)))]


def _materials(
    rng: np.random.Generator,
    species: str,
    color: str,
    ripe: bool,
    jitter: float,
    rgb: tuple[float, float, float] | None,
) -> dict[str, Material]:
    """The materials of one flower's pieces by role."""
    calyx = Material(_jitter(rng, CALYX_RGB, jitter), 0.06, 18.0, 0.2)
    if species == "marigold":
        outer, inner = MARIGOLD_RGB[color]
        if color != "mahogany":
            inner = outer
        petal_outer = _jitter(rng, outer, jitter)
        petal_inner = _jitter(rng, inner, jitter)
        mats = {
            "petal_outer": _petal_material(petal_outer),
            "petal_inner": _petal_material(petal_inner),
            "core": _petal_material(tuple(0.8 * c for c in petal_inner)),
            "centre": _petal_material(tuple(0.9 * c for c in MARIGOLD_RGB[color][1])),
        }
    elif species == "snapdragon":
        petal = _jitter(rng, rgb or SNAPDRAGON_RGB[color], jitter)
        palate = PALATE_RGB if color != "yellow" else (0.99, 0.62, 0.08)
        mats = {
            "petal": _petal_material(petal),
            "palate": _petal_material(_jitter(rng, palate, jitter)),
            "throat": _petal_material(tuple(0.3 * c for c in petal)),
        }
    else:
        upper, lower = PANSY_RGB[color]
        up = _jitter(rng, upper, jitter)
        mats = {
            "upper": _petal_material(up),
            "lower": _petal_material(up if upper == lower else _jitter(rng, lower, jitter)),
            "blotch": _petal_material(_jitter(rng, BLOTCH_RGB, jitter)),
            "eye": _petal_material(_jitter(rng, EYE_RGB, jitter)),
        }
    if not ripe:
        if species == "marigold":
            tip = MARIGOLD_RGB[color][1]
        elif species == "snapdragon":
            tip = rgb or SNAPDRAGON_RGB[color]
        else:
            tip = PANSY_RGB[color][0]
        tinted = tuple(float(0.55 * g + 0.45 * c) for g, c in zip(BUD_GREEN_RGB, tip, strict=True))
        mats["bud"] = Material(_jitter(rng, tinted, jitter), 0.08, 15.0, 0.25)
    mats["calyx"] = calyx
    return mats


# --------------------------------------------------------------------------- per-frame truth


def flower_frame_truth(
    scene: Scene, renderer: Renderer, buffers: RenderBuffers, seq: int, rules: FlowerLabelRules | None = None
) -> FrameTruth:
    """Ground truth of a render of a flower scene: ids, parts, poses, classes."""
    rules = rules or FlowerLabelRules()
    K, T = buffers.intrinsics, buffers.T_world_camera
    T_camera_world = np.linalg.inv(T)
    n = max((g.instance_id for g in scene.targets), default=0)  # a plucked flower leaves a gap
    inst, part = buffers.instance_ids, buffers.part_ids
    head = np.isin(part, [int(x) for x in HEAD_PARTS])
    visible_head = np.bincount(inst[head], minlength=n + 1)
    visible_calyx = np.bincount(inst[part == Part.CALYX], minlength=n + 1)
    # pixels each head would cover alone: the union of its parts' silhouettes
    pairs = []
    for pid in HEAD_PARTS:
        sil = renderer.silhouette(K, T, pid).ravel()
        px = np.flatnonzero(sil)
        pairs.append(px.astype(np.int64) * (n + 1) + sil[px])
    silhouette = np.bincount(np.unique(np.concatenate(pairs)) % (n + 1), minlength=n + 1)
    boxes = find_objects(inst, max_label=n)

    truths = []
    for g in scene.targets:
        k = g.instance_id
        vis = {"head": int(visible_head[k]), "calyx": int(visible_calyx[k])}
        seen = sum(vis.values()) >= rules.min_visible_px
        box = boxes[k - 1]
        box_xyxy = None if box is None else (box[1].start, box[0].start, box[1].stop, box[0].stop)
        cam = g.points.transformed(T_camera_world)
        uv = project(K, np.stack([cam.top, cam.plucking_point]))
        truths.append(
            FlowerTruth(
                instance_id=k,
                species=g.species,
                class_name=g.species if (g.ripe and seen) else None,
                ripe=g.ripe,
                world=g.points,
                camera=cam,
                uv_top=uv[0],
                uv_plucking=uv[1],
                diameter_m=g.diameter_m,
                height_m=g.height_m,
                box_xyxy=box_xyxy,
                visible_px=vis,
                head_silhouette_px=int(silhouette[k]),
            )
        )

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
    name="flower",
    params_from_dict=FlowerSceneParams.from_dict,
    build=build_flower_scene,
    truth=flower_frame_truth,
)
