"""Camera paths of the simulator: where the camera is for every frame, and where the
arm says it is.

A path maps a frame sequence number to two ``(4, 4)`` poses of the camera optical
frame in the world (z up, metres):

- ``path(seq)``, the *true* pose, the one the frame is rendered from;
- ``path.reported(seq)``, the pose an arm would report for that frame (forward
  kinematics times the hand-eye extrinsic): the true pose, or, with ``pose_noise_m``
  / ``pose_noise_deg``, the true pose with a small random error. Frames carry the
  reported pose; ground truth carries both, which is what makes registration
  refinement measurable.

Five paths:

- :class:`StaticView`: a fixed view ``height_m`` above a target, tilted ``tilt_deg``
  from straight down towards +y (the camera stands on the -y side of the row and looks
  slightly across it), image x along world +x, optionally with true per-frame jitter.
- :class:`ArcPath`: ``n_views`` views on an arc of radius ``radius_m`` around the
  target, spanning ``span_deg`` of azimuth at one elevation, each looking at the
  target; the views come in order and repeat (or go back and forth).
- :class:`SweepPath`: the static view's height and tilt, moving along the row at
  ``speed_mps`` (device time ``seq / fps``) over ``length_m``, back and forth.
- :class:`ArmPath`: the camera on an arm (eye-in-hand): each frame is rendered from
  where the arm it is mounted on (:meth:`ArmPath.mount`, an in-process mock arm) is
  when the frame is made, through the hand-eye ``T_tool_camera``.
- :class:`BoardOnArmPath`: a fixed camera and a calibration board carried by the arm
  (eye-to-hand calibration; the ``board`` scene profile).

Every random draw comes from :func:`sim_drivers.streams.frame_rng` of the frame, so a
pose is a pure function of ``(path settings, seed, seq)`` (the arm path's, of where the
arm was); a path that revisits a view gives bit-identical matrices, which the
renderer's per-pose caches rely on.

:func:`path_from_config` validates the ``path:`` mapping of a ``sim`` camera.
"""

from __future__ import annotations

import abc
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import KW_ONLY, dataclass, field, replace
from typing import Any, Protocol

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError
from sim_drivers.streams import STREAM_PATH, STREAM_POSE_NOISE, frame_rng
from sim_drivers.validate import check_bool, check_int, check_mapping, check_number, check_vector

PATH_TYPES = ("static", "arc", "sweep", "arm", "board_on_arm")


class CameraPath(Protocol):
    """What :class:`~sim_drivers.camera.SimCamera` needs of a path."""

    def __call__(self, seq: int) -> np.ndarray:
        """True ``(4, 4)`` T_world_camera of frame ``seq`` (the render's pose)."""
        ...

    def reported(self, seq: int) -> np.ndarray:
        """``(4, 4)`` T_world_camera an arm would report for frame ``seq``."""
        ...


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


def perturb(T: np.ndarray, rng: np.random.Generator, sigma_m: float, sigma_deg: float) -> np.ndarray:
    """``T`` moved by a normal error of ``sigma_m`` per world axis (metres) and turned by
    ``sigma_deg`` per axis of its own frame (degrees); a new ``(4, 4)`` array."""
    out = np.array(T, dtype=np.float64)
    out[:3, 3] += rng.normal(0.0, sigma_m, 3)
    rot = Rotation.from_rotvec(np.radians(rng.normal(0.0, sigma_deg, 3))).as_matrix()
    out[:3, :3] = out[:3, :3] @ rot
    return out


def _triangle(x: float, period: float) -> float:
    """A triangle wave of ``x`` going 0 -> ``period`` / 2 -> 0 every ``period``."""
    u = x % period
    return u if u <= period / 2 else period - u


@dataclass(frozen=True)
class _PathBase(abc.ABC):
    """Pose noise of the reported pose, shared by every path (keyword-only fields):
    ``pose_noise_m`` 1 sigma per world axis, metres; ``pose_noise_deg`` 1 sigma per
    camera axis, degrees."""

    _: KW_ONLY
    pose_noise_m: float = 0.0
    pose_noise_deg: float = 0.0

    @abc.abstractmethod
    def __call__(self, seq: int) -> np.ndarray:
        """The true ``(4, 4)`` ``T_world_camera`` of frame ``seq``."""

    @property
    def revisits(self) -> bool:
        """Whether true poses come back bit for bit (so renders are worth keeping per pose)."""
        return True

    @property
    def live(self) -> bool:
        """Whether a frame's pose is where something is when the frame is made (the arm
        path), so a real-time camera waits for the frame's exposure before it renders."""
        return False

    def host_stamp_ns(self, seq: int) -> int | None:
        """The host time frame ``seq``'s pose was taken at, where the path knows it."""
        return None

    def reported(self, seq: int) -> np.ndarray:
        """The pose an arm reports for frame ``seq``: the true pose with this path's
        pose noise, drawn from ``(seed, seq)``."""
        return self.as_reported(self(seq), seq)

    def as_reported(self, T: np.ndarray, seq: int) -> np.ndarray:
        """What an arm at true pose ``T`` reports for frame ``seq``: ``T`` with this
        path's pose noise drawn from ``(seed, seq)`` (``T`` itself without noise)."""
        if self.pose_noise_m <= 0 and self.pose_noise_deg <= 0:
            return T
        rng = frame_rng(getattr(self, "seed", 0), seq, STREAM_POSE_NOISE)
        return perturb(T, rng, self.pose_noise_m, self.pose_noise_deg)

    def _target(self) -> np.ndarray:
        target = getattr(self, "target", None)
        if target is None:
            raise ValueError(f"{type(self).__name__}: no target (resolve it with with_target())")
        return np.asarray(target, dtype=np.float64)

    def with_target(self, target: np.ndarray) -> _PathBase:
        """This path with ``target`` filled in when it has none (the scene's look-at)."""
        if getattr(self, "target", None) is not None:
            return self
        return replace(self, target=tuple(float(v) for v in np.asarray(target).reshape(3)))


@dataclass(frozen=True)
class StaticView(_PathBase):
    """A fixed view ``height_m`` above ``target``, tilted ``tilt_deg`` from straight
    down towards +y, image x along world +x; each frame optionally jittered by
    ``jitter_m`` (1 sigma per axis, metres) and ``jitter_deg`` (1 sigma per axis,
    about the camera's own axes), drawn from ``(seed, seq)``. The jitter is true motion
    (the frame is rendered from the jittered pose); pose noise is not."""

    target: tuple[float, float, float] | None
    height_m: float
    tilt_deg: float = 20.0
    jitter_m: float = 0.0
    jitter_deg: float = 0.0
    seed: int = 0

    @property
    def revisits(self) -> bool:
        return self.jitter_m <= 0 and self.jitter_deg <= 0

    def __call__(self, seq: int) -> np.ndarray:
        tilt = math.radians(self.tilt_deg)
        target = self._target()
        eye = target + np.array([0.0, -self.height_m * math.tan(tilt), self.height_m])
        T = look_at(eye, target)
        if self.jitter_m > 0 or self.jitter_deg > 0:
            T = perturb(T, frame_rng(self.seed, seq, STREAM_PATH), self.jitter_m, self.jitter_deg)
        return T


@dataclass(frozen=True)
class ArcPath(_PathBase):
    """``n_views`` views on an arc around ``target``: eyes at distance ``radius_m``,
    ``elevation_deg`` above the target's horizontal plane, at azimuths spread evenly
    over ``span_deg`` centred on ``azimuth_deg`` (counter-clockwise from world +x;
    -90 puts the middle view on the -y side, like :class:`StaticView`). Each view looks
    at the target with image x along the arc (tangent, counter-clockwise).

    Frame ``seq`` is at view ``(seq // frames_per_view) mod n_views``; with
    ``pingpong`` the views go 0 .. n-1 .. 1 and again instead.
    """

    target: tuple[float, float, float] | None
    radius_m: float
    n_views: int = 5
    span_deg: float = 60.0
    elevation_deg: float = 70.0
    azimuth_deg: float = -90.0
    frames_per_view: int = 1
    pingpong: bool = False
    seed: int = 0

    def view_index(self, seq: int) -> int:
        """Which of the ``n_views`` views frame ``seq`` is taken from."""
        k = seq // self.frames_per_view
        n = self.n_views
        if not self.pingpong or n < 3:
            return k % n
        k %= 2 * n - 2
        return k if k < n else 2 * n - 2 - k

    def view_pose(self, i: int) -> np.ndarray:
        """``(4, 4)`` T_world_camera of view ``i``."""
        n = self.n_views
        frac = i / (n - 1) - 0.5 if n > 1 else 0.0
        az = math.radians(self.azimuth_deg + self.span_deg * frac)
        el = math.radians(self.elevation_deg)
        target = self._target()
        eye = target + self.radius_m * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        return look_at(eye, target, right=(-math.sin(az), math.cos(az), 0.0))

    def __call__(self, seq: int) -> np.ndarray:
        return self.view_pose(self.view_index(seq))


@dataclass(frozen=True)
class SweepPath(_PathBase):
    """The static view (``height_m`` above the target, tilted ``tilt_deg`` across the
    row) moving along the row direction ``direction_deg`` (counter-clockwise from world
    +x) at ``speed_mps``: at device time ``t = seq / fps`` it is ``speed_mps * t`` along a
    segment of ``length_m`` centred on the target, going back and forth (``pingpong``)
    or starting over at one end. Orientation is constant, image x along the travel."""

    target: tuple[float, float, float] | None
    height_m: float
    tilt_deg: float = 20.0
    length_m: float = 0.4
    speed_mps: float = 0.05
    direction_deg: float = 0.0
    fps: float = 15.0
    pingpong: bool = True
    seed: int = 0

    @property
    def revisits(self) -> bool:
        return self.speed_mps <= 0 or self.length_m <= 0

    def offset_m(self, seq: int) -> float:
        """Signed distance of frame ``seq``'s look-at point from the target along the row."""
        s = self.speed_mps * seq / self.fps
        if self.length_m <= 0:
            return 0.0
        u = _triangle(s, 2 * self.length_m) if self.pingpong else s % self.length_m
        return u - self.length_m / 2

    def __call__(self, seq: int) -> np.ndarray:
        a = math.radians(self.direction_deg)
        along = np.array([math.cos(a), math.sin(a), 0.0])
        across = np.array([-math.sin(a), math.cos(a), 0.0])
        centre = self._target() + self.offset_m(seq) * along
        tilt = math.radians(self.tilt_deg)
        eye = centre - self.height_m * math.tan(tilt) * across + np.array([0.0, 0.0, self.height_m])
        return look_at(eye, centre, right=along)


#: frames whose arm pose an :class:`ArmPath` remembers (for ``frame_at`` / ``ground_truth``)
ARM_POSES_KEPT = 4096


def rigid(T: Any, what: str) -> np.ndarray:
    """``T`` (16 numbers or a 4x4) as a ``(4, 4)`` rigid transform; ``ValueError``
    naming ``what`` otherwise."""
    try:
        M = np.array(T, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise ValueError(f"{what}: expected 16 numbers (a 4x4 row-major transform), got {T!r}") from None
    R = M[:3, :3]
    ok = np.all(np.isfinite(M)) and np.allclose(M[3], (0.0, 0.0, 0.0, 1.0))
    if not ok or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError(f"{what}: not a finite rigid transform (a rotation and a translation)")
    return M


class _Mount:
    """An :class:`ArmPath`'s mutable part: the arm it is on and the poses it had."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.source: Callable[[], np.ndarray] | None = None
        self.poses: OrderedDict[int, tuple[np.ndarray, int]] = OrderedDict()


@dataclass(frozen=True)
class ArmPath(_PathBase):
    """The camera on an arm (eye-in-hand). Frame ``seq`` is rendered from
    ``T_world_base @ T_base_tool @ T_tool_camera``, ``T_base_tool`` the true tool pose
    of the arm the path is mounted on (:meth:`mount`: a callable returning it, e.g. a
    :class:`~sim_drivers.mock_arm.MockArm`'s ``pose_now().matrix``), read when the frame
    is first made and remembered for it (the last :data:`ARM_POSES_KEPT` frames), so
    ``frame_at`` and ``ground_truth`` of a frame read earlier give that frame again.
    ``T_tool_camera`` is where the camera truly is on the tool (the arm client's
    ``arm_client.T_tool_camera`` is its calibration: the two may differ, as a hand-eye
    error does); ``T_world_base`` puts the arm's base in the scene (default: the base
    is the world). The reported pose is the true one with the path's pose noise."""

    T_tool_camera: tuple[float, ...]
    T_world_base: tuple[float, ...] = tuple(float(v) for v in np.eye(4).reshape(16))
    seed: int = 0
    _mount: _Mount = field(default_factory=_Mount, compare=False, repr=False)

    @property
    def live(self) -> bool:
        return True

    @property
    def mounted(self) -> bool:
        return self._mount.source is not None

    def mount(self, source: Callable[[], np.ndarray]) -> None:
        """Put the camera on the arm whose true ``(4, 4)`` T_base_tool ``source()`` returns."""
        if not callable(source):
            raise TypeError(f"ArmPath.mount: expected a callable returning T_base_tool, got {source!r}")
        with self._mount.lock:
            self._mount.source = source

    def with_target(self, target: np.ndarray) -> ArmPath:
        return self  # it looks wherever the arm points it

    def _pose(self, seq: int) -> tuple[np.ndarray, int]:
        m = self._mount
        with m.lock:
            hit = m.poses.get(seq)
            if hit is not None:
                return hit
            if m.source is None:
                raise RuntimeError(
                    "camera.path type arm: the camera is not mounted on an arm (SimCamera.mount; "
                    "`harvestd demo --config FILE` mounts it on the mock arm)"
                )
            stamp = time.time_ns()
            T = self._camera_in_world(rigid(m.source(), "the arm's tool pose"))
            m.poses[seq] = (T, stamp)
            while len(m.poses) > ARM_POSES_KEPT:
                m.poses.popitem(last=False)
            return T, stamp

    def _camera_in_world(self, T_base_tool: np.ndarray) -> np.ndarray:
        return np.reshape(self.T_world_base, (4, 4)) @ T_base_tool @ np.reshape(self.T_tool_camera, (4, 4))

    def __call__(self, seq: int) -> np.ndarray:
        return self._pose(seq)[0]

    def host_stamp_ns(self, seq: int) -> int | None:
        return self._pose(seq)[1]


_IDENTITY16 = tuple(float(v) for v in np.eye(4).reshape(16))


@dataclass(frozen=True)
class BoardOnArmPath(ArmPath):
    """A fixed camera at ``T_base_camera`` and a calibration board on the arm's tool at
    ``T_tool_board`` (eye-to-hand calibration, scene profile ``board``; mounted like
    :class:`ArmPath`).

    The renderer's scenes stand still, so the board stays where the scene put it
    (``T_world_board``, from the scene: :meth:`with_scene`) and the camera is rendered
    from where it stands relative to the board: ``T_world_board @ inv(T_camera_board)``
    with ``T_camera_board = inv(T_base_camera) @ T_base_tool @ T_tool_board``. What the
    camera sees of the board, and the truth's ``T_camera_board``, are as if the arm
    carried it; the table under it moves with it. A frame reports the fixed camera's
    pose (``T_world_base @ T_base_camera``, with the path's pose noise).
    ``T_tool_camera`` is unused."""

    T_tool_camera: tuple[float, ...] = _IDENTITY16
    T_base_camera: tuple[float, ...] = _IDENTITY16
    T_tool_board: tuple[float, ...] = _IDENTITY16
    T_world_board: tuple[float, ...] | None = None

    def with_scene(self, scene: Any) -> BoardOnArmPath:
        """The path with the board's pose from ``scene`` (its one target's
        ``T_world_board``); ``ConfigError`` for a scene with no board."""
        T = getattr(scene.targets[0], "T_world_board", None) if scene.targets else None
        if T is None:
            raise ConfigError(
                "camera.path.type",
                f"board_on_arm: the {scene.profile} scene has no calibration board (camera.profile: board)",
            )
        return replace(self, T_world_board=tuple(float(v) for v in np.reshape(T, 16)))

    def _camera_in_world(self, T_base_tool: np.ndarray) -> np.ndarray:
        if self.T_world_board is None:
            raise RuntimeError("BoardOnArmPath: no board pose yet (with_scene)")
        T_base_camera = np.reshape(self.T_base_camera, (4, 4))
        T_camera_board = np.linalg.inv(T_base_camera) @ T_base_tool @ np.reshape(self.T_tool_board, (4, 4))
        return np.reshape(self.T_world_board, (4, 4)) @ np.linalg.inv(T_camera_board)

    def reported(self, seq: int) -> np.ndarray:
        fixed = np.reshape(self.T_world_base, (4, 4)) @ np.reshape(self.T_base_camera, (4, 4))
        return self.as_reported(fixed, seq)


def _transforms(
    p: Mapping[str, Any], field: str, required: Mapping[str, str], optional: tuple[str, ...]
) -> dict[str, tuple[float, ...]]:
    """The path's rigid transforms from its mapping, 16 numbers each (row-major):
    ``required`` ones (key: what it is, for the message) and ``optional`` ones;
    ``ConfigError`` naming ``<field>.<key>``."""
    for key, what in required.items():
        if key not in p:
            raise ConfigError(f"{field}.{key}", f"required: {what} (16 numbers, row-major)")
    out = {}
    for key in (*required, *optional):
        if key in p:
            try:
                out[key] = tuple(float(v) for v in rigid(p[key], key).reshape(16))
            except ValueError as e:
                raise ConfigError(f"{field}.{key}", str(e).removeprefix(f"{key}: ")) from None
    return out


def path_from_config(
    d: Mapping[str, Any] | None,
    field: str,
    *,
    seed: int,
    fps: float,
    height_m: float,
    tilt_deg: float,
    jitter_m: float = 0.0,
    jitter_deg: float = 0.0,
) -> StaticView | ArcPath | SweepPath | ArmPath:
    """A validated path from a camera's ``path:`` mapping; ``ConfigError`` naming
    ``<field>.<key>``. ``height_m``, ``tilt_deg``, ``jitter_m`` and ``jitter_deg`` are
    the camera's top-level view settings, the defaults of the matching path keys;
    the arc's default radius and elevation make its middle view that static view.

    Keys (all optional; ``target`` defaults to the scene's look-at point)::

        type: static | arc | sweep              (default static)
        target: [x, y, z]                       world metres
        pose_noise_m, pose_noise_deg            error of the reported pose, 1 sigma
        static: height_m, tilt_deg, jitter_m, jitter_deg
        arc:    radius_m, n_views, span_deg, elevation_deg, azimuth_deg,
                frames_per_view, pingpong
        sweep:  height_m, tilt_deg, length_m, speed_mps, direction_deg, pingpong
        arm:    T_tool_camera (required), T_world_base   16 numbers each, row-major
        board_on_arm: T_base_camera, T_tool_board (required), T_world_base
    """
    common = ("type", "target", "pose_noise_m", "pose_noise_deg")
    per_type = {
        "static": ("height_m", "tilt_deg", "jitter_m", "jitter_deg"),
        "arc": (
            "radius_m",
            "n_views",
            "span_deg",
            "elevation_deg",
            "azimuth_deg",
            "frames_per_view",
            "pingpong",
        ),
        "sweep": ("height_m", "tilt_deg", "length_m", "speed_mps", "direction_deg", "pingpong"),
        "arm": ("T_tool_camera", "T_world_base"),
        "board_on_arm": ("T_base_camera", "T_tool_board", "T_world_base"),
    }
    if d is not None and not isinstance(d, Mapping):
        raise ConfigError(field, f"expected a mapping with a 'type' ({', '.join(PATH_TYPES)}), got {d!r}")
    kind = (d or {}).get("type", "static")
    if kind not in per_type:
        raise ConfigError(f"{field}.type", f"unknown path type {kind!r} (available: {', '.join(PATH_TYPES)})")
    p = check_mapping(field, d, common + per_type[kind])

    def num(key: str, default: float, lo: float, hi: float, lo_open: bool = False) -> float:
        return check_number(f"{field}.{key}", p.get(key, default), lo, hi, lo_open)

    target = p.get("target")
    if target is not None:
        target = check_vector(f"{field}.target", target, 3, -1e3, 1e3)
    noise = {
        "pose_noise_m": num("pose_noise_m", 0.0, 0.0, 0.1),
        "pose_noise_deg": num("pose_noise_deg", 0.0, 0.0, 10.0),
    }
    if kind == "static":
        return StaticView(
            target,
            num("height_m", height_m, 0.02, 5.0),
            num("tilt_deg", tilt_deg, 0.0, 80.0),
            num("jitter_m", jitter_m, 0.0, 0.1),
            num("jitter_deg", jitter_deg, 0.0, 20.0),
            seed,
            **noise,
        )
    if kind == "arm":
        if target is not None:
            raise ConfigError(f"{field}.target", "an arm path looks wherever the arm points it: no target")
        mats = _transforms(p, field, {"T_tool_camera": "where the camera is on the tool"}, ("T_world_base",))
        return ArmPath(seed=seed, **mats, **noise)
    if kind == "board_on_arm":
        if target is not None:
            raise ConfigError(f"{field}.target", "a board_on_arm camera looks where it is fixed: no target")
        required = {
            "T_base_camera": "where the fixed camera is in the arm's base frame",
            "T_tool_board": "where the board is on the tool",
        }
        mats = _transforms(p, field, required, ("T_world_base",))
        return BoardOnArmPath(seed=seed, **mats, **noise)
    if kind == "arc":
        distance = height_m / math.cos(math.radians(tilt_deg))
        return ArcPath(
            target,
            num("radius_m", distance, 0.0, 5.0, lo_open=True),
            check_int(f"{field}.n_views", p.get("n_views", 5), 1, 3600),
            num("span_deg", 60.0, 0.0, 360.0),
            num("elevation_deg", 90.0 - tilt_deg, 5.0, 90.0),
            num("azimuth_deg", -90.0, -360.0, 360.0),
            check_int(f"{field}.frames_per_view", p.get("frames_per_view", 1), 1, 100_000),
            check_bool(f"{field}.pingpong", p.get("pingpong", False)),
            seed,
            **noise,
        )
    return SweepPath(
        target,
        num("height_m", height_m, 0.02, 5.0),
        num("tilt_deg", tilt_deg, 0.0, 80.0),
        num("length_m", 0.4, 0.0, 20.0),
        num("speed_mps", 0.05, 0.0, 5.0),
        num("direction_deg", 0.0, -360.0, 360.0),
        fps,
        check_bool(f"{field}.pingpong", p.get("pingpong", True)),
        seed,
        **noise,
    )
