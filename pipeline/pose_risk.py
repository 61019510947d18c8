"""How likely a harvestd pose is to be wrong, from the figures it carries.

A pose from one view -- the embedded default -- has only the stem verdict
(``quality.stem_seen``). On the bundled model's masks that verdict still trusts poses
70-105 deg off (the mask held no point of the stem, and what passed for one was
something else). No single figure of such a pose gives it away, but together they say
much (docs/tea-pose.md, "What one view's pose says of itself"): a logistic
regression on :data:`FIGURES`, fitted on simulated tuning scenes by
``tools/fit_pose_risk.py`` and shipped as ``pipeline/models/harvestd-pose-risk.json``,
gives the chance that a pose is more than 7.5 deg off (``quality.pose_risk``), and the
arm client refuses a target above ``arm_client.max_pose_risk``.

A fused pose has its views' own poses to be checked against as well
(``quality.view_spread_deg``), but views that share a wrong mask agree on a wrong pose:
the arm took 12 poses 32-93 deg off among 2,747 targets on the bundled model's masks
(four tuning sets of 48 scenes, three views). The same figures, fitted on fused poses
(``tools/fit_pose_risk.py --views 3``, shipped as
``pipeline/models/harvestd-pose-risk-fused.json``; the detection score is the mean of
the views' scores, :func:`views_score`), give a fused target its ``quality.pose_risk``
(``pipeline.pose_risk_fused``; docs/tea-pose.md, "What a fused pose says of itself").

The score learns the failures of the segmenter it was fitted with: refit it when the
model changes (``tools/fit_pose_risk.py --write``; the same tool's study says how well
the new fit separates, set by set).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.optimize import minimize
from scipy.stats import rankdata

#: the pose's own figures the score reads (mm, degrees, log points, 0/1 flags)
FIGURES = (
    "residual_mm",
    "d_to_c_mm",
    "stem_length_mm",
    "c_to_b_mm",
    "apices_mm",
    "log_points",
    "extent_mm",
    "tilt_deg",
    "stem_continued",
    "canopy_drop",
    "det_score",
)
#: ``pose_risk: bundled`` names the one-view score shipped in ``pipeline/models``
BUNDLED_RISK_PATH = Path(__file__).resolve().parent / "models" / "harvestd-pose-risk.json"
#: ``pose_risk_fused: bundled`` names the fused targets' score shipped beside it
BUNDLED_FUSED_RISK_PATH = BUNDLED_RISK_PATH.with_name("harvestd-pose-risk-fused.json")


class PoseRiskError(ValueError):
    """A pose-risk file that cannot be used (missing, unreadable, or not this version's)."""


def pose_figures(line: Any, points: np.ndarray, up: np.ndarray, det_score: float | None = None) -> np.ndarray:
    """The :data:`FIGURES` of one harvestd pose line (``line``, a
    :class:`pipeline.tea.PoseLine`) of the cleaned cloud ``points`` (same frame, metres;
    ``up`` the direction opposite gravity there) whose instance the segmenter found with
    ``det_score`` (its confidence; a mask that took in part of a neighbour scores lower:
    median 0.60 against 0.79 on the bundled model). A figure the pose lacks is NaN."""
    info, kp = line.info, line.keypoints
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    tilt = math.degrees(math.acos(float(np.clip(-(line.direction @ up), -1.0, 1.0))))
    along = np.asarray(points, dtype=np.float64) @ line.direction
    return np.array(
        [
            1e3 * line.residual_m,
            1e3 * float(np.linalg.norm(line.stem_point - line.point)),
            1e3 * float(info.get("stem_length_m", np.nan)),
            1e3 * float(info.get("c_to_b_m", np.nan)),
            1e3 * float(np.linalg.norm(kp[0] - kp[1])) if kp is not None else np.nan,
            math.log(max(len(points), 1)),
            1e3 * float(np.ptp(along)) if len(along) else np.nan,
            tilt,
            float("stem_continued_m" in info),
            float("canopy_drop_m" in info),
            float("nan") if det_score is None else float(det_score),
        ]
    )


def views_score(pieces: Iterable[Any], fallback: float | None = None) -> float | None:
    """The detection score of a fused shoot for its :data:`FIGURES`: the mean of its
    views' pieces' scores (``ViewPiece.score``), or ``fallback`` when none has one."""
    scores = [float(p.score) for p in pieces if getattr(p, "score", None) is not None]
    return float(np.mean(scores)) if scores else fallback


def auc(bad: np.ndarray, score: np.ndarray) -> float:
    """The area under the ROC curve of ``score`` for telling ``bad`` (bool) from the
    rest: the chance that a bad one scores above a good one, ties counted half
    (Mann-Whitney U over the product of the counts); NaN scores left out; NaN without
    both kinds."""
    bad, score = np.asarray(bad, dtype=bool), np.asarray(score, dtype=np.float64)
    ok = np.isfinite(score)
    bad, score = bad[ok], score[ok]
    n1, n0 = int(bad.sum()), int((~bad).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(score)
    return float((r[bad].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 0.01) -> np.ndarray:
    """Weights ``(K + 1,)`` (the last the bias) of a logistic regression of ``y``
    (bool) on ``X`` ``(N, K)``: the L2-penalised log loss minimised with L-BFGS."""
    X1 = np.column_stack([X, np.ones(len(X))])
    y = np.asarray(y, dtype=np.float64)

    def loss(w: np.ndarray) -> tuple[float, np.ndarray]:
        z = X1 @ w
        p = 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function, without overflow
        return float(np.sum(np.logaddexp(0.0, z) - y * z) + l2 * w @ w), X1.T @ (p - y) + 2 * l2 * w

    return minimize(loss, np.zeros(X1.shape[1]), jac=True, method="L-BFGS-B").x


@dataclass
class PoseRisk:
    """A fitted score: per figure the centre and scale it is standardised with and its
    weight, and the bias; ``median`` stands in for a figure a pose lacks;
    ``fitted_on``: how it was made (free-form, for the record)."""

    figures: list[str]
    mean: list[float]
    scale: list[float]
    median: list[float]
    weights: list[float]
    bias: float
    fitted_on: dict = field(default_factory=dict)

    @classmethod
    def fit(cls, X: np.ndarray, bad: np.ndarray, fitted_on: dict | None = None) -> PoseRisk:
        """Fit on ``X`` ``(N, len(FIGURES))`` (NaN: the column's median) and ``bad``."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(FIGURES) or len(X) != len(bad) or len(X) < 2:
            raise ValueError(f"expected X (N >= 2, {len(FIGURES)}) and N labels, got {X.shape}, {len(bad)}")
        med = np.array([np.nanmedian(c) if np.isfinite(c).any() else 0.0 for c in X.T])
        X = np.where(np.isfinite(X), X, med)
        mu, sd = X.mean(axis=0), X.std(axis=0)
        sd[sd == 0] = 1.0
        w = fit_logistic((X - mu) / sd, np.asarray(bad, dtype=bool))
        return cls(
            list(FIGURES),
            mu.tolist(),
            sd.tolist(),
            med.tolist(),
            w[:-1].tolist(),
            float(w[-1]),
            fitted_on or {},
        )

    def risk(self, figures: np.ndarray) -> np.ndarray | float:
        """The chance (0-1) that a pose with these :data:`FIGURES` (``(K,)`` or ``(N,
        K)``) is more than 7.5 deg off."""
        x = np.asarray(figures, dtype=np.float64)
        x = np.where(np.isfinite(x), x, np.asarray(self.median))
        z = ((x - np.asarray(self.mean)) / np.asarray(self.scale)) @ np.asarray(self.weights) + self.bias
        p = 0.5 * (1.0 + np.tanh(0.5 * z))
        return float(p) if np.ndim(p) == 0 else p

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(asdict(self), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> PoseRisk:
        """Read a score written by :meth:`save`; :class:`PoseRiskError` naming the file
        and what is wrong with it otherwise."""
        path = Path(path).expanduser()
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise PoseRiskError(f"{path}: no such file (tools/fit_pose_risk.py writes one)") from None
        except (OSError, ValueError) as e:
            raise PoseRiskError(f"{path}: not a pose-risk file ({e})") from None
        keys = ("figures", "mean", "scale", "median", "weights", "bias")
        if not isinstance(d, dict) or any(k not in d for k in keys):
            raise PoseRiskError(f"{path}: a pose-risk file needs the keys {', '.join(keys)}")
        if list(d["figures"]) != list(FIGURES):
            raise PoseRiskError(
                f"{path}: fitted on the figures {d['figures']}, this version computes {list(FIGURES)}: "
                "refit it with tools/fit_pose_risk.py"
            )
        try:
            arrays = [np.asarray(d[k], dtype=np.float64) for k in keys[1:5]]
            bias = float(d["bias"])
        except (TypeError, ValueError) as e:
            raise PoseRiskError(f"{path}: numbers expected ({e})") from None
        if any(a.shape != (len(FIGURES),) for a in arrays):
            raise PoseRiskError(f"{path}: mean, scale, median and weights need {len(FIGURES)} numbers each")
        if not all(np.isfinite(a).all() for a in arrays) or not math.isfinite(bias) or (arrays[1] <= 0).any():
            raise PoseRiskError(f"{path}: the numbers must be finite and the scales positive")
        return cls(list(FIGURES), *(a.tolist() for a in arrays), bias, dict(d.get("fitted_on", {})))


def risk_path(name: str, fused: bool = False) -> Path:
    """The file a config's ``pose_risk`` (``fused``: ``pose_risk_fused``) names
    (``bundled``: the shipped score)."""
    if name == "bundled":
        return BUNDLED_FUSED_RISK_PATH if fused else BUNDLED_RISK_PATH
    return Path(name).expanduser()


def load_configured(name: str | None, fused: bool = False) -> PoseRisk | None:
    """The score ``pipeline.pose_risk`` (``fused``: ``pipeline.pose_risk_fused``) names
    (None: off); a :class:`PoseRiskError` that names the field otherwise."""
    if not name:
        return None
    try:
        return PoseRisk.load(risk_path(name, fused))
    except PoseRiskError as e:
        raise PoseRiskError(f"pipeline.pose_risk{'_fused' if fused else ''}: {e}") from None
