"""Ray-cast rendering of a :class:`~sim_drivers.scene.Scene`: noise-free z-depth,
instance id, part id and a Lambert-shaded colour image from one
``open3d.t.geometry.RaycastingScene`` cast per frame.

All meshes are merged into one Open3D geometry, built once per scene; per-triangle
lookup arrays turn the cast's primitive id into the mesh, its instance, part and
material, and its barycentric coordinates into an interpolated vertex normal, so a
leaf shades smoothly instead of faceted. Rays are built here rather than with
Open3D's ``create_rays_pinhole``, which puts pixel centres at ``u + 0.5``; the
project's convention (``drivers.types``) has the top-left pixel's centre at (0, 0).
Ray directions have camera-frame z = 1, so ``t_hit`` is the z-depth.
"""

from __future__ import annotations

import threading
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


def shade(
    albedo: np.ndarray,
    normals: np.ndarray,
    ray_dirs: np.ndarray,
    light_dir: np.ndarray,
    specular: np.ndarray,
    shininess: np.ndarray,
    translucency: np.ndarray,
    occlusion: np.ndarray | None = None,
) -> np.ndarray:
    """Lambert + Blinn-Phong colour of ``N`` surface points, ``(N, 3)`` float32 in 0..255.

    Light is a sky term (stronger on surfaces facing up), a sun ``light_dir`` lighting
    the side facing it and, through thin leaves, a ``translucency`` share of it lighting
    the other side, plus a white highlight.

    Args:
        albedo: ``(N, 3)`` RGB 0..1.
        normals: ``(N, 3)`` unit surface normals (world), either orientation: each is
            turned towards the viewer here (leaves are two-sided).
        ray_dirs: ``(N, 3)`` viewing rays, camera to surface (world), any length.
        light_dir: ``(3,)`` unit vector towards the light (world).
        specular, shininess, translucency: ``(N,)`` material terms.
        occlusion: optional ``(N,)`` factor 0..1 darkening the whole result.
    """
    light = light_dir.astype(np.float32)
    ray_len = np.sqrt(np.einsum("ij,ij->i", ray_dirs, ray_dirs))
    n_dot_ray = np.einsum("ij,ij->i", normals, ray_dirs)
    flip = np.where(n_dot_ray > 0, np.float32(-1.0), np.float32(1.0))
    n_dot_l = (normals @ light) * flip
    n_dot_v = np.abs(n_dot_ray) / ray_len
    v_dot_l = -(ray_dirs @ light) / ray_len
    # n.h with h = (v + l) / |v + l| and |v + l| = sqrt(2 + 2 v.l)
    n_dot_h = np.maximum((n_dot_v + n_dot_l) / np.sqrt(np.maximum(2.0 + 2.0 * v_dot_l, 1e-6)), 0.0)
    lit = np.maximum(n_dot_l, 0.0)
    diffuse = (
        AMBIENT + SKY_UP * (normals[:, 2] * flip) + DIFFUSE * (lit + translucency * np.maximum(-n_dot_l, 0.0))
    )
    highlight = specular * np.power(n_dot_h, shininess) * (n_dot_l > 0)
    if occlusion is not None:
        diffuse *= occlusion
        highlight *= occlusion
    rgb = albedo * (255.0 * diffuse)[:, None]
    rgb += (255.0 * highlight)[:, None]
    return rgb.astype(np.float32, copy=False)


class Renderer:
    """Renders one scene from any pinhole camera; build once per scene, reuse per frame.

    Thread-safe: a lock serialises casts (Open3D parallelises each cast itself).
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
        self._vertices = np.concatenate([m.vertices for m in meshes]).astype(np.float32)
        self._triangles = np.concatenate(
            [m.triangles + off for m, off in zip(meshes, offsets, strict=True)]
        ).astype(np.int32)
        normals = [
            m.normals if m.normals is not None else vertex_normals(m.vertices, m.triangles) for m in meshes
        ]
        # (M, 3, 3): the three corner normals of every triangle, for one gather per pixel
        self._corner_normals = np.concatenate(normals).astype(np.float32)[self._triangles]
        self._tri_mesh = np.repeat(np.arange(len(meshes), dtype=np.int32), counts_t)
        # per-mesh lookups
        self.mesh_instance = np.array([m.instance_id for m in meshes], dtype=np.int32)
        self.mesh_part = np.array([int(m.part_id) for m in meshes], dtype=np.uint8)
        self._albedo = np.array([m.material.albedo for m in meshes], dtype=np.float32)
        self._specular = np.array([m.material.specular for m in meshes], dtype=np.float32)
        self._shininess = np.array([m.material.shininess for m in meshes], dtype=np.float32)
        self._translucency = np.array([m.material.translucency for m in meshes], dtype=np.float32)
        self._rc = self._raycasting_scene(self._triangles)
        self._part_scenes: dict[int, tuple[o3d.t.geometry.RaycastingScene, np.ndarray]] = {}
        self._last_rays: tuple[tuple[Intrinsics, bytes], np.ndarray] | None = None
        self._lock = threading.Lock()

    @property
    def n_triangles(self) -> int:
        return len(self._triangles)

    def _raycasting_scene(self, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(self._vertices), o3d.core.Tensor(triangles.astype(np.uint32)))
        return rc

    def _camera_rays(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> np.ndarray:
        """World rays ``(H, W, 6)`` float32 (origin, direction with camera z = 1); the
        last one is kept, so a static camera builds its rays once."""
        T = np.asarray(T_world_camera, dtype=np.float64)
        key = (intrinsics, T.tobytes())
        if self._last_rays is not None and self._last_rays[0] == key:
            return self._last_rays[1]
        R = T[:3, :3].astype(np.float32)
        u = ((np.arange(intrinsics.width) - intrinsics.cx) / intrinsics.fx).astype(np.float32)
        v = ((np.arange(intrinsics.height) - intrinsics.cy) / intrinsics.fy).astype(np.float32)
        rays = np.empty((intrinsics.height, intrinsics.width, 6), dtype=np.float32)
        rays[..., :3] = T[:3, 3]
        # R @ (u, v, 1) = u * R[:, 0] + v * R[:, 1] + R[:, 2]: one broadcast add
        np.add((u[:, None] * R[:, 0])[None], (v[:, None] * R[:, 1] + R[:, 2])[:, None], out=rays[..., 3:])
        self._last_rays = (key, rays)
        return rays

    def _cast(self, rc: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> dict[str, np.ndarray]:
        with self._lock:
            out = rc.cast_rays(o3d.core.Tensor(rays), nthreads=self.n_threads)
        return {k: v.numpy() for k, v in out.items()}

    def cast(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> dict[str, np.ndarray]:
        """The raw Open3D cast of every pixel: ``t_hit`` ``(H, W)`` (z-depth, inf on a
        miss), ``primitive_ids``, ``primitive_uvs``, ... as numpy arrays."""
        return self._cast(self._rc, self._camera_rays(intrinsics, T_world_camera))

    def render(self, intrinsics: Intrinsics, T_world_camera: np.ndarray) -> RenderBuffers:
        """Depth, ids and shaded colour of the scene seen from ``T_world_camera``."""
        rays = self._camera_rays(intrinsics, T_world_camera)
        hit = self._cast(self._rc, rays)
        depth = hit["t_hit"]
        shape = depth.shape
        valid = np.isfinite(depth)
        # work on every pixel (nearly all hit something); misses use triangle 0, masked below
        prim = np.where(valid, hit["primitive_ids"], 0).astype(np.intp).ravel()
        mesh = self._tri_mesh[prim]
        mesh_index = np.where(valid, mesh.reshape(shape), -1).astype(np.int32)
        instance_ids = np.where(valid, self.mesh_instance[mesh].reshape(shape), 0).astype(np.int32)
        part_ids = np.where(valid, self.mesh_part[mesh].reshape(shape), 0).astype(np.uint8)

        # vertex normals interpolated with the hit's barycentric coordinates
        uv = hit["primitive_uvs"].reshape(-1, 2)
        weights = np.empty((len(prim), 3), dtype=np.float32)
        weights[:, 1:] = uv
        weights[:, 0] = 1.0 - uv[:, 0] - uv[:, 1]
        n = np.einsum("nk,nkj->nj", weights, np.take(self._corner_normals, prim, axis=0))
        n *= (1.0 / np.maximum(np.sqrt(np.einsum("ij,ij->i", n, n)), 1e-12))[:, None]

        flat_rays = rays.reshape(-1, 6)
        ray_d = flat_rays[:, 3:]
        occlusion = None
        if self.scene.occlusion is not None:
            z = np.where(valid, depth, 0.0).reshape(-1, 1)
            occlusion = self.scene.occlusion(flat_rays[:, :3] + z * ray_d).astype(np.float32)
        rgb = shade(
            np.take(self._albedo, mesh, axis=0),
            n,
            ray_d,
            self.scene.light_dir,
            self._specular[mesh],
            self._shininess[mesh],
            self._translucency[mesh],
            occlusion,
        )
        rgb[~valid.ravel()] = 0.0
        return RenderBuffers(
            depth_m=depth.astype(np.float32, copy=False),
            mesh_index=mesh_index,
            instance_ids=instance_ids,
            part_ids=part_ids,
            color=rgb.reshape(*shape, 3),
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
            tri_sel = np.flatnonzero(self.mesh_part[self._tri_mesh] == part)
            rc = self._raycasting_scene(self._triangles[tri_sel])
            entry = self._part_scenes[part] = (rc, self.mesh_instance[self._tri_mesh[tri_sel]], tri_sel)
        rc, tri_instance, tri_sel = entry
        h, w = intrinsics.height, intrinsics.width
        out = np.zeros((h, w), dtype=np.int32)
        if len(tri_sel) == 0:
            return out
        T = np.asarray(T_world_camera, dtype=np.float64)
        corners = self._vertices[self._triangles[tri_sel]].reshape(-1, 3).astype(np.float64)
        p_cam = (corners - T[:3, 3]) @ T[:3, :3]
        corner_instance = np.repeat(tri_instance, 3)
        rays = self._camera_rays(intrinsics, T).reshape(-1, 6)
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
