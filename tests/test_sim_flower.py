"""The simulated flower bench: its ground truth is true, whichever way it is looked at.

Plucking points are checked against the stem meshes they name (inside the tube, on its
centre line, h below the top along the axis), top centres against the heads (on their
surface, first along the axis, and where the camera sees them at their depth, in the
noise-free and the measured depth), diameters and heights against the seed's ranges
and its Table 4, instance masks against an independent Open3D cast; frames against
themselves for determinism.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest

import drivers
from sim_drivers import flower
from sim_drivers.camera import SimCamera
from sim_drivers.flower import (
    FLOWER_PARTS,
    HEAD_PARTS,
    SPECIES,
    TABLE4,
    FlowerSceneParams,
    build_flower_scene,
)
from sim_drivers.render import Renderer
from sim_drivers.scene import Part
from sim_drivers.snapshot import snapshot

SMALL_BENCH = {"bench_length_m": 0.6, "bench_width_m": 0.5, "leaves_per_pot": 8}


@pytest.fixture(scope="module")
def cam():
    with SimCamera(name="flower_cam", profile="flower", seed=5, realtime=False) as c:
        yield c


@pytest.fixture(scope="module")
def frame(cam):
    return cam.read()


@pytest.fixture(scope="module")
def truth(cam, frame):
    return cam.ground_truth(frame.seq)


@pytest.fixture(scope="module")
def scenes(cam):
    """The camera's scene and two more default benches: ~230 flowers to count."""
    return [cam.scene, build_flower_scene(6), build_flower_scene(7)]


def raycasting(meshes) -> o3d.t.geometry.RaycastingScene:
    rc = o3d.t.geometry.RaycastingScene()
    for m in meshes:
        rc.add_triangles(
            o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32))
        )
    return rc


def perpendiculars(axis: np.ndarray, n: int) -> np.ndarray:
    """``(n, 3)`` unit vectors perpendicular to unit ``axis``, evenly round it."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = ref - (ref @ axis) * axis
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    ang = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * w


def window(uv: np.ndarray, r: int) -> tuple[slice, slice]:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return slice(max(v - r, 0), v + r + 1), slice(max(u - r, 0), u + r + 1)


def in_image(uv: np.ndarray, K, margin: int = 3) -> bool:
    return margin <= uv[0] < K.width - margin and margin <= uv[1] < K.height - margin


def unoccluded_tops(truth):
    """Flowers whose top centre is in the image with nothing nearer around it."""
    for t in truth.targets:
        if in_image(t.uv_top, truth.intrinsics) and not (
            np.nanmin(truth.depth_m[window(t.uv_top, 1)]) < t.camera.top[2] - 0.002
        ):
            yield t


# --------------------------------------------------------------------------- geometry of every flower


def test_plucking_point_is_on_the_stem_h_below_the_top_along_the_axis(scenes):
    for scene in scenes:
        for g in scene.targets:
            top, pp, axis = g.points.top, g.points.plucking_point, g.points.axis
            assert np.linalg.norm(axis) == pytest.approx(1.0)
            assert np.linalg.norm(pp - top) == pytest.approx(g.height_m, abs=1e-9)
            assert np.allclose(pp, top + g.height_m * axis)
            stem = scene.meshes[g.stem_mesh]
            assert stem.part_id == Part.STEM
            rc = raycasting([stem])
            r = g.stem_radius_m
            # inside the tube: its wall is a stem radius away (an octagon's flats: 0.92 r)
            dist = rc.compute_distance(o3d.core.Tensor(pp[None].astype(np.float32))).numpy()[0]
            assert 0.85 * r <= dist <= 1.001 * r, f"flower {g.instance_id}: {dist / r:.2f} r"
            # on its centre line: rays across the axis meet the wall at r in every direction
            dirs = perpendiculars(axis, 8)
            rays = np.hstack([np.repeat(pp[None], 8, 0), dirs]).astype(np.float32)
            t_hit = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            assert np.all(np.abs(t_hit - r) < 0.1 * r), f"flower {g.instance_id}"
            # and running along the axis through it
            along = (stem.vertices - top) @ axis
            assert along.min() < g.height_m - 0.001 < g.height_m + 0.003 < along.max()
            # the whole flower (head and calyx) is above the cut
            for m in scene.meshes:
                if m.instance_id == g.instance_id:
                    assert np.max((m.vertices - top) @ axis) < g.height_m


def test_top_centre_is_where_the_axis_leaves_the_head(scenes):
    for scene in scenes:
        for g in scene.targets:
            top, axis = g.points.top, g.points.axis
            head = raycasting([scene.meshes[i] for i in g.head_meshes])
            assert all(scene.meshes[i].part_id in HEAD_PARTS for i in g.head_meshes)
            assert head.compute_distance(o3d.core.Tensor(top[None].astype(np.float32))).numpy()[0] < 1e-6
            # rays along the axis from above, 0.2 mm beside it, meet the head first at the top
            start = top - 0.05 * axis + 0.0002 * perpendiculars(axis, 4)
            rays = np.hstack([start, np.repeat(axis[None], 4, 0)]).astype(np.float32)
            t_hit = head.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
            assert np.all(np.abs(t_hit - 0.05) < 3e-4), f"flower {g.instance_id}: {t_hit - 0.05}"


def test_diameter_is_the_width_of_the_head_about_its_axis(scenes):
    for scene in scenes:
        for g in scene.targets:
            v = np.concatenate([scene.meshes[i].vertices for i in g.head_meshes]) - g.points.top
            radial = np.linalg.norm(v - np.outer(v @ g.points.axis, g.points.axis), axis=1)
            assert 2 * radial.max() == pytest.approx(g.diameter_m, abs=1e-7)
            if g.ripe:
                assert g.diameter_m == pytest.approx(g.diameter_full_m)
            else:
                assert g.diameter_m < 0.5 * g.diameter_full_m  # a closed bud


def test_diameters_follow_the_seeds_ranges(scenes):
    d = {
        s: np.array([g.diameter_m for sc in scenes for g in sc.targets if g.ripe and g.species == s]) * 1e3
        for s in SPECIES
    }
    assert all(len(v) >= 25 for v in d.values())
    assert d["marigold"].min() >= 28.0 and d["marigold"].max() <= 44.0
    assert np.mean(d["marigold"]) == pytest.approx(36.0, abs=2.0)  # the seed's average
    assert d["snapdragon"].min() >= 22.0 and d["snapdragon"].max() <= 34.0
    assert np.mean(d["snapdragon"]) == pytest.approx(28.0, abs=1.5)
    assert d["pansy"].min() >= 25.0 and d["pansy"].max() <= 60.0  # "reaching up to 60 mm"
    assert np.mean(d["pansy"]) > np.median(d["pansy"])  # a long right tail (two varieties)
    assert np.mean(d["pansy"]) > np.mean(d["marigold"]) > np.mean(d["snapdragon"])


def test_heights_follow_table4_plus_clipped_scatter(scenes):
    p = FlowerSceneParams()
    for species in SPECIES:
        ripe = [g for sc in scenes for g in sc.targets if g.ripe and g.species == species]
        d_mm = np.array([g.diameter_m for g in ripe]) * 1e3
        h_mm = np.array([g.height_m for g in ripe]) * 1e3
        sigma = getattr(p, f"{species}_h_sigma_mm")
        residual = h_mm - TABLE4[species].fit_mm(d_mm)
        assert np.all(np.abs(residual) <= p.h_clip_sigma * sigma + 1e-9)
        assert abs(np.mean(residual)) < 0.5 * sigma
        assert 0.5 * sigma < np.std(residual) < 1.2 * sigma
        # the seed's upper boundary is meant to over-estimate h for >= 85 % of flowers
        assert np.mean(h_mm < TABLE4[species].upper_mm(d_mm)) >= 0.85
    assert TABLE4["marigold"].fit_mm(36.0) == pytest.approx(0.66 * 36 + 7.10)
    assert TABLE4["pansy"].upper_mm(50.0) == pytest.approx(0.36 * 50 + 43.20)


def test_snapdragons_lean_while_marigolds_and_pansies_stand_upright(scenes):
    tilt = {
        s: np.array([g.tilt_deg for sc in scenes for g in sc.targets if g.ripe and g.species == s])
        for s in SPECIES
    }
    assert np.all(tilt["marigold"] <= 18.0 + 1e-6) and np.all(tilt["pansy"] <= 28.0 + 1e-6)
    assert np.mean(tilt["marigold"]) < 15.0 and np.mean(tilt["pansy"]) < 20.0
    assert np.mean(tilt["snapdragon"]) > 30.0
    for sc in scenes:  # every axis points down its stem, below the horizontal
        assert all(g.points.axis[2] < 0 for g in sc.targets)


@pytest.mark.parametrize("density", [3.0, 45.0, 50.0])
def test_flower_density_is_within_the_seeds_3_to_50_per_m2(density):
    p = FlowerSceneParams(flowers_per_m2=density)
    scene = build_flower_scene(1, p)
    per_m2 = len(scene.targets) / (p.bench_length_m * p.bench_width_m)
    assert 3.0 <= per_m2 <= 50.0
    assert per_m2 == pytest.approx(
        density, abs=max(0.1 * density, 1.0 / (p.bench_length_m * p.bench_width_m))
    )
    n_unripe = sum(not g.ripe for g in scene.targets)
    assert n_unripe == pytest.approx(p.unripe_fraction * len(scene.targets), abs=2)


def test_scene_has_every_species_in_blocks_of_pots(scenes):
    for sc in scenes:
        assert {g.species for g in sc.targets} == set(SPECIES)
        assert [g.instance_id for g in sc.targets] == list(range(1, len(sc.targets) + 1))
    only = build_flower_scene(2, FlowerSceneParams(snapdragon_share=0.0, pansy_share=0.0, **SMALL_BENCH))
    assert {g.species for g in only.targets} == {"marigold"}


# --------------------------------------------------------------------------- the frame and its truth


def test_flower_frame_has_the_d405_layout_and_the_bench_fills_it(cam, frame, truth):
    assert frame.color.shape == (480, 848, 3) and frame.depth.shape == (480, 848)
    assert frame.T_world_camera[2, 2] < -0.8  # looking down at the bench
    assert cam.info()["profile"] == "flower"
    assert np.count_nonzero(frame.depth) > 0.5 * frame.depth.size
    categories = np.array([m.category for m in cam.scene.meshes])
    hit = cam.renderer.render(cam.intrinsics, truth.T_world_camera).mesh_index
    assert np.all(hit >= 0) and not np.any(categories[hit] == "floor")


def test_a_zed2i_08_m_above_sees_only_bench_pots_and_plants():
    """The 2.1 mm ZED 2i from 0.8 m, straight down as on the seed's cart, over the
    wider bench its footprint needs (the documented config)."""
    scene = {"bench_length_m": 2.6, "bench_width_m": 1.5, "leaves_per_pot": 12, "flowers_per_m2": 20.0}
    c = SimCamera(
        profile="flower",
        sensor="zed2i",
        width=672,
        height=376,
        camera_height_m=0.8,
        tilt_deg=0.0,
        realtime=False,
        scene=scene,
    )
    buffers = c.renderer.render(c.intrinsics, c.path(0))
    categories = np.array([m.category for m in c.scene.meshes])
    hit = buffers.mesh_index
    assert np.mean((hit < 0) | (categories[np.maximum(hit, 0)] == "floor")) < 0.005
    assert np.mean(buffers.instance_ids > 0) > 0.002  # flowers among them


def test_masks_and_depth_match_an_independent_cast(cam, truth):
    scene = cam.scene
    rc = raycasting(scene.meshes)
    K, T = truth.intrinsics, truth.T_world_camera
    u, v = np.meshgrid(np.arange(K.width), np.arange(K.height))
    d_cam = np.stack([(u - K.cx) / K.fx, (v - K.cy) / K.fy, np.ones_like(u, dtype=float)], axis=-1)
    rays = np.concatenate([np.broadcast_to(T[:3, 3], d_cam.shape), d_cam @ T[:3, :3].T], axis=-1)
    hit = rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    ok = gid != o3d.t.geometry.RaycastingScene.INVALID_ID
    instance = np.zeros(gid.shape, np.int32)
    part = np.zeros(gid.shape, np.uint8)
    instance[ok] = np.array([m.instance_id for m in scene.meshes])[gid[ok]]
    part[ok] = np.array([int(m.part_id) for m in scene.meshes])[gid[ok]]
    assert np.mean(instance == truth.instance_ids) > 0.999
    assert np.mean(part == truth.part_ids) > 0.999
    assert np.array_equal(ok, np.isfinite(truth.depth_m))
    assert np.mean(np.abs(hit["t_hit"].numpy()[ok] - truth.depth_m[ok]) < 1e-5) > 0.999
    # back-projected pixels lie on the surfaces
    sample = np.flatnonzero(ok.ravel())[::797]
    z = truth.depth_m.ravel()[sample]
    p_world = (d_cam.reshape(-1, 3)[sample] * z[:, None]) @ T[:3, :3].T + T[:3, 3]
    assert np.max(rc.compute_distance(o3d.core.Tensor(p_world.astype(np.float32))).numpy()) < 1e-4


def test_instance_masks_are_the_flowers_heads_and_calyces(truth):
    flower_part = np.isin(truth.part_ids, [int(p) for p in FLOWER_PARTS])
    assert np.all(flower_part[truth.instance_ids > 0])
    # petals, centres and calyces belong to a flower (closed buds of a spike's tip do not)
    assert np.all(
        truth.instance_ids[np.isin(truth.part_ids, [Part.PETAL, Part.FLOWER_CENTRE, Part.CALYX])] > 0
    )
    n = len(truth.targets)
    assert [t.instance_id for t in truth.targets] == list(range(1, n + 1))
    seen = 0
    for t in truth.targets:
        mask = truth.instance_ids == t.instance_id
        assert t.n_visible_px == mask.sum()
        assert t.visible_px["calyx"] == np.count_nonzero(mask & (truth.part_ids == Part.CALYX))
        assert t.head_silhouette_px >= t.visible_px["head"]
        if mask.any():
            rows, cols = np.nonzero(mask)
            assert t.box_xyxy == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
            seen += 1
        else:
            assert t.box_xyxy is None
    assert seen >= 8


def test_only_ripe_flowers_seen_enough_are_targets(truth):
    for t in truth.targets:
        if not t.ripe or t.n_visible_px < flower.FlowerLabelRules().min_visible_px:
            assert t.class_name is None
        else:
            assert t.class_name == t.species
    labelled = truth.labelled()
    assert labelled and all(t.ripe for t in labelled)
    assert {t.class_name for t in labelled} == set(SPECIES)
    assert any(not t.ripe and t.n_visible_px >= 30 for t in truth.targets)  # unripe, seen, no class


def test_poses_agree_in_world_camera_and_image(truth):
    T, K = truth.T_world_camera, truth.intrinsics
    for t in truth.targets:
        for name in ("top", "plucking_point"):
            world, camera = getattr(t.world, name), getattr(t.camera, name)
            assert np.allclose(T[:3, :3] @ camera + T[:3, 3], world)
        assert np.allclose(T[:3, :3] @ t.camera.axis, t.world.axis)
        for uv, p in ((t.uv_top, t.camera.top), (t.uv_plucking, t.camera.plucking_point)):
            assert np.allclose(uv, [K.fx * p[0] / p[2] + K.cx, K.fy * p[1] / p[2] + K.cy])
        assert np.linalg.norm(t.camera.plucking_point - t.camera.top) == pytest.approx(t.height_m)


def test_top_centre_projects_onto_its_own_flower_at_its_depth(truth):
    checked = 0
    for t in unoccluded_tops(truth):
        win = window(t.uv_top, 2)
        own = truth.instance_ids[win] == t.instance_id
        assert own.any(), f"flower {t.instance_id}: no pixel of its own at its top"
        assert np.min(np.abs(truth.depth_m[win][own] - t.camera.top[2])) < 0.0015, f"flower {t.instance_id}"
        checked += 1
    assert checked >= 6


def test_measured_depth_at_the_top_back_projects_onto_the_flower_within_sensor_noise(cam, truth, frame):
    """The D405 reading at the top centre's pixel, back-projected, lies on that flower's
    head within a few sigmas of its depth noise (~0.5 mm at 0.3 m), about a pixel from
    the top centre."""
    K, checked = truth.intrinsics, 0
    measured = frame.depth_m()
    noise = cam.sensor.depth_noise
    for t in unoccluded_tops(truth):
        u, v = (int(round(c)) for c in t.uv_top)
        z_true = truth.depth_m[v - 1 : v + 2, u - 1 : u + 2]
        if truth.instance_ids[v, u] != t.instance_id or not np.isfinite(measured[v, u]):
            continue  # the pixel centre falls just beside it, or a hole, or a stereo shadow
        if np.nanmax(z_true) - np.nanmin(z_true) > noise.edge_step_m:
            continue  # a depth edge, where the sensor makes flying pixels
        z = measured[v, u]
        p_cam = np.array([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z])
        p_world = truth.T_world_camera[:3, :3] @ p_cam + truth.T_world_camera[:3, 3]
        head = raycasting([cam.scene.meshes[i] for i in cam.scene.targets[t.instance_id - 1].head_meshes])
        off = head.compute_distance(o3d.core.Tensor(p_world[None].astype(np.float32))).numpy()[0]
        sigma = noise.sigma_m(t.camera.top[2])
        assert off < 5 * sigma + 1e-4, f"flower {t.instance_id}: {off * 1e3:.2f} mm off its head"
        pixel_m = t.camera.top[2] / K.fx
        assert np.linalg.norm(p_cam - t.camera.top) < 2 * pixel_m + 5 * sigma, f"flower {t.instance_id}"
        checked += 1
    assert checked >= 5


# --------------------------------------------------------------------------- determinism and config


def small_camera(**kw) -> SimCamera:
    args = {"profile": "flower", "realtime": False, "width": 424, "height": 240, "scene": SMALL_BENCH, **kw}
    return SimCamera(**args)


def test_same_seed_gives_byte_identical_frames_and_another_seed_differs():
    a, b, c = small_camera(seed=11), small_camera(seed=11), small_camera(seed=12)
    fa, fb, fc = a.frame_at(0), b.frame_at(0), c.frame_at(0)
    assert fa.color.tobytes() == fb.color.tobytes() and fa.depth.tobytes() == fb.depth.tobytes()
    assert a.ground_truth(0).instance_ids.tobytes() == b.ground_truth(0).instance_ids.tobytes()
    assert fa.color.tobytes() != fc.color.tobytes()
    pa = np.array([g.points.top for g in a.scene.targets])
    pc = np.array([g.points.top for g in c.scene.targets])
    assert pa.shape != pc.shape or not np.allclose(pa, pc)


@pytest.mark.parametrize(
    ("scene", "field"),
    [
        ({"flowers_per_m2": 60}, "camera.scene.flowers_per_m2"),
        ({"flowers_per_m2": 2.5}, "camera.scene.flowers_per_m2"),
        ({"marigold_diameter_mm": [44, 28]}, "camera.scene.marigold_diameter_mm"),
        ({"pansy_diameter_mm": [25, "60"]}, "camera.scene.pansy_diameter_mm"),
        ({"unripe_fraction": True}, "camera.scene.unripe_fraction"),
        ({"patch_pots": 1.5}, "camera.scene.patch_pots"),
        ({"pot_size_m": 0.2}, "camera.scene.pot_size_m"),
        ({"snapdragon_tilt_deg": [10, 40]}, "camera.scene.snapdragon_tilt_deg"),
        ({"marigold_share": 0, "snapdragon_share": 0, "pansy_share": 0}, "camera.scene.marigold_share"),
        ({"n_shoots": 3}, "camera.scene.n_shoots"),
    ],
)
def test_bad_scene_config_raises_config_error_naming_the_field(scene, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("camera", {"type": "sim", "profile": "flower", "scene": scene})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")


def test_snapshot_draws_the_flower_truth(tmp_path):
    c = small_camera(seed=3)
    path = tmp_path / "flower.png"
    img = snapshot(c, 0, path)
    assert img.shape == (240, 3 * 424, 3)
    assert np.array_equal(cv2.imread(str(path))[..., ::-1], img)
    # the overlay panel differs from the colour panel where flowers are labelled
    truth = c.ground_truth(0)
    mask = truth.instance_ids > 0
    assert mask.any() and np.any(img[:, 2 * 424 :][mask] != img[:, :424][mask])


def test_renderer_counts_and_scene_size_stay_sane(cam):
    assert 50_000 <= cam.scene.n_triangles <= 150_000
    assert isinstance(cam.renderer, Renderer) and cam.renderer.n_triangles == cam.scene.n_triangles
