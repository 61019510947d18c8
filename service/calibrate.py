"""``harvestd calibrate hand-eye``: find where the camera is on the arm
(``arm_client.T_tool_camera``, eye-in-hand) or in the arm's base frame
(``arm_client.T_base_camera``, a fixed mount) from views of a ChArUco board
(docs/calibration.md; the solver is :mod:`pipeline.calibration`).

Eye-in-hand the board lies still in the robot's reach and the camera looks at it from
the arm's start pose; eye-to-hand (``--mode eye_to_hand``) the camera is fixed and
the tool holds the board in its view. The command then moves the arm itself:

1. **Start**: one view from where the arm is.
2. **Bootstrap**: small turns of the tool about its own x, y and z axes
   (``BOOTSTRAP_DEG``), a view after each, and a first solution from them.
3. **Views**: ``--views`` turns of the start pose about the board's centre (by the
   first solution), ``--tilt-deg`` (every other one 0.6 of it) about axes across the
   line of sight from the camera to that centre, spread round it, and rolled 10 deg
   about it in turn (:func:`pivot_poses`): eye-in-hand the camera goes round the
   board still looking at its centre, eye-to-hand the board tilts before the camera.
   At least half of them must be taken with the board in sight.
4. **Back** to the start pose, and the solution from every view.

Every commanded pose and the straight segment to it must lie inside
``arm_client.workspace`` and turn the tool no more than ``--max-turn-deg`` from the
start; one that does not is skipped (counted). Moves run at ``arm_client.speed_mps`` and
``accel_mps2`` (refused above their maxima); the start pose itself must be inside the
workspace. Once the arm is at rest the frames are read and dropped for ``--settle-s``
(at least two), so that a camera's queue holds nothing from the motion, and the view is
taken from the next frame, with the tool pose read before the drop and after the frame
(a pose that changed in between is taken again).

``--manual`` opens the arm read-only and takes a view each time you press Enter,
having moved the arm (freedrive or the pendant) yourself: nothing is sent to the arm.

The answer is printed with its figures and, with ``--out FILE``, written as a YAML
snippet to merge into the service config; a calibration whose corners reproject worse
than ``--max-rms-px`` or whose board seems to move more than ``--max-spread-mm``
between views is reported and not written (exit 1). ``--arm-sigma-mm`` and
``--arm-sigma-deg`` give the solver the arm's accuracy, and it corrects each view's
tool pose within it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np
from scipy.spatial.transform import Rotation

from drivers.errors import ConfigError, DriverError, FrameRejected, FrameTimeout
from drivers.types import Pose
from pipeline.calibration import (
    MODES,
    BoardSpec,
    BoardView,
    CalibrationError,
    HandEyeResult,
    camera_model,
    detect_board,
    solve_hand_eye,
    turn_deg,
)
from service.planning import Box

#: a fitted board scale further than this from 1 is reported (the print is not the size given)
BOARD_SCALE_WARN = 0.003
#: ``--save DIR``: the views' index file and its schema
VIEWS_FILE = "views.json"
VIEWS_SCHEMA = "harvestd.calibration-views/1"
#: the views' steps along the line of sight (m), so the board's scale can be told
DISTANCE_STEP_M = 0.04
#: the bootstrap's turns of the tool about its own x, y, z (degrees)
BOOTSTRAP_DEG = (6.0, 6.0, 10.0)
#: frames read and dropped after the arm comes to rest, at least (and for ``settle_s``,
#: at most MAX_DRAIN_FRAMES): what a camera queued while the arm moved
DRAIN_FRAMES = 2
MAX_DRAIN_FRAMES = 500
#: a frame and its tool pose agree when the tool moved less than this meanwhile (m, rad)
STILL_M = 1e-4
STILL_RAD = math.radians(0.02)


class Interrupted(CalibrationError):
    """A stop was asked for (SIGINT / SIGTERM): the arm was stopped where it was."""


@dataclass
class Sample:
    """One view: the tool pose, the board as its frame shows it (or why not)."""

    label: str
    T_base_tool: np.ndarray
    view: BoardView | None
    error: str | None = None


def _rotation(axis: np.ndarray, deg: float) -> np.ndarray:
    return Rotation.from_rotvec(np.radians(deg) * np.asarray(axis, dtype=np.float64)).as_matrix()


def bootstrap_poses(T0: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """Tool poses turned from ``T0`` about the tool's own x, y and z by
    :data:`BOOTSTRAP_DEG`, each way, the tool centre point kept where it is."""
    out = []
    for axis, deg in zip(np.eye(3), BOOTSTRAP_DEG, strict=True):
        for sign in (1.0, -1.0):
            T = np.array(T0, dtype=np.float64)
            T[:3, :3] = T0[:3, :3] @ _rotation(axis, sign * deg)
            out.append((f"bootstrap {'xyz'[int(np.argmax(axis))]}{'+' if sign > 0 else '-'}", T))
    return out


def pivot_poses(
    T0: np.ndarray,
    centre: np.ndarray,
    eye: np.ndarray,
    n: int,
    tilt_deg: float,
    roll_deg: float = 10.0,
    step_m: float = DISTANCE_STEP_M,
) -> list[tuple[str, np.ndarray]]:
    """``n`` tool poses: the start pose ``T0`` turned about ``centre`` (the board's
    centre, base) by ``tilt_deg`` (every other one 0.6 of it) about axes across the
    line of sight from ``centre`` to ``eye`` (the camera, base), spread round it,
    rolled ``+-roll_deg`` about that line in turn, and moved along it by 0, ``+step_m``
    and ``-step_m`` in turn.

    Eye-in-hand the turn carries the camera round the board, still looking at its
    centre; eye-to-hand it tilts the board on the tool, its centre kept in the fixed
    camera's line of sight. The steps change the distance between them: without them
    a board printed a little large could not be told from one a little nearer
    (eye-to-hand, where the turns keep the board's centre in place)."""
    v0 = np.asarray(eye, dtype=np.float64) - centre
    v0 = v0 / np.linalg.norm(v0)
    # two directions across the line of sight
    a = np.eye(3)[int(np.argmin(np.abs(v0)))]
    e1 = a - (a @ v0) * v0
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(v0, e1)
    out = []
    for i in range(n):
        phi = 2.0 * math.pi * i / n
        tilt = tilt_deg * (1.0 if i % 2 == 0 else 0.6)
        R = _rotation(v0, roll_deg if i % 2 == 0 else -roll_deg) @ _rotation(
            math.cos(phi) * e1 + math.sin(phi) * e2, tilt
        )
        P = np.eye(4)
        P[:3, :3] = R
        P[:3, 3] = centre - R @ centre + (0.0, step_m, -step_m)[i % 3] * v0
        out.append((f"view {i + 1}/{n}", P @ T0))
    return out


class HandEye:
    """The views and the solution; the camera and arm are open, the caller closes them."""

    def __init__(
        self,
        camera: Any,
        arm: Any,
        board: BoardSpec,
        mode: str,
        cfg: Any,
        settle_s: float = 0.5,
        read_timeout_s: float = 2.0,
        log: Callable[[str], None] | None = None,
        stop_event: threading.Event | None = None,
    ) -> None:
        self.camera, self.arm, self.board, self.mode = camera, arm, board, mode
        self.section = cfg.arm_client
        self.box = Box(np.array(self.section.workspace.min), np.array(self.section.workspace.max))
        self.settle_s = settle_s
        self.read_timeout_s = read_timeout_s
        self.log = log or (lambda s: None)
        self.samples: list[Sample] = []
        self.skipped: list[str] = []
        self.intrinsics = None
        self.stop_event = stop_event or threading.Event()
        self.fit_scale = False
        self.arm_sigma = (0.0, 0.0)  # mm, deg: the arm's own pose error, (0, 0) exact
        self.save_dir: str | None = None
        self._saved: list[dict[str, Any]] = []

    def _check_stop(self) -> None:
        if self.stop_event.is_set():
            raise Interrupted("stopped on request: the arm stays where it is, nothing was calibrated")

    # -- one view ---------------------------------------------------------------------

    def _state(self) -> np.ndarray:
        return self.arm.read_state(self.read_timeout_s).tcp_pose

    def _read(self, label: str) -> Any:
        """One frame; a timeout or a rejected frame is logged, three in a row end the run."""
        for failed in range(1, 4):
            self._check_stop()
            try:
                return self.camera.read(self.read_timeout_s)
            except (FrameTimeout, FrameRejected) as e:
                self.log(f"  {label}: {type(e).__name__}: {e}")
                if failed == 3:
                    raise FrameTimeout(f"calibrate: no frame 3 times in a row ({e})") from e
        raise AssertionError("unreachable")

    def capture(self, label: str) -> Sample:
        """A view from where the arm stands now (module docstring).

        Once the arm is at rest, frames are read and dropped for ``settle_s`` (and at
        least :data:`DRAIN_FRAMES` of them): a camera that queues frames (an OAK's
        output queue, a driver's host buffer) hands over every frame it exposed while
        the arm moved before the one the view is taken from. A frame's host stamp
        cannot tell: drivers stamp a frame when it is read, not when it was exposed."""
        self._check_stop()
        for _ in range(5):
            deadline = time.monotonic() + 10.0
            while self.arm.read_state(self.read_timeout_s).moving:
                self._check_stop()
                if time.monotonic() > deadline:
                    raise DriverError("calibrate: the arm did not come to rest within 10 s")
                time.sleep(0.02)
            before = self._state()
            until = time.monotonic() + self.settle_s
            drained = 0
            while drained < DRAIN_FRAMES or (time.monotonic() < until and drained < MAX_DRAIN_FRAMES):
                self._read(label)
                drained += 1
            frame = self._read(label)
            after = self._state()
            moved = float(np.linalg.norm(after.position - before.position))
            turned = math.radians(turn_deg(before.rotation, after.rotation))
            if moved <= STILL_M and turned <= STILL_RAD:
                break
            self.log(f"  {label}: the tool moved {1e3 * moved:.2f} mm while the frame was taken; again")
        else:
            raise DriverError("calibrate: the tool would not stand still for a frame (5 tries)")
        if self.intrinsics is not None and frame.intrinsics != self.intrinsics:
            raise CalibrationError(
                f"the camera's intrinsics changed between views ({self.intrinsics} -> {frame.intrinsics}): "
                "calibrate with one stream setting"
            )
        if self.intrinsics is None:
            camera_model(frame.intrinsics)  # a distortion model we cannot undo: say so now
        self.intrinsics = frame.intrinsics
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = after.rotation, after.position
        try:
            view = detect_board(frame.color, frame.intrinsics, self.board)
        except CalibrationError as e:
            s = Sample(label, T, None, str(e))
        else:
            s = Sample(label, T, view)
        self.samples.append(s)
        if self.save_dir is not None:
            self._save(frame, s)
        self.log(
            f"  {label}: "
            + (f"{len(s.view.ids)} corners, {s.view.rms_px:.2f} px" if s.view else f"no board ({s.error})")
        )
        return s

    def _save(self, frame: Any, sample: Sample) -> None:
        """The view's image and tool pose under ``save_dir`` (``--save``), the index
        written again after every view so that a run cut short keeps what it took."""
        import cv2

        name = f"view_{len(self.samples):02d}.png"
        cv2.imwrite(os.path.join(self.save_dir, name), cv2.cvtColor(frame.color, cv2.COLOR_RGB2BGR))
        self._saved.append(
            {
                "image": name,
                "label": sample.label,
                "T_base_tool": _matrix_list(sample.T_base_tool),
                "intrinsics": frame.intrinsics.to_dict(),
                "board_found": sample.view is not None,
            }
        )
        doc = {
            "schema": VIEWS_SCHEMA,
            "mode": self.mode,
            "board": {
                "squares_x": self.board.squares_x,
                "squares_y": self.board.squares_y,
                "square_m": self.board.square_m,
                "marker_m": self.board.marker_m,
                "dictionary": self.board.dictionary,
            },
            "views": self._saved,
        }
        tmp = os.path.join(self.save_dir, VIEWS_FILE + ".tmp")
        with open(tmp, "w") as f:
            json.dump(doc, f, indent=1)
        os.replace(tmp, os.path.join(self.save_dir, VIEWS_FILE))

    # -- moving -----------------------------------------------------------------------

    def _check(self, T0: np.ndarray, T: np.ndarray, here: np.ndarray, max_turn_deg: float) -> str | None:
        if not self.box.contains_segment(here, T[:3, 3]):
            return f"outside arm_client.workspace ({np.round(T[:3, 3], 3).tolist()})"
        turn = turn_deg(T0[:3, :3], T[:3, :3])
        if turn > max_turn_deg:
            return f"turns the tool {turn:.1f} deg from the start (--max-turn-deg {max_turn_deg:g})"
        return None

    def move_and_capture(
        self, label: str, T0: np.ndarray, T: np.ndarray, max_turn_deg: float
    ) -> Sample | None:
        s = self.section
        if not (0 < s.speed_mps <= s.max_speed_mps and 0 < s.accel_mps2 <= s.max_accel_mps2):
            raise ConfigError("arm_client.speed_mps", "speed or acceleration beyond arm_client's maxima")
        self._check_stop()
        here = self._state().position
        why = self._check(T0, T, here, max_turn_deg)
        if why:
            self.skipped.append(f"{label}: {why}")
            self.log(f"  {label}: skipped, {why}")
            return None
        if not self.arm.move_linear(Pose.from_matrix(T), s.speed_mps, s.accel_mps2):
            self._check_stop()
            raise DriverError(f"calibrate: the arm stopped before {label} (a stop or a protective stop)")
        return self.capture(label)

    def solve(self, min_views: int, fit_scale: bool | None = None) -> HandEyeResult:
        good = [s for s in self.samples if s.view is not None]
        if self.intrinsics is None:
            raise CalibrationError("no frame was taken")
        return solve_hand_eye(
            [s.T_base_tool for s in good],
            [s.view for s in good],
            self.board,
            self.intrinsics,
            self.mode,
            min_views,
            self.fit_scale if fit_scale is None else fit_scale,
            *self.arm_sigma,
        )

    def run_auto(self, n_views: int, tilt_deg: float, max_turn_deg: float) -> HandEyeResult:
        """The arm moved by the command (module docstring)."""
        first = self.capture("start")
        if first.view is None:
            raise CalibrationError(
                f"the camera does not see the board from the start pose ({first.error}): "
                "point it at the board, 0.25-0.5 m away, and start again"
            )
        T0 = first.T_base_tool
        if not self.box.contains(T0[:3, 3]):
            raise CalibrationError(
                f"the start pose {np.round(T0[:3, 3], 3).tolist()} is outside arm_client.workspace "
                f"(min {list(self.section.workspace.min)}, max {list(self.section.workspace.max)}): "
                "move the arm inside it, or widen it"
            )
        try:
            for label, T in bootstrap_poses(T0):
                self.move_and_capture(label, T0, T, max_turn_deg)
            pre = self.solve(min_views=5, fit_scale=False)  # small turns in place cannot tell the scale
            self.log(
                f"  first solution ({pre.n_views} views): corners {pre.rms_px:.2f} px, "
                f"board spread {pre.board_spread_mm:.2f} mm"
            )
            centre_board = np.append(
                [
                    0.5 * self.board.squares_x * self.board.square_m,
                    0.5 * self.board.squares_y * self.board.square_m,
                    0.0,
                ],
                1.0,
            )
            if self.mode == "eye_in_hand":  # X = T_tool_camera, B = T_base_board
                centre, eye = (pre.B @ centre_board)[:3], (T0 @ pre.X)[:3, 3]
            else:  # X = T_base_camera, B = T_tool_board
                centre, eye = (T0 @ pre.B @ centre_board)[:3], pre.X[:3, 3]
            taken = 0
            for label, T in pivot_poses(T0, centre, eye, n_views, tilt_deg):
                s = self.move_and_capture(label, T0, T, max_turn_deg)
                taken += s is not None and s.view is not None
        finally:
            if not self.stop_event.is_set():
                self._back(T0)
        if taken < max(3, n_views // 2):  # the bootstrap's small turns alone fix X poorly
            raise CalibrationError(
                f"only {taken} of the {n_views} views round the board were taken with it in sight "
                f"({len(self.skipped)} poses skipped: {self.skipped[0] if self.skipped else 'none'}"
                f"{', ...' if len(self.skipped) > 1 else ''}): widen arm_client.workspace or "
                "--max-turn-deg, lower --tilt-deg, or start nearer the board's middle"
            )
        return self.solve(min_views=5)

    def _back(self, T0: np.ndarray) -> None:
        s = self.section
        try:
            here = self._state().position
            if not self.box.contains_segment(here, T0[:3, 3]):  # cannot be: T0 and every pose are inside
                self.log("not going back to the start pose: the way there leaves arm_client.workspace")
                return
            if not self.arm.move_linear(Pose.from_matrix(T0), s.speed_mps, s.accel_mps2):
                self.log("the arm stopped on its way back to the start pose")
        except Exception as e:  # noqa: BLE001 - report, the views are what matter now
            self.log(f"the arm did not go back to the start pose: {e}")

    def run_manual(self, n_views: int, ask: Callable[[str], str]) -> HandEyeResult:
        """The views where the arm is put by hand: Enter takes one, ``q`` ends."""
        i = 0
        while i < n_views:
            answer = ask(f"view {i + 1}/{n_views}: move the arm, then Enter (q: done) ")
            if answer.strip().lower() in ("q", "quit", "done"):
                break
            if self.capture(f"view {i + 1}").view is not None:
                i += 1
        return self.solve(min_views=5)


# -- the command ----------------------------------------------------------------------


def board_from_args(args: argparse.Namespace, camera_section: Any) -> BoardSpec:
    """The board: the options, else a simulated board camera's scene, else the default."""
    base: dict[str, Any] = {}
    extra = (camera_section.model_extra or {}) if camera_section is not None else {}
    if camera_section is not None and camera_section.type == "sim" and extra.get("profile") == "board":
        scene = extra.get("scene") or {}
        for k, key in (("squares_x", "squares_x"), ("squares_y", "squares_y"), ("dictionary", "dictionary")):
            if key in scene:
                base[k] = scene[key]
        if "square_mm" in scene:
            base["square_m"] = float(scene["square_mm"]) * 1e-3
        if "marker_mm" in scene:
            base["marker_m"] = float(scene["marker_mm"]) * 1e-3
    if args.board:
        try:
            sx, sy = (int(v) for v in args.board.lower().split("x"))
        except ValueError:
            raise ConfigError("--board", f"expected COLSxROWS such as 7x5, got {args.board!r}") from None
        base["squares_x"], base["squares_y"] = sx, sy
    if args.square_mm is not None:
        base["square_m"] = args.square_mm * 1e-3
    if args.marker_mm is not None:
        base["marker_m"] = args.marker_mm * 1e-3
    if args.dictionary:
        base["dictionary"] = args.dictionary
    try:
        return BoardSpec(**base)
    except ValueError as e:
        raise ConfigError("--board", str(e)) from None


def _matrix_list(T: np.ndarray) -> list[float]:
    return [float(f"{v:.7f}") + 0.0 for v in np.asarray(T).reshape(16)]


def _difference(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    return 1e3 * float(np.linalg.norm(A[:3, 3] - B[:3, 3])), turn_deg(A[:3, :3], B[:3, :3])


def report(result: HandEyeResult, h: HandEye, configured: np.ndarray | None, field: str) -> dict[str, Any]:
    """The JSON-ready report of a solution."""
    out: dict[str, Any] = {
        "mode": result.mode,
        "field": f"arm_client.{field}",
        "matrix": _matrix_list(result.X),
        "position_m": [float(v) for v in result.X[:3, 3]],
        "rotation_xyz_deg": [
            float(v) for v in Rotation.from_matrix(result.X[:3, :3]).as_euler("xyz", degrees=True)
        ],
        "views_used": result.n_views,
        "views_taken": len(h.samples),
        "views_without_board": sum(1 for s in h.samples if s.view is None),
        "views_dropped": [
            s.label for s, u in zip([s for s in h.samples if s.view], result.used, strict=True) if not u
        ],
        "poses_skipped": list(h.skipped),
        "rms_px": result.rms_px,
        "board_spread_mm": result.board_spread_mm,
        "board_spread_deg": result.board_spread_deg,
        "sigma_mm": result.sigma_mm,
        "sigma_deg": result.sigma_deg,
        "sigma_fit_mm": result.sigma_fit_mm,
        "sigma_fit_deg": result.sigma_fit_deg,
        "sigma_jackknife_mm": result.sigma_jackknife_mm,
        "sigma_jackknife_deg": result.sigma_jackknife_deg,
        "board_scale": result.board_scale,
        "board_scale_sigma": result.board_scale_sigma,
        "arm_sigma_mm": result.arm_sigma_mm,
        "arm_sigma_deg": result.arm_sigma_deg,
        "tool_correction_mm": result.tool_correction_mm,
        "tool_correction_deg": result.tool_correction_deg,
        "init_method": result.init_method,
        "board_pose": _matrix_list(result.B),
        "notes": list(result.notes),
    }
    if configured is not None:
        dmm, ddeg = _difference(result.X, configured)
        out["configured_differs_mm"], out["configured_differs_deg"] = dmm, ddeg
    return out


def yaml_snippet(rep: dict[str, Any], board: BoardSpec, camera: str) -> str:
    m = rep["matrix"]
    rows = ",\n".join("    " + ", ".join(f"{v: .7f}" for v in m[i : i + 4]) for i in range(0, 16, 4))
    stamp = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")
    return (
        f"# harvestd calibrate hand-eye ({rep['mode']}), {stamp}, camera {camera}\n"
        f"# board {board.squares_x}x{board.squares_y}, {1e3 * board.square_m:g} mm squares, "
        f"{1e3 * board.marker_m:g} mm markers, {board.dictionary}\n"
        f"# {rep['views_used']} views, corners {rep['rms_px']:.3f} px RMS, board spread "
        f"{rep['board_spread_mm']:.2f} mm / {rep['board_spread_deg']:.3f} deg, "
        f"sigma {rep['sigma_mm']:.3f} mm / {rep['sigma_deg']:.4f} deg"
        + (
            f", tool poses corrected within {rep['arm_sigma_mm']:g} mm / {rep['arm_sigma_deg']:g} deg"
            if rep["arm_sigma_mm"] > 0
            else ""
        )
        + "\n"
        f"# put this key in the config's own arm_client section, in place of the one there\n"
        f"# (a second arm_client section would replace the first, workspace and all)\n"
        f"arm_client:\n  {rep['field'].split('.', 1)[1]}: [\n{rows}]\n"
    )


def _board_options(p: argparse.ArgumentParser) -> None:
    """The printed board's options, the same for ``hand-eye`` and ``board``."""
    p.add_argument("--board", default=None, metavar="COLSxROWS", help="squares of the board (7x5)")
    p.add_argument("--square-mm", type=float, default=None, metavar="MM", help="square size as printed (30)")
    p.add_argument(
        "--marker-mm", type=float, default=None, metavar="MM", help="marker size as printed (22.5)"
    )
    p.add_argument("--dictionary", default=None, metavar="NAME", help="ArUco dictionary (DICT_4X4_50)")


def add_parser(sub: Any) -> None:
    cal = sub.add_parser(
        "calibrate",
        help="calibrate the camera's pose on the arm (hand-eye) from views of a ChArUco board",
        description="Calibration tools. `calibrate hand-eye` finds arm_client.T_tool_camera "
        "(the camera on the tool) or arm_client.T_base_camera (a fixed camera, the board on the "
        "tool) from views of a ChArUco board (docs/calibration.md).",
    )
    calsub = cal.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)
    p = calsub.add_parser(
        "hand-eye",
        help="T_tool_camera / T_base_camera from views of a ChArUco board",
        description="Eye-in-hand: put the board in reach and point the camera at it from 0.25-0.5 m; "
        "eye-to-hand (--mode eye_to_hand): fix the board to the tool and hold it in the camera's view. "
        "Then run this: it moves the arm through small turns and --views turns about the board's "
        "centre, inside arm_client.workspace, and back (SIGINT stops the arm where it is). "
        "--manual: you move the arm and press Enter per view. Exit 0: calibrated (and --out "
        "written); 1: no calibration or one worse than the limits; 2: a config or option error.",
    )
    p.add_argument(
        "--config", metavar="FILE", help="the service config (camera, arm, arm_client); not with --replay"
    )
    p.add_argument("--save", metavar="DIR", help="keep every view's image and tool pose in DIR (to replay)")
    p.add_argument(
        "--replay", metavar="DIR", help="solve again from the views a --save run kept; no device is opened"
    )
    p.add_argument(
        "--mode", choices=MODES, default="eye_in_hand", help="eye_in_hand (default) or eye_to_hand"
    )
    p.add_argument(
        "--manual", action="store_true", help="you move the arm (opened read-only); Enter per view"
    )
    p.add_argument("--views", type=int, default=12, metavar="N", help="views round the board (12)")
    p.add_argument(
        "--tilt-deg", type=float, default=25.0, metavar="DEG", help="cone round the line of sight (25)"
    )
    p.add_argument(
        "--max-turn-deg",
        type=float,
        default=40.0,
        metavar="DEG",
        help="most the tool turns from the start (40)",
    )
    p.add_argument("--settle-s", type=float, default=0.5, metavar="S", help="rest before a view (0.5)")
    _board_options(p)
    p.add_argument(
        "--max-rms-px", type=float, default=1.0, metavar="PX", help="worst corners' RMS accepted (1.0)"
    )
    p.add_argument(
        "--max-spread-mm", type=float, default=2.0, metavar="MM", help="worst board spread accepted (2.0)"
    )
    p.add_argument(
        "--fit-board-scale",
        action="store_true",
        help="use the board's size as the views measure it, not --square-mm (a print of unknown size)",
    )
    p.add_argument(
        "--arm-sigma-mm",
        type=float,
        default=0.0,
        metavar="MM",
        help="the arm's pose error, one sigma per axis: each view's tool pose is corrected within it "
        "(with --arm-sigma-deg; 0, the default: the poses are exact)",
    )
    p.add_argument(
        "--arm-sigma-deg",
        type=float,
        default=0.0,
        metavar="DEG",
        help="the arm's rotation error, one sigma per axis (with --arm-sigma-mm)",
    )
    p.add_argument(
        "--max-sigma-mm", type=float, default=2.0, metavar="MM", help="largest sigma accepted (2.0)"
    )
    p.add_argument(
        "--max-sigma-deg",
        type=float,
        default=0.5,
        metavar="DEG",
        help="largest sigma accepted, rotation (0.5)",
    )
    p.add_argument("--out", metavar="FILE", help="write the YAML snippet here")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")

    b = calsub.add_parser(
        "board",
        help="write the ChArUco board as an image to print",
        description="Write the board (the same options as hand-eye) as a PNG at --dpi, with a line "
        "saying what it is. Print it at 100 %% (no fit-to-page), measure a square with calipers and "
        "give hand-eye that --square-mm (and --marker-mm scaled alike).",
    )
    b.add_argument("--out", required=True, metavar="FILE.png", help="the image to write")
    b.add_argument("--dpi", type=int, default=300, metavar="N", help="printer dots per inch (300)")
    _board_options(b)


def _configured(cfg: Any, mode: str) -> tuple[str, np.ndarray | None]:
    """The config field the mode calibrates, and the matrix the config has there."""
    field = "T_tool_camera" if mode == "eye_in_hand" else "T_base_camera"
    values = getattr(cfg.arm_client, field)
    return field, None if values is None else np.asarray(values, dtype=np.float64).reshape(4, 4)


def _open_devices(cfg: Any) -> tuple[Any, Any]:
    """The config's camera and arm, made (not opened)."""
    from drivers import registry

    return (
        registry.create("camera", cfg.camera.params(), name=cfg.camera.name),
        registry.create("arm", cfg.arm.params(), name=cfg.arm.name),
    )


def _with_dpi(png: bytes, px_per_m: float) -> bytes:
    """``png`` with a ``pHYs`` chunk (pixels per metre) after its header, so that a
    printer prints it at its size and not at 72 dpi."""
    import struct
    import zlib

    body = b"pHYs" + struct.pack(">IIB", round(px_per_m), round(px_per_m), 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    end_of_ihdr = 8 + 8 + 13 + 4  # signature, IHDR length + type, its 13 bytes, its CRC
    return png[:end_of_ihdr] + chunk + png[end_of_ihdr:]


def write_board(args: argparse.Namespace) -> int:
    """``calibrate board``: the board as a PNG to print at ``--dpi``."""
    import cv2

    if not 72 <= args.dpi <= 2400:
        raise ConfigError("--dpi", f"must be 72..2400, got {args.dpi}")
    board = board_from_args(args, None)
    px_per_m = args.dpi / 0.0254
    sq = max(8, round(board.square_m * px_per_m))  # whole pixels a square, so every square is alike
    w, h = board.squares_x * sq, board.squares_y * sq
    margin = round(0.01 * px_per_m)  # 1 cm of white round it, and the caption below
    img = board.cv_board.generateImage((w, h), marginSize=0, borderBits=1)
    caption = round(0.008 * px_per_m)
    page = np.full((h + 2 * margin + caption, w + 2 * margin), 255, np.uint8)
    page[margin : margin + h, margin : margin + w] = img
    printed_mm = 1e3 * sq / px_per_m
    text = (
        f"harvestd ChArUco {board.squares_x}x{board.squares_y} {board.dictionary}, squares "
        f"{printed_mm:.2f} mm at {args.dpi} dpi: print at 100 %, measure a square, pass --square-mm"
    )
    cv2.putText(
        page, text, (margin, h + margin + int(0.8 * caption)), cv2.FONT_HERSHEY_SIMPLEX, caption / 40.0, 0, 1
    )
    ok, png = cv2.imencode(".png", page)
    if not ok:
        raise ConfigError("--out", "could not encode the board as PNG")
    try:
        with open(args.out, "wb") as f:
            f.write(_with_dpi(png.tobytes(), px_per_m))
    except OSError as e:
        raise ConfigError("--out", f"could not write {args.out!r}: {e.strerror}") from None
    print(
        f"written: {args.out}, {page.shape[1]}x{page.shape[0]} px at {args.dpi} dpi "
        f"({1e3 * page.shape[1] / px_per_m:.0f} x {1e3 * page.shape[0] / px_per_m:.0f} mm); squares "
        f"print {printed_mm:.2f} mm, markers {printed_mm * board.marker_m / board.square_m:.2f} mm"
    )
    return 0


def cmd_calibrate(args: argparse.Namespace, shutdown: Any = None, ask: Callable[[str], str] = input) -> int:
    from service.config import load

    if args.calibrate_command == "board":
        return write_board(args)
    if args.calibrate_command != "hand-eye":  # argparse allows only these two
        raise ConfigError("calibrate", f"unknown {args.calibrate_command!r}")
    if args.views < 3:
        raise ConfigError("--views", f"must be at least 3, got {args.views}")
    if not (0 < args.tilt_deg <= 60):
        raise ConfigError("--tilt-deg", f"must be in (0, 60], got {args.tilt_deg}")
    if not (0 <= args.settle_s <= 10):
        raise ConfigError("--settle-s", f"must be in [0, 10] s, got {args.settle_s}")
    if not (0 < args.max_turn_deg <= 90):
        raise ConfigError("--max-turn-deg", f"must be in (0, 90], got {args.max_turn_deg}")
    if args.manual and args.views < 5:
        raise ConfigError("--views", f"--manual needs at least 5 views, got {args.views}")
    for name, value, most in (
        ("--arm-sigma-mm", args.arm_sigma_mm, 10.0),
        ("--arm-sigma-deg", args.arm_sigma_deg, 1.0),
    ):
        if not (0 <= value <= most):  # NaN too
            raise ConfigError(name, f"must be in [0, {most:g}], got {value}")
    if (args.arm_sigma_mm > 0) != (args.arm_sigma_deg > 0):
        raise ConfigError(
            "--arm-sigma-mm" if args.arm_sigma_mm == 0 else "--arm-sigma-deg",
            "the arm's sigma needs both --arm-sigma-mm and --arm-sigma-deg (or neither)",
        )
    if args.out:
        folder = os.path.dirname(os.path.abspath(args.out))
        if os.path.isdir(args.out) or not os.path.isdir(folder) or not os.access(folder, os.W_OK):
            raise ConfigError(
                "--out", f"cannot write {args.out!r} (a file in a folder that exists and is writable)"
            )
    if args.replay:
        return replay(args)
    if args.config is None:
        raise ConfigError("--config", "required (the service config whose camera and arm to use)")
    if args.save:
        if os.path.exists(args.save) and (not os.path.isdir(args.save) or os.listdir(args.save)):
            raise ConfigError("--save", f"{args.save!r} must be a new or empty folder")
        os.makedirs(args.save, exist_ok=True)
    cfg = load(args.config)
    board = board_from_args(args, cfg.camera)
    camera, arm = _open_devices(cfg)
    err: TextIO = sys.stderr
    log = (lambda s: print(s, file=err, flush=True)) if not args.json else (lambda s: None)
    field, configured = _configured(cfg, args.mode)
    try:
        path = (cfg.camera.model_extra or {}).get("path")
        on_arm = isinstance(path, dict) and path.get("type") in ("arm", "board_on_arm")
        if cfg.camera.type == "sim" and on_arm:
            # a simulated camera on the arm, or a board on it: rendered from where the arm is
            pose_now = getattr(arm, "pose_now", None)
            camera.mount(
                (lambda: pose_now().matrix) if pose_now else (lambda: arm.read_state(1.0).tcp_pose.matrix)
            )
        camera.open()  # first: a camera that is not there ends the run before the robot is touched
        if args.manual:
            arm.open_read_only()
        else:
            arm.open()
        stop = shutdown.event if shutdown is not None else threading.Event()
        h = HandEye(camera, arm, board, args.mode, cfg, args.settle_s, cfg.service.read_timeout_s, log, stop)
        h.fit_scale = args.fit_board_scale
        h.arm_sigma = (args.arm_sigma_mm, args.arm_sigma_deg)
        h.save_dir = args.save
        log(f"calibrate hand-eye ({args.mode}): board {board.squares_x}x{board.squares_y}, {args.config}")
        done = threading.Event()

        def stop_on_signal() -> None:  # SIGINT / SIGTERM stop the arm mid-move
            while not done.is_set():
                if stop.wait(0.1):
                    # again and again until the run has ended: a stop that lands just before
                    # a move starts finds the arm idle, and the next one stops that move
                    try:
                        arm.stop()
                    except Exception as e:  # noqa: BLE001 - say so; the move itself reports too
                        print(f"harvestd calibrate: stopping the arm: {e}", file=sys.stderr)
                    done.wait(0.05)

        watcher = None
        if not args.manual:
            watcher = threading.Thread(target=stop_on_signal, name="calibrate-stop", daemon=True)
            watcher.start()
        elif shutdown is not None:
            shutdown.restore()  # nothing moves by our hand: Ctrl-C may break the prompt
        try:
            result = (
                h.run_manual(args.views, ask)
                if args.manual
                else h.run_auto(args.views, args.tilt_deg, args.max_turn_deg)
            )
        except CalibrationError as e:
            print(f"harvestd calibrate hand-eye: no calibration: {e}", file=sys.stderr)
            return 1
        except (KeyboardInterrupt, EOFError):
            print("harvestd calibrate hand-eye: interrupted: nothing was calibrated", file=sys.stderr)
            return 1
        finally:
            done.set()
            if watcher is not None:
                watcher.join(timeout=2.0)
    finally:
        for dev in (camera, arm):
            try:
                dev.close()
            except Exception as e:  # noqa: BLE001 - closing both matters more
                print(f"harvestd calibrate: closing {dev.name}: {e}", file=sys.stderr)
    if stop.is_set():  # a stop during the way back or the solve: nothing is written
        print("harvestd calibrate hand-eye: stopped on request: nothing was calibrated", file=sys.stderr)
        return 1
    return finish(args, result, h, board, configured, field, cfg.camera.name)


def finish(
    args: argparse.Namespace,
    result: HandEyeResult,
    h: HandEye,
    board: BoardSpec,
    configured: np.ndarray | None,
    field: str,
    camera_name: str,
) -> int:
    """Report a solution, gate it on the limits and write it (``--out``): the exit status."""
    rep = report(result, h, configured, field)
    beyond = [
        f"{what} {value:.{digits}f} (limit {limit:g})"
        for what, value, limit, digits in (
            ("corners px", result.rms_px, args.max_rms_px, 2),
            ("board spread mm", result.board_spread_mm, args.max_spread_mm, 2),
            ("sigma mm", result.sigma_mm, args.max_sigma_mm, 2),
            ("sigma deg", result.sigma_deg, args.max_sigma_deg, 3),
        )
        if not value <= limit  # NaN and inf are beyond too
    ]
    rep["accepted"] = not beyond
    rep["beyond_limits"] = beyond
    if args.json:
        print(json.dumps(rep))
    else:
        print(format_report(rep))
    if beyond:
        print(
            f"harvestd calibrate hand-eye: not accepted: {', '.join(beyond)}; nothing written",
            file=sys.stderr,
        )
        return 1
    off_scale = abs(result.board_scale - 1.0)
    if (
        off_scale > BOARD_SCALE_WARN
        and off_scale > 3.0 * result.board_scale_sigma
        and not args.fit_board_scale
    ):
        print(
            f"harvestd calibrate hand-eye: the views measure the board {result.board_scale:.4f} of the size "
            f"given ({1e3 * board.square_m * result.board_scale:.2f} mm squares, "
            f"not {1e3 * board.square_m:g}): "
            "measure a printed square and give --square-mm, or run with --fit-board-scale",
            file=sys.stderr,
        )
    if args.out:
        with open(args.out, "w") as f:
            f.write(yaml_snippet(rep, board, camera_name))
        if not args.json:
            print(f"written: {args.out}")
    return 0


def replay(args: argparse.Namespace) -> int:
    """``--replay DIR``: the views a ``--save`` run kept, detected and solved again."""
    import cv2

    from drivers.types import Intrinsics
    from service.config import load

    index = os.path.join(args.replay, VIEWS_FILE)
    try:
        with open(index) as f:
            doc = json.load(f)
    except (OSError, ValueError) as e:
        raise ConfigError("--replay", f"no readable {VIEWS_FILE} in {args.replay!r} ({e})") from None
    if not isinstance(doc, dict) or doc.get("schema") != VIEWS_SCHEMA:
        raise ConfigError("--replay", f"{index}: not a {VIEWS_SCHEMA} file")
    try:
        board = BoardSpec(**doc["board"])
        mode = doc["mode"]
        cfg = load(args.config)
        h = HandEye(None, None, board, mode, cfg)
        h.fit_scale = args.fit_board_scale
        h.arm_sigma = (args.arm_sigma_mm, args.arm_sigma_deg)
        for v in doc["views"]:
            img = cv2.imread(os.path.join(args.replay, v["image"]), cv2.IMREAD_COLOR)
            if img is None:
                raise ConfigError("--replay", f"{v['image']} in {args.replay!r} is missing or not an image")
            intr = Intrinsics(**{**v["intrinsics"], "coeffs": tuple(v["intrinsics"]["coeffs"])})
            if h.intrinsics is not None and intr != h.intrinsics:
                raise ConfigError("--replay", f"{v['image']}: the intrinsics differ from the first view's")
            h.intrinsics = intr
            T = np.asarray(v["T_base_tool"], dtype=np.float64).reshape(4, 4)
            try:
                s = Sample(v["label"], T, detect_board(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), intr, board))
            except CalibrationError as e:
                s = Sample(v["label"], T, None, str(e))
            h.samples.append(s)
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, ConfigError):
            raise
        raise ConfigError("--replay", f"{index}: malformed ({type(e).__name__}: {e})") from None
    field, configured = _configured(cfg, mode)
    if not args.config:  # no config given: nothing to compare the answer with
        configured = None
    try:
        result = h.solve(min_views=5)
    except CalibrationError as e:
        print(f"harvestd calibrate hand-eye: no calibration: {e}", file=sys.stderr)
        return 1
    return finish(args, result, h, board, configured, field, f"replay of {args.replay}")


def format_report(rep: dict[str, Any]) -> str:
    m = rep["matrix"]
    lines = [
        f"{rep['field']} ({rep['mode']}):",
        *("  [" + ", ".join(f"{v: .6f}" for v in m[i : i + 4]) + "]" for i in range(0, 16, 4)),
        f"  position {np.round(np.asarray(rep['position_m']) * 1e3, 2).tolist()} mm, rotation xyz "
        f"{np.round(rep['rotation_xyz_deg'], 3).tolist()} deg",
        f"views: {rep['views_used']} used of {rep['views_taken']} taken "
        f"({rep['views_without_board']} without the board, "
        f"{len(rep['views_dropped'])} dropped as outliers, {len(rep['poses_skipped'])} poses skipped)",
        f"corners: {rep['rms_px']:.3f} px RMS; the board seems to move {rep['board_spread_mm']:.2f} mm / "
        f"{rep['board_spread_deg']:.3f} deg between views; "
        f"sigma {rep['sigma_mm']:.3f} mm / {rep['sigma_deg']:.4f} deg (corners' noise "
        f"{rep['sigma_fit_mm']:.3f} mm, views' jackknife {rep['sigma_jackknife_mm']:.3f} mm)",
        f"board scale {rep['board_scale']:.4f} +- {rep['board_scale_sigma']:.4f} "
        "(the printed size over the one given)",
        (
            f"tool poses corrected by {rep['tool_correction_mm']:.3f} mm / "
            f"{rep['tool_correction_deg']:.4f} deg RMS (arm sigma given {rep['arm_sigma_mm']:g} mm / "
            f"{rep['arm_sigma_deg']:g} deg)"
            if rep["arm_sigma_mm"] > 0
            else "tool poses taken as exact (no --arm-sigma-mm/--arm-sigma-deg)"
        ),
    ]
    if "configured_differs_mm" in rep:
        lines.append(
            f"the config's {rep['field']} is {rep['configured_differs_mm']:.2f} mm / "
            f"{rep['configured_differs_deg']:.3f} deg from this"
        )
    for s in rep["poses_skipped"]:
        lines.append(f"  skipped {s}")
    for s in rep["notes"]:
        lines.append(f"  note: {s}")
    return "\n".join(lines)
