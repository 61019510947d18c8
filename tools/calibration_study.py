"""How well ``harvestd calibrate hand-eye`` finds the camera on the simulator: the
answer's error against the simulator's truth, and the sigma it reports, over scene
seeds (the sensor noise) and start poses, for a number of views.

    python tools/calibration_study.py [--seeds 10] [--views 8,12,16] [--arm-error-mm 0.3
                                      --arm-error-deg 0.03] [--arm-sigma-mm 0.3
                                      --arm-sigma-deg 0.03] [--json]

Each run is the command's own procedure (``service.calibrate.HandEye.run_auto``) on
``deploy/examples/calibrate-sim.yaml`` (eye-in-hand) and
``deploy/examples/calibrate-sim-fixed.yaml`` (eye-to-hand) with instant mock-arm
moves; run ``k`` starts from the example's start pose moved by up to 2 cm and turned
by up to 4 deg (drawn from ``k``) and renders with scene seed ``k``; with
``--arm-error-*`` the arm reports every rest pose off by a fixed random error of that
size (a real arm's kinematics; the simulator's are exact); with ``--arm-sigma-*`` the
solver is given that accuracy and corrects each tool pose within it (the command's
``--arm-sigma-mm/--arm-sigma-deg``). Printed per mode
and number of views: the error's median and max (mm, deg), the median reported sigma,
how many runs had an error within 3 sigma, and the error of the closed-form start
alone (the best of OpenCV's ``calibrateHandEye`` methods by reprojection, before the
refinement). Progress goes to stderr; nothing leaves the machine.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import zlib
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers.types import Pose  # noqa: E402
from pipeline.calibration import BoardSpec  # noqa: E402
from service.calibrate import HandEye  # noqa: E402
from service.config import load  # noqa: E402
from sim_drivers.camera import SimCamera  # noqa: E402
from sim_drivers.mock_arm import DEFAULT_HOME, MockArm  # noqa: E402

EXAMPLES = {
    "eye_in_hand": (ROOT / "deploy/examples/calibrate-sim.yaml", "T_tool_camera"),
    "eye_to_hand": (ROOT / "deploy/examples/calibrate-sim-fixed.yaml", "T_base_camera"),
}


class _ArmWithError:
    """The mock arm, reporting each rest pose off by a fixed random error of its own
    (drawn from the pose itself, so reading the same pose twice gives the same error),
    as a real arm's kinematics are: ``mm`` per axis and ``deg`` per axis, 1 sigma."""

    def __init__(self, arm: MockArm, mm: float, deg: float, seed: int) -> None:
        self._arm, self.mm, self.deg, self.seed = arm, mm, deg, seed

    def __getattr__(self, name: str):
        return getattr(self._arm, name)

    def read_state(self, timeout_s: float = 1.0):
        from dataclasses import replace

        s = self._arm.read_state(timeout_s)
        if self.mm <= 0 and self.deg <= 0:
            return s
        key = np.round(np.concatenate([s.tcp_pose.position, s.tcp_pose.rotation.ravel()]), 6)
        rng = np.random.default_rng([self.seed, zlib.crc32(key.tobytes())])
        d = Rotation.from_rotvec(np.radians(rng.normal(0.0, self.deg, 3))).as_matrix()
        pose = Pose(s.tcp_pose.position + rng.normal(0.0, self.mm * 1e-3, 3), s.tcp_pose.rotation @ d)
        return replace(s, tcp_pose=pose)


def one_run(
    mode: str,
    seed: int,
    views: int,
    arm_mm: float = 0.0,
    arm_deg: float = 0.0,
    sigma: tuple[float, float] = (0.0, 0.0),
) -> dict:
    path, key = EXAMPLES[mode]
    cfg = load(str(path))
    extra = cfg.camera.model_extra
    rng = np.random.default_rng(seed)
    home = Pose.from_ur(DEFAULT_HOME)
    turn = Rotation.from_rotvec(np.radians(rng.uniform(-4.0, 4.0, 3))).as_matrix()
    start = Pose(home.position + rng.uniform(-0.02, 0.02, 3), home.rotation @ turn)
    arm = MockArm(home=list(start.to_ur()), time_scale=0.0)
    camera = SimCamera(
        name="d405", profile="board", seed=seed, realtime=False, scene=extra["scene"], path=extra["path"]
    )
    camera.mount(lambda: arm.pose_now().matrix)
    truth = np.asarray(extra["path"][key], dtype=np.float64).reshape(4, 4)
    with camera, arm:
        h = HandEye(camera, _ArmWithError(arm, arm_mm, arm_deg, seed), BoardSpec(), mode, cfg, settle_s=0.0)
        h.arm_sigma = sigma
        res = h.run_auto(views, 25.0, 40.0)

    def off(X: np.ndarray) -> tuple[float, float]:
        turn = np.linalg.norm(Rotation.from_matrix(X[:3, :3].T @ truth[:3, :3]).as_rotvec())
        return 1e3 * float(np.linalg.norm(X[:3, 3] - truth[:3, 3])), math.degrees(float(turn))

    err_mm, err_deg = off(res.X)
    cf_mm, cf_deg = off(res.X_closed_form)
    return {
        "mode": mode,
        "seed": seed,
        "views": views,
        "views_used": res.n_views,
        "err_mm": err_mm,
        "err_deg": err_deg,
        "closed_form_mm": cf_mm,
        "closed_form_deg": cf_deg,
        "closed_form_method": res.init_method,
        "sigma_mm": res.sigma_mm,
        "sigma_deg": res.sigma_deg,
        "sigma_fit_mm": res.sigma_fit_mm,
        "sigma_jackknife_mm": res.sigma_jackknife_mm,
        "rms_px": res.rms_px,
        "spread_mm": res.board_spread_mm,
        "tool_correction_mm": res.tool_correction_mm,
        "tool_correction_deg": res.tool_correction_deg,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--views", default="8,12,16")
    ap.add_argument("--modes", default="eye_in_hand,eye_to_hand")
    ap.add_argument("--arm-error-mm", type=float, default=0.0, help="the arm's pose error, 1 sigma per axis")
    ap.add_argument("--arm-error-deg", type=float, default=0.0, help="the same, rotation")
    ap.add_argument("--arm-sigma-mm", type=float, default=0.0, help="the arm's sigma given to the solver")
    ap.add_argument("--arm-sigma-deg", type=float, default=0.0, help="the same, rotation")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    views = [int(v) for v in args.views.split(",")]
    modes = args.modes.split(",")
    rows = []
    t0 = time.perf_counter()
    total = len(modes) * len(views) * args.seeds
    for mode in modes:
        for n in views:
            for seed in range(args.seeds):
                rows.append(
                    one_run(
                        mode,
                        seed,
                        n,
                        args.arm_error_mm,
                        args.arm_error_deg,
                        (args.arm_sigma_mm, args.arm_sigma_deg),
                    )
                )
                print(
                    f"\r{len(rows)}/{total} runs, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr
                )
    print(file=sys.stderr)
    table = []
    for mode in modes:
        for n in views:
            r = [x for x in rows if x["mode"] == mode and x["views"] == n]
            e_mm, e_deg = np.array([x["err_mm"] for x in r]), np.array([x["err_deg"] for x in r])
            s_mm, s_deg = np.array([x["sigma_mm"] for x in r]), np.array([x["sigma_deg"] for x in r])
            table.append(
                {
                    "mode": mode,
                    "views": n,
                    "runs": len(r),
                    "err_mm_median": float(np.median(e_mm)),
                    "err_mm_max": float(e_mm.max()),
                    "err_deg_median": float(np.median(e_deg)),
                    "err_deg_max": float(e_deg.max()),
                    "sigma_mm_median": float(np.median(s_mm)),
                    "sigma_deg_median": float(np.median(s_deg)),
                    "within_3_sigma": int(np.sum((e_mm <= 3 * s_mm) & (e_deg <= 3 * s_deg))),
                    "rms_px_median": float(np.median([x["rms_px"] for x in r])),
                    "closed_form_mm_median": float(np.median([x["closed_form_mm"] for x in r])),
                    "closed_form_deg_median": float(np.median([x["closed_form_deg"] for x in r])),
                    "tool_correction_mm_median": float(np.median([x["tool_correction_mm"] for x in r])),
                }
            )
    if args.json:
        print(json.dumps({"table": table, "runs": rows}))
        return 0
    print(
        "| mode | views | runs | error mm: median / max | error deg: median / max | sigma: mm / deg "
        "| within 3 sigma | corners px | OpenCV's closed form alone: mm / deg (median) "
        "| tool poses corrected mm (median) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for t in table:
        print(
            f"| {t['mode']} | {t['views']} | {t['runs']} | "
            f"{t['err_mm_median']:.2f} / {t['err_mm_max']:.2f} | "
            f"{t['err_deg_median']:.3f} / {t['err_deg_max']:.3f} | {t['sigma_mm_median']:.2f} / "
            f"{t['sigma_deg_median']:.3f} | {t['within_3_sigma']} of {t['runs']} | "
            f"{t['rms_px_median']:.2f} | "
            f"{t['closed_form_mm_median']:.2f} / {t['closed_form_deg_median']:.3f} | "
            f"{t['tool_correction_mm_median']:.2f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
