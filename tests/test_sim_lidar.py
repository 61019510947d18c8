"""The simulated UTM-30LX: its beams, ranges and noise are what the device's
specification says, and its ground truth agrees with an independent cast.

Walls at known distances are built here as scenes of their own; the corn row is
checked against an Open3D cast of its meshes built here with rays from the pose's
own rotation.
"""

from __future__ import annotations

import math
import time

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

import drivers
from sim_drivers.lidar import SimLidar
from sim_drivers.scene import Material, Mesh, Part, Scene

SMALL_CORN = {"n_rows": 1, "rows_behind": 1, "row_length_m": 1.2}


def wall(axis: int, at: float, lo: tuple[float, float], hi: tuple[float, float], instance_id: int) -> Mesh:
    """A rectangle perpendicular to world ``axis`` (0: x, 1: y) at ``at``, spanning
    ``lo..hi`` in the other horizontal axis and in z."""
    (u0, z0), (u1, z1) = lo, hi
    corners = [(u0, z0), (u1, z0), (u1, z1), (u0, z1)]
    v = np.array([[at, u, z] if axis == 0 else [u, at, z] for u, z in corners])
    return Mesh(v, [[0, 1, 2], [0, 2, 3]], Part.SOIL, Material((0.5, 0.5, 0.5)), instance_id, "wall")


def room() -> Scene:
    """Walls x = +2 (id 1), y = +1 (id 2), and x = -3 only where y > 0 (id 3), each
    ending 8 m out (every return under 10 m): beams towards -x -y see nothing."""
    meshes = [
        wall(0, 2.0, (-8, -8), (8, 8), 1),
        wall(1, 1.0, (-8, -8), (8, 8), 2),
        wall(0, -3.0, (0, -8), (8, 8), 3),
    ]
    return Scene("walls", 0, meshes, [], light_dir=np.array([0.0, 0.0, 1.0]))


def room_truth(angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ranges and wall ids of beams from the origin at ``angles`` in :func:`room`, by hand."""
    c, s = np.cos(angles), np.sin(angles)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_x2, t_y1, t_x3 = 2.0 / c, 1.0 / s, -3.0 / c
        candidates = np.stack(
            [
                np.where((t_x2 > 0) & (np.abs(t_x2 * s) <= 8), t_x2, np.inf),
                np.where((t_y1 > 0) & (np.abs(t_y1 * c) <= 8), t_y1, np.inf),
                np.where((t_x3 > 0) & (t_x3 * s >= 0) & (t_x3 * s <= 8), t_x3, np.inf),
            ]
        )
    ids = np.argmin(candidates, axis=0) + 1
    ranges = candidates.min(axis=0)
    return np.where(np.isfinite(ranges), ranges, np.nan), np.where(np.isfinite(ranges), ids, 0)


def room_lidar(**kw) -> SimLidar:
    return SimLidar.of_scene(room(), position_m=[0.0, 0.0, 0.5], realtime=False, **kw)


# --------------------------------------------------------------------------- beams and walls


def test_beams_are_the_utm30lx_steps():
    scan = room_lidar().scan_at(0)
    assert len(scan.ranges_m) == 1081 and scan.ranges_m.dtype == np.float32
    assert scan.angle_min == pytest.approx(math.radians(-135.0), abs=1e-12)
    assert scan.angle_increment == pytest.approx(math.radians(0.25), abs=1e-15)
    assert scan.angles[-1] == pytest.approx(math.radians(135.0), abs=1e-12)
    assert scan.angles[540] == pytest.approx(0.0, abs=1e-12)
    assert scan.intensities.size == 0 and scan.frame_id == "laser"


def test_walls_at_known_distances_read_right():
    lidar = room_lidar()
    expected, ids = room_truth(lidar.ground_truth(0).angles_rad)
    truth = lidar.ground_truth(0)
    assert np.array_equal(np.isnan(truth.ranges_m), np.isnan(expected))
    assert np.nanmax(np.abs(truth.ranges_m - expected)) < 1e-5
    assert np.array_equal(truth.instance_ids, ids)
    scans = np.array([lidar.scan_at(k).ranges_m for k in range(60)], dtype=np.float64)
    assert np.array_equal(np.isnan(scans), np.broadcast_to(np.isnan(expected), scans.shape))
    assert np.nanmax(np.abs(scans - expected)) <= 0.030 + 1e-6
    assert np.nanmax(np.abs(scans.mean(axis=0) - expected)) < 0.006  # unbiased beam by beam
    # straight ahead 2 m, straight left 1 m, 45 degrees right sqrt(8) m; towards -x -y nothing
    assert np.nanmean(scans[:, 540]) == pytest.approx(2.0, abs=0.004)
    assert np.nanmean(scans[:, 900]) == pytest.approx(1.0, abs=0.004)
    assert np.nanmean(scans[:, 360]) == pytest.approx(math.sqrt(8.0), abs=0.004)
    assert np.all(np.isnan(scans[:, :180]))


def test_the_pose_turns_and_moves_the_scan():
    # yawed 90 degrees left and moved 0.5 m towards the x = 2 wall: it is now 1.5 m to the right
    lidar = SimLidar.of_scene(room(), position_m=[0.5, 0.0, 0.5], rpy_deg=[0.0, 0.0, 90.0], realtime=False)
    truth = lidar.ground_truth(0)
    assert truth.ranges_m[180] == pytest.approx(1.5, abs=1e-5) and truth.instance_ids[180] == 1
    assert truth.ranges_m[540] == pytest.approx(1.0, abs=1e-5) and truth.instance_ids[540] == 2
    assert np.allclose(truth.points_world[np.isfinite(truth.ranges_m), 2], 0.5, atol=1e-6)


def test_returns_beyond_30_m_or_within_23_mm_read_nan():
    far = Scene("far", 0, [wall(0, 40.0, (-100, -50), (100, 50), 1)], [], np.array([0.0, 0.0, 1.0]))
    lidar = SimLidar.of_scene(far, position_m=[0.0, 0.0, 0.0], realtime=False)
    assert lidar.ground_truth(0).ranges_m[540] == pytest.approx(40.0, abs=1e-4)
    assert not lidar.ground_truth(0).in_range.any()
    assert np.all(np.isnan(lidar.scan_at(0).ranges_m))
    near = Scene("near", 0, [wall(0, 0.015, (-1, -1), (1, 1), 1)], [], np.array([0.0, 0.0, 1.0]))
    lidar = SimLidar.of_scene(near, position_m=[0.0, 0.0, 0.0], realtime=False)
    assert np.isnan(lidar.scan_at(0).ranges_m[540])
    assert lidar.ground_truth(0).ranges_m[540] == pytest.approx(0.015, abs=1e-5)


# --------------------------------------------------------------------------- noise


def test_range_noise_is_within_the_specified_accuracy():
    lidar = room_lidar()
    expected, _ = room_truth(lidar.ground_truth(0).angles_rad)
    errors = np.array([lidar.scan_at(k).ranges_m for k in range(200)], dtype=np.float64) - expected
    e = errors[np.isfinite(errors)]
    assert np.max(np.abs(e)) <= 0.030 + 1e-6  # +-30 mm from 0.1 to 10 m
    assert 0.0085 < np.std(e) < 0.0115 and abs(np.mean(e)) < 0.0005
    assert np.mean(np.abs(e) > 0.020) > 0.02  # not a narrower distribution than claimed
    r = np.array([lidar.scan_at(k).ranges_m for k in range(3)], dtype=np.float64)
    mm = r[np.isfinite(r)] * 1000.0
    assert np.max(np.abs(mm - np.rint(mm))) < 1e-3  # whole millimetres, as SCIP sends them
    # beyond 10 m: +-50 mm
    far = Scene("far", 0, [wall(0, 15.0, (-100, -50), (100, 50), 1)], [], np.array([0.0, 0.0, 1.0]))
    lidar = SimLidar.of_scene(far, position_m=[0.0, 0.0, 0.0], realtime=False)
    truth = lidar.ground_truth(0).ranges_m
    errors = np.array([lidar.scan_at(k).ranges_m for k in range(100)], dtype=np.float64) - truth
    e = errors[np.isfinite(errors)]
    assert np.max(np.abs(e)) <= 0.050 + 1e-5 and 0.014 < np.std(e) < 0.019


def test_scans_are_deterministic_per_seed_and_seq():
    a, b = room_lidar(seed=3), room_lidar(seed=3)
    assert a.scan_at(4).ranges_m.tobytes() == b.scan_at(4).ranges_m.tobytes()
    assert a.scan_at(0).ranges_m.tobytes() == b.scan_at(0).ranges_m.tobytes()
    assert a.scan_at(0).ranges_m.tobytes() != a.scan_at(1).ranges_m.tobytes()
    assert a.scan_at(0).ranges_m.tobytes() != room_lidar(seed=4).scan_at(0).ranges_m.tobytes()
    c1 = SimLidar(profile="corn", seed=1, scene=SMALL_CORN, realtime=False)
    c2 = SimLidar(profile="corn", seed=2, scene=SMALL_CORN, realtime=False)
    t1, t2 = c1.ground_truth(0), c2.ground_truth(0)
    assert not np.array_equal(t1.ranges_m, t2.ranges_m, equal_nan=True)  # another scene


# --------------------------------------------------------------------------- the corn row


@pytest.fixture(scope="module")
def corn_lidar():
    return SimLidar(profile="corn", seed=4, realtime=False)


def test_corn_ranges_match_an_independent_cast(corn_lidar):
    scene = corn_lidar.scene
    rc = o3d.t.geometry.RaycastingScene()
    for m in scene.meshes:
        rc.add_triangles(
            o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32))
        )
    truth = corn_lidar.ground_truth(0)
    position = truth.T_world_laser[:3, 3]
    R = Rotation.from_euler("ZYX", [0.0, 0.0, 0.0]).as_matrix()  # the default pose: level, x along the row
    assert np.allclose(truth.T_world_laser[:3, :3], R)
    a = np.radians(np.linspace(-135.0, 135.0, 1081))
    d = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1) @ R.T
    hit = rc.cast_rays(o3d.core.Tensor(np.hstack([np.tile(position, (1081, 1)), d]).astype(np.float32)))
    t = hit["t_hit"].numpy()
    ok = np.isfinite(t)
    assert np.array_equal(ok, np.isfinite(truth.ranges_m))
    assert np.max(np.abs(t[ok] - truth.ranges_m[ok])) < 1e-4
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    assert np.array_equal(np.where(ok, gid, -1), truth.mesh_index)
    assert np.array_equal(
        truth.instance_ids,
        np.where(ok, np.array([m.instance_id for m in scene.meshes])[np.where(ok, gid, 0)], 0),
    )
    scan = corn_lidar.scan_at(0)
    valid = np.isfinite(scan.ranges_m)
    assert np.array_equal(valid, truth.in_range)
    assert np.max(np.abs(scan.ranges_m[valid] - truth.ranges_m[valid])) <= 0.030 + 1e-6


def test_the_default_scan_cuts_the_stalks_of_both_rows_from_the_lane(corn_lidar):
    truth = corn_lidar.ground_truth(0)
    p = corn_lidar.scene.params
    assert truth.T_world_laser[2, 3] == pytest.approx(0.20)
    assert truth.T_world_laser[1, 3] == pytest.approx(p.row_y_m - 0.5 * p.row_spacing_m)
    stalk = truth.part_ids == Part.STALK
    ys = truth.points_world[stalk, 1]
    assert np.any(ys > 0.3) and np.any(ys < -0.3)  # the row to the left and the one to the right
    assert set(np.unique(truth.part_ids)) <= {0, Part.LEAF, Part.STALK, Part.SOIL, Part.WHORL}
    assert np.array_equal(truth.instance_ids > 0, truth.part_ids == Part.LEAF)
    left = stalk & (truth.angles_rad > 0)
    assert 0.3 < np.min(truth.ranges_m[left]) < 0.6  # the nearest stalk of the left row


def test_a_vertical_scan_across_the_row_lies_in_its_plane():
    lidar = SimLidar(
        profile="corn",
        seed=4,
        scene=SMALL_CORN,
        position_m=[0.0, 0.0, 0.3],
        rpy_deg=[90, 0, 90],
        realtime=False,
    )
    truth = lidar.ground_truth(0)
    hits = np.isfinite(truth.ranges_m)
    assert np.allclose(truth.points_world[hits, 0], 0.0, atol=1e-5)  # the world y-z plane
    assert truth.ranges_m[180] == pytest.approx(0.3, abs=0.02)  # straight down: the soil
    assert truth.part_ids[180] == Part.SOIL
    ahead = hits & (np.abs(truth.angles_rad) < math.radians(45))
    assert ahead.sum() > 20 and np.all(truth.points_world[ahead, 1] > 0.05)  # beam 540 is +y


# --------------------------------------------------------------------------- device


def test_read_paces_to_40_hz_with_device_stamps():
    lidar = SimLidar.of_scene(room(), position_m=[0.0, 0.0, 0.5], n_scans=4)
    t0 = time.monotonic()
    with lidar:
        scans = [lidar.read() for _ in range(3)]
        elapsed = time.monotonic() - t0
        seqs = [s.seq for s in scans]
        assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
        assert [s.stamp_ns for s in scans] == [seq * 25_000_000 for seq in seqs]
        assert elapsed >= seqs[-1] / 40.0 - 0.005
        with pytest.raises(drivers.DeviceDisconnected):
            while True:
                lidar.read()
    info = lidar.info()
    assert info["type"] == "sim" and info["model"] == "sim-utm-30lx" and info["n_beams"] == 1081


def test_the_registry_creates_it_and_a_closed_one_cannot_be_read():
    lidar = drivers.create("lidar", {"type": "sim", "seed": 2, "realtime": False}, name="laser0")
    assert isinstance(lidar, SimLidar) and lidar.name == "laser0" and not lidar.is_open
    with pytest.raises(drivers.DriverError):
        lidar.read()


@pytest.mark.parametrize(
    ("key", "value", "field"),
    [
        ("profile", "potato", "lidar.profile"),
        ("seed", -1, "lidar.seed"),
        ("fps", 0, "lidar.fps"),
        ("position_m", [0.0, 1.0], "lidar.position_m"),
        ("rpy_deg", [0, 0, "up"], "lidar.rpy_deg[2]"),
        ("range_sigma_m", -0.01, "lidar.range_sigma_m"),
        ("realtime", "yes", "lidar.realtime"),
        ("n_scans", 0, "lidar.n_scans"),
        ("scene", {"n_rows": 0}, "lidar.scene.n_rows"),
    ],
)
def test_bad_config_raises_config_error_naming_the_field(key, value, field):
    with pytest.raises(drivers.ConfigError) as e:
        drivers.create("lidar", {"type": "sim", key: value})
    assert e.value.field == field
    assert "\n" not in str(e.value) and str(e.value).startswith(field + ": ")


def test_it_scans_the_scene_a_camera_of_the_same_seed_renders():
    from sim_drivers.camera import SimCamera

    camera = SimCamera(profile="corn", seed=9, scene=SMALL_CORN, realtime=False)
    lidar = SimLidar(profile="corn", seed=9, scene=SMALL_CORN, realtime=False)
    a, b = camera.scene.meshes, lidar.scene.meshes
    assert len(a) == len(b) and all(np.array_equal(x.vertices, y.vertices) for x, y in zip(a, b, strict=True))
