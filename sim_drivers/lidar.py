"""``SimLidar``: a simulated Hokuyo UTM-30LX-class 2D LiDAR (config ``lidar: {type: sim}``).

It builds the same procedural scene as a ``sim`` camera of the same ``profile``,
``seed`` and ``scene`` parameters and ray-casts it in one plane: 1081 beams over
+-135 degrees (0.25 degree steps, SCIP's AMIN 0 .. AMAX 1080 with AFRT 540 straight
ahead), 40 scans a second, returns from 0.023 m to 30 m. Beam ``i`` points at
``-135 + 0.25 i`` degrees, counter-clockwise from the laser frame's x axis (x forward,
y left, z up; the scan plane is its x-y plane), as in :class:`drivers.types.LaserScan`.

Range error, after the UTM-30LX's specification (accuracy +-30 mm from 0.1 to 10 m,
+-50 mm from 10 to 30 m): Gaussian with ``range_sigma_m`` (default 10 mm) up to 10 m and
5/3 of it beyond, clipped at 3 sigma, so a reading is never further from the truth
than the specified accuracy; readings are whole millimetres, as SCIP sends them. A
beam that hits nothing, or hits closer than 0.023 m or beyond 30 m (or reads under
0.023 m with its error), reads NaN. No
intensities (an empty array). A scan is a pure function of (profile, scene
parameters, seed, pose, seq): its noise is drawn from ``(seed, seq)`` only.

The scan plane's pose in the world is ``position_m`` (metres) and ``rpy_deg`` (roll,
pitch, yaw in degrees, applied about the fixed world axes x, then y, then z, as ROS
does). By default it is the scene's ``lidar_pose`` (corn: a horizontal plane 0.20 m
above the soil on the lane's centre line, x along the row, cutting the stalks of
both rows), else a horizontal plane 5 cm above the scene's look-at point.
``rpy_deg: [90, 0, 90]`` stands the plane up across the row (the world y-z plane,
beam 540 along +y, beam 900 straight up): a vertical scan like the seed's trailing
LiDAR, whose plane sweeps the row as the robot drives.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, DeviceDisconnected, FrameTimeout
from drivers.interfaces import Lidar2D
from drivers.types import LaserScan
from sim_drivers.scene import Scene
from sim_drivers.streams import frame_rng
from sim_drivers.validate import check_bool, check_int, check_number, check_vector

#: UTM-30LX: 1440 steps a turn, steps 0..1080 measured, step 540 straight ahead
N_BEAMS = 1081
ANGLE_INCREMENT_RAD = 2.0 * math.pi / 1440.0
ANGLE_MIN_RAD = -540 * ANGLE_INCREMENT_RAD
MIN_RANGE_M = 0.023
MAX_RANGE_M = 30.0
#: the specified accuracy: +-30 mm up to 10 m, +-50 mm beyond
ACCURACY_NEAR_M = 0.030
ACCURACY_FAR_M = 0.050
ACCURACY_SPLIT_M = 10.0

#: the noise stream of a scan (``sim_drivers.streams`` numbers the cameras' streams
#: 0, 1, 2, ...; this one stays clear of them)
STREAM_LIDAR_RANGE = 0x11DA


@dataclass(frozen=True)
class LidarTruth:
    """What is true about one scan (never part of the scan itself).

    Attributes:
        seq: the scan's sequence number.
        T_world_laser: ``(4, 4)`` pose of the laser frame in the world.
        angles_rad: ``(N,)`` beam angles in the laser frame.
        ranges_m: ``(N,)`` float64 true range of each beam's first hit, metres; NaN
            where the beam hits nothing (any range, also beyond the sensor's limits).
        instance_ids: ``(N,)`` int32 target instance hit (0: none, or not a target).
        part_ids: ``(N,)`` uint8 :class:`~sim_drivers.scene.Part` hit (0: nothing).
        mesh_index: ``(N,)`` int32 index into ``scene.meshes``, -1 where nothing is hit.
        points_world: ``(N, 3)`` the hit points, NaN where nothing is hit.
        in_range: ``(N,)`` bool, the hits the sensor can report (0.023 m .. 30 m).
    """

    seq: int
    T_world_laser: np.ndarray
    angles_rad: np.ndarray
    ranges_m: np.ndarray
    instance_ids: np.ndarray
    part_ids: np.ndarray
    mesh_index: np.ndarray
    points_world: np.ndarray
    in_range: np.ndarray


def laser_pose(position_m: tuple[float, float, float], rpy_deg: tuple[float, float, float]) -> np.ndarray:
    """``(4, 4)`` T_world_laser from a position (metres) and roll, pitch, yaw (degrees,
    about the fixed x, y, z axes in that order: ``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", rpy_deg, degrees=True).as_matrix()
    T[:3, 3] = position_m
    return T


def beam_angles() -> np.ndarray:
    """``(1081,)`` beam angles, radians, from -135 to +135 degrees."""
    return ANGLE_MIN_RAD + ANGLE_INCREMENT_RAD * np.arange(N_BEAMS)


def range_sigma(ranges_m: np.ndarray, sigma_m: float) -> np.ndarray:
    """``(N,)`` 1 sigma of the range error at true ranges ``(N,)``: ``sigma_m`` up to
    10 m, ``5/3 sigma_m`` beyond (the specification's 30 and 50 mm at 3 sigma)."""
    return np.where(ranges_m > ACCURACY_SPLIT_M, sigma_m * ACCURACY_FAR_M / ACCURACY_NEAR_M, sigma_m)


def measure_ranges(rng: np.random.Generator, ranges_m: np.ndarray, sigma_m: float) -> np.ndarray:
    """``(N,)`` readings of true ranges ``(N,)`` (finite): plus a Gaussian error of
    :func:`range_sigma` clipped at 3 sigma, rounded to whole millimetres and kept within
    3 sigma of the truth after the rounding too. Always draws ``N`` numbers from ``rng``."""
    bound = 3.0 * range_sigma(ranges_m, sigma_m)
    reading = np.round(ranges_m + np.clip(rng.standard_normal(len(ranges_m)), -3.0, 3.0) * bound / 3.0, 3)
    over = reading - ranges_m
    reading -= np.where(np.abs(over) > bound, 0.001 * np.sign(over), 0.0)  # a whole mm back in
    return reading


class SimLidar(Lidar2D):
    """A simulated 2D LiDAR scanning a procedural scene in a plane.

    Config (all optional; a bad value raises ``ConfigError("lidar.<key>", ...)``):
        profile: scene profile (default ``"corn"``), one of
            :func:`sim_drivers.camera.scene_profiles`.
        seed: scene and noise seed, integer >= 0 (the same as a camera's: same scene).
        scene: the profile's scene parameters (as a ``sim`` camera's ``scene:``).
        position_m: ``[x, y, z]`` of the laser in the world, metres.
        rpy_deg: ``[roll, pitch, yaw]`` of the laser frame, degrees (module docstring).
        fps: scans a second (UTM-30LX: 40); ``stamp_ns = seq * 1e9 / fps``.
        realtime: pace ``read()`` to ``fps`` and skip the scans nobody read in time,
            like the device; if False, scans come as fast as they are cast.
        n_scans: None for an endless stream; else reads after ``seq = n_scans - 1``
            raise ``DeviceDisconnected``.
        range_sigma_m: 1 sigma of the range error up to 10 m (default 0.010).
        frame_id: the laser frame's name.
    """

    type_name = "sim"

    def __init__(
        self,
        name: str = "lidar",
        profile: str = "corn",
        seed: int = 0,
        scene: dict[str, Any] | None = None,
        position_m: list[float] | tuple[float, float, float] | None = None,
        rpy_deg: list[float] | tuple[float, float, float] | None = None,
        fps: float = 40.0,
        realtime: bool = True,
        n_scans: int | None = None,
        range_sigma_m: float = 0.010,
        frame_id: str = "laser",
    ) -> None:
        from sim_drivers.camera import scene_profiles  # camera imports every profile

        if not isinstance(name, str) or not name:
            raise ConfigError("lidar.name", f"expected a non-empty string, got {name!r}")
        super().__init__(name=name)
        profiles = scene_profiles()
        if profile not in profiles:
            raise ConfigError(
                "lidar.profile", f"unknown profile {profile!r} (available: {', '.join(profiles)})"
            )
        self.profile = profiles[profile]
        self.seed = check_int("lidar.seed", seed, 0, 2**63 - 1)
        if scene is not None and not isinstance(scene, dict):
            raise ConfigError("lidar.scene", f"expected a mapping of scene parameters, got {scene!r}")
        self.scene_params = self.profile.params_from_dict(scene, "lidar.scene")
        self._position = None if position_m is None else check_vector("lidar.position_m", position_m, 3)
        self._rpy = None if rpy_deg is None else check_vector("lidar.rpy_deg", rpy_deg, 3, -360.0, 360.0)
        self.fps = check_number("lidar.fps", fps, 0.0, 1000.0, lo_open=True)
        self.realtime = check_bool("lidar.realtime", realtime)
        self.n_scans = None if n_scans is None else check_int("lidar.n_scans", n_scans, 1)
        self.range_sigma_m = check_number("lidar.range_sigma_m", range_sigma_m, 0.0, 0.1)
        if not isinstance(frame_id, str) or not frame_id:
            raise ConfigError("lidar.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.frame_id = frame_id
        self._scene: Scene | None = None
        self._truth: LidarTruth | None = None
        self._next_seq = 0
        self._anchor = 0.0

    @classmethod
    def of_scene(cls, scene: Scene, **kwargs: Any) -> SimLidar:
        """A LiDAR scanning a scene built elsewhere (a test's wall, a camera's scene);
        ``kwargs`` as the constructor's, ``profile`` and ``scene`` excepted."""
        lidar = cls(**kwargs)
        lidar._scene = scene
        return lidar

    # ------------------------------------------------------------------ scene and pose

    @property
    def scene(self) -> Scene:
        """The scene scanned (built on first use)."""
        if self._scene is None:
            self._scene = self.profile.build(self.seed, self.scene_params)
        return self._scene

    @property
    def T_world_laser(self) -> np.ndarray:
        """``(4, 4)`` pose of the laser frame in the world (see the module docstring)."""
        scene = self.scene
        if self._position is None and self._rpy is None and scene.lidar_pose is not None:
            return scene.lidar_pose.copy()
        position = self._position
        if position is None:
            base = (
                scene.lidar_pose[:3, 3] if scene.lidar_pose is not None else scene.look_at + (0.0, 0.0, 0.05)
            )
            position = tuple(float(v) for v in base)
        return laser_pose(position, self._rpy or (0.0, 0.0, 0.0))

    # ------------------------------------------------------------------ truth and scans

    def ground_truth(self, seq: int = 0) -> LidarTruth:
        """The true returns of scan ``seq`` (the scene and pose are static: the same
        for every ``seq`` but for the number)."""
        seq = check_int("seq", seq, 0)
        if self._truth is None:
            self._truth = self._cast()
        return replace(self._truth, seq=seq)

    def _cast(self) -> LidarTruth:
        scene = self.scene
        meshes = scene.meshes
        counts = np.array([len(m.triangles) for m in meshes])
        offsets = np.concatenate([[0], np.cumsum([len(m.vertices) for m in meshes])[:-1]])
        vertices = np.concatenate([m.vertices for m in meshes]).astype(np.float32)
        triangles = np.concatenate([m.triangles + o for m, o in zip(meshes, offsets, strict=True)])
        tri_mesh = np.repeat(np.arange(len(meshes), dtype=np.int32), counts)
        rc = o3d.t.geometry.RaycastingScene()
        rc.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles.astype(np.uint32)))

        T = self.T_world_laser
        angles = beam_angles()
        d_laser = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        d_world = d_laser @ T[:3, :3].T
        rays = np.concatenate([np.broadcast_to(T[:3, 3], d_world.shape), d_world], axis=1)
        hit = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
        t = hit["t_hit"].numpy().astype(np.float64)
        ok = np.isfinite(t)
        mesh_index = np.full(N_BEAMS, -1, dtype=np.int32)
        mesh_index[ok] = tri_mesh[hit["primitive_ids"].numpy()[ok].astype(np.int64)]
        instance = np.array([m.instance_id for m in meshes] + [0], dtype=np.int32)[mesh_index]
        part = np.array([int(m.part_id) for m in meshes] + [0], dtype=np.uint8)[mesh_index]
        ranges = np.where(ok, t, np.nan)
        points = T[:3, 3] + ranges[:, None] * d_world
        return LidarTruth(
            seq=0,
            T_world_laser=T,
            angles_rad=angles,
            ranges_m=ranges,
            instance_ids=instance,
            part_ids=part,
            mesh_index=mesh_index,
            points_world=points,
            in_range=ok & (ranges >= MIN_RANGE_M) & (ranges <= MAX_RANGE_M),
        )

    def scan_at(self, seq: int) -> LaserScan:
        """Scan ``seq``, without pacing and without moving the stream (what ``read()``
        returns for that ``seq``, up to ``host_stamp_ns``)."""
        seq = check_int("seq", seq, 0)
        truth = self.ground_truth(seq)
        rng = frame_rng(self.seed, seq, STREAM_LIDAR_RANGE)
        measured = measure_ranges(rng, np.nan_to_num(truth.ranges_m), self.range_sigma_m)
        measured[~truth.in_range | (measured < MIN_RANGE_M)] = np.nan
        return LaserScan(
            angle_min=ANGLE_MIN_RAD,
            angle_increment=ANGLE_INCREMENT_RAD,
            ranges_m=measured.astype(np.float32),
            intensities=np.zeros(0, dtype=np.float32),
            stamp_ns=round(seq * 1e9 / self.fps),
            host_stamp_ns=time.time_ns(),
            seq=seq,
            frame_id=self.frame_id,
        )

    # ------------------------------------------------------------------ device

    def _do_open(self) -> None:
        self.ground_truth(0)  # build and cast now, not in the first read
        self._anchor = time.monotonic() - self._next_seq / self.fps

    def _do_close(self) -> None:
        pass

    def _info(self) -> dict[str, Any]:
        return {
            "model": "sim-utm-30lx",
            "serial": f"SIM-LIDAR-{self.profile.name}-{self.seed:06d}",
            "profile": self.profile.name,
            "seed": self.seed,
            "fps": self.fps,
            "frame_id": self.frame_id,
            "n_beams": N_BEAMS,
            "angle_min": ANGLE_MIN_RAD,
            "angle_increment": ANGLE_INCREMENT_RAD,
            "range_m": [MIN_RANGE_M, MAX_RANGE_M],
            "T_world_laser": self.T_world_laser.tolist(),
        }

    def _read(self, timeout_s: float) -> LaserScan:
        seq = self._next_seq
        if self.realtime:
            now = time.monotonic()
            seq = max(seq, math.floor((now - self._anchor) * self.fps))
            wait = self._anchor + seq / self.fps - now
            if wait > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                raise FrameTimeout(f"{self.name}: no scan within {timeout_s} s (fps {self.fps})")
        if self.n_scans is not None and seq >= self.n_scans:
            raise DeviceDisconnected(f"{self.name}: end of simulated sequence ({self.n_scans} scans)")
        scan = self.scan_at(seq)
        if self.realtime:
            wait = self._anchor + seq / self.fps - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        self._next_seq = seq + 1
        return scan
