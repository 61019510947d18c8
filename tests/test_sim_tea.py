"""The simulated tea camera: frames look like a D405's, and its ground truth is true.

Ground truth is checked against the render it comes with (keypoints land on the
surfaces they name) and against an independent Open3D cast built here from the
scene's meshes; frames are checked for layout, range, noise and determinism.
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import open3d as o3d
import pytest

import drivers
from sim_drivers.camera import SimCamera
from sim_drivers.scene import Part
from sim_drivers.sensors import sensor_models
from sim_drivers.snapshot import snapshot
from sim_drivers.tea import CLASSES

SMALL_SCENE = {"n_shoots": 4, "n_old_leaves": 60, "n_branches": 5}
SHOOT_PARTS = (Part.STEM, Part.BUD, Part.LEAF)


@pytest.fixture(scope="module")
def cam():
    with SimCamera(name="tea_cam", seed=3, realtime=False) as c:
        yield c


@pytest.fixture(scope="module")
def frame(cam):
    return cam.read()


@pytest.fixture(scope="module")
def truth(cam, frame):
    return cam.ground_truth(frame.seq)


def small_camera(**kw) -> SimCamera:
    args = {"realtime": False, "width": 424, "height": 240, "scene": SMALL_SCENE, **kw}
    return SimCamera(**args)


def window(img: np.ndarray, uv: np.ndarray, r: int) -> tuple[slice, slice]:
    u, v = int(round(uv[0])), int(round(uv[1]))
    return slice(max(v - r, 0), v + r + 1), slice(max(u - r, 0), u + r + 1)


def in_image(uv: np.ndarray, K, margin: int = 3) -> bool:
    return margin <= uv[0] < K.width - margin and margin <= uv[1] < K.height - margin


# --------------------------------------------------------------------------- frame layout


def test_frame_has_the_d405_layout(cam, frame):
    K = frame.intrinsics
    assert frame.color.shape == (480, 848, 3) and frame.color.dtype == np.uint8
    assert frame.depth.shape == (480, 848) and frame.depth.dtype == np.uint16
    assert frame.depth_scale == 1e-4
    assert (K.width, K.height) == (848, 480)
    assert K.fx == pytest.approx(434, abs=2) and K.fy == pytest.approx(434, abs=2)
    assert K.cx == pytest.approx(424.5, abs=1) and K.cx != int(K.cx)
    assert K.cy == pytest.approx(240.5, abs=1) and K.cy != int(K.cy)
    assert frame.frame_id == "d405_color_optical_frame"
    assert frame.seq == 0 and frame.stamp_ns == 0
    assert frame.T_world_camera.shape == (4, 4)
    # looking down at the row: optical z points mostly along world -z
    assert frame.T_world_camera[2, 2] < -0.8
    assert np.count_nonzero(frame.depth) > 0.5 * frame.depth.size
    info = cam.info()
    assert info["type"] == "sim" and info["model"] == "sim-d405" and "3" in info["serial"]
    assert info["intrinsics"]["fx"] == K.fx and info["depth_scale"] == 1e-4 and info["profile"] == "tea"


def test_1280x720_mode_has_its_own_intrinsics():
    c = small_camera(width=1280, height=720)
    f = c.frame_at(0)
    assert f.color.shape == (720, 1280, 3) and f.depth.shape == (720, 1280)
    assert f.intrinsics.fx == pytest.approx(434 * 1.5, abs=3)


def test_sequence_numbers_and_device_stamps_follow_fps():
    with small_camera(fps=10.0) as c:
        frames = [c.read() for _ in range(3)]
    assert [f.seq for f in frames] == [0, 1, 2]
    assert [f.stamp_ns for f in frames] == [0, 100_000_000, 200_000_000]
    assert all(f.host_stamp_ns > 0 for f in frames)


def test_realtime_read_paces_to_fps_and_never_returns_a_frame_early():
    c = small_camera(fps=20.0, realtime=True)
    t_open = time.monotonic()
    with c:
        frames = [c.read() for _ in range(4)]
        elapsed = time.monotonic() - t_open
    seqs = [f.seq for f in frames]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))  # gaps = dropped frames
    assert elapsed >= seqs[-1] / 20.0 - 0.005  # frame n is not there before n / fps
    assert seqs[-1] <= elapsed * 20.0 + 1  # and the stream runs no faster than fps


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_byte_identical_frames_whatever_the_read_order():
    a, b = small_camera(seed=11), small_camera(seed=11)
    with a:
        fa = [a.read() for _ in range(2)]
    b.ground_truth(1)  # render frame 1 first, then 0: no effect on their content
    fb = [b.frame_at(0), b.frame_at(1)]
    for x, y in zip(fa, fb, strict=True):
        assert x.color.tobytes() == y.color.tobytes()
        assert x.depth.tobytes() == y.depth.tobytes()
        assert np.array_equal(x.T_world_camera, y.T_world_camera)
    assert fa[0].color.tobytes() != fa[1].color.tobytes()  # noise differs frame to frame


def test_different_seed_gives_a_different_scene_and_frames():
    a, b = small_camera(seed=11), small_camera(seed=12)
    fa, fb = a.frame_at(0), b.frame_at(0)
    assert fa.color.tobytes() != fb.color.tobytes()
    assert not np.allclose(a.scene.targets[0].keypoints.C, b.scene.targets[0].keypoints.C)


def test_ground_truth_of_a_read_frame_is_cached_and_a_rerender_agrees(cam, frame, truth):
    assert cam.ground_truth(frame.seq) is truth
    fresh = SimCamera(seed=3, realtime=False).ground_truth(frame.seq)
    assert np.array_equal(fresh.instance_ids, truth.instance_ids)
    assert np.array_equal(fresh.depth_m, truth.depth_m, equal_nan=True)
    assert [t.class_name for t in fresh.targets] == [t.class_name for t in truth.targets]


# --------------------------------------------------------------------------- ground truth


def test_ids_and_depth_match_an_independent_cast_of_the_scene(cam, truth):
    """One Open3D geometry per mesh, pixel-centre rays built here: the same ids and z."""
    scene = cam.scene
    rc = o3d.t.geometry.RaycastingScene()
    for m in scene.meshes:
        rc.add_triangles(
            o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32))
        )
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
    t_hit = hit["t_hit"].numpy()
    assert np.mean(np.abs(t_hit[ok] - truth.depth_m[ok]) < 1e-5) > 0.999  # edge-grazing rays may differ
    # z-depth: back-projected pixels lie on the surfaces
    sample = np.flatnonzero(ok.ravel())[::997]
    z = truth.depth_m.ravel()[sample]
    p_cam = d_cam.reshape(-1, 3)[sample] * z[:, None]
    p_world = p_cam @ T[:3, :3].T + T[:3, 3]
    dist = rc.compute_distance(o3d.core.Tensor(p_world.astype(np.float32))).numpy()
    assert np.max(dist) < 1e-4


def test_instance_mask_is_exactly_the_shoots_visible_parts(truth):
    is_shoot = np.isin(truth.part_ids, [int(p) for p in SHOOT_PARTS])
    assert np.array_equal(truth.instance_ids > 0, is_shoot)
    ids = {t.instance_id for t in truth.targets}
    assert ids == set(range(1, len(truth.targets) + 1))
    for t in truth.targets:
        mask = truth.instance_ids == t.instance_id
        assert t.n_visible_px == mask.sum()
        for name, part in zip(("stem", "bud", "leaf"), SHOOT_PARTS, strict=True):
            assert t.visible_px[name] == np.count_nonzero(mask & (truth.part_ids == part))
            assert t.silhouette_px[name] >= t.visible_px[name]
        if mask.any():
            rows, cols = np.nonzero(mask)
            assert t.box_xyxy == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
        else:
            assert t.box_xyxy is None


def test_keypoints_are_consistent_in_world_camera_and_image(cam, truth):
    T = truth.T_world_camera
    for t, g in zip(truth.targets, cam.scene.targets, strict=True):
        for kp in (t.world, t.camera):
            assert np.allclose(kp.D, (kp.A + kp.B + kp.C) / 3)
            assert np.linalg.norm(kp.direction) == pytest.approx(1.0)
            assert np.allclose(kp.D + np.linalg.norm(kp.C - kp.D) * kp.direction, kp.C)
        for name in "ABCD":
            world, camera = getattr(t.world, name), getattr(t.camera, name)
            assert np.allclose(T[:3, :3] @ camera + T[:3, 3], world)
            uv = getattr(t.uv, name)
            K = truth.intrinsics
            assert np.allclose(uv, [K.fx * camera[0] / camera[2] + K.cx, K.fy * camera[1] / camera[2] + K.cy])
        # C is the stem's lowest axis point, B the top of the bud, growth near vertical
        assert g.keypoints.C[2] == pytest.approx(g.stem_axis[:, 2].min())
        assert np.linalg.norm(g.keypoints.B - g.stem_axis[-1]) == pytest.approx(g.bud_length_m, abs=0.003)
        assert g.growth_tilt_deg <= 35.0
        assert 0.015 <= g.stem_length_m <= 0.040 and 0.025 <= g.leaf_length_m <= 0.045


def test_bud_and_leaf_apexes_project_onto_their_own_surfaces(truth):
    checked = {"B": 0, "A": 0}
    for t in truth.targets:
        for name, part in (("B", Part.BUD), ("A", Part.LEAF)):
            uv, z = getattr(t.uv, name), getattr(t.camera, name)[2]
            if not in_image(uv, truth.intrinsics):
                continue
            near = truth.depth_m[window(truth.depth_m, uv, 1)]
            if np.nanmin(near) < z - 0.002:
                continue  # something is in front of the apex
            win = window(truth.depth_m, uv, 2)
            own = (truth.instance_ids[win] == t.instance_id) & (truth.part_ids[win] == part)
            assert own.any(), f"shoot {t.instance_id}: no {part.name} pixel at {name}"
            assert np.min(np.abs(truth.depth_m[win][own] - z)) < 0.004, f"shoot {t.instance_id} {name}"
            checked[name] += 1
    assert checked["B"] >= 5 and checked["A"] >= 5


def test_depth_at_the_stem_bottom_back_projects_to_C(truth, frame):
    K, checked = truth.intrinsics, 0
    for t in truth.targets:
        uv = t.uv.C
        if not in_image(uv, K):
            continue
        if np.nanmin(truth.depth_m[window(truth.depth_m, uv, 1)]) < t.camera.C[2] - 0.004:
            continue  # hidden, by a leaf or by the stem's own upper part
        win = window(truth.depth_m, uv, 2)
        stem = (truth.instance_ids[win] == t.instance_id) & (truth.part_ids[win] == Part.STEM)
        if not stem.any():
            continue
        vs, us = np.mgrid[win]
        z = truth.depth_m[win][stem]
        pts = np.stack([(us[stem] - K.cx) / K.fx * z, (vs[stem] - K.cy) / K.fy * z, z], axis=1)
        assert np.min(np.linalg.norm(pts - t.camera.C, axis=1)) < 0.003, f"shoot {t.instance_id}"
        checked += 1
    assert checked >= 3


def test_classes_follow_the_visibility_rule(truth):
    names = [t.class_name for t in truth.targets]
    assert set(names) - {None} <= set(CLASSES)
    assert len(set(names) - {None}) >= 2
    for t in truth.targets:
        if t.class_name is None:
            assert t.n_visible_px < 30
        elif t.class_name == "tea_V":
            assert t.visible_px["stem"] < max(6, 0.2 * t.silhouette_px["stem"])
        else:
            assert t.visible_px["stem"] >= max(6, 0.2 * t.silhouette_px["stem"])
            assert (t.bud_leaf_overlap >= 0.5) == (t.class_name == "tea_I")


# --------------------------------------------------------------------------- sensor model


def test_depth_is_truth_plus_small_noise_in_depth_units(frame, truth):
    measured = frame.depth_m()
    both = np.isfinite(measured) & np.isfinite(truth.depth_m)
    # away from depth edges, where flying pixels live
    z = np.where(np.isfinite(truth.depth_m), truth.depth_m, 0).astype(np.float32)
    smooth = (cv2.dilate(z, np.ones((5, 5))) - cv2.erode(z, np.ones((5, 5)))) < 0.004
    err = (measured - truth.depth_m)[both & smooth]
    assert len(err) > 0.3 * frame.depth.size
    assert abs(np.median(err)) < 2e-4
    assert 5e-5 < np.median(np.abs(err)) < 1e-3  # noisy, but ~0.2-0.5 mm at these distances
    assert np.count_nonzero(np.isfinite(truth.depth_m) & ~np.isfinite(measured)) > 100  # holes


def test_depth_outside_the_valid_range_reads_zero(frame, truth):
    measured = frame.depth_m()
    assert np.nanmin(measured) >= 0.07 and np.nanmax(measured) <= 0.50
    # far from the camera, and not next to a nearer surface (where flying pixels are)
    z = np.where(np.isfinite(truth.depth_m), truth.depth_m, 10.0).astype(np.float32)
    far = cv2.erode(z, np.ones((3, 3))) > 0.52
    assert far.sum() > 100 and np.all(frame.depth[far] == 0)
    d405 = sensor_models()["d405"]
    ramp = np.tile(np.linspace(0.03, 0.7, 424, dtype=np.float32), (240, 1))
    color = np.full((240, 424, 3), 100.0, np.float32)
    _, depth = d405.measure(ramp, color, np.random.default_rng(0))
    out_of_range = (ramp < 0.068) | (ramp > 0.505)
    assert np.all(depth[out_of_range] == 0)
    assert np.count_nonzero(depth[~out_of_range]) > 0.9 * np.count_nonzero(~out_of_range)


# --------------------------------------------------------------------------- config and lifecycle


@pytest.mark.parametrize(
    ("key", "value", "field"),
    [
        ("seed", -1, "camera.seed"),
        ("seed", "7", "camera.seed"),
        ("profile", "potato", "camera.profile"),
        ("sensor", "zed9", "camera.sensor"),
        ("width", 1000, "camera.width"),
        ("fps", 0, "camera.fps"),
        ("realtime", "yes", "camera.realtime"),
        ("n_frames", 0, "camera.n_frames"),
        ("camera_height_m", 5.0, "camera.camera_height_m"),
        ("scene", {"n_shoots": 0}, "camera.scene.n_shoots"),
        ("scene", {"leaf_length_mm": [40, 20]}, "camera.scene.leaf_length_mm"),
        ("scene", {"n_buds": 3}, "camera.scene.n_buds"),
    ],
)
def test_bad_config_raises_config_error_naming_the_field(key, value, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("camera", {"type": "sim", key: value})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")


def test_registry_creates_the_sim_model():
    c = drivers.create("camera", {"type": "sim", "seed": 2, "realtime": False}, name="cam0")
    assert isinstance(c, SimCamera) and c.name == "cam0" and not c.is_open


def test_reading_a_closed_camera_raises_driver_error():
    c = small_camera()
    with pytest.raises(drivers.DriverError):
        c.read()
    c.open()
    c.read()
    c.close()
    with pytest.raises(drivers.DriverError):
        c.read()


def test_a_finite_sequence_ends_with_device_disconnected():
    with small_camera(n_frames=2) as c:
        assert [c.read().seq for _ in range(2)] == [0, 1]
        with pytest.raises(drivers.DeviceDisconnected, match="end of simulated sequence"):
            c.read()


def test_a_realtime_read_that_would_wait_past_its_timeout_raises_frame_timeout():
    with small_camera(fps=0.5, realtime=True) as c:
        assert c.read(timeout_s=0.1).seq == 0
        with pytest.raises(drivers.FrameTimeout):
            c.read(timeout_s=0.1)  # the next frame is due 2 s after the first


def test_snapshot_writes_colour_depth_and_overlay_side_by_side(cam, tmp_path):
    path = tmp_path / "snap.png"
    img = snapshot(cam, 0, path)
    assert img.shape == (480, 3 * 848, 3) and img.dtype == np.uint8
    back = cv2.imread(str(path))
    assert back.shape == img.shape and np.array_equal(back[..., ::-1], img)
