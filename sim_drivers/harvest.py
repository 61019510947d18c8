"""Picks on a simulated tea row (or flower bench), graded and carried out: where the
arm's cutter went against where the shoot's (the flower's) stem truly was, and the
shoot gone once it is cut. Grasps on simulated maize rows, graded: how far the
gripper's point was from the nearest leaf's surface, and whether that part of the leaf
is a segment of one rolling angle (a grasp cuts nothing).

:class:`Harvest` takes each executed pick's approach point (the arm's base frame) from
any thread, and on its own thread, in order: finds the target whose true action point
is nearest (tea: ``pick_offset_m`` up its stem's centre line from C, as the pipeline
places it; a flower: its plucking point), records how far off the cutter was, then,
with ``cut``, asks the camera to cut the stem within ``cut_radius_m``
(:meth:`SimCamera.cut`): that shoot (flower head) is gone from every later frame. A
cutter further than that from every stem cuts nothing (a miss, counted). ``harvestd
demo`` reports its :meth:`summary`.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

#: how near the cutter must come to a stem's centre line to cut it (the simulator's
#: cutter: :meth:`SimCamera.cut`, :class:`Harvest`; ``harvestd eval tea``'s ``pick_cuts``)
CUT_RADIUS_M = 0.01


def distance_to_stem(stem_axis: np.ndarray, point: np.ndarray) -> float:
    """How far ``point`` ``(3,)`` is from a stem's centre line ``(K, 3)`` (a polyline;
    one point: that point), metres."""
    a = np.asarray(stem_axis, dtype=np.float64)
    p = np.asarray(point, dtype=np.float64).reshape(3)
    if len(a) == 1:
        return float(np.linalg.norm(p - a[0]))
    seg = a[1:] - a[:-1]
    along = np.einsum("ij,ij->i", p - a[:-1], seg) / np.maximum((seg**2).sum(1), 1e-18)
    u = np.clip(along, 0.0, 1.0)
    return float(np.min(np.linalg.norm(a[:-1] + u[:, None] * seg - p, axis=1)))


def picking_point(stem_axis: np.ndarray, offset_m: float) -> np.ndarray:
    """The point ``offset_m`` up a stem's centre line (``(K, 3)``, from C up) from C;
    its top when the stem is shorter."""
    axis = np.asarray(stem_axis, dtype=np.float64)
    if len(axis) == 1:
        return axis[0].copy()
    seg = np.linalg.norm(np.diff(axis, axis=0), axis=1)
    at = np.concatenate([[0.0], np.cumsum(seg)])
    k = int(np.clip(np.searchsorted(at, offset_m, side="right") - 1, 0, len(seg) - 1))
    u = 0.0 if seg[k] == 0 else float(np.clip((offset_m - at[k]) / seg[k], 0.0, 1.0))
    return axis[k] + u * (axis[k + 1] - axis[k])


@dataclass(frozen=True)
class Pick:
    """One executed pick: its approach point (world), the nearest shoot's instance id
    and how far its true picking point was, mm; ``cut`` the shoot cut (None: none).
    A corn grasp: the nearest leaf, how far its surface was, and ``segment`` the
    0-based segment of that leaf the nearest surface point is on (-1: a twist)."""

    point_world: tuple[float, float, float]
    nearest: int | None
    off_mm: float | None
    cut: int | None
    segment: int | None = None


def true_action_point(target: object, pick_offset_m: float) -> np.ndarray:
    """Where a simulated target should be cut, world frame: a flower's plucking point
    (its ``points.plucking_point``), else (tea) ``pick_offset_m`` up its stem from C."""
    points = getattr(target, "points", None)
    if points is not None and hasattr(points, "plucking_point"):
        return np.asarray(points.plucking_point, dtype=np.float64)
    return picking_point(target.stem_axis, pick_offset_m)


class Harvest:
    """Grades (and, with ``cut``, carries out) the picks of an arm on a simulated
    camera's scene (tea, or flowers). ``T_world_base``: the arm's base in the scene (the camera
    path's, else the identity: the static camera's world is the arm's base)."""

    def __init__(
        self, camera: Any, pick_offset_m: float, cut: bool = True, cut_radius_m: float = CUT_RADIUS_M
    ) -> None:
        targets = camera.scene.targets
        corn = camera.profile.name == "corn"
        if targets and not corn and getattr(targets[0], "stem_axis", None) is None:
            raise ValueError(f"Harvest: the {camera.profile.name} profile's targets have no stems")
        #: what a target is called in the report
        self.kind = {"flower": "flower", "corn": "leaf"}.get(camera.profile.name, "shoot")
        self.camera = camera
        self.pick_offset_m = float(pick_offset_m)
        self.cut = bool(cut) and not corn  # a grasp takes no leaf away
        self._leaves = _LeafSurfaces(camera.scene) if corn else None
        self.cut_radius_m = float(cut_radius_m)
        T = getattr(camera.path, "T_world_base", None)
        self.T_world_base = np.eye(4) if T is None else np.reshape(T, (4, 4)).astype(np.float64)
        self.picks: list[Pick] = []
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue[np.ndarray | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="sim-harvest", daemon=True)
        self._thread.start()

    def pick(self, point_base: Any) -> None:
        """An executed pick's approach point in the arm's base frame (any thread)."""
        p = np.asarray(point_base, dtype=np.float64).reshape(3)
        self._queue.put(self.T_world_base[:3, :3] @ p + self.T_world_base[:3, 3])

    def close(self, timeout_s: float = 5.0) -> None:
        """Finish the picks queued so far, then stop."""
        self._queue.put(None)
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while (p := self._queue.get()) is not None:
            if self._leaves is not None:
                leaf, segment, off_m = self._leaves.nearest(p)
                with self._lock:
                    self.picks.append(Pick(tuple(float(v) for v in p), leaf, off_m * 1e3, None, segment))
                continue
            nearest, off_mm = None, None
            targets = self.camera.scene.targets
            if targets:
                pts = np.stack([true_action_point(g, self.pick_offset_m) for g in targets])
                d = np.linalg.norm(pts - p, axis=1)
                i = int(np.argmin(d))
                nearest, off_mm = int(targets[i].instance_id), float(d[i] * 1e3)
            cut = self.camera.cut(p, self.cut_radius_m) if self.cut else None
            with self._lock:
                self.picks.append(Pick(tuple(float(v) for v in p), nearest, off_mm, cut))

    def summary(self) -> dict[str, Any]:
        """``picks``; ``shoots`` (distinct nearest targets: shoots, or flowers); ``off_mm``
        median and max; ``cut`` (targets cut) and ``missed`` (picks that cut nothing),
        with ``cut`` on; ``cut_radius_mm``; ``kind`` (``shoot``, ``flower`` or ``leaf``).
        Corn's ``off_mm`` is to the nearest leaf's surface, and it adds ``on_leaf`` (grasps
        within ``cut_radius_mm`` of a leaf) and ``on_segment`` (of those, on a segment of
        one rolling angle, not a twist)."""
        with self._lock:
            picks = list(self.picks)
        off = [p.off_mm for p in picks if p.off_mm is not None]
        extra: dict[str, Any] = {}
        if self._leaves is not None:
            near = [p for p in picks if p.off_mm is not None and p.off_mm <= self.cut_radius_m * 1e3]
            extra = {"on_leaf": len(near), "on_segment": sum(1 for p in near if (p.segment or 0) >= 0)}
        return {
            "picks": len(picks),
            "shoots": len({p.nearest for p in picks if p.nearest is not None}),
            "off_mm": {"median": float(np.median(off)), "max": float(np.max(off))} if off else None,
            "cut": sum(p.cut is not None for p in picks) if self.cut else None,
            "missed": sum(p.cut is None for p in picks) if self.cut else None,
            "cut_radius_mm": self.cut_radius_m * 1e3,
            "kind": self.kind,
            **extra,
        }


class _LeafSurfaces:
    """The leaf meshes of a corn scene in one Open3D raycasting scene: the nearest leaf
    surface point to a point, its leaf and its segment."""

    def __init__(self, scene: Any) -> None:
        import open3d as o3d

        from sim_drivers.corn import segment_of_mesh

        seg = segment_of_mesh(scene)
        self._rc = o3d.t.geometry.RaycastingScene()
        self._ids: list[tuple[int, int]] = []
        for k, m in enumerate(scene.meshes):
            if m.instance_id > 0 and m.category == "leaf":
                self._rc.add_triangles(
                    o3d.core.Tensor(np.asarray(m.vertices, np.float32)),
                    o3d.core.Tensor(np.asarray(m.triangles, np.uint32)),
                )
                self._ids.append((int(m.instance_id), int(seg[k])))

    def nearest(self, point: np.ndarray) -> tuple[int | None, int | None, float]:
        """``(leaf instance id, segment (-1: a twist), distance m)``; no leaves: None, None, inf."""
        import open3d as o3d

        if not self._ids:
            return None, None, float("inf")
        q = o3d.core.Tensor(np.asarray(point, np.float32).reshape(1, 3))
        ans = self._rc.compute_closest_points(q)
        closest = ans["points"].numpy()[0]
        leaf, segment = self._ids[int(ans["geometry_ids"].numpy()[0])]
        return leaf, segment, float(np.linalg.norm(closest - np.asarray(point, np.float64)))
