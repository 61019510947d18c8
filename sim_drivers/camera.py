"""``SimCamera``: the simulator as an ``RGBDCamera`` model (config ``type: sim``).

It builds a procedural scene for ``profile`` and ``seed`` (once, on first use), places
the camera with a path (a function ``seq -> T_world_camera``), ray-casts every frame,
and passes the render through a sensor model (``sensor: d405``). A frame is a pure
function of (profile, scene parameters, seed, sensor, resolution, path, seq): the same
config gives byte-identical frames whenever they are read. Ground truth for the
evaluation harness comes from :meth:`SimCamera.ground_truth`, never through the frame.

Camera path for now: :class:`StaticView`, a fixed view above the scene's look-at point
(the tea row's centre) at ``camera_height_m`` above it, the optical axis tilted
``tilt_deg`` from straight down towards +y (the camera stands on the -y side of the
row and looks slightly across it), image x along world +x (along the row), image y
towards world -y; optional per-frame jitter of position and orientation.
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, DeviceDisconnected, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame
from sim_drivers import tea
from sim_drivers.render import RenderBuffers, Renderer
from sim_drivers.scene import FrameTruth, Scene, SceneProfile
from sim_drivers.sensors import SensorModel, sensor_models

#: a camera path: frame sequence number -> (4, 4) T_world_camera
CameraPath = Callable[[int], np.ndarray]

# independent random streams per frame, so that e.g. adding pose jitter does not
# change the sensor noise of the same frame
_STREAM_SENSOR = 0
_STREAM_PATH = 1


def frame_rng(seed: int, seq: int, stream: int) -> np.random.Generator:
    """The generator of one frame's random ``stream``: PCG64 seeded from
    ``(seed, seq, stream)``, so a frame's noise does not depend on when it is read."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, seq, stream])))


def look_at(eye: np.ndarray, target: np.ndarray, right: np.ndarray = (1.0, 0.0, 0.0)) -> np.ndarray:
    """``(4, 4)`` T_world_camera of an optical frame at ``eye`` whose z axis points at
    ``target`` and whose x axis (image right) is as close to ``right`` as it can be."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    r = np.asarray(right, dtype=np.float64)
    x = r - (r @ z) * z
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: 'right' is parallel to the viewing direction")
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


@dataclass(frozen=True)
class StaticView:
    """A fixed view ``height_m`` above ``target``, tilted ``tilt_deg`` from straight
    down towards +y, image x along world +x; each frame optionally jittered by
    ``jitter_m`` (1 sigma per axis, metres) and ``jitter_deg`` (1 sigma per axis,
    about the camera's own axes), drawn from ``(seed, seq)``."""

    target: tuple[float, float, float]
    height_m: float
    tilt_deg: float = 20.0
    jitter_m: float = 0.0
    jitter_deg: float = 0.0
    seed: int = 0

    def __call__(self, seq: int) -> np.ndarray:
        tilt = math.radians(self.tilt_deg)
        target = np.asarray(self.target, dtype=np.float64)
        eye = target + np.array([0.0, -self.height_m * math.tan(tilt), self.height_m])
        T = look_at(eye, target)
        if self.jitter_m > 0 or self.jitter_deg > 0:
            rng = frame_rng(self.seed, seq, _STREAM_PATH)
            T[:3, 3] += rng.normal(0.0, self.jitter_m, 3)
            rot = Rotation.from_rotvec(np.radians(rng.normal(0.0, self.jitter_deg, 3))).as_matrix()
            T[:3, :3] = T[:3, :3] @ rot
        return T


def scene_profiles() -> Mapping[str, SceneProfile]:
    """Every scene profile by config name."""
    return {"tea": tea.PROFILE}


@dataclass
class _Rendered:
    buffers: RenderBuffers
    color: np.ndarray
    depth: np.ndarray
    truth: FrameTruth | None = None


def _check_int(field: str, value: Any, lo: int, hi: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(field, f"expected an integer, got {value!r}")
    if value < lo or (hi is not None and value > hi):
        raise ConfigError(field, f"must be in {lo}..{hi if hi is not None else 'inf'}, got {value}")
    return int(value)


def _check_number(field: str, value: Any, lo: float, hi: float, lo_open: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(field, f"expected a number, got {value!r}")
    if value < lo or value > hi or (lo_open and value == lo):
        raise ConfigError(field, f"must be in {'(' if lo_open else '['}{lo}, {hi}], got {value}")
    return float(value)


class SimCamera(RGBDCamera):
    """A simulated RGB-D camera looking at a procedural scene.

    Config (all optional; a bad value raises ``ConfigError("camera.<key>", ...)``):
        profile: scene profile, ``"tea"``.
        seed: scene and noise seed, integer >= 0.
        sensor: sensor model, ``"d405"``; ``width`` x ``height`` one of its modes
            (d405: 1280x720, 848x480, 640x360, 424x240).
        fps: frame rate; ``stamp_ns = seq * 1e9 / fps`` (simulated device clock).
        realtime: if True, ``read()`` paces frames to ``fps`` on the monotonic clock
            and, like a real camera with a one-frame queue, skips the sequence
            numbers whose exposure time has passed while nobody read (``seq`` gaps);
            if False, frames come as fast as they render, ``seq`` 0, 1, 2, ...
        n_frames: None for an endless stream; else reads after ``seq = n_frames - 1``
            raise ``DeviceDisconnected`` ("end of simulated sequence").
        camera_height_m: height of the camera above the look-at point, metres.
        tilt_deg: optical axis tilt from straight down (see :class:`StaticView`).
        jitter_m, jitter_deg: per-frame pose jitter (1 sigma).
        scene: the profile's scene parameters (tea: :class:`~sim_drivers.tea.TeaSceneParams`).
        frame_id: optical frame name (default the sensor's, ``d405_color_optical_frame``).
        cache_frames: how many recent renders to keep for :meth:`ground_truth`.
    """

    type_name = "sim"

    def __init__(
        self,
        name: str = "camera",
        profile: str = "tea",
        seed: int = 0,
        sensor: str = "d405",
        width: int = 848,
        height: int = 480,
        fps: float = 15.0,
        realtime: bool = True,
        n_frames: int | None = None,
        camera_height_m: float = 0.30,
        tilt_deg: float = 20.0,
        jitter_m: float = 0.0,
        jitter_deg: float = 0.0,
        scene: dict[str, Any] | None = None,
        frame_id: str | None = None,
        cache_frames: int = 4,
    ) -> None:
        if not isinstance(name, str) or not name:
            raise ConfigError("camera.name", f"expected a non-empty string, got {name!r}")
        super().__init__(name=name)
        profiles = scene_profiles()
        if profile not in profiles:
            raise ConfigError(
                "camera.profile", f"unknown profile {profile!r} (available: {', '.join(profiles)})"
            )
        sensors = sensor_models()
        if sensor not in sensors:
            raise ConfigError(
                "camera.sensor", f"unknown sensor model {sensor!r} (available: {', '.join(sensors)})"
            )
        self.sensor: SensorModel = sensors[sensor]
        self.seed = _check_int("camera.seed", seed, 0, 2**63 - 1)
        width = _check_int("camera.width", width, 1)
        height = _check_int("camera.height", height, 1)
        if (width, height) not in self.sensor.modes:
            modes = ", ".join(f"{w}x{h}" for w, h in self.sensor.modes)
            raise ConfigError("camera.width", f"{sensor} has no {width}x{height} mode (modes: {modes})")
        self.intrinsics: Intrinsics = self.sensor.intrinsics(width, height)
        self.fps = _check_number("camera.fps", fps, 0.0, 1000.0, lo_open=True)
        if not isinstance(realtime, bool):
            raise ConfigError("camera.realtime", f"expected true or false, got {realtime!r}")
        self.realtime = realtime
        self.n_frames = None if n_frames is None else _check_int("camera.n_frames", n_frames, 1)
        height_m = _check_number("camera.camera_height_m", camera_height_m, 0.02, 2.0)
        tilt = _check_number("camera.tilt_deg", tilt_deg, 0.0, 60.0)
        jm = _check_number("camera.jitter_m", jitter_m, 0.0, 0.1)
        jd = _check_number("camera.jitter_deg", jitter_deg, 0.0, 20.0)
        if scene is not None and not isinstance(scene, dict):
            raise ConfigError("camera.scene", f"expected a mapping of scene parameters, got {scene!r}")
        if frame_id is not None and (not isinstance(frame_id, str) or not frame_id):
            raise ConfigError("camera.frame_id", f"expected a non-empty string, got {frame_id!r}")
        self.frame_id = frame_id or self.sensor.frame_id
        self._cache_size = _check_int("camera.cache_frames", cache_frames, 1, 1000)
        self.profile: SceneProfile = profiles[profile]
        self.scene_params = self.profile.params_from_dict(scene, "camera.scene")
        self._path_settings = (height_m, tilt, jm, jd)
        self._path: CameraPath | None = None  # made with the scene (it needs its look-at point)

        self._scene: Scene | None = None
        self._renderer: Renderer | None = None
        self._cache: OrderedDict[int, _Rendered] = OrderedDict()
        self._lock = threading.RLock()
        self._next_seq = 0
        self._anchor = 0.0  # monotonic time of seq 0's exposure

    # ------------------------------------------------------------------ scene

    @property
    def scene(self) -> Scene:
        """The scene (built on first use; the same for every frame)."""
        self._ensure_scene()
        assert self._scene is not None
        return self._scene

    @property
    def path(self) -> CameraPath:
        """The camera path, ``seq -> (4, 4) T_world_camera``."""
        self._ensure_scene()
        assert self._path is not None
        return self._path

    @property
    def renderer(self) -> Renderer:
        self._ensure_scene()
        assert self._renderer is not None
        return self._renderer

    def _ensure_scene(self) -> None:
        with self._lock:
            if self._scene is not None:
                return
            scene = self.profile.build(self.seed, self.scene_params)
            self._renderer = Renderer(scene)
            height_m, tilt, jm, jd = self._path_settings
            if self._path is None:
                self._path = StaticView(tuple(scene.look_at), height_m, tilt, jm, jd, self.seed)
            self._scene = scene

    # ------------------------------------------------------------------ device

    def _do_open(self) -> None:
        self._ensure_scene()
        # keep the sequence going across close/open; re-anchor the device clock to now
        self._anchor = time.monotonic() - self._next_seq / self.fps

    def _do_close(self) -> None:
        pass

    def _info(self) -> dict[str, Any]:
        return {
            "model": self.sensor.model,
            "serial": f"SIM-{self.profile.name}-{self.seed:06d}",
            "profile": self.profile.name,
            "sensor": self.sensor.name,
            "seed": self.seed,
            "fps": self.fps,
            "frame_id": self.frame_id,
            "intrinsics": self.intrinsics.to_dict(),
            "depth_scale": self.sensor.depth_scale,
            "depth_range_m": [self.sensor.min_depth_m, self.sensor.max_depth_m],
        }

    def _read(self, timeout_s: float) -> RGBDFrame:
        seq = self._next_seq
        if self.realtime:
            now = time.monotonic()
            seq = max(seq, math.floor((now - self._anchor) * self.fps))
            wait = self._anchor + seq / self.fps - now
            if wait > timeout_s:
                time.sleep(max(timeout_s, 0.0))
                raise FrameTimeout(f"{self.name}: no frame within {timeout_s} s (fps {self.fps})")
        if self.n_frames is not None and seq >= self.n_frames:
            raise DeviceDisconnected(f"{self.name}: end of simulated sequence ({self.n_frames} frames)")
        rendered = self._rendered(seq)
        if self.realtime:
            wait = self._anchor + seq / self.fps - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        self._next_seq = seq + 1
        return self._frame(seq, rendered)

    # ------------------------------------------------------------------ frames and truth

    def frame_at(self, seq: int) -> RGBDFrame:
        """The frame ``seq`` of this camera, without pacing and without moving the
        stream (what ``read()`` returns for that ``seq``, up to ``host_stamp_ns``)."""
        seq = _check_int("seq", seq, 0)
        return self._frame(seq, self._rendered(seq))

    def ground_truth(self, seq: int) -> FrameTruth:
        """Ground truth of frame ``seq``: id and part images, noise-free depth, and the
        profile's per-target truth (tea: :class:`~sim_drivers.tea.ShootTruth`).
        Recently read frames come from a cache; others are re-rendered identically."""
        seq = _check_int("seq", seq, 0)
        with self._lock:
            rendered = self._rendered(seq)
            if rendered.truth is None:
                rendered.truth = self.profile.truth(self.scene, self.renderer, rendered.buffers, seq)
            return rendered.truth

    def _rendered(self, seq: int) -> _Rendered:
        with self._lock:
            hit = self._cache.get(seq)
            if hit is not None:
                self._cache.move_to_end(seq)
                return hit
            self._ensure_scene()
            assert self._path is not None and self._renderer is not None
            buffers = self._renderer.render(self.intrinsics, self._path(seq))
            color, depth = self.sensor.measure(
                buffers.depth_m, buffers.color, frame_rng(self.seed, seq, _STREAM_SENSOR)
            )
            rendered = _Rendered(buffers, color, depth)
            self._cache[seq] = rendered
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return rendered

    def _frame(self, seq: int, rendered: _Rendered) -> RGBDFrame:
        return RGBDFrame(
            color=rendered.color.copy(),  # the cache keeps its own; a consumer may write
            depth=rendered.depth.copy(),
            depth_scale=self.sensor.depth_scale,
            intrinsics=self.intrinsics,
            stamp_ns=round(seq * 1e9 / self.fps),
            host_stamp_ns=time.time_ns(),
            seq=seq,
            frame_id=self.frame_id,
            T_world_camera=rendered.buffers.T_world_camera.copy(),
        )
