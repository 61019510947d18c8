"""Sensor models: what a particular RGB-D camera makes of a noise-free render.

A sensor model is its intrinsics per streaming mode plus noise functions: a depth
model, the valid depth range, quantisation to the depth unit, and colour noise. Every
random draw comes from the ``numpy.random.Generator`` the caller passes, so a frame is
a pure function of (render, generator state).

Two depth models share the stereo effects (occlusion shadows of the baseline, flying
pixels at depth edges, random holes):

- :class:`StereoDepthNoise` (D405): error ``sigma_const + sigma_quad * z**2`` in depth.
- :class:`DisparityDepthNoise` (ZED 2i, OAK-D): the error is made where a stereo camera
  makes it, in disparity ``d = f b / z``: a sub-pixel matching error of
  ``disparity_sigma_px``, so ``sigma_z = z**2 * sigma_d / (f b)``; disparity quantised to
  ``1 / subpixel_levels`` px; no match beyond the disparity search range (too near) or
  on low-texture surfaces (passive stereo finds nothing to match on a smooth surface).

Models: ``d405`` (Intel RealSense D405, 1e-4 m units, 0.07-0.50 m), ``zed2i``
(Stereolabs ZED 2i, 12 cm baseline, 1e-3 m units, 0.3-20 m), ``oakd`` (Luxonis OAK-D /
OAK-D Pro, 7.5 cm baseline, 1e-3 m units, 0.2-12 m). Adding a camera means adding one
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

    def apply(
        self, depth_m: np.ndarray, focal_px: float, rng: np.random.Generator, color: np.ndarray | None = None
    ) -> np.ndarray:
        """Measured depth ``(H, W)`` float32 metres, 0 where there is no measurement,
        from the true z-depth ``(H, W)`` (``inf`` or NaN where no surface). ``color``
        (the render) is not used: an active D405-like camera does not need texture."""
        h, w = depth_m.shape
        valid = np.isfinite(depth_m) & (depth_m > 0)
        z = np.where(valid, depth_m, np.float32(0.0)).astype(np.float32, copy=False)
        shadow = occlusion_shadow(z, valid, focal_px * self.baseline_m)
        flying_pixels(z, valid, self.edge_step_m, 0.0, self.flying_prob, rng)

        # z^2-growing noise, part white and part smooth
        noise = correlated_unit_noise(rng, h, w, self.correlated_fraction, self.correlation_px)
        sigma = z * z
        sigma *= np.float32(self.sigma_quad_per_m)
        sigma += np.float32(self.sigma_const_m)
        noise *= sigma
        z += noise

        holes = random_holes(rng, h, w, self.holes_per_mpx, self.hole_radius_px)
        z[~valid | shadow | holes] = 0.0
        return z


@dataclass(frozen=True)
class DisparityDepthNoise:
    """Depth errors of a stereo camera made in disparity, such as the ZED 2i or OAK-D.

    A surface at true depth ``z`` has disparity ``d = f b / z`` pixels (``f`` the focal
    length of the output mode, ``b`` the baseline). The camera measures
    ``d + disparity_sigma_px * n`` (``n`` unit noise, part white, part smooth in cells of
    ``correlation_px``), quantised to ``1 / subpixel_levels`` px when ``subpixel_levels``
    is not 0, and reports ``f b / d``; hence ``sigma_z ~= z**2 * disparity_sigma_px / (f b)``.

    Attributes:
        baseline_m: stereo baseline, metres (also sets the occlusion shadows).
        disparity_sigma_px: sub-pixel matching error, 1 sigma, pixels of the mode.
        subpixel_levels: disparity steps per pixel (OAK: 8, 3 fractional bits); 0 = none.
        max_disparity_px: the disparity search range; nearer surfaces read 0. None = no limit.
        min_disparity_px: smaller measured disparities (farther than the matcher can
            tell from infinity) read 0.
        correlated_fraction, correlation_px: as in :class:`StereoDepthNoise`.
        texture_window_px: window of the local contrast that stereo matching needs.
        texture_min_sigma, texture_full_sigma: local standard deviation of the
            (noise-free) grey image, 8-bit levels: below the first matching always
            fails, above the second it never fails, in between it fails with a linearly
            falling probability, drawn in cells of ``correlation_px`` (holes come in
            blobs). ``texture_min_sigma = texture_full_sigma = 0`` turns this off.
        holes_per_mpx, hole_radius_px, flying_prob: as in :class:`StereoDepthNoise`.
        edge_step_m, edge_step_rel: a depth step over a 3x3 neighbourhood above
            ``max(edge_step_m, edge_step_rel * z)`` is a depth edge (where flying pixels are).
    """

    baseline_m: float
    disparity_sigma_px: float
    subpixel_levels: int = 0
    max_disparity_px: float | None = None
    min_disparity_px: float = 0.5
    correlated_fraction: float = 0.5
    correlation_px: int = 8
    texture_window_px: int = 7
    texture_min_sigma: float = 0.4
    texture_full_sigma: float = 1.5
    holes_per_mpx: float = 10.0
    hole_radius_px: tuple[float, float] = (1.5, 4.5)
    flying_prob: float = 0.4
    edge_step_m: float = 0.01
    edge_step_rel: float = 0.03

    def sigma_m(self, z_m: np.ndarray, focal_px: float) -> np.ndarray:
        """First-order standard deviation of the depth error at true depth ``z_m``
        (metres) for a mode of focal length ``focal_px``: ``z**2 * sigma_d / (f b)``
        (quantisation not included: it adds ``1 / (12 levels**2)`` to ``sigma_d**2``)."""
        return np.square(z_m) * (self.disparity_sigma_px / (focal_px * self.baseline_m))

    def apply(
        self, depth_m: np.ndarray, focal_px: float, rng: np.random.Generator, color: np.ndarray | None = None
    ) -> np.ndarray:
        """Measured depth ``(H, W)`` float32 metres, 0 where there is no measurement,
        from the true z-depth ``(H, W)`` (``inf`` or NaN where no surface) and the
        noise-free ``(H, W, 3)`` colour render (0..255; None: texture everywhere)."""
        h, w = depth_m.shape
        valid = np.isfinite(depth_m) & (depth_m > 0)
        z = np.where(valid, depth_m, np.float32(0.0)).astype(np.float32, copy=False)
        fb = np.float32(focal_px * self.baseline_m)
        shadow = occlusion_shadow(z, valid, float(fb))
        flying_pixels(z, valid, self.edge_step_m, self.edge_step_rel, self.flying_prob, rng)

        d = np.divide(fb, z, out=np.zeros_like(z), where=z > 0)
        noise = correlated_unit_noise(rng, h, w, self.correlated_fraction, self.correlation_px)
        noise *= np.float32(self.disparity_sigma_px)
        d += noise
        if self.subpixel_levels:
            levels = np.float32(self.subpixel_levels)
            d *= levels
            np.rint(d, out=d)
            d /= levels
        lost = ~valid | shadow | (d < np.float32(self.min_disparity_px))
        if self.max_disparity_px is not None:
            lost |= d > np.float32(self.max_disparity_px)
        if color is not None and self.texture_full_sigma > 0:
            lost |= low_texture(
                color,
                rng,
                self.texture_window_px,
                self.texture_min_sigma,
                self.texture_full_sigma,
                self.correlation_px,
            )
        lost |= random_holes(rng, h, w, self.holes_per_mpx, self.hole_radius_px)
        out = np.divide(fb, d, out=np.zeros_like(d), where=~lost)
        return out


def occlusion_shadow(z: np.ndarray, valid: np.ndarray, focal_baseline: float) -> np.ndarray:
    """``(H, W)`` bool: pixels of the (left, reference) view that the second imager,
    ``baseline`` to the right, cannot see. Pixel ``u`` is hidden when a pixel ``u' > u``
    has disparity ``d(u') - d(u) >= u' - u``, i.e. when ``max_{u'>u} (d - u')`` exceeds
    ``d(u) - u`` (by half a pixel); ``d = focal_baseline / z`` (0 where not ``valid``)."""
    w = z.shape[1]
    disparity = np.divide(np.float32(focal_baseline), z, out=np.zeros_like(z), where=valid)
    g = disparity - np.arange(w, dtype=np.float32)[None, :]
    g_right = np.empty_like(g)  # max over the pixels strictly to the right
    g_right[:, :-1] = np.maximum.accumulate(g[:, :0:-1], axis=1)[:, ::-1]
    g_right[:, -1] = -1e9
    return g_right > g + np.float32(0.5)


def flying_pixels(
    z: np.ndarray, valid: np.ndarray, step_m: float, step_rel: float, prob: float, rng: np.random.Generator
) -> None:
    """On depth edges (a 3x3 step above ``max(step_m, step_rel * z)``), give a pixel with
    probability ``prob`` a random depth between its nearest and farthest neighbour, in
    place on ``(H, W)`` float32 ``z`` (0 where not ``valid``)."""
    box = np.ones((3, 3), np.uint8)
    z_max = cv2.dilate(z, box)
    z_min = cv2.erode(np.where(valid, z, np.float32(1e3)), box)
    step = z_max - z_min > step_m
    if step_rel > 0:
        step &= z_max - z_min > np.float32(step_rel) * z_min
    edge = np.flatnonzero(valid & step & (z_min < 1e3))
    draw = rng.random((2, edge.size), dtype=np.float32)
    fly = edge[draw[0] < prob]
    mix = draw[1][draw[0] < prob]
    zf = z.reshape(-1)
    zf[fly] = z_min.reshape(-1)[fly] + mix * (z_max.reshape(-1)[fly] - z_min.reshape(-1)[fly])


def correlated_unit_noise(
    rng: np.random.Generator, h: int, w: int, correlated_fraction: float, cell_px: int
) -> np.ndarray:
    """``(H, W)`` float32 noise of standard deviation ~1: a white part (variance
    ``1 - correlated_fraction``) plus a smooth part, bilinearly interpolated from iid
    cells of ``cell_px`` (stereo matching errors come in blobs, not per pixel)."""
    white = unit_noise(rng, h * w).reshape(h, w)
    cell = max(1, int(cell_px))
    coarse = rng.standard_normal((h // cell + 2, w // cell + 2), dtype=np.float32)
    # bilinear interpolation keeps (2/3)^2 of the variance of iid cells: scale back up
    smooth = cv2.resize(coarse, (w + 2 * cell, h + 2 * cell), interpolation=cv2.INTER_LINEAR)
    f = correlated_fraction
    noise = np.float32(np.sqrt(1.0 - f)) * white
    noise += np.float32(1.5 * np.sqrt(f)) * smooth[cell : cell + h, cell : cell + w]
    return noise


def random_holes(
    rng: np.random.Generator, h: int, w: int, per_mpx: float, radius_px: tuple[float, float]
) -> np.ndarray:
    """``(H, W)`` bool mask of a Poisson number (``per_mpx`` per megapixel) of small
    disks of radius uniform in ``radius_px``."""
    holes = np.zeros((h, w), np.uint8)
    n_holes = rng.poisson(per_mpx * h * w / 1e6)
    centres = rng.uniform((0, 0), (w, h), size=(n_holes, 2))
    radii = rng.uniform(*radius_px, size=n_holes)
    for (cu, cv), r in zip(centres, radii, strict=True):
        cv2.circle(holes, (int(cu), int(cv)), max(1, round(r)), 1, thickness=-1)
    return holes > 0


def low_texture(
    color: np.ndarray,
    rng: np.random.Generator,
    window_px: int,
    min_sigma: float,
    full_sigma: float,
    cell_px: int,
) -> np.ndarray:
    """``(H, W)`` bool: where stereo matching fails for lack of texture. The local
    standard deviation of the grey (luma) ``(H, W, 3)`` RGB image over ``window_px``
    squares (8-bit levels) sets a failure probability, 1 below ``min_sigma`` falling to 0
    at ``full_sigma``; one uniform draw per cell of ``cell_px`` decides, so holes are
    blobs."""
    h, w = color.shape[:2]
    grey = cv2.cvtColor(np.ascontiguousarray(color, dtype=np.float32), cv2.COLOR_RGB2GRAY)
    k = (int(window_px), int(window_px))
    var = cv2.blur(grey * grey, k)
    mean = cv2.blur(grey, k)
    var -= mean * mean
    # fail where std < full - u (full - min), u uniform per cell: compare variances
    cell = max(1, int(cell_px))
    u = rng.random((h // cell + 1, w // cell + 1), dtype=np.float32)
    limit = np.float32(full_sigma) - u * np.float32(full_sigma - min_sigma)
    limit *= limit
    limit = cv2.resize(limit, (limit.shape[1] * cell, limit.shape[0] * cell), interpolation=cv2.INTER_NEAREST)
    return var < limit[:h, :w]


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
        depth_noise, color_noise: the noise models (a depth model's ``apply`` takes the
            true depth, the focal length of the mode, the generator and the noise-free
            colour render).
        frame_id: default name of the colour optical frame.
    """

    name: str
    model: str
    modes: Mapping[tuple[int, int], Intrinsics]
    depth_scale: float
    min_depth_m: float
    max_depth_m: float
    depth_noise: StereoDepthNoise | DisparityDepthNoise = field(default_factory=StereoDepthNoise)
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
        z = self.depth_noise.apply(depth_m, focal, rng, color)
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


def _zed2i() -> SensorModel:
    # Rectified left image of a ZED 2i (2.1 mm lens, 2 um pixels): the SDK hands out
    # undistorted images, so the distortion model is "none". HD720 is the sensor binned
    # 2x and VGA 4x, hence half and a quarter of the 2K focal length.
    return SensorModel(
        name="zed2i",
        model="sim-zed2i",
        modes=MappingProxyType(
            {
                (2208, 1242): Intrinsics(2208, 1242, 1059.62, 1059.36, 1101.87, 622.36),
                (1280, 720): Intrinsics(1280, 720, 529.81, 529.68, 639.94, 361.18),
                (672, 376): Intrinsics(672, 376, 264.91, 264.84, 335.47, 188.59),
            }
        ),
        depth_scale=1e-3,
        min_depth_m=0.3,
        max_depth_m=20.0,
        depth_noise=DisparityDepthNoise(baseline_m=0.12, disparity_sigma_px=0.15, holes_per_mpx=8.0),
        color_noise=ColorNoise(read_sigma=2.0, gain=0.03),
        frame_id="zed2i_left_camera_optical_frame",
    )


def _oakd() -> SensorModel:
    # Depth aligned to the colour camera (IMX378): 1280x720 is its 1080P stream scaled
    # by 2/3 (HFOV ~65 deg), 640x400 the full sensor cropped to 16:10 and scaled. Stereo
    # runs on the OV9282 pair, 7.5 cm apart, with 3 fractional disparity bits and
    # extended disparity (190 px search range); the disparity error is modelled in
    # pixels of the output mode. The OAK-D Pro's IR dot projector would fill most
    # low-texture holes indoors; in sunlight it does not, which is what is modelled.
    return SensorModel(
        name="oakd",
        model="sim-oakd",
        modes=MappingProxyType(
            {
                (1280, 720): Intrinsics(1280, 720, 998.27, 997.91, 641.39, 359.12),
                (640, 400): Intrinsics(640, 400, 485.63, 485.37, 321.06, 201.48),
            }
        ),
        depth_scale=1e-3,
        min_depth_m=0.2,
        max_depth_m=12.0,
        depth_noise=DisparityDepthNoise(
            baseline_m=0.075,
            disparity_sigma_px=0.1,
            subpixel_levels=8,
            max_disparity_px=190.0,
            holes_per_mpx=15.0,
        ),
        color_noise=ColorNoise(read_sigma=2.5, gain=0.04),
        frame_id="oak_rgb_camera_optical_frame",
    )


def sensor_models() -> Mapping[str, SensorModel]:
    """Every sensor model by config name (read-only)."""
    return MappingProxyType({"d405": _d405(), "zed2i": _zed2i(), "oakd": _oakd()})
