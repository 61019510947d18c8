"""Sensor models: each camera's modes, depth unit, range and noise behave like the
camera it stands for.

The noise is measured where it can be predicted: on one big flat quad facing the
camera, built here as a tiny :class:`~sim_drivers.scene.Scene` and ray-cast by the
real renderer, at two distances. A checkered quad has texture for passive stereo to
match; a plain one has none.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_drivers.camera import SimCamera
from sim_drivers.paths import look_at
from sim_drivers.render import Renderer
from sim_drivers.scene import Material, Mesh, Part, Scene
from sim_drivers.sensors import DisparityDepthNoise, sensor_models


def quad_scene(size_m: float, tile_m: float | None) -> Scene:
    """A ``size_m`` square in the plane z = 0 facing up, checkered in ``tile_m`` tiles of
    two greys (None: one plain grey)."""
    if tile_m is None:
        h = size_m / 2
        v = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
        meshes = [Mesh(v, [[0, 1, 2], [0, 2, 3]], Part.SOIL, Material((0.4, 0.4, 0.4)))]
        return Scene("quad", 0, meshes, [], light_dir=np.array([0.0, 0.0, 1.0]))
    n = round(size_m / tile_m)
    edges = np.linspace(-size_m / 2, size_m / 2, n + 1)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    meshes = []
    for parity, grey in ((0, 0.25), (1, 0.6)):
        sel = (i + j) % 2 == parity
        a, b = i[sel], j[sel]
        corners = [(a, b), (a + 1, b), (a + 1, b + 1), (a, b + 1)]
        v = np.stack([np.stack([edges[x], edges[y], np.zeros(len(a))], -1) for x, y in corners], 1)
        k = 4 * np.arange(len(a))[:, None]
        t = np.concatenate([k + [0, 1, 2], k + [0, 2, 3]])
        meshes.append(Mesh(v.reshape(-1, 3), t, Part.SOIL, Material((grey, grey, grey))))
    return Scene("quad", 0, meshes, [], light_dir=np.array([0.0, 0.0, 1.0]))


@pytest.fixture(scope="module")
def checkered() -> Renderer:
    return Renderer(quad_scene(2.4, 0.0125))


def depth_error_std(
    renderer: Renderer, sensor: str, mode: tuple[int, int], z_m: float
) -> tuple[float, float]:
    """(standard deviation of measured - true depth over the measured pixels, the share
    of quad pixels measured), the camera ``z_m`` above the quad looking straight down."""
    model = sensor_models()[sensor]
    K = model.intrinsics(*mode)
    b = renderer.render(K, look_at([0.0, 0.0, z_m], [0.0, 0.0, 0.0]))
    _, depth = model.measure(b.depth_m, b.color, np.random.default_rng(7))
    on_quad = np.isfinite(b.depth_m)
    ok = on_quad & (depth > 0)
    err = depth[ok] * model.depth_scale - b.depth_m[ok]
    return (float(err.std()) if err.size else math.nan), float(ok.sum() / on_quad.sum())


# --------------------------------------------------------------------------- modes


def test_every_model_has_float_intrinsics_per_mode_near_the_image_centre():
    for name, model in sensor_models().items():
        assert model.depth_scale > 0 and 0 < model.min_depth_m < model.max_depth_m
        for (w, h), K in model.modes.items():
            assert (K.width, K.height) == (w, h), name
            assert all(isinstance(v, float) for v in (K.fx, K.fy, K.cx, K.cy)), name
            assert K.fy == pytest.approx(K.fx, rel=0.005), name
            assert abs(K.cx - (w - 1) / 2) < 0.02 * w and abs(K.cy - (h - 1) / 2) < 0.02 * h, name


def test_zed2i_modes_are_its_2k_sensor_full_and_binned():
    zed = sensor_models()["zed2i"]
    assert set(zed.modes) == {(2208, 1242), (1280, 720), (672, 376)}
    k2 = zed.intrinsics(2208, 1242)
    assert k2.fx == pytest.approx(1060, abs=10)  # 2.1 mm lens, 2 um pixels
    assert 85 < math.degrees(2 * math.atan(k2.width / 2 / k2.fx)) < 110  # wide-angle
    assert zed.intrinsics(1280, 720).fx == pytest.approx(k2.fx / 2, rel=0.01)
    assert zed.intrinsics(672, 376).fx == pytest.approx(k2.fx / 4, rel=0.01)
    assert zed.depth_scale == 1e-3 and (zed.min_depth_m, zed.max_depth_m) == (0.3, 20.0)
    assert isinstance(zed.depth_noise, DisparityDepthNoise) and zed.depth_noise.baseline_m == 0.12


def test_oakd_modes_range_and_baseline():
    oak = sensor_models()["oakd"]
    assert set(oak.modes) == {(1280, 720), (640, 400)}
    for K in oak.modes.values():
        assert 60 < math.degrees(2 * math.atan(K.width / 2 / K.fx)) < 75  # the colour camera's HFOV
    assert oak.depth_scale == 1e-3 and (oak.min_depth_m, oak.max_depth_m) == (0.2, 12.0)
    assert oak.depth_noise.baseline_m == 0.075 and oak.depth_noise.subpixel_levels == 8


@pytest.mark.parametrize(
    ("sensor", "mode", "model", "frame_id"),
    [
        ("d405", (424, 240), "sim-d405", "d405_color_optical_frame"),
        ("zed2i", (672, 376), "sim-zed2i", "zed2i_left_camera_optical_frame"),
        ("oakd", (640, 400), "sim-oakd", "oak_rgb_camera_optical_frame"),
    ],
)
def test_a_sim_camera_reports_its_sensor_model_and_frame_id(sensor, mode, model, frame_id):
    scene = {"n_shoots": 2, "n_old_leaves": 20, "n_branches": 2}
    cam = SimCamera(sensor=sensor, width=mode[0], height=mode[1], realtime=False, scene=scene)
    info = cam.info()
    assert info["model"] == model and info["sensor"] == sensor and info["frame_id"] == frame_id
    assert info["depth_scale"] == sensor_models()[sensor].depth_scale
    frame = cam.frame_at(0)
    assert frame.frame_id == frame_id and frame.depth_scale == info["depth_scale"]
    assert frame.color.shape == (mode[1], mode[0], 3)


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize(("sensor", "mode"), [("zed2i", (672, 376)), ("oakd", (640, 400))])
def test_stereo_depth_noise_grows_with_z_squared_as_disparity_noise_predicts(checkered, sensor, mode):
    model = sensor_models()[sensor]
    noise = model.depth_noise
    fx = model.intrinsics(*mode).fx
    # the disparity lattice adds a uniform error of 1 / levels px: variance 1 / (12 levels^2)
    quant = 1.0 / (12 * noise.subpixel_levels**2) if noise.subpixel_levels else 0.0
    sigma_d = math.sqrt(noise.disparity_sigma_px**2 + quant)
    measured = {}
    for z in (1.0, 2.0):
        std, share = depth_error_std(checkered, sensor, mode, z)
        assert share > 0.8, f"{sensor} at {z} m: only {share:.0%} of the textured quad measured"
        predicted = z**2 * sigma_d / (fx * noise.baseline_m)
        assert std == pytest.approx(predicted, rel=0.15), f"{sensor} at {z} m"
        measured[z] = std
    assert 3.4 < measured[2.0] / measured[1.0] < 4.6  # twice as far: four times the error


def test_d405_noise_follows_its_z_squared_law_on_the_plane(checkered):
    d405 = sensor_models()["d405"]
    for z in (0.15, 0.4):
        std, share = depth_error_std(checkered, "d405", (424, 240), z)
        assert share > 0.9
        assert std == pytest.approx(float(d405.depth_noise.sigma_m(z)), rel=0.15)


def test_passive_stereo_finds_nothing_to_match_on_a_plain_surface():
    plain = Renderer(quad_scene(2.4, None))
    _, zed_share = depth_error_std(plain, "zed2i", (672, 376), 1.0)
    _, oak_share = depth_error_std(plain, "oakd", (640, 400), 1.0)
    assert zed_share < 0.05 and oak_share < 0.05
    _, d405_share = depth_error_std(plain, "d405", (424, 240), 0.3)  # active: no texture needed
    assert d405_share > 0.9


def test_measured_depth_is_gated_to_the_valid_range():
    rng = np.random.default_rng(3)
    for name, mode in (("zed2i", (672, 376)), ("oakd", (640, 400))):
        model = sensor_models()[name]
        w, h = mode
        true = np.tile(np.geomspace(0.05, 3 * model.max_depth_m, w, dtype=np.float32), (h, 1))
        texture = rng.uniform(40, 200, (h, w, 3)).astype(np.float32)
        _, depth = model.measure(true, texture, rng)
        m = depth * model.depth_scale
        valid = depth > 0
        assert np.all((m[valid] >= model.min_depth_m - 1e-9) & (m[valid] <= model.max_depth_m + 1e-9)), name
        assert not valid[true < 0.8 * model.min_depth_m].any(), name
        assert not valid[true > 2.5 * model.max_depth_m].any(), name
        mid = (true > 2 * model.min_depth_m) & (true < 0.3 * model.max_depth_m)
        assert valid[mid].mean() > 0.9, name


def test_depth_is_quantised_to_its_unit_and_oak_disparity_to_eighth_pixels():
    rng = np.random.default_rng(5)
    oak, zed = sensor_models()["oakd"], sensor_models()["zed2i"]
    w, h = 640, 400
    true = np.tile(np.linspace(3.0, 8.0, 672, dtype=np.float32), (h, 1))
    texture = rng.uniform(40, 200, (h, 672, 3)).astype(np.float32)
    _, depth = oak.measure(true[:, :w], np.ascontiguousarray(texture[:, :w]), rng)
    assert depth.dtype == np.uint16
    z = depth[depth > 0].astype(np.float64) * oak.depth_scale
    fb = oak.intrinsics(w, h).fx * oak.depth_noise.baseline_m
    steps = fb / z * oak.depth_noise.subpixel_levels  # disparity in 1/8 px
    # up to the 1 mm depth unit, every depth sits on the disparity lattice
    tolerance = fb / z**2 * 0.5e-3 * oak.depth_noise.subpixel_levels + 1e-6
    assert np.all(np.abs(steps - np.rint(steps)) <= tolerance)
    assert len(np.unique(depth[depth > 0])) < 200  # a few hundred lattice steps between 3 and 8 m
    # the ZED's depth is continuous: many levels
    _, zdepth = zed.measure(true[:376, :], np.ascontiguousarray(texture[:376, :]), rng)
    assert len(np.unique(zdepth[zdepth > 0])) > 1000
