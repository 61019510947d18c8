"""Sensor data types shared by every layer.

Conventions (they hold for every driver, real or simulated):

- Camera frames are *optical* frames: x right, y down, z forward, metres.
- Images are row-major ``(H, W)``; pixel ``(u, v)`` is column ``u``, row ``v``; the
  centre of the top-left pixel is ``(0, 0)``.
- Colour is RGB (not BGR) ``uint8``; depth is ``uint16`` aligned to the colour
  stream, ``0`` meaning "no measurement"; metres = ``depth * depth_scale``.
- Every timestamp is an integer in nanoseconds: ``stamp_ns`` is the device's clock
  (monotonic on the device, epoch unknown), ``host_stamp_ns`` is the host's
  ``time.time_ns()`` when the data was received.
- Transforms are 4x4 homogeneous ``float64`` matrices named ``T_<to>_<from>``:
  ``p_world = T_world_camera @ p_camera``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of one stream, in pixels (never truncated to int).

    ``model`` names the distortion model (``"none"``, ``"brown_conrady"``,
    ``"inverse_brown_conrady"``, ``"kannala_brandt4"``) and ``coeffs`` holds its
    coefficients in the vendor's order (k1, k2, p1, p2, k3 for Brown-Conrady).
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    model: str = "none"
    coeffs: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"Intrinsics: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"Intrinsics: focal lengths must be positive, got fx={self.fx} fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        """The 3x3 camera matrix, float64."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera resampled to ``width`` x ``height`` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            width,
            height,
            self.fx * sx,
            self.fy * sy,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            self.model,
            self.coeffs,
        )

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "model": self.model,
            "coeffs": list(self.coeffs),
        }


@dataclass(frozen=True)
class RGBDFrame:
    """Colour and depth of the same instant, depth aligned to colour.

    Attributes:
        color: ``(H, W, 3)`` uint8, RGB.
        depth: ``(H, W)`` uint16, aligned to ``color``; 0 = no measurement.
        depth_scale: metres per depth unit (D405: 1e-4, most others: 1e-3).
        intrinsics: of the colour stream (and so of the aligned depth).
        stamp_ns: device timestamp of the exposure, ns.
        host_stamp_ns: host ``time.time_ns()`` when the frame was received.
        seq: the device's frame counter (gaps mean dropped frames).
        frame_id: name of the camera optical frame, e.g. ``"d405_color_optical_frame"``.
        T_world_camera: optional 4x4 pose of the camera at ``stamp_ns`` (from the
            arm's forward kinematics and the hand-eye extrinsic, or a simulator path).
    """

    color: np.ndarray
    depth: np.ndarray
    depth_scale: float
    intrinsics: Intrinsics
    stamp_ns: int
    host_stamp_ns: int
    seq: int
    frame_id: str
    T_world_camera: np.ndarray | None = None

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        if self.color.shape != (h, w, 3) or self.color.dtype != np.uint8:
            raise ValueError(
                f"RGBDFrame.color: expected ({h}, {w}, 3) uint8, got {self.color.shape} {self.color.dtype}"
            )
        if self.depth.shape != (h, w) or self.depth.dtype != np.uint16:
            raise ValueError(
                f"RGBDFrame.depth: expected ({h}, {w}) uint16, got {self.depth.shape} {self.depth.dtype}"
            )
        if not (self.depth_scale > 0 and np.isfinite(self.depth_scale)):
            raise ValueError(f"RGBDFrame.depth_scale: must be a positive number, got {self.depth_scale}")
        if self.T_world_camera is not None:
            T = np.asarray(self.T_world_camera, dtype=np.float64)
            if T.shape != (4, 4) or not np.all(np.isfinite(T)):
                raise ValueError("RGBDFrame.T_world_camera: expected a finite 4x4 matrix")
            object.__setattr__(self, "T_world_camera", T)

    def depth_m(self) -> np.ndarray:
        """Depth in metres, ``(H, W)`` float32, NaN where there is no measurement."""
        d = self.depth.astype(np.float32) * np.float32(self.depth_scale)
        d[self.depth == 0] = np.nan
        return d


@dataclass(frozen=True)
class LaserScan:
    """One sweep of a 2D LiDAR in its own frame (x forward, y left, z up).

    Beam ``i`` points at ``angle_min + i * angle_increment`` radians (counter-clockwise
    from x). ``ranges_m`` is ``(N,)`` float32 metres, NaN where there was no return;
    ``intensities`` is ``(N,)`` float32 or empty.
    """

    angle_min: float
    angle_increment: float
    ranges_m: np.ndarray
    intensities: np.ndarray
    stamp_ns: int
    host_stamp_ns: int
    seq: int
    frame_id: str = "laser"

    @property
    def angles(self) -> np.ndarray:
        return self.angle_min + self.angle_increment * np.arange(len(self.ranges_m))

    def points_xy(self) -> np.ndarray:
        """``(M, 2)`` Cartesian points of the valid returns, metres."""
        ok = np.isfinite(self.ranges_m)
        a = self.angles[ok]
        r = self.ranges_m[ok]
        return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


@dataclass(frozen=True)
class Pose:
    """A rigid pose: ``position`` in metres ``(3,)`` and ``rotation`` as a 3x3 matrix.

    ``Pose`` of the tool in the base frame is ``T_base_tool``. Universal Robots'
    ``[x, y, z, rx, ry, rz]`` (rotation vector, radians) converts with
    :meth:`from_ur` / :meth:`to_ur`.
    """

    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        p = np.asarray(self.position, dtype=np.float64).reshape(3)
        R = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(R))):
            raise ValueError("Pose: position and rotation must be finite")
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "rotation", R)

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        T = np.asarray(T, dtype=np.float64)
        return cls(T[:3, 3].copy(), T[:3, :3].copy())

    @classmethod
    def from_ur(cls, xyz_rotvec) -> Pose:
        v = np.asarray(xyz_rotvec, dtype=np.float64).reshape(6)
        return cls(v[:3], Rotation.from_rotvec(v[3:]).as_matrix())

    @staticmethod
    def ur_from_config(value, field: str) -> list[float]:
        """A config value as UR's ``[x, y, z, rx, ry, rz]`` (m, rad), six finite floats;
        ``ConfigError`` naming ``field`` otherwise."""
        from drivers.errors import ConfigError

        try:
            v = np.asarray(value, dtype=np.float64).reshape(6)
        except (TypeError, ValueError):
            raise ConfigError(field, f"expected [x, y, z, rx, ry, rz] (m, rad), got {value!r}") from None
        if not np.all(np.isfinite(v)):
            raise ConfigError(field, f"must be finite, got {value!r}")
        return [float(x) for x in v]

    def to_ur(self) -> list[float]:
        return [*map(float, self.position), *map(float, Rotation.from_matrix(self.rotation).as_rotvec())]

    @property
    def matrix(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.position
        return T

    def quaternion_xyzw(self) -> np.ndarray:
        return Rotation.from_matrix(self.rotation).as_quat()

    def __matmul__(self, other: Pose) -> Pose:
        return Pose.from_matrix(self.matrix @ other.matrix)

    def inverse(self) -> Pose:
        Rt = self.rotation.T
        return Pose(-Rt @ self.position, Rt)
