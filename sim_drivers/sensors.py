"""Sensor models: what a particular RGB-D camera makes of a noise-free render.

A sensor model is its intrinsics per streaming mode plus noise functions: a depth
model (:class:`StereoDepthNoise`: z²-growing error with a spatially correlated part,
stereo occlusion shadows, flying pixels at depth edges, random holes), the valid
depth range, quantisation to the depth unit, and colour noise. Every random draw comes
from the ``numpy.random.Generator`` the caller passes, so a frame is a pure function of
(render, generator state). Adding a camera (ZED, OAK) means adding one
:class:`SensorModel` value to :func:`sensor_models`, or a noise class with the same
``apply`` signature.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import cv2
import numpy as np

from drivers.types import Intrinsics


@dataclass(frozen=True)
class StereoDepthNoise:
    """Depth errors of a short-baseline stereo camera such as the D405.

    Attributes:
        sigma_const_m: error floor, metres.
        sigma_quad_per_m: growth with z²: ``sigma(z) = sigma_const_m + sigma_quad_per_m * z**2``
            (z in metres; 4e-3 gives 0.26 mm at 0.2 m, 0.46 mm at 0.3 m, 1.1 mm at 0.5 m).
        correlated_fraction: share of the variance in a smooth component (stereo
            matching errors come in blobs, not per pixel).
        correlation_px: cell size of that smooth component, pixels.
        baseline_m: stereo baseline; background next to the left of a nearer surface
            is not seen by the second imager and reads 0 (occlusion shadow).
        holes_per_mpx: mean number of random small holes per megapixel.
        hole_radius_px: ``(min, max)`` radius of a hole, pixels.
        flying_prob: probability that a pixel on a depth edge takes a depth between
            the foreground and the background (a "flying pixel").
        edge_step_m: depth step across a 3x3 neighbourhood that counts as an edge.
    """

    sigma_const_m: float = 1.0e-4
    sigma_quad_per_m: float = 4.0e-3
    correlated_fraction: float = 0.5
    correlation_px: int = 8
    baseline_m: float = 0.018
    holes_per_mpx: float = 25.0
    hole_radius_px: tuple[float, float] = (1.5, 4.5)
    flying_prob: float = 0.4
    edge_step_m: float = 0.006

    def sigma_m(self, z_m: np.ndarray) -> np.ndarray:
        """Standard deviation of the depth error at true depth ``z_m`` (metres)."""
        return self.sigma_const_m + self.sigma_quad_per_m * np.square(z_m)

    def apply(self, depth_m: np.ndarray, focal_px: float, rng: np.random.Generator) -> np.ndarray:
        """Measured depth ``(H, W)`` float32 metres, 0 where there is no measurement,
        from the true z-depth ``(H, W)`` (``inf`` or NaN where no surface)."""
        h, w = depth_m.shape
        valid = np.isfinite(depth_m) & (depth_m > 0)
        z = np.where(valid, depth_m, np.float32(0.0)).astype(np.float32, copy=False)

        # occlusion shadow: pixel u is hidden from the second imager when a pixel u' to
        # its right has disparity d(u') - d(u) >= u' - u, i.e. max_{u'>u} (d - u') > d(u) - u
        disparity = np.divide(np.float32(focal_px * self.baseline_m), z, out=np.zeros_like(z), where=valid)
        g = disparity - np.arange(w, dtype=np.float32)[None, :]
        reach = int(np.ceil(disparity.max())) + 1
        kernel = np.ones((1, reach + 1), np.uint8)
        kernel[0, 0] = 0  # strictly to the right
        g_right = cv2.dilate(g, kernel, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=-1e9)
        shadow = g_right > g + np.float32(0.5)

        # flying pixels: on depth edges, a random mix of the nearest and farthest neighbour
        box = np.ones((3, 3), np.uint8)
        z_max = cv2.dilate(z, box)
        z_min = cv2.erode(np.where(valid, z, np.float32(1e3)), box)
        edge = np.flatnonzero(valid & (z_max - z_min > self.edge_step_m) & (z_min < 1e3))
        draw = rng.random((2, edge.size), dtype=np.float32)
        fly = edge[draw[0] < self.flying_prob]
        mix = draw[1][draw[0] < self.flying_prob]
        zf = z.reshape(-1)
        zf[fly] = z_min.reshape(-1)[fly] + mix * (z_max.reshape(-1)[fly] - z_min.reshape(-1)[fly])

        # z^2-growing noise, part white and part smooth
        white = unit_noise(rng, h * w).reshape(h, w)
        cell = max(1, int(self.correlation_px))
        coarse = rng.standard_normal((h // cell + 2, w // cell + 2), dtype=np.float32)
        # bilinear interpolation keeps (2/3)^2 of the variance of iid cells: scale back up
        smooth = cv2.resize(coarse, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_LINEAR)
        f = self.correlated_fraction
        noise = np.float32(np.sqrt(1.0 - f)) * white
        noise += np.float32(1.5 * np.sqrt(f)) * smooth[cell : cell + h, cell : cell + w]
        sigma = z * z
        sigma *= np.float32(self.sigma_quad_per_m)
        sigma += np.float32(self.sigma_const_m)
        noise *= sigma
        z += noise

        # random small holes
        holes = np.zeros((h, w), np.uint8)
        n_holes = rng.poisson(self.holes_per_mpx * h * w / 1e6)
        centres = rng.uniform((0, 0), (w, h), size=(n_holes, 2))
        radii = rng.uniform(*self.hole_radius_px, size=n_holes)
        for (cu, cv), r in zip(centres, radii, strict=True):
            cv2.circle(holes, (int(cu), int(cv)), max(1, round(r)), 1, thickness=-1)

        z[~valid | shadow | (holes > 0)] = 0.0
        return z


def unit_noise(rng: np.random.Generator, n: int) -> np.ndarray:
    """``(n,)`` float32 noise of mean 0 and standard deviation 1: the sum of four
    uniform random bytes, centred and scaled (Irwin-Hall, close to Gaussian and bounded
    at 3.45 sigma). Three times cheaper than ``standard_normal`` for a frame's worth."""
    b = np.frombuffer(rng.bytes(4 * n), dtype=np.uint8).reshape(4, n)
    s = b[0].astype(np.int16)
    s += b[1]
    s += b[2]
    s += b[3]
    # four uniform bytes: mean 510, variance 4 * (256^2 - 1) / 12
    out = s.astype(np.float32)
    out -= np.float32(510.0)
    out *= np.float32(1.0 / np.sqrt(4 * (256**2 - 1) / 12))
    return out


@dataclass(frozen=True)
class ColorNoise:
    """Per-channel sensor noise of the colour imager: ``sigma = sqrt(read**2 + gain * I)``
    in 8-bit levels for intensity ``I`` (shot noise grows with brightness), drawn with
    :func:`unit_noise`."""

    read_sigma: float = 1.5
    gain: float = 0.02

    def apply(self, color: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """``(H, W, 3)`` uint8 RGB from a ``(H, W, 3)`` float image in 0..255."""
        c = np.add(color, np.float32(0.5), dtype=np.float32)  # round, not truncate, to 8 bits
        c = np.clip(c, 0.0, 255.0, out=c).astype(np.uint8)
        # sigma per 8-bit level, looked up rather than computed per value
        sigma = np.sqrt(self.read_sigma**2 + self.gain * np.arange(256, dtype=np.float32)).astype(np.float32)
        noisy = unit_noise(rng, c.size).reshape(c.shape)
        noisy *= sigma[c]
        noisy += c
        np.clip(noisy, 0.0, 255.0, out=noisy)
        return np.rint(noisy, out=noisy).astype(np.uint8)


@dataclass(frozen=True)
class SensorModel:
    """An RGB-D camera model: streaming modes, depth unit and range, noise.

    Attributes:
        name: config name (``"d405"``).
        model: what ``info()["model"]`` reports (``"sim-d405"``).
        modes: ``(width, height)`` -> intrinsics of the colour stream (depth is
            aligned to it).
        depth_scale: metres per depth unit.
        min_depth_m, max_depth_m: valid range; measurements outside read 0.
        depth_noise, color_noise: the noise models.
        frame_id: default name of the colour optical frame.
    """

    name: str
    model: str
    modes: Mapping[tuple[int, int], Intrinsics]
    depth_scale: float
    min_depth_m: float
    max_depth_m: float
    depth_noise: StereoDepthNoise = field(default_factory=StereoDepthNoise)
    color_noise: ColorNoise = field(default_factory=ColorNoise)
    frame_id: str = "camera_color_optical_frame"

    def intrinsics(self, width: int, height: int) -> Intrinsics:
        """Intrinsics of the ``width`` x ``height`` mode; ``KeyError`` if there is none."""
        return self.modes[(width, height)]

    def measure(
        self, depth_m: np.ndarray, color: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """What the camera delivers for a render: ``(color (H, W, 3) uint8 RGB,
        depth (H, W) uint16 in units of depth_scale, 0 = no measurement)``.

        ``depth_m`` is the true z-depth ``(H, W)`` (inf where no surface), ``color``
        the shaded ``(H, W, 3)`` float image in 0..255."""
        focal = self.intrinsics(depth_m.shape[1], depth_m.shape[0]).fx
        z = self.depth_noise.apply(depth_m, focal, rng)
        in_range = (z >= self.min_depth_m) & (z <= self.max_depth_m)
        units = np.rint(z / np.float32(self.depth_scale))
        depth = np.where(in_range, units, 0.0).astype(np.uint16)
        return self.color_noise.apply(color, rng), depth


def _d405() -> SensorModel:
    # Values like a factory-calibrated D405 colour stream; 848x480 is the 1280x720 sensor
    # scaled by 2/3 and cropped by 5 columns, which is why its aspect is not exactly 16:9.
    hd = Intrinsics(1280, 720, 651.41, 650.72, 640.67, 360.82)
    vga = Intrinsics(848, 480, 434.27, 433.81, 424.61, 240.38)
    return SensorModel(
        name="d405",
        model="sim-d405",
        modes=MappingProxyType(
            {
                (1280, 720): hd,
                (848, 480): vga,
                (640, 360): hd.scaled(640, 360),
                (424, 240): vga.scaled(424, 240),
            }
        ),
        depth_scale=1e-4,
        min_depth_m=0.07,
        max_depth_m=0.50,
        frame_id="d405_color_optical_frame",
    )


def sensor_models() -> Mapping[str, SensorModel]:
    """Every sensor model by config name (read-only)."""
    return MappingProxyType({"d405": _d405()})
