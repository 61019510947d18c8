"""The simulated ChArUco calibration board (``profile: board``).

OpenCV's own ``cv2.aruco.CharucoDetector`` reads the board in simulated D405 frames,
and ``cv2.solvePnP`` on what it finds recovers the truth's ``T_camera_board``: the
pattern is OpenCV's and the truth's frames are OpenCV's board frame. The bounds are
set from what was measured (seed 0; seeds 1-2 within a few percent), with margin:

======================================  =================  ===========  ============
view                                    corner error max   PnP |dt|     PnP |dR|
======================================  =================  ===========  ============
default 7x5, 0.35 m, tilt 10, 848x480   0.53 px            0.24 mm      0.32 deg
default 7x5, tilt 35, yaw 30, 848x480   0.36 px            0.22 mm      0.04 deg
9x6 20/15 mm 5X5, tilt 35, yaw 30, 720p 0.76 px            0.26 mm      0.10 deg
the first two, 4x4 supersampled         0.24 px            0.24 mm      0.07 deg
======================================  =================  ===========  ============

The renderer samples each pixel at its centre, with no anti-aliasing: an edge's
position is quantised to whole pixels, and on a board whose rows run along the image
rows (yaw 0) the errors of a row of corners are alike and do not average out, which
is why the default view's rotation is the worst. On a supersampled render the
detected corners are within a quarter pixel of the truth's.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError
from sim_drivers.board import BoardSceneParams, marker_cells, pattern_cells
from sim_drivers.camera import SimCamera
from sim_drivers.export import export_dataset, export_profiles
from sim_drivers.scene import Part, project, transform_points

#: the non-default board of the tilted view
SMALL_5X5 = {
    "squares_x": 9,
    "squares_y": 6,
    "square_mm": 20.0,
    "marker_mm": 15.0,
    "dictionary": "DICT_5X5_100",
}


def board_camera(**kwargs) -> SimCamera:
    return SimCamera(profile="board", seed=0, realtime=False, **kwargs)


@pytest.fixture(scope="module")
def default_camera() -> SimCamera:
    """The default board from the profile's default view: 0.35 m over it, tilted 10 deg."""
    return board_camera()


def distortion(intrinsics) -> np.ndarray:
    """OpenCV's distortion vector of a frame's intrinsics (the simulator's are pinhole)."""
    if intrinsics.model == "none":
        return np.zeros(5)
    assert intrinsics.model == "brown_conrady", intrinsics.model
    return np.asarray(intrinsics.coeffs, dtype=np.float64)


def detect(color: np.ndarray, board) -> tuple[np.ndarray, np.ndarray, int]:
    """OpenCV's ChArUco detection on an RGB image: ``(corners (N, 2), ids (N,), markers)``."""
    gray = cv2.cvtColor(color, cv2.COLOR_RGB2GRAY)
    corners, ids, _, marker_ids = cv2.aruco.CharucoDetector(board.opencv_board()).detectBoard(gray)
    if ids is None:
        return np.zeros((0, 2)), np.zeros(0, int), 0 if marker_ids is None else len(marker_ids)
    return corners.reshape(-1, 2), ids.ravel(), len(marker_ids)


def pnp_error(corners: np.ndarray, ids: np.ndarray, board, intrinsics) -> tuple[float, float]:
    """``solvePnP`` on detected corners against the truth: ``(|dt| mm, |dR| deg)``."""
    objects = board.opencv_board().getChessboardCorners()[ids]
    ok, rvec, tvec = cv2.solvePnP(objects, corners, intrinsics.K, distortion(intrinsics))
    assert ok
    R, _ = cv2.Rodrigues(rvec)
    truth = board.T_camera_board
    dt_mm = 1000.0 * float(np.linalg.norm(tvec.ravel() - truth[:3, 3]))
    dr_deg = float(np.degrees(Rotation.from_matrix(R.T @ truth[:3, :3]).magnitude()))
    return dt_mm, dr_deg


def n_inner(board) -> int:
    return (board.squares_x - 1) * (board.squares_y - 1)


def supersampled(camera: SimCamera, factor: int = 4) -> np.ndarray:
    """Frame 0's noise-free colour rendered at ``factor`` times the resolution and
    box-filtered back: ``(H, W, 3)`` uint8 RGB, as a camera's pixel integrates light."""
    K = camera.intrinsics
    h, w = K.height, K.width
    big = camera.renderer.render(K.scaled(factor * w, factor * h), camera.path(0)).color
    return np.clip(big.reshape(h, factor, w, factor, 3).mean(axis=(1, 3)) + 0.5, 0, 255).astype(np.uint8)


# --------------------------------------------------------------------------- detection and pose


def test_opencv_finds_every_inner_corner_with_its_id_in_a_d405_frame(default_camera):
    frame, truth = default_camera.frame_at(0), default_camera.ground_truth(0)
    (board,) = truth.targets
    assert frame.intrinsics == truth.intrinsics and truth.intrinsics.width == 848
    assert 0.34 < np.linalg.norm(frame.T_world_camera[:3, 3] - default_camera.scene.look_at) < 0.36
    corners, ids, n_markers = detect(frame.color, board)
    assert n_markers == board.squares_x * board.squares_y // 2
    assert sorted(ids) == list(range(n_inner(board)))
    # a corner is where the truth projects its id's corner (neighbours are ~40 px apart)
    err = np.linalg.norm(corners - board.corners_uv[ids], axis=1)
    assert err.max() < 1.0, err.max()


def test_pnp_on_the_detected_corners_recovers_the_true_board_pose(default_camera):
    frame, truth = default_camera.frame_at(0), default_camera.ground_truth(0)
    (board,) = truth.targets
    corners, ids, _ = detect(frame.color, board)
    assert len(ids) == n_inner(board)
    dt_mm, dr_deg = pnp_error(corners, ids, board, frame.intrinsics)
    assert dt_mm < 1.0 and dr_deg < 0.5, (dt_mm, dr_deg)  # measured 0.24 mm, 0.32 deg


@pytest.mark.parametrize(
    ("scene", "size"),
    [({"yaw_deg": 30.0}, (848, 480)), ({"yaw_deg": 30.0, **SMALL_5X5}, (1280, 720))],
    ids=["7x5-4x4", "9x6-5x5"],
)
def test_a_tilted_yawed_view_of_any_board_gives_the_true_pose(scene, size):
    camera = board_camera(scene=scene, tilt_deg=35.0, width=size[0], height=size[1])
    frame, truth = camera.frame_at(0), camera.ground_truth(0)
    (board,) = truth.targets
    assert (board.squares_x, board.squares_y, board.dictionary) == (
        scene.get("squares_x", 7),
        scene.get("squares_y", 5),
        scene.get("dictionary", "DICT_4X4_50"),
    )
    corners, ids, _ = detect(frame.color, board)
    assert sorted(ids) == list(range(n_inner(board)))
    assert np.linalg.norm(corners - board.corners_uv[ids], axis=1).max() < 1.5
    dt_mm, dr_deg = pnp_error(corners, ids, board, frame.intrinsics)
    assert dt_mm < 1.0 and dr_deg < 0.25, (dt_mm, dr_deg)  # measured <= 0.26 mm, 0.10 deg


@pytest.mark.parametrize("scene", [{}, {"yaw_deg": 30.0}], ids=["yaw0", "yaw30"])
def test_on_an_antialiased_render_the_truth_is_exact_to_a_fraction_of_a_pixel(scene):
    camera = board_camera(scene=scene, tilt_deg=10.0 if not scene else 35.0)
    (board,) = camera.ground_truth(0).targets
    corners, ids, _ = detect(supersampled(camera), board)
    assert sorted(ids) == list(range(n_inner(board)))
    err = np.linalg.norm(corners - board.corners_uv[ids], axis=1)
    assert err.mean() < 0.15 and err.max() < 0.4, (err.mean(), err.max())  # measured <= 0.11, 0.24 px
    dt_mm, dr_deg = pnp_error(corners, ids, board, camera.intrinsics)
    assert dt_mm < 0.5 and dr_deg < 0.15, (dt_mm, dr_deg)  # measured <= 0.24 mm, 0.07 deg


# --------------------------------------------------------------------------- frames and pixels


def test_the_board_frame_is_opencvs_on_a_face_up_board_at_its_place():
    params = {"center_xy": [0.10, -0.05], "z_m": 0.02, "yaw_deg": 30.0}
    camera = board_camera(scene=params)
    (board,) = camera.scene.targets
    T = board.T_world_board
    yaw = math.radians(30.0)
    np.testing.assert_allclose(T[:3, 0], [math.cos(yaw), math.sin(yaw), 0.0], atol=1e-12)  # x: yawed +x
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)  # z: into the board, down
    np.testing.assert_allclose(np.cross(T[:3, 0], T[:3, 1]), T[:3, 2], atol=1e-12)
    np.testing.assert_allclose(board.corners_board, board.opencv_board().getChessboardCorners(), atol=1e-7)
    centre = transform_points(T, [3.5 * board.square_m, 2.5 * board.square_m, 0.0])
    np.testing.assert_allclose(centre, [0.10, -0.05, 0.02], atol=1e-12)
    np.testing.assert_allclose(camera.scene.look_at, [0.10, -0.05, 0.02])
    assert np.allclose(board.corners_world[:, 2], 0.02)
    assert {m.instance_id for m in camera.scene.meshes} == {0}
    assert {m.part_id for m in camera.scene.meshes} == {Part.BOARD, Part.TABLE}
    for mesh in camera.scene.meshes:  # flat, matte and facing up (+z), by normals and by winding
        v = mesh.vertices[mesh.triangles]
        assert np.all(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])[:, 2] > 0), mesh.category
        np.testing.assert_array_equal(mesh.normals, np.tile([0.0, 0.0, 1.0], (len(mesh.vertices), 1)))
        assert mesh.material.specular == 0.0
    np.testing.assert_allclose([m.vertices[:, 2].max() for m in camera.scene.meshes], [0.02, 0.02, 0.017])
    truth = camera.ground_truth(0)
    T_cb = truth.targets[0].T_camera_board
    np.testing.assert_allclose(T_cb, np.linalg.inv(truth.T_world_camera) @ T, atol=1e-12)


def test_white_squares_render_bright_and_black_ones_dark_where_the_truth_projects_them(default_camera):
    frame, truth = default_camera.frame_at(0), default_camera.ground_truth(0)
    (board,) = truth.targets
    s, m = board.square_m, board.marker_m
    # a ChArUco board's white squares are those holding a marker (OpenCV's own corners)
    white = {
        tuple(int(c // s) for c in np.min(corners, axis=0)[1::-1])
        for corners in board.opencv_board().getObjPoints()
    }
    assert len(white) == board.squares_x * board.squares_y // 2
    margin = 0.5 * (s - m)  # the white paper round a marker, then the marker's black border bit
    bit = m / marker_cells(board.dictionary)
    paper, ink, depth_err = [], [], []
    for i in range(board.squares_y):
        for j in range(board.squares_x):
            if (i, j) in white:
                points = [(paper, j * s + 0.5 * margin), (ink, j * s + margin + 0.5 * bit)]
            else:
                points = [(ink, (j + 0.5) * s)]
            for samples, x in points:
                p_cam = transform_points(board.T_camera_board, [x, (i + 0.5) * s, 0.0])
                u, v = np.rint(project(truth.intrinsics, p_cam)).astype(int)
                assert truth.part_ids[v, u] == Part.BOARD
                depth_err.append(abs(truth.depth_m[v, u] - p_cam[2]))
                samples.append(frame.color[v, u].mean())
    assert len(paper) == len(white) and len(ink) == board.squares_x * board.squares_y
    assert min(paper) > 180 and max(ink) < 50, (min(paper), max(ink))  # measured ~230 and ~13
    assert max(depth_err) < 1e-3  # the top face lies where the truth says
    # beside the board: the grey table, 3 mm lower
    p_cam = transform_points(board.T_camera_board, [-0.02, 0.5 * board.squares_y * s, 0.0])
    u, v = np.rint(project(truth.intrinsics, p_cam)).astype(int)
    assert truth.part_ids[v, u] == Part.TABLE and 80 < frame.color[v, u].mean() < 160


def test_the_board_mesh_is_a_few_hundred_triangles_of_merged_runs(default_camera):
    # 7 x 5 squares of 8 cells: 2240 cells would be 4480 triangles one per cell
    assert default_camera.scene.n_triangles < 1000


# --------------------------------------------------------------------------- parameters


@pytest.mark.parametrize(
    ("scene", "key", "fragment"),
    [
        ({"squares_x": 1}, "squares_x", "2..20"),
        ({"squares_y": 21}, "squares_y", "2..20"),
        ({"squares_x": 7.0}, "squares_x", "integer"),
        ({"square_mm": 4.0}, "square_mm", "[5.0, 200.0]"),
        ({"square_mm": 201}, "square_mm", "[5.0, 200.0]"),
        ({"marker_mm": 30.0}, "marker_mm", "(0, square_mm"),
        ({"marker_mm": 0.0}, "marker_mm", "(0, square_mm"),
        ({"dictionary": "DICT_9X9_1"}, "dictionary", "unknown ArUco dictionary"),
        ({"dictionary": 50}, "dictionary", "expected a name"),
        ({"squares_x": 20, "squares_y": 20}, "dictionary", "has 50 markers"),
        ({"marker_mm": 22.2}, "marker_mm", "off a whole-cell grid"),
        ({"center_xy": [0.1]}, "center_xy", "pair of numbers"),
        ({"table": "yes"}, "table", "true or false"),
        ({"light_elevation_deg": 5.0}, "light_elevation_deg", "[10.0, 90.0]"),
        ({"colour": "white"}, "colour", "unknown board scene parameter"),
    ],
)
def test_bad_parameters_are_one_line_config_errors_naming_the_key(scene, key, fragment):
    with pytest.raises(ConfigError) as e:
        board_camera(scene=scene)
    assert e.value.field == f"camera.scene.{key}"
    assert fragment in e.value.problem and "\n" not in str(e.value), str(e.value)


def test_an_unrepresentable_ratio_is_refused_with_ratios_that_work():
    with pytest.raises(ConfigError) as e:
        BoardSceneParams.from_dict({"marker_mm": 22.2}, "camera.scene")
    assert "must be 6k of n cells" in e.value.problem and "22.5 (6 of 8 cells)" in e.value.problem, (
        e.value.problem
    )
    offered = [float(w.split(" (")[0]) for w in e.value.problem.split("marker_mm ")[-1].split(", ")]
    assert len(offered) == 4 and 22.5 in offered
    for marker_mm in offered:  # each size it offers draws in whole cells
        assert BoardSceneParams.from_dict({"marker_mm": marker_mm}).marker_mm == marker_mm
    assert pattern_cells(30.0, 22.5, "DICT_4X4_50") == (8, 1)
    assert pattern_cells(20.0, 15.0, "DICT_5X5_100") == (56, 6)  # 7 bits a marker: 42 of 56 cells
    assert pattern_cells(30.0, 22.2, "DICT_4X4_50") is None


def test_a_board_of_any_whole_cell_ratio_and_dictionary_builds_and_is_found():
    scene = {
        "squares_x": 5,
        "squares_y": 4,
        "square_mm": 40.0,
        "marker_mm": 28.0,
        "dictionary": "DICT_6X6_50",
    }
    camera = board_camera(scene=scene)  # 8 cells a 6x6 marker: 28/40 = 0.7 = 56/80 cells
    (board,) = camera.ground_truth(0).targets
    corners, ids, _ = detect(camera.frame_at(0).color, board)
    assert sorted(ids) == list(range(n_inner(board)))


# --------------------------------------------------------------------------- export and the CLI


def test_export_refuses_the_board_and_all_leaves_it_out(tmp_path):
    assert "board" not in export_profiles("all")
    assert export_profiles("all") == ["tea", "corn", "flower"]
    with pytest.raises(ValueError, match="the board profile has no classes to label"):
        export_profiles("board")
    with pytest.raises(ValueError, match="no classes to label"):
        export_dataset("board", 1, tmp_path / "ds", progress=False)
    assert not (tmp_path / "ds").exists()


def test_harvestd_sim_export_of_the_board_is_a_one_line_error_and_snapshot_works(tmp_path, capsys):
    from service.cli import main

    rc = main(["sim", "export", "--profile", "board", "--n", "1", "--out", str(tmp_path / "ds")])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("harvestd: config error: --profile: the board profile has no classes to label")
    out = tmp_path / "board.png"
    cmd = ["sim", "snapshot", "--profile", "board", "--out", str(out), "--width", "424", "--height", "240"]
    assert main(cmd) == 0
    image = cv2.imread(str(out))
    assert image.shape == (240, 3 * 424, 3)
    np.testing.assert_array_equal(image[:, :424, ::-1], board_camera(width=424, height=240).frame_at(0).color)


def test_a_board_camera_has_no_stems_to_cut():
    with pytest.raises(ValueError, match="no stems"):
        board_camera().cut(np.zeros(3))


def _m(values) -> np.ndarray:
    return np.asarray(values, dtype=np.float64).reshape(4, 4)


def _rigid(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_a_board_on_the_arm_is_seen_by_the_fixed_camera_where_the_arm_holds_it():
    T_base_camera = _rigid([math.pi, 0.05, 0.02], [0.01, 0.45, 0.80])  # above, looking down
    T_tool_board = _rigid([0.01, -0.02, 0.03], [-0.105, -0.075, 0.05])
    path = {
        "type": "board_on_arm",
        "T_base_camera": T_base_camera.reshape(16).tolist(),
        "T_tool_board": T_tool_board.reshape(16).tolist(),
    }
    cam = SimCamera(profile="board", seed=0, realtime=False, path=path, scene={"yaw_deg": 15.0})
    tool = [_rigid([math.pi, 0.0, 0.0], [0.0, 0.45, 0.35])]
    cam.mount(lambda: tool[0])
    with cam:
        for T_base_tool in (tool[0], _rigid([math.pi * 0.95, 0.1, 0.2], [0.03, 0.42, 0.33])):
            tool[0] = T_base_tool
            frame = cam.read(2.0)
            truth = cam.ground_truth(frame.seq).targets[0]
            expected = np.linalg.inv(T_base_camera) @ T_base_tool @ T_tool_board
            assert np.allclose(truth.T_camera_board, expected, atol=1e-9)
            # OpenCV finds it there in the frame
            board = truth.opencv_board()
            gray = cv2.cvtColor(frame.color, cv2.COLOR_RGB2GRAY)
            corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
            assert ids is not None and len(ids) == 24
            obj = board.getChessboardCorners()[ids.ravel()]
            ok, rvec, tvec = cv2.solvePnP(obj, corners, frame.intrinsics.K, np.zeros(5))
            assert ok and 1e3 * np.linalg.norm(tvec.ravel() - expected[:3, 3]) < 2.0
            # the frame reports where the fixed camera is, not where it was rendered from
            assert np.allclose(frame.T_world_camera, T_base_camera)


def test_a_board_on_arm_path_needs_both_poses_and_a_board_scene():
    eye = np.eye(4).reshape(16).tolist()
    with pytest.raises(ConfigError, match="camera.path.T_tool_board"):
        SimCamera(profile="board", path={"type": "board_on_arm", "T_base_camera": eye})
    cam = SimCamera(profile="tea", path={"type": "board_on_arm", "T_base_camera": eye, "T_tool_board": eye})
    cam.mount(lambda: np.eye(4))
    with pytest.raises(ConfigError, match="board_on_arm: the tea scene has no calibration board"):
        cam.open()
