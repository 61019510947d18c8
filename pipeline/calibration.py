"""Hand-eye calibration: where the camera is on the arm (eye-in-hand, ``T_tool_camera``)
or in the arm's base frame (a fixed mount, ``T_base_camera``), from views of a ChArUco
board (docs/calibration.md).

The board is OpenCV's ChArUco board (:class:`BoardSpec`): a chessboard whose white
squares hold ArUco markers, so that every inner corner it shows is identified even
when the board is seen in part. Its frame is OpenCV's: origin at the pattern's outer
top-left corner, x along its columns, y along its rows, z into the board; a corner is
``(x, y, 0)``.

Each view pairs the arm's tool pose ``T_base_tool`` (forward kinematics at rest) with
the board's corners the camera found in its image (:func:`detect_board`). With the
camera on the tool and the board fixed in the base frame, every view ``i`` satisfies

    T_camera_board_i = inv(X) @ inv(T_base_tool_i) @ B      X = T_tool_camera, B = T_base_board

and with the camera fixed and the board on the tool

    T_camera_board_i = inv(X) @ T_base_tool_i @ B           X = T_base_camera, B = T_tool_board.

:func:`solve_hand_eye` starts from OpenCV's closed-form solutions of ``AX = XB``
(``cv2.calibrateHandEye``; Tsai, Park, Horaud, Andreff, Daniilidis: the one whose
answer reprojects the corners best), then refines ``X`` and ``B`` together by least
squares on every corner's reprojection error in pixels (a robust loss, so that a
corner found wrong pulls little), drops views whose error stands out and solves again.
The result says how well the data pin it down: the corners' error per view, how far
the board seems to move between views when each is posed with the answer, and the
answer's standard deviation from the fit's covariance. A set of poses that turns the
tool about one axis only cannot fix ``X`` (its translation along that axis is free):
it is refused by name before anything is solved. Given the arm's own accuracy
(``arm_sigma_mm``, ``arm_sigma_deg``), each view's tool pose is corrected in the fit
as well, within that prior, instead of being taken as exact.

Pure: numpy, OpenCV and scipy; no I/O. Metres, radians inside, degrees in reports.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from drivers.types import Intrinsics, Pose

Mode = Literal["eye_in_hand", "eye_to_hand"]
MODES: tuple[str, ...] = ("eye_in_hand", "eye_to_hand")

#: OpenCV's closed-form hand-eye methods, tried in turn for the starting point
_INIT_METHODS = {
    "tsai": cv2.CALIB_HAND_EYE_TSAI,
    "park": cv2.CALIB_HAND_EYE_PARK,
    "horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}

#: a view whose corners reproject worse than this many times the views' median RMS
#: (and worse than :data:`OUTLIER_MIN_PX`) is dropped and the rest solved again
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 1.0
#: a fitted board scale whose sigma is above this is not fitted (the views do not tell it)
MAX_SCALE_SIGMA = 0.002
#: the tool's rotations must span more than one axis: the second largest RMS turn
#: (:func:`rotation_spread_deg`) at least this. The bootstrap's turns alone (6, 6, 10 deg
#: each way) give 3.5; without one x and one y turn, 3.0
MIN_SECOND_ROTATION_DEG = 2.5
#: with the tool poses taken as exact, a views' jackknife sigma this many times the
#: corners' says the poses are off by more than the pixels (on the simulator: 0.65-1.44
#: with exact poses, 2.4-7.3 with the arm 0.3 mm / 0.03 deg off, 30 runs each)
POSE_ERROR_RATIO = 2.0
#: with the arm's sigma given, the tool poses' RMS shift over it outside these bounds
#: says the sigma is not the arm's (on the simulator, 10 runs a row: 0.66-1.03 when it
#: is; 0.21-0.42 when it is over three times the arm's error or the poses are exact;
#: 1.14-2.62 when it is a third of it)
CORRECTION_RATIO = (0.5, 1.3)
#: forward-difference step of the corrections' fit (scipy's own: the square root of eps)
_STEP = math.sqrt(np.finfo(float).eps)


class CalibrationError(ValueError):
    """Views that give no calibration (no board in an image, too few views, motions
    that cannot fix the answer), with what to do about it."""


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board as printed: ``squares_x`` x ``squares_y`` squares of
    ``square_m``, markers of ``marker_m`` from ``cv2.aruco`` dictionary ``dictionary``
    (a ``DICT_*`` name). Measure the printed squares: the scale of the answer's
    translation is the scale of ``square_m``."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.030
    marker_m: float = 0.0225
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if not (isinstance(self.squares_x, int) and isinstance(self.squares_y, int)):
            raise ValueError(f"board: squares must be integers, got {self.squares_x!r} x {self.squares_y!r}")
        if not (2 <= self.squares_x <= 50 and 2 <= self.squares_y <= 50):
            raise ValueError(f"board: squares must be 2..50 each, got {self.squares_x} x {self.squares_y}")
        if not (math.isfinite(self.square_m) and 0.001 <= self.square_m <= 1.0):
            raise ValueError(f"board: square_m must be 0.001..1 m, got {self.square_m}")
        if not (math.isfinite(self.marker_m) and 0 < self.marker_m < self.square_m):
            raise ValueError(
                f"board: marker_m must be > 0 and < square_m ({self.square_m}), got {self.marker_m}"
            )
        if not self.dictionary.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(
                f"board: unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50, DICT_5X5_100, "
                "DICT_6X6_250; cv2.aruco's DICT_* names)"
            )
        n_markers = (self.squares_x * self.squares_y) // 2
        size = int(self.dictionary.rsplit("_", 1)[1]) if self.dictionary.rsplit("_", 1)[1].isdigit() else None
        if size is not None and n_markers > size:
            raise ValueError(
                f"board: {self.squares_x} x {self.squares_y} squares need {n_markers} markers, "
                f"{self.dictionary} has {size}"
            )

    @cached_property
    def cv_board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV board object."""
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(
            (self.squares_x, self.squares_y), self.square_m, self.marker_m, dictionary
        )

    @cached_property
    def detector(self) -> cv2.aruco.CharucoDetector:
        """OpenCV's detector of this board (made once: a calibration reads many views)."""
        return cv2.aruco.CharucoDetector(self.cv_board)

    @cached_property
    def corners(self) -> np.ndarray:
        """``(N, 3)`` the inner chessboard corners in the board frame, metres, by id."""
        return np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def n_corners(self) -> int:
        return (self.squares_x - 1) * (self.squares_y - 1)


@dataclass(frozen=True)
class BoardView:
    """The board as one image shows it.

    Attributes:
        ids: ``(K,)`` the corners found (indices into :attr:`BoardSpec.corners`).
        image_points: ``(K, 2)`` their pixels (sub-pixel; the top-left pixel's centre
            is (0, 0)).
        T_camera_board: ``(4, 4)`` the board's pose in the camera optical frame from
            these corners alone (PnP).
        rms_px: the corners' RMS reprojection error under that pose.
        n_markers: markers found.
    """

    ids: np.ndarray
    image_points: np.ndarray
    T_camera_board: np.ndarray
    rms_px: float
    n_markers: int


def camera_model(intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """``(K (3, 3), dist (5,))`` for OpenCV from a stream's intrinsics. Brown-Conrady's
    coefficients are OpenCV's (k1, k2, p1, p2, k3); the inverse model and the fisheye
    one are accepted only with zero coefficients (then there is nothing to undo)."""
    coeffs = np.zeros(5)
    c = np.asarray(intrinsics.coeffs, dtype=np.float64)
    if intrinsics.model in ("none", "") or not np.any(c):
        pass
    elif intrinsics.model == "brown_conrady":
        coeffs[: min(5, len(c))] = c[:5]
    else:
        raise CalibrationError(
            f"camera intrinsics: distortion model {intrinsics.model!r} with non-zero coefficients is not "
            "supported for calibration (brown_conrady or none; a RealSense colour stream is brown_conrady)"
        )
    return intrinsics.K, coeffs


def _inv(T: np.ndarray) -> np.ndarray:
    """The inverse of a rigid ``(4, 4)`` transform."""
    return Pose.from_matrix(T).inverse().matrix


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """The rotation matrix of an axis x angle vector (OpenCV's Rodrigues: the
    solver's inner loop calls it for every view, and scipy's is ten times slower)."""
    return cv2.Rodrigues(np.asarray(v, dtype=np.float64).reshape(3, 1))[0]


def turn_deg(R0: np.ndarray, R1: np.ndarray) -> float:
    """The angle (degrees) of the turn from rotation ``R0`` to ``R1`` (3x3)."""
    return math.degrees(float(np.linalg.norm(Rotation.from_matrix(R0.T @ R1).as_rotvec())))


def detect_board(
    color_rgb: np.ndarray, intrinsics: Intrinsics, board: BoardSpec, min_corners: int = 6
) -> BoardView:
    """Find ``board`` in an ``(H, W, 3)`` uint8 RGB image and pose it.

    Raises:
        CalibrationError: no marker of the board's dictionary in the image, fewer than
            ``min_corners`` corners (a board too far, too oblique, or mostly outside),
            or corners on one line (no pose).
    """
    img = np.asarray(color_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise CalibrationError(
            f"detect_board: expected an (H, W, 3) uint8 image, got {img.shape} {img.dtype}"
        )
    if (img.shape[1], img.shape[0]) != (intrinsics.width, intrinsics.height):
        raise CalibrationError(
            f"detect_board: image {img.shape[1]}x{img.shape[0]} "
            f"but intrinsics {intrinsics.width}x{intrinsics.height}"
        )
    K, dist = camera_model(intrinsics)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    ch_corners, ch_ids, mk_corners, mk_ids = board.detector.detectBoard(gray)
    n_markers = 0 if mk_ids is None else len(mk_ids)
    if n_markers == 0:
        raise CalibrationError(f"no {board.dictionary} marker of the board in the image")
    k = 0 if ch_ids is None else len(ch_ids)
    if k < min_corners:
        raise CalibrationError(
            f"{k} board corners found ({n_markers} markers), at least {min_corners} needed: "
            "bring the board nearer or into the middle of the view"
        )
    ids = np.asarray(ch_ids, dtype=np.int64).reshape(-1)
    pix = np.asarray(ch_corners, dtype=np.float64).reshape(-1, 2)
    obj = board.corners[ids]
    if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(axis=0), tol=1e-9) < 2:
        raise CalibrationError(f"the {k} board corners found lie on one line: no pose from them")
    ok, rvec, tvec = cv2.solvePnP(obj, pix, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError("solvePnP found no pose for the board's corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, pix, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - pix) ** 2, axis=1))))
    pose = Pose.from_ur(np.concatenate([np.ravel(tvec), np.ravel(rvec)])).matrix
    return BoardView(ids, pix, pose, rms, n_markers)


@dataclass(frozen=True)
class HandEyeResult:
    """What :func:`solve_hand_eye` found.

    Attributes:
        mode: ``eye_in_hand`` (``X`` = ``T_tool_camera``, ``B`` = ``T_base_board``) or
            ``eye_to_hand`` (``X`` = ``T_base_camera``, ``B`` = ``T_tool_board``).
        X: ``(4, 4)`` the camera's pose on the tool (or in base).
        B: ``(4, 4)`` the board's pose in base (or on the tool).
        rms_px: every kept corner's RMS reprojection error.
        view_rms_px: per view given (in order), its corners' RMS under the answer.
        used: per view, whether it was kept (False: dropped as an outlier).
        board_spread_mm, board_spread_deg: how far the board seems to move between the
            kept views when each view's own PnP pose is put in base (or tool) with
            ``X``: the RMS distance of those poses' origins from ``B``'s, and their RMS
            angle from ``B``.
        sigma_mm, sigma_deg: standard deviation of ``X``'s translation (norm of the
            three) and rotation: the larger of the fit's covariance
            (``sigma_fit_*``: the corners' pixel noise) and the views' jackknife
            (``sigma_jackknife_*``: how the answer moves with one view left out, which
            also sees errors of the tool poses themselves).
        init_method: the closed-form method whose answer the refinement started from.
        n_views: views kept.
        X_closed_form: ``(4, 4)`` that method's ``X`` on all views, before refinement
            (for comparison: OpenCV's answer alone).
        board_scale, board_scale_sigma: the printed board's size over the one given,
            as the views measure it, and its standard deviation (with ``fit_scale`` the
            scale the answer used; a large sigma: the views cannot tell it).
        arm_sigma_mm, arm_sigma_deg: the arm's pose error the fit was given (zero: the
            tool poses were taken as exact).
        tool_correction_mm, tool_correction_deg: with an arm sigma, how far the fit
            moved the kept views' tool poses: the RMS per axis of the corrections'
            shifts and turns (of the order of the sigma given when it is right; well
            above it, the arm is worse than it was said to be or a pose is wrong).
        notes: what was dropped and why; whether the views suggest the tool poses are
            off (``POSE_ERROR_RATIO``).
    """

    mode: str
    X: np.ndarray
    B: np.ndarray
    rms_px: float
    view_rms_px: tuple[float, ...]
    used: tuple[bool, ...]
    board_spread_mm: float
    board_spread_deg: float
    sigma_mm: float
    sigma_deg: float
    init_method: str
    n_views: int
    X_closed_form: np.ndarray = field(default_factory=lambda: np.eye(4))
    sigma_fit_mm: float = math.inf
    sigma_fit_deg: float = math.inf
    sigma_jackknife_mm: float = math.inf
    sigma_jackknife_deg: float = math.inf
    board_scale: float = 1.0
    board_scale_sigma: float = 0.0
    arm_sigma_mm: float = 0.0
    arm_sigma_deg: float = 0.0
    tool_correction_mm: float = 0.0
    tool_correction_deg: float = 0.0
    notes: tuple[str, ...] = field(default=())


def _motions(T_base_tool: Sequence[np.ndarray], mode: str) -> list[np.ndarray]:
    """``A_i`` with ``T_camera_board_i = inv(X) A_i B``."""
    return [_inv(T) if mode == "eye_in_hand" else np.asarray(T, dtype=np.float64) for T in T_base_tool]


def rotation_spread_deg(T_base_tool: Sequence[np.ndarray]) -> np.ndarray:
    """The singular values (degrees, descending) of the tool's rotations relative to
    the first pose, as axis x angle vectors, over the square root of their number:
    the RMS turn about each of three independent axes. Hand-eye needs two of them
    well above zero."""
    R0 = Rotation.from_matrix(np.asarray(T_base_tool[0])[:3, :3])
    vecs = [(R0.inv() * Rotation.from_matrix(np.asarray(T)[:3, :3])).as_rotvec() for T in T_base_tool[1:]]
    if not vecs:
        return np.zeros(3)
    # divided by sqrt(n): an RMS turn per axis, the same for 6 views as for 60
    return np.degrees(np.linalg.svd(np.asarray(vecs), compute_uv=False)) / math.sqrt(len(vecs))


class _Problem:
    """The least-squares problem of :func:`solve_hand_eye` on a set of views.

    Parameters ``p``: ``X``'s rotation as a small turn ``dX`` from a reference
    (``R_X = R0_X exp(dX)``, so that its covariance is in radians about the answer
    whatever the answer's own angle), ``X``'s translation, the same two for ``B``, the
    log of the board's scale (fitted only with ``fit_scale``: the printed board's size
    over the one given; the arm's motions are metric, so a board printed 1 % large is
    seen and corrected, not taken into ``X``), then with ``arm`` six per view: a
    correction of that view's tool pose (a turn in the tool's frame and a shift in
    base, the arm's own error), each pulled to zero by a prior of the arm's accuracy.

    Residuals, per view in turn: its corners' reprojection errors (pixels), then with
    ``arm`` its correction over the arm's sigma times the pixels' sigma (so that a
    correction of one arm sigma costs what one pixel sigma does)."""

    def __init__(
        self,
        poses,
        views,
        board: BoardSpec,
        K,
        dist,
        R0X,
        R0B,
        fit_scale: bool,
        mode: str,
        arm: tuple[float, float] | None = None,
        sigma_px: float = 1.0,
    ) -> None:
        self.poses, self.views, self.board, self.K, self.dist = list(poses), list(views), board, K, dist
        self.A = _motions(self.poses, mode)
        self.R0X, self.R0B, self.fit_scale, self.mode = R0X, R0B, fit_scale, mode
        self.arm, self.sigma_px = arm, sigma_px
        self.size = 13 + (6 * len(self.views) if arm else 0)

    @property
    def n_base(self) -> int:
        """How many of the first 13 parameters are fitted (the scale's only with ``fit_scale``)."""
        return 13 if self.fit_scale else 12

    def unpack(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        X = np.eye(4)
        X[:3, :3] = self.R0X @ _rotvec_matrix(p[0:3])
        X[:3, 3] = p[3:6]
        B = np.eye(4)
        B[:3, :3] = self.R0B @ _rotvec_matrix(p[6:9])
        B[:3, 3] = p[9:12]
        return X, B, float(np.exp(np.clip(p[12], -1.0, 1.0))) if self.fit_scale else 1.0

    def pack(self, X: np.ndarray, B: np.ndarray, scale: float = 1.0) -> np.ndarray:
        dX = Rotation.from_matrix(self.R0X.T @ X[:3, :3]).as_rotvec()
        dB = Rotation.from_matrix(self.R0B.T @ B[:3, :3]).as_rotvec()
        return np.concatenate([dX, X[:3, 3], dB, B[:3, 3], [math.log(scale)], np.zeros(self.size - 13)])

    def _view(self, p: np.ndarray, i: int, X_inv, B, scale) -> tuple[np.ndarray, np.ndarray]:
        """View ``i``'s residuals: its corners' pixels, and with ``arm`` its correction's
        prior (the tool pose it is projected from is then the corrected one: a turn in
        the tool's frame, a shift in base)."""
        v = self.views[i]
        Ai = self.A[i]
        if self.arm:
            d = p[13 + 6 * i : 19 + 6 * i]
            T_tool = self.poses[i].copy()
            T_tool[:3, :3] = T_tool[:3, :3] @ _rotvec_matrix(d[:3])
            T_tool[:3, 3] += d[3:]
            Ai = _motions([T_tool], self.mode)[0]
        T = X_inv @ Ai @ B
        proj, _ = cv2.projectPoints(scale * self.board.corners[v.ids], T[:3, :3], T[:3, 3], self.K, self.dist)
        pix = (proj.reshape(-1, 2) - v.image_points).ravel()
        if not self.arm:
            return pix, np.zeros(0)
        return pix, np.concatenate([d[:3] / self.arm[0], d[3:] / self.arm[1]]) * self.sigma_px

    def residuals(self, p: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
        X, B, scale = self.unpack(p)
        Xi = _inv(X)
        out = []
        for i in range(len(self.views)):
            if keep is not None and not keep[i]:
                continue
            out.extend(self._view(p, i, Xi, B, scale))
        return np.concatenate(out) if out else np.zeros(0)

    def view_rms(self, p: np.ndarray) -> np.ndarray:
        """Per view, its corners' RMS reprojection error (pixels, per corner)."""
        X, B, scale = self.unpack(p)
        Xi = _inv(X)
        return np.asarray(
            [
                math.sqrt(2.0 * float(np.mean(self._view(p, i, Xi, B, scale)[0] ** 2)))
                for i in range(len(self.views))
            ]
        )

    def _rows(self, keep: np.ndarray) -> list[tuple[int, slice]]:
        """``(view, its rows in residuals(p, keep))`` for the kept views."""
        out, row = [], 0
        for i, v in enumerate(self.views):
            if keep[i]:
                n = 2 * len(v.ids) + (6 if self.arm else 0)
                out.append((i, slice(row, row + n)))
                row += n
        return out

    def _free(self, keep: np.ndarray) -> np.ndarray:
        """The indices of the parameters a fit on the kept views moves."""
        idx = list(range(self.n_base))
        if self.arm:
            for i in np.flatnonzero(keep):
                idx.extend(range(13 + 6 * i, 19 + 6 * i))
        return np.asarray(idx)

    def refine(self, p0: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Least squares on the kept views (soft-L1 beyond 1 px); ``(params,
        covariance)``, the covariance's rows and columns of the parameters not fitted
        zero. The last fit's residuals and Jacobian are kept for :meth:`jackknife`."""
        free = self._free(keep)

        def f(q: np.ndarray) -> np.ndarray:
            p = p0.copy()
            p[free] = q
            return self.residuals(p, keep)

        jac: str | Callable[[np.ndarray], np.ndarray] = "2-point"
        if self.arm:
            jac = self._grouped_jacobian(f, keep, len(free))
        fit = least_squares(f, p0[free], jac=jac, loss="soft_l1", f_scale=1.0, x_scale="jac", method="trf")
        r = fit.fun
        J = fit.jac
        self._last = (r, J, keep.copy(), free)
        s2 = float(np.sum(r**2)) / max(len(r) - len(free), 1)
        cov = np.zeros((self.size, self.size))
        try:
            cov[np.ix_(free, free)] = np.linalg.inv(J.T @ J) * s2
        except np.linalg.LinAlgError:
            cov[np.ix_(free, free)] = np.inf
        p = p0.copy()
        p[free] = fit.x
        return p, cov

    def _grouped_jacobian(self, f, keep: np.ndarray, n: int) -> Callable[[np.ndarray], np.ndarray]:
        """Forward differences of ``f`` for the corrections' fit, in 19 evaluations
        however many views: one per parameter of ``X``, ``B`` and the scale, and one per
        axis of the corrections (a view's correction moves only its own rows, so all
        views' corrections about one axis are stepped together)."""
        base = self.n_base
        rows = self._rows(keep)

        def jac(q: np.ndarray) -> np.ndarray:
            f0 = f(q)
            J = np.zeros((len(f0), n))
            for j in range(base):
                h = _STEP * max(1.0, abs(q[j]))
                dq = q.copy()
                dq[j] += h
                J[:, j] = (f(dq) - f0) / h
            for axis in range(6):
                cols = base + 6 * np.arange(len(rows)) + axis
                h = _STEP * np.maximum(1.0, np.abs(q[cols]))
                dq = q.copy()
                dq[cols] += h
                df = f(dq) - f0
                for k, (_, rs) in enumerate(rows):
                    J[rs, cols[k]] = df[rs] / h[k]
            return J

        return jac

    def jackknife(self) -> np.ndarray:
        """``(n_kept, size)`` the change of the last fit's parameters with each kept view
        left out, by one Gauss-Newton step from the fit (``H_i^-1 J_i^T r_i`` with
        ``H_i`` the normal matrix without view ``i``'s rows, and without its own
        correction): the leave-one-out answers without refitting."""
        r, J, keep, free = self._last
        H = J.T @ J
        g_all = J.T @ r
        base = self.n_base
        out = []
        for k, (_, rows) in enumerate(self._rows(keep)):
            Ji, ri = J[rows], r[rows]
            cols = np.ones(len(free), dtype=bool)
            if self.arm:
                cols[base + 6 * k : base + 6 * k + 6] = False
            Hi = (H - Ji.T @ Ji)[np.ix_(cols, cols)]
            gi = (g_all - Ji.T @ ri)[cols]
            d = np.zeros(self.size)
            try:
                d[free[cols]] = -np.linalg.solve(Hi, gi)
            except np.linalg.LinAlgError:
                d[free[cols]] = np.inf
            out.append(d)
        return np.asarray(out)


def _initial(
    poses: list[np.ndarray], views: list[BoardView], board, K, dist, mode: str
) -> tuple[np.ndarray, np.ndarray, str]:
    """The closed-form start with the smallest reprojection error: ``(X, B, method)``."""
    A = _motions(poses, mode)
    # cv2.calibrateHandEye's "gripper2base" is our inv(A_i) (T_base_tool for eye-in-hand;
    # its inverse for eye-to-hand, which then returns T_base_camera)
    G = [_inv(Ai) for Ai in A]
    Rg = [g[:3, :3] for g in G]
    tg = [g[:3, 3] for g in G]
    Rc = [v.T_camera_board[:3, :3] for v in views]
    tc = [v.T_camera_board[:3, 3] for v in views]
    best: tuple[float, np.ndarray, np.ndarray, str] | None = None
    for name, method in _INIT_METHODS.items():
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)  # a method's own
        try:  # complaint ("not enough informative motions") is not ours: the others may do
            R, t = cv2.calibrateHandEye(Rg, tg, Rc, tc, method=method)
        except cv2.error:
            continue
        finally:
            cv2.utils.logging.setLogLevel(level)
        if R is None or not np.all(np.isfinite(R)) or not np.all(np.isfinite(t)) or np.linalg.det(R) <= 0:
            continue  # on data that fit no hand-eye (the wrong mode) a method can give a reflection
        X = np.eye(4)
        X[:3, :3] = Rotation.from_matrix(R).as_matrix()  # re-orthonormalised
        X[:3, 3] = np.asarray(t).reshape(3)
        # B from every view, averaged: B_i = inv(A_i) X T_camera_board_i
        Bs = [_inv(Ai) @ X @ v.T_camera_board for Ai, v in zip(A, views, strict=True)]
        B = np.eye(4)
        B[:3, :3] = Rotation.from_matrix(np.stack([b[:3, :3] for b in Bs])).mean().as_matrix()
        B[:3, 3] = np.mean([b[:3, 3] for b in Bs], axis=0)
        prob = _Problem(poses, views, board, K, dist, X[:3, :3], B[:3, :3], False, mode)
        err = float(np.sqrt(np.mean(prob.residuals(prob.pack(X, B)) ** 2)))
        if best is None or err < best[0]:
            best = (err, X, B, name)
    if best is None:
        raise CalibrationError("no closed-form hand-eye solution (OpenCV's five methods all failed)")
    return best[1], best[2], best[3]


def _pixel_sigma(views: Sequence[BoardView], keep: np.ndarray) -> float:
    """The corners' pixel noise, one sigma per coordinate: the kept views' median PnP
    RMS (which no tool pose enters), for the six parameters PnP fitted."""
    s = [
        v.rms_px / math.sqrt(2.0) * math.sqrt(2 * len(v.ids) / max(2 * len(v.ids) - 6, 1))
        for v, k in zip(views, keep, strict=True)
        if k
    ]
    return max(float(np.median(s)), 0.02)


def _check_turns(poses: list[np.ndarray], what: str) -> None:
    spread = rotation_spread_deg(poses)
    if spread[1] < MIN_SECOND_ROTATION_DEG:
        raise CalibrationError(
            f"{what} turned the tool about one axis only (rotation spread {spread[0]:.1f} / "
            f"{spread[1]:.1f} / {spread[2]:.1f} deg RMS): tilt the camera about two different axes "
            "by 10 deg or more between views, or the camera's offset along the turning axis cannot "
            "be found"
        )


def solve_hand_eye(
    T_base_tool: Sequence[np.ndarray],
    views: Sequence[BoardView],
    board: BoardSpec,
    intrinsics: Intrinsics,
    mode: Mode = "eye_in_hand",
    min_views: int = 5,
    fit_scale: bool = False,
    arm_sigma_mm: float = 0.0,
    arm_sigma_deg: float = 0.0,
) -> HandEyeResult:
    """``X`` and ``B`` (module docstring) from paired tool poses and board views.

    Args:
        T_base_tool: ``(4, 4)`` tool poses in base, one per view (the arm at rest).
        views: the board as each pose's image shows it (:func:`detect_board`).
        board: the board.
        intrinsics: the camera's (the images').
        mode: ``eye_in_hand`` (camera on the tool) or ``eye_to_hand`` (camera fixed,
            board on the tool).
        min_views: fewer views than this (after outliers) is an error.
        fit_scale: use the printed board's scale as the views measure it, not the one
            given (``board``'s): right for a print of unknown size, but on a real arm it
            takes in some of the arm's own pose error (on the simulator, 0.3 mm / 0.03
            deg per view: 2.2 mm off against 1.3 mm with the scale given). Either way
            the views' measure of it is reported (``board_scale``).
        arm_sigma_mm, arm_sigma_deg: the arm's own pose error, one sigma per axis (its
            accuracy over the poses of the run). Both above zero: after the outliers
            are dropped, each view's tool pose is corrected in the fit as well, within
            that prior (``tool_correction_*`` says by how much), instead of being
            taken as exact. Zero (the default): the tool poses are exact.

    Raises:
        CalibrationError: too few views, motions about one axis only (before or after
            outliers are dropped), or no solution.
    """
    if mode not in MODES:
        raise CalibrationError(f"mode must be one of {', '.join(MODES)}, got {mode!r}")
    poses = [np.asarray(T, dtype=np.float64).reshape(4, 4) for T in T_base_tool]
    views = list(views)
    if len(poses) != len(views):
        raise CalibrationError(f"{len(poses)} tool poses but {len(views)} board views")
    need = max(min_views, 3)
    if len(views) < need:
        raise CalibrationError(f"{len(views)} views with the board, at least {need} needed")
    if not all(np.all(np.isfinite(T)) for T in poses):
        raise CalibrationError("a tool pose is not finite")
    if (
        not (math.isfinite(arm_sigma_mm) and math.isfinite(arm_sigma_deg))
        or min(arm_sigma_mm, arm_sigma_deg) < 0
    ):
        raise CalibrationError(
            f"the arm's sigma must be finite and not negative, got {arm_sigma_mm} mm / {arm_sigma_deg} deg"
        )
    if (arm_sigma_mm > 0) != (arm_sigma_deg > 0):
        raise CalibrationError(
            "the arm's sigma needs both its translation (mm) and its rotation (deg), or neither"
        )
    _check_turns(poses, "the views")
    K, dist = camera_model(intrinsics)
    X0, B0, init = _initial(poses, views, board, K, dist, mode)
    prob = _Problem(poses, views, board, K, dist, X0[:3, :3], B0[:3, :3], fit_scale, mode)
    p = prob.pack(X0, B0)
    keep = np.ones(len(views), dtype=bool)
    notes: list[str] = []
    p, cov = prob.refine(p, keep)
    for _ in range(3):  # drop outlying views and solve again, at most three times
        rms = prob.view_rms(p)
        limit = max(OUTLIER_FACTOR * float(np.median(rms[keep])), OUTLIER_MIN_PX)
        bad = keep & (rms > limit)
        if not bad.any() or keep.sum() - bad.sum() < need:
            break
        for i in np.flatnonzero(bad):
            notes.append(f"view {i}: {rms[i]:.2f} px, more than {limit:.2f}: dropped")
        keep &= ~bad
        _check_turns([T for T, k in zip(poses, keep, strict=True) if k], "the views left after outliers")
        p, cov = prob.refine(p, keep)  # every drop is followed by a solve
    scale_sigma = math.sqrt(max(cov[12, 12], 0.0))
    if fit_scale and not scale_sigma <= MAX_SCALE_SIGMA:
        # the motions do not tell the board's scale (a board a little large and one a
        # little nearer look alike without steps towards it): take it as given
        notes.append(
            f"the board's scale is not determined by these views (sigma {scale_sigma:.4f}): taken as given"
        )
        prob.fit_scale = False
        p[12] = 0.0
        p, cov = prob.refine(p, keep)
        fit_scale = False
    arm = (math.radians(arm_sigma_deg), 1e-3 * arm_sigma_mm) if arm_sigma_mm > 0 else None
    if arm:  # the outliers are the pixels-only fit's (a correction would hide a bad pose)
        prob = _Problem(
            poses, views, board, K, dist, prob.R0X, prob.R0B, fit_scale, mode, arm, _pixel_sigma(views, keep)
        )
        p, cov = prob.refine(np.concatenate([p[:13], np.zeros(prob.size - 13)]), keep)
    X, B, scale = prob.unpack(p)
    r = prob.residuals(p, keep)
    rms_all = math.sqrt(2.0 * float(np.mean(r**2)))
    kept = np.flatnonzero(keep)

    # each kept view's own board pose, carried into B's frame with X; PnP took the board
    # at the size given, so its distance is the board's scale off: put it right first
    def metric(T: np.ndarray) -> np.ndarray:
        out = T.copy()
        out[:3, 3] *= scale
        return out

    Bs = [_inv(prob.A[i]) @ X @ metric(views[i].T_camera_board) for i in kept]
    d_t = [np.linalg.norm(b[:3, 3] - B[:3, 3]) for b in Bs]
    d_r = [turn_deg(B[:3, :3], b[:3, :3]) for b in Bs]
    var = np.diag(cov)
    finite = bool(np.all(np.isfinite(var[:6])))
    sigma_fit_mm = 1e3 * math.sqrt(float(np.sum(var[3:6]))) if finite else math.inf
    sigma_fit_deg = math.degrees(math.sqrt(float(np.sum(var[0:3])))) if finite else math.inf
    # the views' jackknife: what the answer does with one view left out. It sees what
    # the pixels' covariance cannot: the tool poses' own errors (a real arm's
    # kinematics), which are alike for every corner of a view
    steps = prob.jackknife()
    jk_t, jk_r = [], []
    for d in steps:
        Xi = prob.unpack(p + d)[0]
        jk_t.append(Xi[:3, 3])
        jk_r.append(Rotation.from_matrix(X[:3, :3].T @ Xi[:3, :3]).as_rotvec())
    n = len(kept)
    jt, jr = np.asarray(jk_t), np.asarray(jk_r)
    sigma_jk_mm = 1e3 * math.sqrt((n - 1) / n * float(np.sum((jt - jt.mean(axis=0)) ** 2)))
    sigma_jk_deg = math.degrees(math.sqrt((n - 1) / n * float(np.sum((jr - jr.mean(axis=0)) ** 2))))
    if not arm and sigma_jk_mm > POSE_ERROR_RATIO * sigma_fit_mm:
        notes.append(
            f"the views disagree more than the corners' noise explains (jackknife sigma "
            f"{sigma_jk_mm:.2f} mm, {sigma_jk_mm / sigma_fit_mm:.1f} times the corners' "
            f"{sigma_fit_mm:.2f} mm): the tool poses are likely off by more than the pixels; "
            "give the arm's accuracy (calibrate's --arm-sigma-mm / --arm-sigma-deg) to have "
            "each pose corrected within it"
        )
    corr_mm = corr_deg = 0.0
    if arm:  # the corrections' RMS per axis, comparable with the sigma given
        d = np.asarray([p[13 + 6 * i : 19 + 6 * i] for i in kept])
        corr_deg = math.degrees(math.sqrt(float(np.mean(d[:, :3] ** 2))))
        corr_mm = 1e3 * math.sqrt(float(np.mean(d[:, 3:] ** 2)))
        ratio = corr_mm / arm_sigma_mm
        moved = (
            f"the tool poses were moved {corr_mm:.2f} mm RMS, {ratio:.1f} times the arm sigma given "
            f"({arm_sigma_mm:g} mm): "
        )
        if ratio > CORRECTION_RATIO[1]:
            notes.append(moved + "the arm is likely worse than that; a larger sigma fits it better")
        elif ratio < CORRECTION_RATIO[0]:
            notes.append(
                moved + "the arm is likely better than that, and a sigma larger than its error costs "
                "accuracy; try a smaller one, or none"
            )
    if fit_scale:
        measured, sigma_scale = scale, math.sqrt(var[12]) if np.isfinite(var[12]) else math.inf
    else:  # the views' measure of the board, fitted beside the answer, not used by it
        check = _Problem(poses, views, board, K, dist, prob.R0X, prob.R0B, True, mode, arm, prob.sigma_px)
        q, cov_s = check.refine(np.concatenate([p[:12], [0.0], p[13:]]), keep)
        measured, sigma_scale = float(np.exp(q[12])), math.sqrt(max(cov_s[12, 12], 0.0))
    return HandEyeResult(
        mode=mode,
        X=X,
        B=B,
        rms_px=rms_all,
        view_rms_px=tuple(float(x) for x in prob.view_rms(p)),
        used=tuple(bool(k) for k in keep),
        board_spread_mm=1e3 * math.sqrt(float(np.mean(np.square(d_t)))),
        board_spread_deg=math.sqrt(float(np.mean(np.square(d_r)))),
        sigma_mm=max(sigma_fit_mm, sigma_jk_mm),
        sigma_deg=max(sigma_fit_deg, sigma_jk_deg),
        init_method=init,
        n_views=int(keep.sum()),
        X_closed_form=X0,
        sigma_fit_mm=sigma_fit_mm,
        sigma_fit_deg=sigma_fit_deg,
        sigma_jackknife_mm=sigma_jk_mm,
        sigma_jackknife_deg=sigma_jk_deg,
        board_scale=measured,
        board_scale_sigma=sigma_scale,
        arm_sigma_mm=arm_sigma_mm,
        arm_sigma_deg=arm_sigma_deg,
        tool_correction_mm=corr_mm,
        tool_correction_deg=corr_deg,
        notes=tuple(notes),
    )
