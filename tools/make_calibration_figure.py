"""The hand-eye calibration figure of docs/calibration.md (docs/img/calibration.png).

    python tools/make_calibration_figure.py [--out docs/img/calibration.png]

Runs ``harvestd calibrate hand-eye``'s procedure on ``deploy/examples/calibrate-sim.yaml``
(the simulated D405 on the mock arm over the simulator's ChArUco board, instant moves)
and draws, left to right: the start view and the most tilted view, each with the
corners OpenCV found (green circles), where the solved ``T_tool_camera`` puts them (red
crosses) and their difference 30 times enlarged (yellow), and the board's axes as the
solution places it (x red, y green, z blue); then the camera positions of every view
seen from above the board (base x right, y up), the start's larger.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.calibration import BoardSpec, camera_model  # noqa: E402
from service.calibrate import HandEye  # noqa: E402
from service.config import load  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402
from sim_drivers.mock_arm import MockArm  # noqa: E402

CONFIG = ROOT / "deploy/examples/calibrate-sim.yaml"


PANEL_H = 520


def _text(img: np.ndarray, s: str, org: tuple[int, int], scale: float = 0.6) -> None:
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)


def _titled(img: np.ndarray, lines: list[str]) -> np.ndarray:
    strip = np.full((26 * len(lines) + 10, img.shape[1], 3), 30, np.uint8)
    for i, line in enumerate(lines):
        _text(strip, line, (10, 24 + 26 * i))
    return np.vstack([strip, img])


def view_panel(color: np.ndarray, sample, res, board: BoardSpec, intr, title: str) -> np.ndarray:
    K, dist = camera_model(intr)
    img = cv2.cvtColor(color, cv2.COLOR_RGB2BGR)
    T = np.linalg.inv(res.X) @ np.linalg.inv(sample.T_base_tool) @ res.B  # T_camera_board by the answer
    rvec = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    proj, _ = cv2.projectPoints(board.corners[sample.view.ids], rvec, T[:3, 3], K, dist)
    proj = proj.reshape(-1, 2)
    for seen, pred in zip(sample.view.image_points, proj, strict=True):
        p0 = tuple(int(round(v)) for v in seen)
        cv2.circle(img, p0, 5, (0, 200, 0), 1, cv2.LINE_AA)
        cv2.drawMarker(img, tuple(int(round(v)) for v in pred), (0, 0, 255), cv2.MARKER_CROSS, 7, 1)
        tip = seen + 30.0 * (pred - seen)
        cv2.line(img, p0, tuple(int(round(v)) for v in tip), (0, 220, 255), 1, cv2.LINE_AA)
    cv2.drawFrameAxes(img, K, dist, rvec, T[:3, 3], 0.06, 2)
    rms = math.sqrt(float(np.mean(np.sum((proj - sample.view.image_points) ** 2, axis=1))))
    # crop to the board (its outer corners) with a margin, and enlarge
    outer = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float) * [
        board.squares_x * board.square_m,
        board.squares_y * board.square_m,
        0,
    ]
    o, _ = cv2.projectPoints(outer, rvec, T[:3, 3], K, dist)
    o = o.reshape(-1, 2)
    x0, y0 = np.maximum(o.min(axis=0) - 30, 0).astype(int)
    x1, y1 = np.minimum(o.max(axis=0) + 30, [img.shape[1] - 1, img.shape[0] - 1]).astype(int)
    crop = img[y0 : y1 + 1, x0 : x1 + 1]
    k = (PANEL_H - 62) / crop.shape[0]
    crop = cv2.resize(crop, None, fx=k, fy=k, interpolation=cv2.INTER_NEAREST)
    return _titled(crop, [title, f"{len(sample.view.ids)} corners, {rms:.2f} px RMS under the answer"])


def top_panel(samples, res, h: int, w: int) -> np.ndarray:
    h -= 62
    img = np.full((h, w, 3), 40, np.uint8)
    eyes = np.array([(s.T_base_tool @ res.X)[:3, 3] for s in samples])
    corners = np.array([[0, 0, 0, 1], [0.21, 0, 0, 1], [0.21, 0.15, 0, 1], [0, 0.15, 0, 1]]) @ res.B.T
    pts = np.vstack([eyes[:, :2], corners[:, :2]])
    lo, hi = pts.min(axis=0) - 0.03, pts.max(axis=0) + 0.03
    s = min((w - 40) / (hi[0] - lo[0]), (h - 80) / (hi[1] - lo[1]))

    def px(p) -> tuple[int, int]:
        return int(20 + (p[0] - lo[0]) * s), int(h - 20 - (p[1] - lo[1]) * s)

    cv2.polylines(img, [np.array([px(c) for c in corners])], True, (230, 230, 230), 2, cv2.LINE_AA)
    centre = corners[:, :2].mean(axis=0)
    for e in eyes:
        cv2.line(img, px(e), px(centre), (90, 90, 90), 1, cv2.LINE_AA)
        cv2.circle(img, px(e), 4, (255, 200, 0), -1, cv2.LINE_AA)
    cv2.circle(img, px(eyes[0]), 8, (0, 200, 255), 2, cv2.LINE_AA)  # the start (and the bootstrap's)
    return _titled(img, ["camera positions from above", "base x right, y up; orange: the start"])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=str(ROOT / "docs/img/calibration.png"))
    args = ap.parse_args()
    cfg = load(str(CONFIG))
    extra = cfg.camera.model_extra
    camera = SimCamera(
        name="d405", profile="board", seed=0, realtime=False, scene=extra["scene"], path=extra["path"]
    )
    arm = MockArm(time_scale=0.0)
    camera.mount(lambda: arm.pose_now().matrix)
    last = []
    read = camera.read

    def keep(timeout_s: float = 1.0):
        f = read(timeout_s)
        last[:] = [f]
        return f

    camera.read = keep  # the figure needs the frame each view was taken from
    frames = []

    class Keeping(HandEye):
        def capture(self, label: str):
            s = super().capture(label)
            frames.append(last[0])  # the last frame read is the view's
            return s

    board = BoardSpec()
    with camera, arm:
        h = Keeping(camera, arm, board, "eye_in_hand", cfg, settle_s=0.0)
        res = h.run_auto(12, 25.0, 40.0)
    assert len(frames) == len(h.samples)
    first = 0
    tilts = [
        math.degrees(
            np.arccos(np.clip(s.view.T_camera_board[:3, 2] @ h.samples[0].view.T_camera_board[:3, 2], -1, 1))
        )
        for s in h.samples
    ]
    most = int(np.argmax(tilts))
    left = view_panel(frames[first].color, h.samples[first], res, board, h.intrinsics, "start view")
    mid = view_panel(
        frames[most].color,
        h.samples[most],
        res,
        board,
        h.intrinsics,
        f"{h.samples[most].label}, {tilts[most]:.0f} deg",
    )
    right = top_panel(h.samples, res, PANEL_H, 420)
    gap = np.full((PANEL_H, 6, 3), 255, np.uint8)
    out = np.hstack([left, gap, mid, gap, right])
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(args.out, out)
    print(
        f"{args.out}: {res.n_views} views, corners {res.rms_px:.3f} px, sigma {res.sigma_mm:.2f} mm / "
        f"{res.sigma_deg:.3f} deg"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
