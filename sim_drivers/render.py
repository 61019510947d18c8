"""Ray-cast rendering of a :class:`~sim_drivers.scene.Scene`: noise-free z-depth,
instance id, part id and a shaded colour image from one
``open3d.t.geometry.RaycastingScene`` cast per frame.

All meshes are merged into one Open3D geometry, built once per scene, with lookup
tables per triangle: its mesh, instance and part, and the colour of each of its
corners seen from either side, with the scene's occlusion (darkening inside a
canopy) baked in. Shading is Gouraud: a corner's colour is Lambert light on its
vertex normal plus a Blinn-Phong highlight for the view of the current camera pose,
and a pixel blends its triangle's three corners with the hit's barycentric
coordinates. A pixel thus costs one cast, one table gather and one blend.

What depends on the camera pose is built once per pose and kept for the last few
(:class:`_View`): the rays (one outer sum of a per-row and a per-column vector, since
``R (u, v, 1) = (u R_x + R_z) + v R_y``), the side of every triangle the camera is on
(one dot product per triangle instead of one per pixel), and, on the first render from
the pose, the corner colour table for the sides seen, with highlights evaluated only on
the glossy corners of the triangles that render hit (about a third of them).

Rays are built here rather than with Open3D's ``create_rays_pinhole``, which puts
pixel centres at ``u + 0.5``; the project's convention (``drivers.types``) has the
top-left pixel's centre at (0, 0). Ray directions have camera-frame z = 1, so
``t_hit`` is the z-depth.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from drivers.types import Intrinsics
from sim_drivers.scene import Part, Scene, vertex_normals

#: shading constants: sky light (scaled by how much a normal faces up), sun diffuse
AMBIENT = 0.42
SKY_UP = 0.14
DIFFUSE = 0.56


@dataclass(frozen=True)
class RenderBuffers:
    """One noise-free render.

    Attributes:
        depth_m: ``(H, W)`` float32 camera z-depth in metres, ``inf`` where no surface.
        mesh_index: ``(H, W)`` int32 index into ``scene.meshes``, -1 where no surface.
        instance_ids: ``(H, W)`` int32 instance id of the mesh seen (0 = not a target).
        part_ids: ``(H, W)`` uint8 :class:`~sim_drivers.scene.Part` of the mesh seen.
        color: ``(H, W, 3)`` float32 RGB in 0..255 (not clipped, not quantised).
        intrinsics: of the image.
        T_world_camera: ``(4, 4)`` camera pose used.
    """

    depth_m: np.ndarray
    mesh_index: np.ndarray
    instance_ids: np.ndarray
    part_ids: np.ndarray
    color: np.ndarray
    intrinsics: Intrinsics
    T_world_camera: np.ndarray


#: how many camera poses a renderer keeps the rays and colour tables of
VIEW_CACHE = 2


@dataclass
class _View:
    """What a renderer keeps of one camera pose: the ``(H, W, 6)`` float32 rays (origin,
    direction with camera z = 1), ``behind`` ``(M + 1,)`` intp (1 where the camera sees a
    triangle's back; the last entry, "no hit", 0), and, once rendered, the corner colours
    of every triangle seen from that side as ``(M + 1, 3, 3)`` rows
    ``(c0, c1 - c0, c2 - c0)`` of RGB, so that a hit at barycentric ``(u, v)`` is
    ``c0 + u (c1 - c0) + v (c2 - c0)`` (the last row: no hit)."""

    eye: np.ndarray
    rays: np.ndarray
    behind: np.ndarray
    corner_rgb: np.ndarray | None = None


def camera_rays(intrinsics: Intrinsics, T_world_camera: np.ndarray) -> np.ndarray:
    """``(H, W, 6)`` float32 world rays ``(origin, direction)`` through every pixel
    centre, directions ``R (u', v', 1)`` with ``u' = (u - cx) / fx``, ``v' = (v - cy) / fy``
    (camera-frame z = 1, so a hit's ``t`` is its z-depth). The direction is separable,
    ``(u' R_x + R_z) + v' R_y``: one broadcast sum of a ``(W, 3)`` and a ``(H, 3)`` table."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    R = T[:3, :3]
    u = (np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx
    v = (np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy
    # (origin, v R_y) per row plus (0, u R_x + R_z) per column: one contiguous broadcast
    per_row = np.empty((intrinsics.height, 6), dtype=np.float32)
    per_row[:, :3] = T[:3, 3]
    per_row[:, 3:] = v[:, None] * R[:, 1]
    per_column = np.zeros((intrinsics.width, 6), dtype=np.float32)
    per_column[:, 3:] = u[:, None] * R[:, 0] + R[:, 2]
    return per_row[:, None, :] + per_column[None, :, :]


def diffuse_light(normals_facing: np.ndarray, light_dir: np.ndarray, translucency: np.ndarray) -> np.ndarray:
    """Diffuse light factor ``(N,)`` for unit normals ``(N, 3)`` turned towards the
    viewer: sky (``AMBIENT`` plus ``SKY_UP`` times how much the normal faces up), the sun
    ``light_dir`` on the side facing it and a ``translucency`` share of it through a
    thin blade lit from behind. An albedo times 255 times this is the diffuse colour."""
    n_dot_l = np.einsum("ij,j->i", normals_facing, light_dir)
    sun = np.maximum(n_dot_l, 0.0) + translucency * np.maximum(-n_dot_l, 0.0)
    return AMBIENT + SKY_UP * normals_facing[:, 2] + DIFFUSE * sun


def highlight(
    normals_facing: np.ndarray,
    view_dirs: np.ndarray,
    light_dir: np.ndarray,
    specular: np.ndarray,
    shininess: np.ndarray,
) -> np.ndarray:
    """Blinn-Phong highlight ``(N,)`` in 8-bit levels: ``255 * specular * (n.h)^shininess``
    with ``h`` halfway between the unit ``view_dirs`` (surface to camera, ``(N, 3)``) and
    ``light_dir``, zero where the sun does not light the side seen."""
    h = view_dirs + light_dir
    n_dot_h = np.einsum("ij,ij->i", normals_facing, h) / np.sqrt(np.einsum("ij,ij->i", h, h))
    lit = np.einsum("ij,j->i", normals_facing, light_dir) > 0
    return 255.0 * specular * np.power(np.maximum(n_dot_h, 0.0), shininess) * lit


class Renderer:
    """Renders one scene from any pinhole camera; build once per scene, reuse per frame.

    ``n_threads`` is Open3D's thread count per cast (0: all cores). Thread-safe: a lock
    serialises casts and view updates (Open3D parallelises each cast itself).
    """

    def __init__(self, scene: Scene, n_threads: int = 0) -> None:
        self.scene = scene
        self.n_threads = n_threads
        meshes = scene.meshes
        if not meshes:
            raise ValueError("Renderer: the scene has no meshes")
        counts_v = np.array([len(m.vertices) for m in meshes])
        counts_t = np.array([len(m.triangles) for m in meshes])
        offsets = np.concatenate([[0], np.cumsum(counts_v)[:-1]])
        vertices = np.concatenate([m.vertices for m in meshes])
        self._vertices = vertices.astype(np.float32)
        self._triangles = np.concatenate(
            [m.triangles + off for m, off in zip(meshes, offsets, strict=True)]
        ).astype(np.int32)
        tri_mesh = np.repeat(np.arange(len(meshes), dtype=np.int32), counts_t)
        self.mesh_instance = np.array([m.instance_id for m in meshes], dtype=np.int32)
        self.mesh_part = np.array([int(m.part_id) for m in meshes], dtype=np.uint8)
        # per triangle, plus the "no hit" row at the end (a miss maps there)
        self._tri_mesh = np.append(tri_mesh, -1).astype(np.int32)
        self._tri_instance = np.append(self.mesh_instance[tri_mesh], 0).astype(np.int32)
        self._tri_part = np.append(self.mesh_part[tri_mesh], 0).astype(np.uint8)

        # per triangle: albedo r, g, b and specular with occlusion baked in; shininess; translucency
        mat = np.array(
            [
                (*m.material.albedo, m.material.specular, m.material.shininess, m.material.translucency)
                for m in meshes
            ],
            dtype=np.float64,
        )[tri_mesh]
        corners = vertices[self._triangles]  # (M, 3 corners, 3)
        if scene.occlusion is not None:
            mat[:, :4] *= np.asarray(scene.occlusion(corners.mean(axis=1)), dtype=np.float64)[:, None]
        normals = np.concatenate(
            [m.normals if m.normals is not None else vertex_normals(m.vertices, m.triangles) for m in meshes]
        )
        # every corner seen from both sides: (M, 2 sides, 3 corners) flattened
        corner_n = normals[self._triangles]
        side_normals = np.stack([corner_n, -corner_n], axis=1).reshape(-1, 3)
        light = scene.light_dir
        diffuse = diffuse_light(side_normals, light, np.repeat(mat[:, 5], 6))
        rgb = 255.0 * mat[:, None, None, :3] * diffuse.reshape(-1, 2, 3, 1)  # (M, 2, corner, channel)
        # (M + 1, 2 sides, 3 corners, RGB); the last row: no hit
        self._diffuse_rgb = np.concatenate([rgb, np.zeros((1, 2, 3, 3))]).astype(np.float32)
        # the corners whose highlight can show (lit, and able to reach half an 8-bit level),
        # kept contiguous since every new camera pose evaluates those of the sides it sees
        specular = np.repeat(mat[:, 3], 6)
        glossy = np.flatnonzero((specular * 255.0 >= 0.5) & ((side_normals @ light) > 0))
        self._glossy_tri = (glossy // 6).astype(np.intp)
        self._glossy_side = ((glossy // 3) % 2).astype(bool)
        self._glossy_slot = (3 * self._glossy_tri + glossy % 3).astype(
            np.intp
        )  # corner in a (M + 1, 3) table
        self._glossy_points = np.repeat(corners[:, None], 2, axis=1).reshape(-1, 3)[glossy].astype(np.float32)
        self._glossy_normals = side_normals[glossy].astype(np.float32)
        self._glossy_specular = specular[glossy].astype(np.float32)
        self._glossy_shininess = np.repeat(mat[:, 4], 6)[glossy].astype(np.float32)
        self._glossy_diffuse = self._diffuse_rgb[:-1].reshape(-1, 3)[glossy]
        # the plane of every triangle (as Open3D casts it: float32 corners): a camera at
        # ``eye`` sees its back when n . (v0 - eye) > 0
        v32 = self._vertices.astype(np.float64)[self._triangles]
        self._face_n = np.cross(v32[:, 1] - v32[:, 0], v32[:, 2] - v32[:, 0])
        self._face_d = np.einsum("ij,ij->i", self._face_n, v32[:, 0])
        self._rows = np.arange(len(self._triangles) + 1)

        self._rc = self._raycasting_scene(self._triangles)
        self._part_scenes: dict[int, tuple[o3d.t.geometry.RaycastingScene, np.ndarray, np.ndarray]] = {}
        self._views: OrderedDict[tuple[Intrinsics, bytes], _View] = OrderedDict()
        self._lock = threading.RLock()

    @property
    def n_triangles(self) -> int:
        return len(self._triangles)

    def _raycasting_scene(self, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(self._vertices), o3d.core.Tensor(triangles.astype(np.uint32)))
        return rc

    def _view_of(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> _View:
        """Rays and triangle sides of a camera pose; the last :data:`VIEW_CACHE` poses
        are kept, so a static camera builds them once."""
        T = np.asarray(T_world_camera, dtype=np.float64)
        key = (intrinsics, T.tobytes())
        with self._lock:
            view = self._views.get(key)
            if view is not None:
                self._views.move_to_end(key)
                return view
            eye = T[:3, 3].copy()
            behind = np.zeros(len(self._rows), dtype=np.intp)
            behind[:-1] = self._face_d - self._face_n @ eye > 0
            view = _View(eye, camera_rays(intrinsics, T), behind)
            self._views[key] = view
            while len(self._views) > VIEW_CACHE:
                self._views.popitem(last=False)
            return view

    def _corner_table(self, view: _View, prim: np.ndarray) -> np.ndarray:
        """The view's ``(M + 1, 3, 3)`` corner colour table (see :class:`_View`) for the
        triangles in ``prim`` (the render's hits), with highlights on their glossy corners;
        the rows of the triangles not hit are 0."""
        hit = np.zeros(len(self._rows), dtype=bool)
        hit[prim] = True
        # only the rows of the triangles hit are ever read (the same pose hits the same
        # ones); the others stay 0
        rows = np.flatnonzero(hit)
        corner_rgb = np.zeros((len(self._rows), 3, 3), dtype=np.float32)
        corner_rgb[rows] = self._diffuse_rgb[rows, view.behind[rows]]
        tri = self._glossy_tri
        seen = np.flatnonzero(hit[tri] & (self._glossy_side == view.behind[tri].astype(bool)))
        to_camera = view.eye.astype(np.float32) - self._glossy_points[seen]
        to_camera *= (1.0 / np.sqrt(np.einsum("ij,ij->i", to_camera, to_camera)))[:, None]
        glint = highlight(
            self._glossy_normals[seen],
            to_camera,
            self.scene.light_dir.astype(np.float32),
            self._glossy_specular[seen],
            self._glossy_shininess[seen],
        )
        corner_rgb.reshape(-1, 3)[self._glossy_slot[seen]] = self._glossy_diffuse[seen] + glint[:, None]
        corner_rgb[rows, 1:] -= corner_rgb[rows, :1]
        return corner_rgb

    def prepare(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> None:
        """Build (or find) what a render from this pose needs besides the cast: its rays
        and the side of every triangle it sees (the colour table follows the first cast)."""
        self._view_of(intrinsics, T_world_camera)

    def _cast(self, rc: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> dict[str, np.ndarray]:
        with self._lock:
            out = rc.cast_rays(o3d.core.Tensor.from_numpy(rays), nthreads=self.n_threads)
        return {k: v.numpy() for k, v in out.items()}

    def cast(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> dict[str, np.ndarray]:
        """The raw Open3D cast of every pixel: ``t_hit`` ``(H, W)`` (z-depth, inf on a
        miss), ``primitive_ids``, ``primitive_uvs``, ... as numpy arrays."""
        return self._cast(self._rc, self._view_of(intrinsics, T_world_camera).rays)

    def render(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> RenderBuffers:
        """Depth, ids and shaded colour of the scene seen from ``T_world_camera``."""
        view = self._view_of(intrinsics, T_world_camera)
        hit = self._cast(self._rc, view.rays)
        h, w = intrinsics.height, intrinsics.width
        # a miss (INVALID_ID) becomes the "no hit" row of every table
        prim = np.minimum(hit["primitive_ids"].reshape(-1), self.n_triangles).astype(np.intp)
        with self._lock:
            if view.corner_rgb is None:  # the same pose always hits the same triangles
                view.corner_rgb = self._corner_table(view, prim)
        corners = np.take(view.corner_rgb, prim, axis=0)
        rgb = np.einsum("nkc,nk->nc", corners[:, 1:], hit["primitive_uvs"].reshape(-1, 2))
        rgb += corners[:, 0]
        return RenderBuffers(
            depth_m=hit["t_hit"].astype(np.float32, copy=False),
            mesh_index=self._tri_mesh[prim].reshape(h, w),
            instance_ids=self._tri_instance[prim].reshape(h, w),
            part_ids=self._tri_part[prim].reshape(h, w),
            color=rgb.reshape(h, w, 3),
            intrinsics=intrinsics,
            T_world_camera=np.asarray(T_world_camera, dtype=np.float64),
        )

    def silhouette(self, intrinsics: Intrinsics, T_world_camera: np.ndarray, part: Part | int) -> np.ndarray:
        """``(H, W)`` int32 instance ids of the meshes of one ``part`` cast alone, as if
        nothing else were in the scene (0 where none of them is hit). Used for ground
        truth such as how much of a bud the leaf in front of it hides. Only the pixels
        inside each instance's projected bounding box are cast."""
        part = int(part)
        entry = self._part_scenes.get(part)
        if entry is None:
            tri_sel = np.flatnonzero(self._tri_part[:-1] == part)
            rc = self._raycasting_scene(self._triangles[tri_sel])
            entry = self._part_scenes[part] = (rc, self._tri_instance[tri_sel], tri_sel)
        rc, tri_instance, tri_sel = entry
        h, w = intrinsics.height, intrinsics.width
        out = np.zeros((h, w), dtype=np.int32)
        if len(tri_sel) == 0:
            return out
        T = np.asarray(T_world_camera, dtype=np.float64)
        corners = self._vertices[self._triangles[tri_sel]].reshape(-1, 3).astype(np.float64)
        p_cam = np.einsum("nk,kj->nj", corners - T[:3, 3], T[:3, :3])
        corner_instance = np.repeat(tri_instance, 3)
        rays = self._view_of(intrinsics, T).rays.reshape(-1, 6)
        if np.any(p_cam[:, 2] <= 1e-6):
            pixels = np.arange(h * w)  # something behind the camera: no box, cast all
        else:
            u = intrinsics.fx * p_cam[:, 0] / p_cam[:, 2] + intrinsics.cx
            v = intrinsics.fy * p_cam[:, 1] / p_cam[:, 2] + intrinsics.cy
            boxes = []
            for k in np.unique(corner_instance):
                sel = corner_instance == k
                u0, u1 = max(int(np.floor(u[sel].min())), 0), min(int(np.ceil(u[sel].max())) + 1, w)
                v0, v1 = max(int(np.floor(v[sel].min())), 0), min(int(np.ceil(v[sel].max())) + 1, h)
                if u0 < u1 and v0 < v1:
                    boxes.append((np.arange(v0, v1)[:, None] * w + np.arange(u0, u1)[None]).ravel())
            if not boxes:
                return out
            pixels = np.unique(np.concatenate(boxes))
        hit = self._cast(rc, rays[pixels])
        valid = np.isfinite(hit["t_hit"])
        out.ravel()[pixels[valid]] = tri_instance[hit["primitive_ids"][valid].astype(np.intp)]
        return out
