"""``SimCamera``: the simulator as an ``RGBDCamera`` model (config ``type: sim``).

It builds a procedural scene for ``profile`` and ``seed`` (once, on first use), places
the camera with a path (:mod:`sim_drivers.paths`: static, arc or sweep; the frame is
rendered from the path's true pose and carries the pose an arm would report),
ray-casts every frame, passes the render through a sensor model (``sensor: d405``,
``zed2i``, ``oakd``) and, on request, through faults (:mod:`sim_drivers.faults`). A
frame's content is a pure function of (profile, scene parameters, seed, sensor,
resolution, path, faults, seq): the same config gives byte-identical frames whenever
they are read. Ground truth for the evaluation harness comes from
:meth:`SimCamera.ground_truth`, never through the frame.

Renders are cached per distinct true pose (a static view renders once, an arc once
per view), so a revisited pose costs only the sensor model.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.errors import ConfigError, DeviceDisconnected, DeviceNotFound, FrameRejected, FrameTimeout
from drivers.interfaces import RGBDCamera
from drivers.types import Intrinsics, RGBDFrame
from sim_drivers import board, corn, flower, tea
from sim_drivers.faults import ContentFaults, FaultInjector, faults_from_config
from sim_drivers.harvest import CUT_RADIUS_M, distance_to_stem
from sim_drivers.paths import (
    ArcPath,
    ArmPath,
    BoardOnArmPath,
    CameraPath,
    StaticView,
    SweepPath,
    look_at,
    path_from_config,
    rigid,
)
from sim_drivers.render import RenderBuffers, Renderer
from sim_drivers.scene import FrameTruth, Scene, SceneProfile
from sim_drivers.sensors import SensorModel, sensor_models
from sim_drivers.streams import STREAM_PATH, STREAM_SENSOR, frame_rng
from sim_drivers.validate import check_int as _check_int
from sim_drivers.validate import check_number as _check_number

__all__ = [
    "ArcPath",
    "CameraPath",
    "SimCamera",
    "StaticView",
    "SweepPath",
    "frame_rng",
    "look_at",
    "scene_profiles",
]

# kept under their old names for callers of this module
_STREAM_SENSOR = STREAM_SENSOR
_STREAM_PATH = STREAM_PATH

#: a read gives up (FrameTimeout) after this many frames in a row taken by faults
_MAX_TAKEN_IN_A_ROW = 10_000


def scene_profiles() -> Mapping[str, SceneProfile]:
    """Every scene profile by config name."""
    return {
        "tea": tea.PROFILE,
        "corn": corn.PROFILE,
        "flower": flower.PROFILE,
        "board": board.PROFILE,
    }


@dataclass
class _Rendered:
    buffers: RenderBuffers
    color: np.ndarray
    depth: np.ndarray
    reported: np.ndarray  # (4, 4) T_world_camera the arm reports for the frame
    faults: ContentFaults
    truth: FrameTruth | None = None
    from_path: bool = True  # False: a look_from frame, at no seq of the path


def _buffers_nbytes(b: RenderBuffers) -> int:
    return sum(a.nbytes for a in (b.depth_m, b.mesh_index, b.instance_ids, b.part_ids, b.color))


class SimCamera(RGBDCamera):
    """A simulated RGB-D camera looking at a procedural scene.

    Config (all optional; a bad value raises ``ConfigError("camera.<key>", ...)``):
        profile: scene profile, one of :func:`scene_profiles` (``"tea"``).
        seed: scene and noise seed, integer >= 0.
        sensor: sensor model, one of :func:`~sim_drivers.sensors.sensor_models`;
            ``width`` x ``height`` one of its modes (d405: 1280x720, 848x480,
            640x360, 424x240; zed2i: 2208x1242, 1280x720, 672x376; oakd: 1280x720,
            640x400).
        fps: frame rate; ``stamp_ns = seq * 1e9 / fps`` (simulated device clock).
        realtime: if True, ``read()`` paces frames to ``fps`` on the monotonic clock
            and, like a real camera with a one-frame queue, skips the sequence
            numbers whose exposure time has passed while nobody read (``seq`` gaps,
            counted in ``stream_counts["overrun"]``); if False, frames come as fast as
            they render, ``seq`` 0, 1, 2, ... (gaps only where faults took frames).
        n_frames: None for an endless stream; else reads after ``seq = n_frames - 1``
            raise ``DeviceDisconnected`` ("end of simulated sequence").
        camera_height_m, tilt_deg: the static view (see
            :class:`~sim_drivers.paths.StaticView`); default the profile's
            ``default_view``, else 0.30 m and 20 degrees. Also the defaults of the
            other paths' height, tilt and radius.
        jitter_m, jitter_deg: per-frame true pose jitter of the static view (1 sigma).
        path: the camera path, ``{"type": "static" | "arc" | "sweep" | "arm", ...}`` (see
            :func:`~sim_drivers.paths.path_from_config`; errors name
            ``camera.path.<key>``), with ``pose_noise_m`` / ``pose_noise_deg`` for
            the error of the reported pose. An ``arm`` path (eye-in-hand) renders from
            the arm the camera is put on with :meth:`mount` before it is opened.
        faults: faults on request (see :func:`~sim_drivers.faults.faults_from_config`;
            errors name ``camera.faults.<fault>.<key>``); none by default.
        scene: the profile's scene parameters (tea: :class:`~sim_drivers.tea.TeaSceneParams`).
        frame_id: optical frame name (default the sensor's, ``d405_color_optical_frame``).
        cache_frames: how many recent frames to keep for :meth:`ground_truth`.
        pose_cache_mb: memory for renders kept per distinct true pose, MiB (at least
            one render is always kept; only one for a path whose poses never repeat).

    Counters: :attr:`fault_counts` (see :mod:`sim_drivers.faults`) and
    :attr:`stream_counts` (``generated``: sequence numbers the stream went through,
    ``delivered``: frames ``read()`` returned, ``overrun``: realtime frames nobody read
    in time, ``ended``: reads refused after the last of ``n_frames``). Always
    ``generated == delivered + frames_taken_by_faults + overrun``.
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
        camera_height_m: float | None = None,
        tilt_deg: float | None = None,
        jitter_m: float = 0.0,
        jitter_deg: float = 0.0,
        path: dict[str, Any] | None = None,
        faults: dict[str, Any] | None = None,
        scene: dict[str, Any] | None = None,
        frame_id: str | None = None,
        cache_frames: int = 4,
        pose_cache_mb: float = 128.0,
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
        self.profile: SceneProfile = profiles[profile]
        default_height, default_tilt = getattr(self.profile, "default_view", (0.30, 20.0))
        if camera_height_m is None:
            camera_height_m = default_height
        if tilt_deg is None:
            tilt_deg = default_tilt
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
        self._pose_cache_bytes = int(
            _check_number("camera.pose_cache_mb", pose_cache_mb, 0.0, 65536.0) * 2**20
        )
        self.scene_params = self.profile.params_from_dict(scene, "camera.scene")
        # the path's target is the scene's look-at point unless given: resolved with the scene
        self._path: StaticView | ArcPath | SweepPath | ArmPath = path_from_config(
            path,
            "camera.path",
            seed=self.seed,
            fps=self.fps,
            height_m=height_m,
            tilt_deg=tilt,
            jitter_m=jm,
            jitter_deg=jd,
        )
        self._faults = FaultInjector(faults_from_config(faults, "camera.faults", self.seed))

        self._scene: Scene | None = None
        self._renderer: Renderer | None = None
        self._cache: OrderedDict[int, _Rendered] = OrderedDict()
        self._pose_cache: OrderedDict[bytes, RenderBuffers] = OrderedDict()
        self._lock = threading.RLock()
        self._next_seq = 0
        self._anchor = 0.0  # monotonic time of seq 0's exposure
        self._stall_until = 0.0  # monotonic time a stalled device delivers again
        self._delivered = 0
        self._overrun = 0
        self._ended = 0
        #: instance ids of the shoots :meth:`cut` took, in order
        self.cuts: list[int] = []

    # ------------------------------------------------------------------ scene

    @property
    def scene(self) -> Scene:
        """The scene (built on first use; the same for every frame)."""
        self._ensure_scene()
        assert self._scene is not None
        return self._scene

    @property
    def path(self) -> CameraPath:
        """The camera path: ``path(seq)`` the true ``(4, 4)`` T_world_camera,
        ``path.reported(seq)`` the pose the frame carries."""
        self._ensure_scene()
        return self._path

    def mount(self, tool_pose: Callable[[], np.ndarray]) -> None:
        """Put a camera with an ``arm`` path on the arm whose true ``(4, 4)`` T_base_tool
        ``tool_pose()`` returns (in one process: ``lambda: mock_arm.pose_now().matrix``);
        ``ConfigError`` naming ``camera.path.type`` for any other path."""
        if not isinstance(self._path, ArmPath):
            kind = self._info()["path"]
            raise ConfigError("camera.path.type", f"{kind}: only a camera on an arm path is put on an arm")
        self._path.mount(tool_pose)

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
            self._path = self._path.with_target(scene.look_at)
            if hasattr(self._path, "with_scene"):  # a path that needs more of the scene
                self._path = self._path.with_scene(scene)
            self._scene = scene

    def cut(self, point_world: np.ndarray, radius_m: float = CUT_RADIUS_M) -> int | None:
        """Harvest: the shoot whose stem's centre line passes within ``radius_m`` of
        ``point_world`` (the nearest, where several do) is cut off and gone from the
        scene -- from every later frame and its truth; returns its instance id, or None
        when no stem is that near (nothing changes). For a profile whose targets have
        stems (tea; flowers, whose head goes and whose stem stays on the plant);
        ``ValueError`` for another. Frames already read stay what they
        were; ``frame_at`` and ``ground_truth`` of an earlier ``seq`` render the scene as it
        is now."""
        point = np.asarray(point_world, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)) or not radius_m > 0:
            raise ValueError("cut: point_world must be finite and radius_m positive")
        with self._lock:
            scene = self.scene
        if scene.targets and getattr(scene.targets[0], "stem_axis", None) is None:
            raise ValueError(f"cut: the {self.profile.name} profile's targets have no stems to cut")
        best, best_d = None, radius_m
        for g in scene.targets:
            d = distance_to_stem(g.stem_axis, point)
            if d <= best_d:
                best, best_d = g.instance_id, d
        if best is None:
            return None
        cut = dataclasses.replace(
            scene,
            meshes=[m for m in scene.meshes if m.instance_id != best],
            targets=[g for g in scene.targets if g.instance_id != best],
        )
        renderer = Renderer(cut)  # built outside the lock: reads go on meanwhile
        with self._lock:
            if self._scene is not scene:  # cut meanwhile: cut that scene instead
                return self.cut(point, radius_m)
            self._scene, self._renderer = cut, renderer
            self._cache.clear()
            self._pose_cache.clear()
            self.cuts.append(best)
        return best

    # ------------------------------------------------------------------ counters

    @property
    def fault_counts(self) -> dict[str, int]:
        """Every fault counted (a copy): frames taken (``dropped``, ``stalled``,
        ``disconnected``, ``rejected``), events and changed frames."""
        return dict(self._faults.counts)

    @property
    def fault_log(self) -> list[tuple[int, str]]:
        """``(seq, counter)`` of every frame a fault took or changed, oldest first."""
        return list(self._faults.log)

    @property
    def frames_taken_by_faults(self) -> int:
        return self._faults.frames_taken

    @property
    def stream_counts(self) -> dict[str, int]:
        """``generated`` (= next seq), ``delivered``, ``overrun`` frames of ``read()``, and
        ``ended``: reads that raised "end of simulated sequence"."""
        return {
            "generated": self._next_seq,
            "delivered": self._delivered,
            "overrun": self._overrun,
            "ended": self._ended,
        }

    # ------------------------------------------------------------------ device

    def _do_open(self) -> None:
        down_until = self._faults.down_until
        if down_until is not None:
            left = down_until - time.monotonic()
            if left > 0:
                self._faults.count("reopen_refused")
                raise DeviceNotFound(
                    f"{self.name}: no camera {self._serial()} on the bus "
                    f"(simulated disconnect, back in {left:.2f} s)"
                )
            self._faults.down_until = None
        if isinstance(self._path, ArmPath) and not self._path.mounted:
            raise ConfigError(
                "camera.path.type",
                "arm: the camera is not mounted on an arm (SimCamera.mount; `harvestd demo --config FILE` "
                "mounts it on the mock arm; `harvestd run` has no arm in its process)",
            )
        self._ensure_scene()
        # keep the sequence going across close/open; re-anchor the device clock to now
        self._anchor = time.monotonic() - self._next_seq / self.fps

    def _do_close(self) -> None:
        pass

    @property
    def made_on_read(self) -> bool:
        """In real time a read renders the frame due now (the ones nobody read are
        skipped): a consumer that reads on demand loses nothing. Not in free-running
        mode, where every ``seq`` comes in turn."""
        return self.realtime

    def _serial(self) -> str:
        return f"SIM-{self.profile.name}-{self.seed:06d}"

    def _info(self) -> dict[str, Any]:
        path_type = {
            StaticView: "static",
            ArcPath: "arc",
            SweepPath: "sweep",
            ArmPath: "arm",
            BoardOnArmPath: "board_on_arm",
        }.get(
            type(self._path), "custom"
        )
        return {
            "model": self.sensor.model,
            "serial": self._serial(),
            "profile": self.profile.name,
            "sensor": self.sensor.name,
            "seed": self.seed,
            "fps": self.fps,
            "frame_id": self.frame_id,
            "intrinsics": self.intrinsics.to_dict(),
            "depth_scale": self.sensor.depth_scale,
            "depth_range_m": [self.sensor.min_depth_m, self.sensor.max_depth_m],
            "path": path_type,
            "faults": list(self._faults.enabled),
        }

    def _wait_stall(self, deadline: float, timeout_s: float) -> None:
        """Wait out a stall that ends before ``deadline``; else wait until the deadline
        and raise ``FrameTimeout``, as a real driver's read would."""
        now = time.monotonic()
        if self._stall_until <= now:
            return
        if self._stall_until > deadline:
            time.sleep(max(deadline - now, 0.0))
            self._faults.count("stall_timeouts")
            raise FrameTimeout(f"{self.name}: no frame within {timeout_s} s (device stalled)")
        time.sleep(self._stall_until - now)

    def _read(self, timeout_s: float) -> RGBDFrame:
        faults = self._faults
        if faults.down_until is not None:
            raise DeviceDisconnected(f"{self.name}: device is gone (simulated disconnect); close and reopen")
        deadline = time.monotonic() + timeout_s
        self._wait_stall(deadline, timeout_s)
        for _ in range(_MAX_TAKEN_IN_A_ROW):
            seq = self._next_seq
            if self.realtime:
                now = time.monotonic()
                due = max(seq, math.floor((now - self._anchor) * self.fps))
                self._overrun += due - seq
                seq = self._next_seq = due
                wait = self._anchor + seq / self.fps - now
                if now + wait > deadline:
                    time.sleep(max(deadline - now, 0.0))
                    raise FrameTimeout(f"{self.name}: no frame within {timeout_s} s (fps {self.fps})")
            if self.n_frames is not None and seq >= self.n_frames:
                self._ended += 1
                raise DeviceDisconnected(f"{self.name}: end of simulated sequence ({self.n_frames} frames)")
            kind = "disconnect" if faults.disconnect_due(seq) else faults.stream_fault(seq)
            if kind == "disconnect":
                self._next_seq = seq + 1
                faults.count("disconnected", seq)
                faults.down_until = time.monotonic() + faults.config.disconnect_down_s
                raise DeviceDisconnected(f"{self.name}: USB link lost at frame {seq} (simulated disconnect)")
            if kind == "stall":
                faults.count("stalls")
                start = (
                    max(time.monotonic(), self._anchor + seq / self.fps)
                    if self.realtime
                    else time.monotonic()
                )
                self._stall_until = start + faults.config.stall_s
                # the frames exposed while the device stalls are lost with it
                last = math.ceil((self._stall_until - self._anchor) * self.fps) if self.realtime else seq + 1
                last = max(last, seq + 1)
                faults.count("stalled", seq, last - seq)
                self._next_seq = last
                self._wait_stall(deadline, timeout_s)
                continue
            if kind == "drop":
                self._next_seq = seq + 1
                faults.count("dropped", seq)
                continue
            if self.realtime and self._path.live:
                # where the arm is at the exposure, not when the last read returned
                wait = self._anchor + seq / self.fps - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            rendered = self._rendered(seq)
            if rendered.faults.rejected:
                self._next_seq = seq + 1
                faults.count("rejected", seq)
                raise FrameRejected(
                    f"{self.name}: frame {seq} rejected: depth corrupt "
                    f"({rendered.faults.nan_fraction:.0%} NaN from the device)"
                )
            if self.realtime:
                wait = self._anchor + seq / self.fps - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
            self._next_seq = seq + 1
            self._delivered += 1
            for kind in rendered.faults.kinds:
                faults.count(kind, seq)
            return self._frame(seq, rendered)
        raise FrameTimeout(f"{self.name}: {_MAX_TAKEN_IN_A_ROW} frames in a row taken by faults")

    # ------------------------------------------------------------------ frames and truth

    def frame_at(self, seq: int) -> RGBDFrame:
        """The frame ``seq`` of this camera, without pacing and without moving the
        stream: what ``read()`` returns for that ``seq`` (up to ``host_stamp_ns``),
        content faults included; stream faults (drops, stalls, disconnects, the
        rejection of a corrupt frame) belong to ``read()`` and are not applied."""
        seq = _check_int("seq", seq, 0)
        return self._frame(seq, self._rendered(seq))

    def ground_truth(self, seq: int) -> FrameTruth:
        """Ground truth of frame ``seq``: id and part images, noise-free depth, the true
        pose (``T_world_camera``) and the reported one (``T_world_camera_reported``),
        and the profile's per-target truth (tea: :class:`~sim_drivers.tea.ShootTruth`).
        Recently read frames come from a cache; others are re-rendered identically."""
        seq = _check_int("seq", seq, 0)
        with self._lock:
            rendered = self._rendered(seq)
            if rendered.truth is None:
                truth = self.profile.truth(self.scene, self.renderer, rendered.buffers, seq)
                rendered.truth = dataclasses.replace(truth, T_world_camera_reported=rendered.reported.copy())
            return rendered.truth

    def look_from(self, T_world_camera: np.ndarray, seq: int) -> tuple[RGBDFrame, FrameTruth]:
        """A frame and its truth from a pose the path does not hold: where an arm was
        sent to look again (``pipeline.plan.look_again_pose``). ``T_world_camera`` is
        where the camera goes (the render's true pose); the frame carries it with the
        path's pose noise, drawn for ``seq``, as the arm would report it; the sensor's
        noise is drawn for ``seq`` too, so use a ``seq`` no path frame of the run uses.
        Content faults are not applied; nothing is cached."""
        seq = _check_int("seq", seq, 0)
        T = rigid(T_world_camera, "look_from: T_world_camera")
        with self._lock:
            self._ensure_scene()
            assert self._renderer is not None
            buffers = self._renderer.render(self.intrinsics, T)
            color, depth = self.sensor.measure(
                buffers.depth_m, buffers.color, frame_rng(self.seed, seq, STREAM_SENSOR)
            )
            reported = self._path.as_reported(T, seq)
            truth = self.profile.truth(self.scene, self._renderer, buffers, seq)
        truth = dataclasses.replace(truth, T_world_camera_reported=reported.copy())
        frame = self._frame(seq, _Rendered(buffers, color, depth, reported, ContentFaults(), from_path=False))
        return frame, truth

    def _render_pose(self, T_true: np.ndarray) -> RenderBuffers:
        """The noise-free render from ``T_true``, cached per distinct pose (read-only arrays)."""
        key = T_true.tobytes()
        hit = self._pose_cache.get(key)
        if hit is not None:
            self._pose_cache.move_to_end(key)
            return hit
        assert self._renderer is not None
        buffers = self._renderer.render(self.intrinsics, T_true)
        for a in (buffers.depth_m, buffers.mesh_index, buffers.instance_ids, buffers.part_ids, buffers.color):
            a.flags.writeable = False
        self._pose_cache[key] = buffers
        # a path that never comes back (a sweep, a jittered view) keeps only the last one
        keep = self._pose_cache_bytes // max(_buffers_nbytes(buffers), 1) if self._path.revisits else 1
        while len(self._pose_cache) > max(1, keep):
            self._pose_cache.popitem(last=False)
        return buffers

    def _rendered(self, seq: int) -> _Rendered:
        with self._lock:
            hit = self._cache.get(seq)
            if hit is not None:
                self._cache.move_to_end(seq)
                return hit
            self._ensure_scene()
            buffers = self._render_pose(np.asarray(self._path(seq), dtype=np.float64))
            color = buffers.color
            gain = self._faults.color_gain(seq)
            if gain != 1.0:
                color = color * np.float32(gain)
            color, depth = self.sensor.measure(
                buffers.depth_m, color, frame_rng(self.seed, seq, STREAM_SENSOR)
            )
            depth, content = self._faults.apply_depth(seq, depth, self.sensor.depth_scale)
            if gain != 1.0:
                content = dataclasses.replace(content, kinds=(*content.kinds, "exposure"))
            reported = np.asarray(self._path.reported(seq), dtype=np.float64)
            rendered = _Rendered(buffers, color, depth, reported, content)
            self._cache[seq] = rendered
            while len(self._cache) > self._cache_size:
                self._cache.popitem(last=False)
            return rendered

    def _frame(self, seq: int, rendered: _Rendered) -> RGBDFrame:
        host_stamp = self._path.host_stamp_ns(seq) if rendered.from_path else None
        return RGBDFrame(
            color=rendered.color.copy(),  # the cache keeps its own; a consumer may write
            depth=rendered.depth.copy(),
            depth_scale=self.sensor.depth_scale,
            intrinsics=self.intrinsics,
            stamp_ns=round(seq * 1e9 / self.fps),
            # a live path's frame is stamped when its pose was taken (the exposure)
            host_stamp_ns=time.time_ns() if host_stamp is None else host_stamp,
            seq=seq,
            frame_id=self.frame_id,
            T_world_camera=rendered.reported.copy(),
        )
