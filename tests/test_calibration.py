"""The hand-eye solver (pipeline/calibration.py) on views made with known poses.

Corners are projected with OpenCV from poses chosen here, with pixel noise, so the
true ``X`` is known exactly; the board's detection runs the real ArUco detector on
the board's own pattern image warped into a camera view by the homography of a known
pose. The simulator's board and the command are tested in tests/test_calibrate_cli.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from drivers.types import Intrinsics
from pipeline.calibration import (
    BoardSpec,
    BoardView,
    CalibrationError,
    camera_model,
    detect_board,
    rotation_spread_deg,
    solve_hand_eye,
)

INTR = Intrinsics(848, 480, 430.0, 430.0, 424.0, 240.0)
BOARD = BoardSpec()


def T_of(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(rotvec, dtype=np.float64)).as_matrix()
    T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T)


def angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(A[:3, :3].T @ B[:3, :3]).as_rotvec())))


def project_view(T_camera_board: np.ndarray, rng, noise_px: float = 0.2) -> BoardView | None:
    """The corners a camera at that pose sees (inside the image), with noise, and their
    PnP pose, as detect_board would give them."""
    K, dist = camera_model(INTR)
    rvec = Rotation.from_matrix(T_camera_board[:3, :3]).as_rotvec()
    proj, _ = cv2.projectPoints(BOARD.corners, rvec, T_camera_board[:3, 3], K, dist)
    proj = proj.reshape(-1, 2)
    inside = (
        (proj[:, 0] > 5) & (proj[:, 0] < INTR.width - 5) & (proj[:, 1] > 5) & (proj[:, 1] < INTR.height - 5)
    )
    if inside.sum() < 10 or T_camera_board[2, 3] <= 0:
        return None
    ids = np.flatnonzero(inside)
    pix = proj[ids] + rng.normal(0.0, noise_px, (len(ids), 2))
    ok, r, t = cv2.solvePnP(BOARD.corners[ids], pix, K, dist)
    assert ok
    back, _ = cv2.projectPoints(BOARD.corners[ids], r, t, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((back.reshape(-1, 2) - pix) ** 2, axis=1))))
    return BoardView(ids, pix, T_of(r.ravel(), t.ravel()), rms, 0)


#: the camera on the tool: 3 cm across, 5 cm ahead, 6 cm along the tool's z, turned
X_TRUE = T_of([0.02, -0.03, 1.5], [0.03, -0.05, 0.06])
#: the board in base, face up, 0.5 m out
B_TRUE = T_of([np.pi, 0.0, 0.3], [0.5, 0.1, 0.0])


def eye_in_hand_views(n: int, seed: int = 1, max_deg: float = 30.0, axes: str = "xyz"):
    """``n`` tool poses whose camera sees the board from 0.30-0.40 m, turned up to
    ``max_deg`` about the camera's ``axes``."""
    rng = np.random.default_rng(seed)
    poses, views = [], []
    for _ in range(20 * n):
        if len(views) == n:
            break
        angles = {a: rng.uniform(-max_deg, max_deg) for a in axes}
        R = Rotation.from_euler("xyz", [angles.get(a, 0.0) for a in "xyz"], degrees=True)
        centre = [0.5 * BOARD.squares_x * BOARD.square_m, 0.5 * BOARD.squares_y * BOARD.square_m, 0.0]
        # the camera rotated about the board's centre, 0.30-0.40 m away
        T_cb = T_of(R.as_rotvec(), np.zeros(3))
        T_cb[:3, 3] = -(T_cb[:3, :3] @ centre) + [
            rng.uniform(-0.03, 0.03),
            rng.uniform(-0.03, 0.03),
            rng.uniform(0.3, 0.4),
        ]
        v = project_view(T_cb, rng)
        if v is None:
            continue
        poses.append(B_TRUE @ inv(T_cb) @ inv(X_TRUE))  # T_base_tool with T_cb = inv(X) inv(Tbt) B
        views.append(v)
    assert len(views) == n
    return poses, views


def test_eye_in_hand_is_recovered_to_a_tenth_of_a_millimetre_from_noisy_corners():
    poses, views = eye_in_hand_views(12)
    res = solve_hand_eye(poses, views, BOARD, INTR, "eye_in_hand")
    err_mm = 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3])
    assert err_mm < 0.3
    assert angle_deg(res.X, X_TRUE) < 0.05
    assert 1e3 * np.linalg.norm(res.B[:3, 3] - B_TRUE[:3, 3]) < 0.5
    # 0.2 px noise per axis is 0.28 px per corner
    assert 0.2 < res.rms_px < 0.4
    assert res.n_views == 12 and all(res.used)
    assert not any("--arm-sigma-mm" in note for note in res.notes)  # exact poses: no such note
    # the reported uncertainty is the right size: the error within 4 sigma, sigma < 1 mm
    assert err_mm < 4 * res.sigma_mm and res.sigma_mm < 1.0
    assert res.board_spread_mm < 1.5


def test_eye_to_hand_is_recovered_with_the_board_on_the_tool():
    rng = np.random.default_rng(2)
    X = T_of([np.pi * 0.8, 0.1, 0.2], [0.6, 0.0, 0.5])  # T_base_camera, looking down at the arm
    B = T_of([0.1, 0.2, 0.0], [-0.1, -0.07, 0.12])  # T_tool_board
    poses, views = [], []
    for _ in range(400):
        if len(views) == 12:
            break
        e = [180 + rng.uniform(-25, 25), rng.uniform(-25, 25), rng.uniform(-40, 40)]
        Tbt = T_of(
            Rotation.from_euler("xyz", e, degrees=True).as_rotvec(),
            [0.6 + rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.15 + rng.uniform(0, 0.1)],
        )
        v = project_view(inv(X) @ Tbt @ B, rng)
        if v is not None:
            poses.append(Tbt)
            views.append(v)
    assert len(views) == 12
    res = solve_hand_eye(poses, views, BOARD, INTR, "eye_to_hand")
    assert 1e3 * np.linalg.norm(res.X[:3, 3] - X[:3, 3]) < 1.0
    assert angle_deg(res.X, X) < 0.1
    assert 1e3 * np.linalg.norm(res.B[:3, 3] - B[:3, 3]) < 1.0
    # the same data read as eye-in-hand do not fit: far worse corners
    wrong = solve_hand_eye(poses, views, BOARD, INTR, "eye_in_hand")
    assert wrong.rms_px > 10 * res.rms_px


def test_a_view_whose_tool_pose_is_wrong_is_dropped_and_the_rest_still_give_x():
    poses, views = eye_in_hand_views(12, seed=3)
    bad = poses[4].copy()
    bad[:3, 3] += [0.02, 0.0, 0.0]  # the arm reported a pose 2 cm off (read while moving)
    poses[4] = bad
    res = solve_hand_eye(poses, views, BOARD, INTR, "eye_in_hand")
    assert res.used[4] is False and sum(res.used) == 11
    assert any(n.startswith("view 4:") for n in res.notes)
    assert 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3]) < 0.5
    assert res.view_rms_px[4] > 10 * res.rms_px


def test_turning_the_tool_about_one_axis_only_is_refused_by_name():
    poses, views = eye_in_hand_views(8, seed=4, axes="z")
    # relative to the first pose the camera's turns are all about its z, and so the tool's
    assert rotation_spread_deg(poses)[1] < 1.0
    with pytest.raises(CalibrationError, match="one axis only"):
        solve_hand_eye(poses, views, BOARD, INTR, "eye_in_hand")


def test_too_few_views_and_mismatched_inputs_are_errors():
    poses, views = eye_in_hand_views(6, seed=5)
    with pytest.raises(CalibrationError, match="4 views with the board, at least 5"):
        solve_hand_eye(poses[:4], views[:4], BOARD, INTR)
    with pytest.raises(CalibrationError, match="6 tool poses but 5 board views"):
        solve_hand_eye(poses, views[:5], BOARD, INTR)
    with pytest.raises(CalibrationError, match="mode must be"):
        solve_hand_eye(poses, views, BOARD, INTR, "eye_on_hand")


def board_image(T_camera_board: np.ndarray, px_per_square: int = 80) -> np.ndarray:
    """The board's own pattern (OpenCV's generateImage) warped into an 848x480 view by
    the plane homography of ``T_camera_board``: an image with a known board pose."""
    w, h = BOARD.squares_x * px_per_square, BOARD.squares_y * px_per_square
    pattern = BOARD.cv_board.generateImage((w, h), marginSize=0, borderBits=1)
    s = BOARD.square_m / px_per_square  # metres per pattern pixel (pixel centres at (i + 0.5) s)
    S = np.array([[s, 0, 0.5 * s], [0, s, 0.5 * s], [0, 0, 1.0]])
    R, t = T_camera_board[:3, :3], T_camera_board[:3, 3]
    H = INTR.K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
    out = cv2.warpPerspective(pattern, H, (INTR.width, INTR.height), flags=cv2.INTER_AREA, borderValue=128)
    return np.repeat(out[:, :, None], 3, axis=2)


def test_the_board_is_found_and_posed_in_an_image_of_known_pose():
    T = T_of(Rotation.from_euler("xyz", [20, -15, 5], degrees=True).as_rotvec(), [-0.09, -0.06, 0.33])
    v = detect_board(board_image(T), INTR, BOARD)
    assert len(v.ids) == BOARD.n_corners and v.n_markers == (BOARD.squares_x * BOARD.squares_y) // 2
    assert 1e3 * np.linalg.norm(v.T_camera_board[:3, 3] - T[:3, 3]) < 1.0
    assert angle_deg(v.T_camera_board, T) < 0.3
    assert v.rms_px < 0.5


def test_an_image_without_the_board_or_of_the_wrong_shape_is_a_clear_error():
    blank = np.full((480, 848, 3), 128, np.uint8)
    with pytest.raises(CalibrationError, match="no DICT_4X4_50 marker"):
        detect_board(blank, INTR, BOARD)
    with pytest.raises(CalibrationError, match="uint8"):
        detect_board(blank.astype(np.float32), INTR, BOARD)
    with pytest.raises(CalibrationError, match="intrinsics 848x480"):
        detect_board(blank[:240], INTR, BOARD)
    # another dictionary's board: its markers are not this board's
    other = BoardSpec(dictionary="DICT_6X6_250")
    T = T_of([0.0, 0.0, 0.0], [-0.1, -0.07, 0.35])
    with pytest.raises(CalibrationError, match="DICT_6X6_250"):
        detect_board(board_image(T), INTR, other)


def test_board_spec_refuses_what_cannot_be_printed():
    with pytest.raises(ValueError, match="marker_m must be"):
        BoardSpec(square_m=0.02, marker_m=0.02)
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        BoardSpec(dictionary="DICT_9X9_1")
    with pytest.raises(ValueError, match="need 60 markers, DICT_4X4_50 has 50"):
        BoardSpec(squares_x=12, squares_y=10)
    with pytest.raises(ValueError, match="2..50"):
        BoardSpec(squares_x=1)
    assert BoardSpec().n_corners == 24 and BoardSpec().corners.shape == (24, 3)


def test_camera_model_takes_brown_conrady_and_refuses_what_opencv_cannot_undo():
    K, d = camera_model(
        Intrinsics(640, 480, 500.0, 501.0, 320.0, 240.0, "brown_conrady", (0.1, -0.2, 0.001, 0.002, 0.03))
    )
    assert K[1, 1] == 501.0 and d.tolist() == [0.1, -0.2, 0.001, 0.002, 0.03]
    _, d0 = camera_model(
        Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0, "inverse_brown_conrady", (0, 0, 0, 0, 0))
    )
    assert not d0.any()
    with pytest.raises(CalibrationError, match="kannala_brandt4"):
        camera_model(Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0, "kannala_brandt4", (0.1, 0, 0, 0)))


def perturb_pose(T: np.ndarray, rng, mm: float, deg: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += rng.normal(0.0, mm * 1e-3, 3)
    out[:3, :3] = out[:3, :3] @ Rotation.from_rotvec(np.radians(rng.normal(0.0, deg, 3))).as_matrix()
    return out


def test_views_left_turning_about_one_axis_after_outliers_go_are_refused():
    # ten views turned about the camera's z only, and the four tilted ones with tool poses
    # 2 cm off: once those are dropped, what is left cannot fix X
    poses, views = eye_in_hand_views(10, seed=7, axes="z")
    more_poses, more_views = eye_in_hand_views(4, seed=8, axes="x", max_deg=25.0)
    for T in more_poses:
        T[:3, 3] += [0.02, 0.0, 0.0]
    with pytest.raises(
        CalibrationError, match="the views left after outliers turned the tool about one axis"
    ):
        solve_hand_eye(poses + more_poses, views + more_views, BOARD, INTR)


def test_the_views_jackknife_sees_the_arms_own_pose_error_the_pixels_do_not():
    # tool poses off by 0.3 mm / 0.03 deg per axis (a real arm's kinematics): the error
    # grows to millimetres, the corners' covariance does not notice, the jackknife does
    rng = np.random.default_rng(11)
    inside = 0
    for seed in range(4):
        poses, views = eye_in_hand_views(15, seed=seed)
        poses = [perturb_pose(T, rng, 0.3, 0.03) for T in poses]
        res = solve_hand_eye(poses, views, BOARD, INTR)
        err = 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3])
        assert res.sigma_jackknife_mm > 2.0 * res.sigma_fit_mm
        assert res.sigma_mm == max(res.sigma_fit_mm, res.sigma_jackknife_mm)
        assert any("--arm-sigma-mm" in note for note in res.notes)  # and says what to do
        inside += err <= 3.0 * res.sigma_mm
    assert inside == 4  # measured: errors 1.0-2.8 mm, sigmas 1.5-2.5 mm


def test_a_board_printed_one_percent_small_is_measured_and_with_fit_scale_not_taken_into_x():
    global BOARD
    printed = BoardSpec(square_m=0.0297, marker_m=0.022275)  # 99 % of the given 30 / 22.5 mm
    K, dist = camera_model(INTR)
    nominal, BOARD = BOARD, printed
    try:
        poses, views = eye_in_hand_views(15, seed=2)
    finally:
        BOARD = nominal
    # the views as detect_board gives them: PnP with the size the user gave
    given = []
    for v in views:
        ok, r, t = cv2.solvePnP(BOARD.corners[v.ids], v.image_points, K, dist)
        given.append(BoardView(v.ids, v.image_points, T_of(r.ravel(), t.ravel()), v.rms_px, 0))
    # by default the size given is used, and the print's error goes into X (millimetres),
    # but the views measure the board and say so
    given_size = solve_hand_eye(poses, given, BOARD, INTR)
    assert 1e3 * np.linalg.norm(given_size.X[:3, 3] - X_TRUE[:3, 3]) > 2.0
    assert given_size.board_scale == pytest.approx(0.99, abs=0.001) and given_size.board_scale_sigma < 0.001
    # fitted, the scale is the print's and X is right
    res = solve_hand_eye(poses, given, BOARD, INTR, fit_scale=True)
    assert res.board_scale == pytest.approx(0.99, abs=0.001)
    assert 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3]) < 0.5
    # with the arm's poses off as well, the scale and the poses' corrections fit together
    # (measured: 0.91 mm; 2.25 mm with the scale alone, 3.9 mm with neither)
    rng = np.random.default_rng(3)
    off_poses = [perturb_pose(T, rng, 0.3, 0.03) for T in poses]
    both = solve_hand_eye(off_poses, given, BOARD, INTR, fit_scale=True, arm_sigma_mm=0.3, arm_sigma_deg=0.03)
    scale_only = solve_hand_eye(off_poses, given, BOARD, INTR, fit_scale=True)
    assert both.board_scale == pytest.approx(0.99, abs=0.005)
    err_both = 1e3 * np.linalg.norm(both.X[:3, 3] - X_TRUE[:3, 3])
    assert err_both < 1.5 and err_both < 0.6 * 1e3 * np.linalg.norm(scale_only.X[:3, 3] - X_TRUE[:3, 3])


def test_with_the_arms_sigma_each_tool_pose_is_corrected_and_x_comes_closer_to_the_truth():
    # tool poses off by 0.3 mm / 0.03 deg per axis, drawn per pose: taken as exact they
    # put a millimetre or more into X; corrected within that sigma, X comes back closer,
    # the corrections are of the size of the error, and the sigma still covers the error
    rng = np.random.default_rng(5)
    exact, corrected, exact_deg, corrected_deg = [], [], [], []
    for seed in range(4):
        poses, views = eye_in_hand_views(12, seed=20 + seed)
        poses = [perturb_pose(T, rng, 0.3, 0.03) for T in poses]
        plain = solve_hand_eye(poses, views, BOARD, INTR)
        res = solve_hand_eye(poses, views, BOARD, INTR, arm_sigma_mm=0.3, arm_sigma_deg=0.03)
        assert plain.tool_correction_mm == 0.0 and plain.arm_sigma_mm == 0.0
        assert (res.arm_sigma_mm, res.arm_sigma_deg) == (0.3, 0.03)
        assert 0.05 < res.tool_correction_mm < 0.6 and 0.003 < res.tool_correction_deg < 0.06
        exact.append(1e3 * np.linalg.norm(plain.X[:3, 3] - X_TRUE[:3, 3]))
        corrected.append(1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3]))
        exact_deg.append(angle_deg(plain.X, X_TRUE))
        corrected_deg.append(angle_deg(res.X, X_TRUE))
        assert corrected[-1] <= 3.0 * res.sigma_mm
        assert not any("times the arm sigma given" in n for n in res.notes)  # the right sigma
    # measured: exact 1.1-2.7 mm / 0.25-0.82 deg, corrected 0.43-0.64 mm / 0.07-0.18 deg
    # (sigma 0.68-0.79 mm), corrections 0.18-0.25 mm / 0.013-0.019 deg RMS
    assert np.mean(corrected) < 0.6 * np.mean(exact)
    assert np.mean(corrected_deg) < 0.6 * np.mean(exact_deg)


def test_the_arms_sigma_on_exact_poses_moves_them_little_and_keeps_x():
    # measured: 0.44 mm / 0.10 deg (0.53 mm / 0.08 deg taken as exact), corrections
    # 0.07 mm / 0.009 deg RMS
    poses, views = eye_in_hand_views(12, seed=9)
    res = solve_hand_eye(poses, views, BOARD, INTR, arm_sigma_mm=0.3, arm_sigma_deg=0.03)
    assert 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3]) < 0.8
    assert angle_deg(res.X, X_TRUE) < 0.15
    assert res.tool_correction_mm < 0.3
    assert any("the arm is likely better than that" in n for n in res.notes)  # and it says so


def test_a_sigma_a_third_of_the_arms_error_is_said_to_be_too_small():
    # poses 0.3 mm / 0.03 deg off, given as 0.1 mm / 0.01 deg: moved 1.8 times that (measured)
    rng = np.random.default_rng(7)
    poses, views = eye_in_hand_views(12, seed=22)
    poses = [perturb_pose(T, rng, 0.3, 0.03) for T in poses]
    res = solve_hand_eye(poses, views, BOARD, INTR, arm_sigma_mm=0.1, arm_sigma_deg=0.01)
    assert res.tool_correction_mm > 1.3 * 0.1
    assert any("the arm is likely worse than that" in n for n in res.notes)


def test_a_pose_far_off_is_still_dropped_with_the_arms_sigma_not_corrected_away():
    poses, views = eye_in_hand_views(12, seed=3)
    poses[4] = poses[4].copy()
    poses[4][:3, 3] += [0.02, 0.0, 0.0]
    res = solve_hand_eye(poses, views, BOARD, INTR, arm_sigma_mm=0.3, arm_sigma_deg=0.03)
    assert res.used[4] is False and sum(res.used) == 11
    assert 1e3 * np.linalg.norm(res.X[:3, 3] - X_TRUE[:3, 3]) < 0.8


@pytest.mark.parametrize(
    ("mm", "deg", "match"),
    [
        (0.3, 0.0, "both"),
        (0.0, 0.03, "both"),
        (-0.1, 0.03, "not negative"),
        (float("nan"), 0.03, "finite"),
        (0.3, float("inf"), "finite"),
    ],
)
def test_the_arms_sigma_needs_both_halves_finite_and_not_negative(mm, deg, match):
    poses, views = eye_in_hand_views(6, seed=1)
    with pytest.raises(CalibrationError, match=match):
        solve_hand_eye(poses, views, BOARD, INTR, arm_sigma_mm=mm, arm_sigma_deg=deg)
