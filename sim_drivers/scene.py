"""Generic containers of the simulator: triangle meshes with their labels, the scene
they make up with its profile-specific ground truth, and the per-frame ground truth
that the evaluation harness reads beside the pipeline's output.

A scene is nothing more than a list of :class:`Mesh` (each with an instance id, a
part id, a category and a material) plus a list of ground-truth objects whose type
belongs to the profile (``tea.ShootGeometry`` for tea). New profiles (flowers, corn)
add a builder and a truth function in their own module and describe themselves with
a :class:`SceneProfile`; nothing here changes.

Everything is in the world frame (z up, metres) unless a name says otherwise.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from typing import Any

import numpy as np

from drivers.errors import ConfigError
from drivers.types import Intrinsics


class Part(IntEnum):
    """Part ids of the part-id image. 0 is "nothing" (a ray that hit no mesh).

    Tea uses 1-7, corn 3 (its leaf blades), 6 and 8-9; later profiles append their
    own values (never renumber).
    """

    NONE = 0
    STEM = 1
    BUD = 2
    LEAF = 3
    OLD_LEAF = 4
    BRANCH = 5
    SOIL = 6
    FOLIAGE = 7  # the dense, shadowed interior of a bush seen through gaps
    STALK = 8  # a corn stalk (with the leaf sheaths wrapped round it)
    WHORL = 9  # the furled young leaves at the top of a corn plant, not yet collared
    PETAL = 10  # a flower's petals (flower profile)
    FLOWER_CENTRE = 11  # a flower's centre: marigold centre, snapdragon mouth, pansy eye
    CALYX = 12  # the green calyx (marigold involucre) under a flower's head
    POT = 13  # a plant pot
    BENCH = 14  # a greenhouse bench
    BOARD = 15  # a calibration board (board profile)
    TABLE = 16  # the table a calibration board lies on


@dataclass(frozen=True)
class Material:
    """How a surface shades (see :func:`sim_drivers.render.shade`).

    ``albedo`` is RGB in 0..1 (display space: a surface lit head-on from the light
    shows roughly ``albedo * 255``); ``specular`` scales a Blinn-Phong highlight of
    exponent ``shininess``; ``translucency`` is how much light a thin leaf lets
    through when lit from behind.
    """

    albedo: tuple[float, float, float]
    specular: float = 0.0
    shininess: float = 20.0
    translucency: float = 0.0


@dataclass(frozen=True)
class Mesh:
    """One labelled triangle mesh in the world frame.

    Attributes:
        vertices: ``(N, 3)`` float, metres.
        triangles: ``(M, 3)`` int vertex indices.
        part_id: a :class:`Part` value.
        material: its :class:`Material`.
        instance_id: the ground-truth instance this mesh belongs to, 0 when it is
            not a target (old leaves, branches, soil).
        category: a short name for what it is (``"shoot"``, ``"old_leaf"``, ...).
        normals: optional ``(N, 3)`` unit vertex normals; computed from the faces
            (area-weighted, so the surface shades smoothly) when omitted.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    part_id: int
    material: Material
    instance_id: int = 0
    category: str = ""
    normals: np.ndarray | None = None

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=np.float64)
        t = np.asarray(self.triangles, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"Mesh: expected (N, 3) vertices and (M, 3) triangles, got {v.shape} {t.shape}")
        if len(t) and (t.min() < 0 or t.max() >= len(v)):
            raise ValueError("Mesh: triangle index out of range")
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        if self.normals is not None:
            n = np.asarray(self.normals, dtype=np.float64)
            if n.shape != v.shape:
                raise ValueError(f"Mesh: normals must match vertices {v.shape}, got {n.shape}")
            object.__setattr__(self, "normals", n)


@dataclass
class Scene:
    """A procedural scene: what to ray-cast and what is true about it.

    Attributes:
        profile: which profile built it (``"tea"``).
        seed: the seed it was built from; the same seed builds the same scene.
        meshes: every surface, targets and distractors.
        targets: the profile's ground-truth objects in world frame (for tea, one
            ``tea.ShootGeometry`` per shoot, ``instance_id`` 1..n).
        light_dir: ``(3,)`` unit vector from the surfaces towards the light (world).
        occlusion: optional function ``(N, 3)`` world points -> ``(N,)`` factor in
            0..1 that darkens surfaces deep inside a canopy (a cheap stand-in for
            shadows and ambient occlusion); the renderer bakes it per triangle.
        look_at: ``(3,)`` world point a default camera looks at.
        params: the builder's parameters, for reports.
        lidar_pose: optional ``(4, 4)`` T_world_laser of a default 2D LiDAR (laser
            frame x forward, y left, z up; the scan plane is its x-y plane); None lets
            the LiDAR model choose (see :class:`sim_drivers.lidar.SimLidar`).
    """

    profile: str
    seed: int
    meshes: list[Mesh]
    targets: list[Any]
    light_dir: np.ndarray
    occlusion: Callable[[np.ndarray], np.ndarray] | None = None
    look_at: np.ndarray = field(default_factory=lambda: np.zeros(3))
    params: Any = None
    lidar_pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        d = np.asarray(self.light_dir, dtype=np.float64).reshape(3)
        self.light_dir = d / np.linalg.norm(d)
        self.look_at = np.asarray(self.look_at, dtype=np.float64).reshape(3)
        if self.lidar_pose is not None:
            self.lidar_pose = np.asarray(self.lidar_pose, dtype=np.float64).reshape(4, 4)

    @property
    def n_triangles(self) -> int:
        return int(sum(len(m.triangles) for m in self.meshes))


@dataclass(frozen=True)
class FrameTruth:
    """What is true about one rendered frame (never part of the frame itself).

    Attributes:
        seq: the frame's sequence number.
        T_world_camera: ``(4, 4)`` true pose of the camera optical frame in the world
            (the one the frame was rendered from).
        intrinsics: of the rendered image.
        depth_m: ``(H, W)`` float32 noise-free z-depth in metres, NaN where no surface.
        instance_ids: ``(H, W)`` int32, the target instance seen at each pixel, 0 for
            background and non-target surfaces (tea: shoot ``k`` is ``k``, 1-based).
        part_ids: ``(H, W)`` uint8 :class:`Part` seen at each pixel.
        targets: the profile's per-frame truth objects (tea: ``tea.ShootTruth``), one
            per scene target, in instance-id order, visible or not.
        T_world_camera_reported: ``(4, 4)`` the pose the frame itself carries (what an
            arm reports: ``T_world_camera`` plus the path's pose noise); None when the
            truth was made outside a camera.
    """

    seq: int
    T_world_camera: np.ndarray
    intrinsics: Intrinsics
    depth_m: np.ndarray
    instance_ids: np.ndarray
    part_ids: np.ndarray
    targets: tuple[Any, ...]
    T_world_camera_reported: np.ndarray | None = None

    def labelled(self) -> list[Any]:
        """The targets that carry a class in this frame (those seen well enough)."""
        return [t for t in self.targets if getattr(t, "class_name", None)]


@dataclass(frozen=True)
class SceneProfile:
    """How a profile plugs into :class:`sim_drivers.camera.SimCamera`.

    ``params_from_dict(d, field)`` validates the config's ``scene:`` mapping and
    raises ``drivers.ConfigError`` naming ``field.<key>``; ``build(seed, params)``
    returns a :class:`Scene`; ``truth(scene, renderer, buffers, seq)`` returns a
    :class:`FrameTruth` for a render of that scene. ``default_view`` is the camera's
    height above ``Scene.look_at`` (metres) and its tilt from straight down (degrees)
    when the config gives neither (see :class:`sim_drivers.camera.StaticView`).
    """

    name: str
    params_from_dict: Callable[[dict, str], Any]
    build: Callable[[int, Any], Scene]
    truth: Callable[..., FrameTruth]
    default_view: tuple[float, float] = (0.30, 20.0)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals, ``(N, 3)`` float64, for ``(N, 3)`` vertices
    and ``(M, 3)`` triangles. A vertex of only degenerate triangles gets ``(0, 0, 1)``."""
    v = np.asarray(vertices, dtype=np.float64)
    t = np.asarray(triangles, dtype=np.int64)
    face = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])  # length = 2 * area
    n = np.zeros_like(v)
    for axis in range(3):  # scatter-add each face normal onto its three corners
        n[:, axis] = np.bincount(t.ravel(), np.repeat(face[:, axis], 3), minlength=len(v))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    n = np.divide(n, length, out=np.zeros_like(n), where=length > 0)
    n[length[:, 0] == 0] = (0.0, 0.0, 1.0)
    return n


def grid_triangles(n_rows: int, n_cols: int) -> np.ndarray:
    """Triangles of a ``n_rows x n_cols`` vertex grid stored row-major, ``(2(r-1)(c-1), 3)``."""
    i, j = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols - 1), indexing="ij")
    a = (i * n_cols + j).ravel()
    return np.concatenate(
        [np.stack([a, a + n_cols, a + 1], axis=1), np.stack([a + 1, a + n_cols, a + n_cols + 1], axis=1)]
    )


def ring_triangles(n_rings: int, n_sides: int) -> np.ndarray:
    """Triangles of a tube of ``n_rings`` closed rings of ``n_sides`` vertices each,
    stored ring after ring, ``(2 (n_rings - 1) n_sides, 3)``."""
    i, j = np.meshgrid(np.arange(n_rings - 1), np.arange(n_sides), indexing="ij")
    a0 = i * n_sides + j
    a1 = i * n_sides + (j + 1) % n_sides
    quads = np.stack([np.stack([a0, a0 + n_sides, a1], -1), np.stack([a1, a0 + n_sides, a1 + n_sides], -1)])
    return quads.reshape(-1, 3)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``T @ p`` for ``(..., 3)`` points and a ``(4, 4)`` transform."""
    p = np.asarray(points, dtype=np.float64)
    return p @ T[:3, :3].T + T[:3, 3]


def project(intrinsics: Intrinsics, points_cam: np.ndarray) -> np.ndarray:
    """Pinhole projection of ``(..., 3)`` camera-frame points to ``(..., 2)`` pixel
    coordinates ``(u, v)`` (centre of the top-left pixel is ``(0, 0)``)."""
    p = np.asarray(points_cam, dtype=np.float64)
    z = p[..., 2]
    return np.stack(
        [intrinsics.fx * p[..., 0] / z + intrinsics.cx, intrinsics.fy * p[..., 1] / z + intrinsics.cy],
        axis=-1,
    )


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and np.isfinite(v)


def load_scene_file(path: str, option: str = "--scene") -> dict[str, Any]:
    """A scene-parameter mapping from a YAML file (a command line's ``--scene FILE``): the
    file is the mapping itself, or a service config whose ``camera.scene`` holds it (a
    file with a top-level ``camera`` key; no scene parameter has that name). Keys and
    values are checked where the camera is built (``params_from_dict``); here only that
    the file reads and is a mapping -- else ``ConfigError(option, ...)`` naming the file."""
    import yaml

    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except OSError as e:
        raise ConfigError(option, f"cannot read {path}: {e.strerror}") from None
    except yaml.YAMLError as e:
        raise ConfigError(option, f"{path} is not YAML: {' '.join(str(e).split())}") from None
    if isinstance(data, dict) and "camera" in data:
        camera = data["camera"] or {}
        if not isinstance(camera, dict):
            raise ConfigError(option, f"{path}: camera must be a mapping, got {camera!r}")
        data = camera.get("scene")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(option, f"{path}: expected a mapping of scene parameters, got {data!r}")
    return data


def params_from_dict(cls: type, d: dict[str, Any] | None, prefix: str, what: str):
    """A profile's frozen parameter dataclass from a config mapping.

    Every key must be a field of ``cls``; each value is checked against the type of
    the field's default (str, bool, int, float, or a pair of ints / floats) and then the whole
    is checked by ``cls._validate(prefix)``. Errors are ``ConfigError("<prefix>.<key>",
    ...)``; ``what`` names the parameters in the unknown-key message.
    """
    d = dict(d or {})
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(known))
    if unknown:
        raise ConfigError(f"{prefix}.{unknown[0]}", f"unknown {what} (known: {', '.join(known)})")
    defaults = cls()
    values: dict[str, Any] = {}
    for key, value in d.items():
        default = getattr(defaults, key)
        name = f"{prefix}.{key}"
        if isinstance(default, str):
            if not isinstance(value, str):
                raise ConfigError(name, f"expected a name such as {default!r}, got {value!r}")
            values[key] = value
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise ConfigError(name, f"expected true or false, got {value!r}")
            values[key] = value
        elif isinstance(default, int):
            if not _is_int(value):
                raise ConfigError(name, f"expected an integer, got {value!r}")
            values[key] = int(value)
        elif isinstance(default, float):
            if not _is_number(value):
                raise ConfigError(name, f"expected a number, got {value!r}")
            values[key] = float(value)
        elif isinstance(default, tuple) and len(default) == 2 and isinstance(default[0], int):
            if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(map(_is_int, value))):
                raise ConfigError(name, f"expected a pair of integers [a, b], got {value!r}")
            values[key] = (int(value[0]), int(value[1]))
        else:
            if not (isinstance(value, (list, tuple)) and len(value) == 2 and all(map(_is_number, value))):
                raise ConfigError(name, f"expected a pair of numbers [a, b], got {value!r}")
            values[key] = (float(value[0]), float(value[1]))
    params = replace(defaults, **values)
    params._validate(prefix)
    return params
