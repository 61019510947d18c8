"""The simulated corn row: its ground truth is true of the render it comes with.

Checks are independent of how the truth was made: ids and depth against an Open3D
cast built here from the scene's meshes; per-pixel segments against each pixel's arc
length along the midrib (from its back-projected depth); rolling angles against
normals fitted to the rendered depth as the seed fits them (least-squares planes of
pixel neighbourhoods); grasp points against the depth seen at their pixels.
"""

from __future__ import annotations

import cv2
import numpy as np
import open3d as o3d
import pytest
from scipy.spatial import cKDTree

import drivers
from sim_drivers.camera import SimCamera
from sim_drivers.corn import CLASSES, REFERENCE_AXIS, CornSceneParams
from sim_drivers.scene import Part
from sim_drivers.snapshot import snapshot

SMALL_SCENE = {"n_rows": 1, "rows_behind": 0, "row_length_m": 0.8}
#: margin kept clear of a segment's ends and of leaf edges, metres / pixels
END_MARGIN_M = 0.015


@pytest.fixture(scope="module")
def cam():
    with SimCamera(name="corn_cam", profile="corn", seed=5, realtime=False) as c:
        yield c


@pytest.fixture(scope="module")
def frame(cam):
    return cam.read()


@pytest.fixture(scope="module")
def truth(cam, frame):
    return cam.ground_truth(frame.seq)


@pytest.fixture(scope="module")
def world_points(truth):
    """``(H, W, 3)`` world points of every pixel's noise-free depth (NaN where none)."""
    K, T = truth.intrinsics, truth.T_world_camera
    v, u = np.mgrid[: K.height, : K.width]
    z = truth.depth_m
    p_cam = np.stack([(u - K.cx) / K.fx * z, (v - K.cy) / K.fy * z, z], axis=-1)
    return p_cam @ T[:3, :3].T + T[:3, 3]


def small_camera(**kw) -> SimCamera:
    args = {"profile": "corn", "realtime": False, "width": 424, "height": 240, "scene": SMALL_SCENE, **kw}
    return SimCamera(**args)


def arc_length(leaf, points: np.ndarray) -> np.ndarray:
    """``(N,)`` arc length along the leaf's midrib of the foot of each ``(N, 3)`` point
    (the midrib resampled every 2 mm)."""
    s_fine = np.arange(0.0, leaf.length_m, 0.002)
    mid = np.stack([np.interp(s_fine, leaf.midrib_s_m, leaf.midrib_world[:, k]) for k in range(3)], -1)
    return s_fine[cKDTree(mid).query(points)[1]]


def interior(mask: np.ndarray, r: int) -> np.ndarray:
    """Pixels of ``mask`` whose whole ``(2r+1)^2`` neighbourhood is in it."""
    return cv2.erode(mask.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8)) > 0


def neighbourhood_covariances(points: np.ndarray, r: int) -> np.ndarray:
    """``(H, W, 3, 3)`` covariance of the ``(2r+1)^2`` neighbourhood of each pixel of
    ``(H, W, 3)`` points (NaN points count as 0: use pixels well inside a surface)."""
    p = np.nan_to_num(points).astype(np.float64)
    k = (2 * r + 1, 2 * r + 1)
    mean = np.stack([cv2.blur(p[..., i], k) for i in range(3)], -1)
    cov = np.empty((*p.shape[:2], 3, 3))
    for i in range(3):
        for j in range(i, 3):
            cov[..., i, j] = cov[..., j, i] = cv2.blur(p[..., i] * p[..., j], k) - mean[..., i] * mean[..., j]
    return cov


def plane_normals(cov: np.ndarray) -> np.ndarray:
    """``(N, 3)`` unit normals of the least-squares planes of ``(N, 3, 3)`` covariances
    (the seed's Eqs. 1-2: the eigenvector of the smallest eigenvalue)."""
    return np.linalg.eigh(cov)[1][:, :, 0]


# --------------------------------------------------------------------------- the view and the scene


def test_the_default_camera_stands_in_the_lane_looking_down_across_the_row(cam, frame):
    T = frame.T_world_camera
    row_y = cam.scene.params.row_y_m
    assert 0.25 < row_y - T[1, 3] < 0.45  # beside the row, in the lane
    assert T[2, 3] > 0.3  # at leaf height, not at the soil
    optical = T[:3, 2]
    assert optical[1] > 0.75 and -0.6 < optical[2] < -0.2  # across the row, tilted down
    assert np.array_equal(T[:3, 0], [1.0, 0.0, 0.0])  # image x along the row
    # the D405 (0.07-0.50 m) sees the near row: leaves fill much of the depth image
    assert np.count_nonzero(frame.depth) > 0.4 * frame.depth.size
    assert cam.info()["profile"] == "corn"


def test_plants_are_v6_to_v10_maize(cam):
    leaves = cam.scene.targets
    plants = {leaf.plant_id: leaf.plant for leaf in leaves}
    per_plant = np.bincount([leaf.plant_id for leaf in leaves])[1:]
    assert len(plants) >= 20 and per_plant.min() >= 6 and per_plant.max() <= 10
    assert all(0.020 <= 2 * p.stalk_radius_m <= 0.030 for p in plants.values())
    assert all(0.50 <= leaf.length_m <= 0.90 and 0.06 <= leaf.width_m <= 0.10 for leaf in leaves)
    for leaf in leaves:
        mid = leaf.midrib_world
        assert np.sum(np.linalg.norm(np.diff(mid, axis=0), axis=1)) == pytest.approx(leaf.length_m, rel=1e-3)
        # it rises from the collar and arches over: the tip is lower than the highest point
        assert mid[:, 2].max() > mid[0, 2] and mid[-1, 2] < mid[:, 2].max()
        assert np.linalg.norm(mid[0, :2] - leaf.plant.base_world[:2]) < 0.02  # on its stalk
        assert abs(leaf.azimuth_deg % 180.0 - 90.0) >= 90.0 - 25.0 - 1e-6  # near the row's direction


def test_segments_partition_each_leaf_with_twists_between_them(cam):
    p = cam.scene.params
    counts = np.bincount([len(leaf.segments) for leaf in cam.scene.targets], minlength=4)
    assert counts[0] == 0 and counts[1:].min() > 10  # 1, 2 and 3 segments all occur
    for leaf in cam.scene.targets:
        segs = leaf.segments
        assert segs[0].extent_m[0] == 0.0 and segs[-1].extent_m[1] == pytest.approx(leaf.length_m)
        for a, b in zip(segs, segs[1:], strict=False):
            assert b.extent_m[0] - a.extent_m[1] == pytest.approx(p.twist_m)
            assert abs(b.rolling_angle_deg - a.rolling_angle_deg) >= p.min_angle_step_deg - 1e-9
        for s in segs:
            assert s.extent_m[1] - s.extent_m[0] >= p.min_segment_m - 1e-9
            assert 40.0 <= s.rolling_angle_deg <= 140.0


def test_rolling_angle_is_the_seeds_angle_between_the_upper_normal_and_y(cam, truth):
    R_cw = truth.T_world_camera[:3, :3].T
    for leaf, t in zip(cam.scene.targets, truth.targets, strict=True):
        for g, s in zip(leaf.segments, t.segments, strict=True):
            n = s.normal_world
            assert np.linalg.norm(n) == pytest.approx(1.0)
            assert np.degrees(np.arccos(n @ REFERENCE_AXIS)) == pytest.approx(s.rolling_angle_deg, abs=1e-6)
            assert n[2] > 0  # the upper face
            # perpendicular to the midrib where the grasp point is
            s_grasp = arc_length(leaf, g.grasp_world[None])[0]
            assert g.extent_m[0] - 1e-3 <= s_grasp <= g.extent_m[1] + 1e-3
            ends = np.clip([s_grasp - 0.003, s_grasp + 0.003], 0.0, leaf.length_m)
            pts = [np.interp(ends, leaf.midrib_s_m, leaf.midrib_world[:, k]) for k in range(3)]
            tangent = np.diff(np.stack(pts, -1), axis=0)[0]
            assert abs(n @ tangent) / np.linalg.norm(tangent) < 0.03
            assert np.allclose(s.normal_camera, R_cw @ n)


# --------------------------------------------------------------------------- ground truth against the render


def test_ids_and_depth_match_an_independent_cast_of_the_scene(cam, truth, world_points):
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
    z = truth.depth_m[ok]
    # float32 casts: relative precision ~1e-6 on the soil out to the horizon
    assert np.mean(np.abs(hit["t_hit"].numpy()[ok] - z) < 1e-5 * np.maximum(z, 1.0)) > 0.999
    sample = world_points[ok][::499]
    assert np.max(rc.compute_distance(o3d.core.Tensor(sample.astype(np.float32))).numpy()) < 1e-4
    assert set(np.unique(part)) <= {0, Part.LEAF, Part.SOIL, Part.STALK, Part.WHORL}


def test_instance_masks_are_exactly_the_leaf_blades(truth):
    assert np.array_equal(truth.instance_ids > 0, truth.part_ids == Part.LEAF)
    assert [t.instance_id for t in truth.targets] == list(range(1, len(truth.targets) + 1))
    counts = np.bincount(truth.instance_ids.ravel(), minlength=len(truth.targets) + 1)
    labelled = 0
    for t in truth.targets:
        mask = truth.instance_ids == t.instance_id
        assert t.visible_px == counts[t.instance_id]
        assert t.class_name == (CLASSES[0] if t.visible_px >= 50 else None)
        labelled += t.class_name is not None
        if mask.any():
            rows, cols = np.nonzero(mask)
            assert t.box_xyxy == (cols.min(), rows.min(), cols.max() + 1, rows.max() + 1)
        else:
            assert t.box_xyxy is None
        seen = truth.segment_ids[mask]
        assert [s.visible_px for s in t.segments] == [int(np.sum(seen == s.index)) for s in t.segments]
    assert labelled >= 20
    assert np.all(truth.segment_ids[truth.instance_ids == 0] == -1)


def test_segment_of_each_pixel_matches_its_arc_length_along_the_midrib(cam, truth, world_points):
    checked = 0
    for leaf, t in zip(cam.scene.targets, truth.targets, strict=True):
        if t.visible_px < 300:
            continue
        mask = truth.instance_ids == t.instance_id
        rows, cols = np.nonzero(mask)
        pick = slice(None, None, 5)
        s = arc_length(leaf, world_points[rows[pick], cols[pick]])
        seg = truth.segment_ids[rows[pick], cols[pick]]
        for g in leaf.segments:
            a, b = g.extent_m
            inside = (s > a + END_MARGIN_M) & (s < b - END_MARGIN_M)
            assert np.all(seg[inside] == g.index), f"leaf {t.instance_id} segment {g.index}"
        for g, h in zip(leaf.segments, leaf.segments[1:], strict=False):
            twist = (s > g.extent_m[1] + 0.004) & (s < h.extent_m[0] - 0.004)
            assert np.all(seg[twist] == -1), f"leaf {t.instance_id} twist after segment {g.index}"
        checked += 1
    assert checked >= 15


def test_rolling_angles_are_recovered_from_the_rendered_surface(cam, truth, world_points):
    """Per segment: normals of 5x5-pixel planes fitted to the noise-free depth, turned
    to the upper side, make the truth's angle with [0, 1, 0] (median within 1.5 deg)."""
    cov = neighbourhood_covariances(world_points, 2)
    errors = []
    for leaf, t in zip(cam.scene.targets, truth.targets, strict=True):
        if t.visible_px < 300:
            continue
        inner = interior(truth.instance_ids == t.instance_id, 3)
        rows, cols = np.nonzero(inner)
        rows, cols = rows[::3], cols[::3]
        s = arc_length(leaf, world_points[rows, cols])
        for g in leaf.segments:
            a, b = g.extent_m
            sel = (s > a + END_MARGIN_M) & (s < b - END_MARGIN_M)
            if np.count_nonzero(sel) < 40:
                continue
            n = plane_normals(cov[rows[sel], cols[sel]])
            n *= np.where(n[:, 2:] < 0, -1.0, 1.0)  # the upper side
            angle = np.degrees(np.arccos(np.clip(n @ REFERENCE_AXIS, -1.0, 1.0)))
            errors.append(np.median(angle) - g.rolling_angle_deg)
    errors = np.abs(np.array(errors))
    assert len(errors) >= 20
    assert np.max(errors) < 1.5, np.sort(errors)[-5:]
    assert np.median(errors) < 0.5


def test_grasp_points_lie_on_their_segment_of_their_leaf(cam, truth, frame):
    K = truth.intrinsics
    sigma = 1e-4 + 4e-3 * 0.5**2  # the D405's depth noise at its far limit, metres
    checked = 0
    measured = frame.depth_m()
    for t in truth.targets:
        for s in t.segments:
            u, v = np.rint(s.grasp_uv).astype(int)
            if not (3 <= u < K.width - 3 and 3 <= v < K.height - 3) or s.grasp_camera[2] <= 0:
                continue
            if abs(s.normal_camera @ s.grasp_camera) < 0.25 * np.linalg.norm(s.grasp_camera):
                continue  # the blade is seen (nearly) edge-on there
            win = (slice(v - 2, v + 3), slice(u - 2, u + 3))
            if np.nanmin(truth.depth_m[v - 1 : v + 2, u - 1 : u + 2]) < s.grasp_camera[2] - 0.003:
                continue  # something stands in front of it
            own = (truth.instance_ids[win] == t.instance_id) & (truth.segment_ids[win] == s.index)
            assert own.any(), f"leaf {t.instance_id} segment {s.index}: grasp point not on it"
            assert np.min(np.abs(truth.depth_m[win][own] - s.grasp_camera[2])) < 0.002
            m = measured[win][own]
            if s.grasp_camera[2] < 0.48 and np.isfinite(m).any():  # where the D405 measures
                assert np.nanmin(np.abs(m - s.grasp_camera[2])) < 3 * sigma + 0.002
            checked += 1
    assert checked >= 6


def test_grasp_point_is_the_surface_point_nearest_the_segments_mean(cam):
    scene = cam.scene
    for leaf in scene.targets[:40]:
        for s in leaf.segments:
            tri = np.concatenate(
                [scene.meshes[i].vertices[scene.meshes[i].triangles] for i in s.mesh_indices]
            )
            area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
            mean = (area[:, None] * tri.mean(axis=1)).sum(axis=0) / area.sum()
            assert np.allclose(mean, s.centroid_world, atol=1e-9)
            assert s.area_m2 == pytest.approx(area.sum())
            corners = tri.reshape(-1, 3)
            nearest_vertex = np.min(np.linalg.norm(corners - mean, axis=1))
            # (the grasp point is searched every 1 mm along the midrib: a few um off the best)
            assert np.linalg.norm(s.grasp_world - mean) <= nearest_vertex + 5e-5
            # on the surface: within half a millimetre of one of the segment's triangles' planes
            d = np.abs(
                np.einsum("ij,ij->i", tri[:, 0] - s.grasp_world, s.normal_world[None].repeat(len(tri), 0))
            )
            assert d.min() < 5e-4


# --------------------------------------------------------------------------- determinism, config, snapshot


def test_same_seed_gives_byte_identical_frames_and_another_seed_differs():
    a, b, c = small_camera(seed=7), small_camera(seed=7), small_camera(seed=8)
    fa = [a.frame_at(0), a.frame_at(1)]
    b.ground_truth(1)  # render frame 1 first: no effect on either frame
    fb = [b.frame_at(0), b.frame_at(1)]
    for x, y in zip(fa, fb, strict=True):
        assert x.color.tobytes() == y.color.tobytes() and x.depth.tobytes() == y.depth.tobytes()
    assert fa[0].color.tobytes() != fa[1].color.tobytes()  # sensor noise differs frame to frame
    assert np.array_equal(a.ground_truth(0).instance_ids, b.ground_truth(0).instance_ids)
    assert fa[0].color.tobytes() != c.frame_at(0).color.tobytes()
    la, lc = a.scene.targets[0], c.scene.targets[0]
    assert not np.allclose(la.midrib_world[-1], lc.midrib_world[-1])


@pytest.mark.parametrize(
    ("scene", "field"),
    [
        ({"n_rows": 0}, "camera.scene.n_rows"),
        ({"n_leaves": [8, 6]}, "camera.scene.n_leaves"),
        ({"n_leaves": [6.5, 8]}, "camera.scene.n_leaves"),
        ({"n_segments": [1, 4]}, "camera.scene.n_segments"),
        ({"leaf_length_m": "long"}, "camera.scene.leaf_length_m"),
        ({"stalk_diameter_mm": [20, 300]}, "camera.scene.stalk_diameter_mm"),
        ({"rolling_angle_deg": [10, 140]}, "camera.scene.rolling_angle_deg"),
        ({"leaf_azimuth_jitter_deg": 30, "rolling_angle_deg": [34, 140]}, "camera.scene.rolling_angle_deg"),
        ({"rolling_angle_deg": [80, 100]}, "camera.scene.min_angle_step_deg"),
        ({"twist_m": True}, "camera.scene.twist_m"),
        ({"n_cobs": 1}, "camera.scene.n_cobs"),
    ],
)
def test_bad_scene_config_raises_config_error_naming_the_field(scene, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("camera", {"type": "sim", "profile": "corn", "scene": scene})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")


def test_scene_params_from_dict_accept_good_values():
    p = CornSceneParams.from_dict({"n_leaves": [7, 7], "n_segments": [3, 3], "leaf_length_m": [0.6, 0.7]})
    assert p.n_leaves == (7, 7) and p.n_segments == (3, 3) and p.leaf_length_m == (0.6, 0.7)
    cam = small_camera(seed=1, scene={**SMALL_SCENE, "n_leaves": [7, 7], "n_segments": [3, 3]})
    assert all(len(leaf.segments) == 3 for leaf in cam.scene.targets)
    assert np.all(np.bincount([leaf.plant_id for leaf in cam.scene.targets])[1:] == 7)


def test_snapshot_writes_colour_depth_and_overlay_side_by_side(cam, tmp_path):
    path = tmp_path / "corn.png"
    img = snapshot(cam, 0, path)
    assert img.shape == (480, 3 * 848, 3) and img.dtype == np.uint8
    back = cv2.imread(str(path))
    assert np.array_equal(back[..., ::-1], img)
