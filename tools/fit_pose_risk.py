"""Can a pose say it is wrong? Study the figures a harvestd pose carries, and fit the
score the pipeline publishes as ``quality.pose_risk``.

    python tools/fit_pose_risk.py [--seeds 300,400,600] [--scenes 48] [--views 1]
                                  [--masks model] [--config FILE] [--scene FILE]
                                  [--scenario NAME] [--max-risk 0.5] [--json]
                                  [--write pipeline/models/harvestd-pose-risk.json]
                                  [--figure docs/img/tea-pose-risk.png]

With one view -- the embedded default -- the arm has only the stem verdict
(``quality.stem_seen``) to go by; with several it also has the views' own poses to check
a fused pose against (``quality.view_spread_deg``), which views that share a wrong mask
pass. For every shoot of each set of scenes (``harvestd eval tea``'s shoots, as its
``--seed S --scenes N --views V`` builds them; fused shoots with the pipeline's view
check, their detection score the mean of their views') that the stem verdict trusts,
this takes the pose's own figures (:data:`pipeline.pose_risk.FIGURES`) and scores how
well they tell the shoots posed more than 7.5 deg off from the rest:

* each figure alone: the area under the ROC curve (0.5: no information, 1: perfect;
  below 0.5 the figure is smaller on the bad shoots);
* all of them in a logistic regression (:class:`pipeline.pose_risk.PoseRisk`), fitted
  on the other sets and scored on each set in turn (leave one set out), and what
  refusing above ``--max-risk`` (the arm client's default) and refusing the top 5 % and
  10 % would do: the gross errors (> 30 deg) and the bad shoots caught, the good lost,
  the mean and max of the rest;
* where the error comes from: the line with the true C instead of the estimated one
  (D kept), and with the true D (C kept).

``--write PATH`` then fits the score on every set together and writes it (the bundled
``pipeline/models/harvestd-pose-risk.json`` is this command's output with its
defaults, ``pipeline/models/harvestd-pose-risk-fused.json`` with ``--views 3``). The
score learns the failures of the segmenter it is fitted with, on the shoots it is
fitted on: refit it when the model changes, and for a crop unlike the simulator's
default (``--scene FILE``, ``--config FILE`` with the crop's priors, as ``harvestd eval
tea`` takes them; then ``pipeline.pose_risk: PATH``, or ``pipeline.pose_risk_fused:
PATH`` for a fit with several views). Progress goes to stderr; three sets of 48 scenes
on the bundled model's masks take about 2 minutes on 2 cores with one view, 3 with
three.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.clean import clean
from pipeline.core import harvestd_params
from pipeline.metrics import angle_error_deg
from pipeline.pose_risk import FIGURES, PoseRisk, auc, pose_figures
from pipeline.tea import estimate, stem_seen
from service.config import load as load_config
from service.eval_tea import SCENARIOS, Benchmark, scene_shoots

UP = np.array([0.0, 0.0, 1.0])
BAD_DEG, GROSS_DEG = 7.5, 30.0
#: the tuning sets the bundled score was fitted on (first scene of each, scenes per set)
DEFAULT_SEEDS, DEFAULT_SCENES = (300, 400, 600), 48


def _line_angle(D: np.ndarray, C: np.ndarray, truth: np.ndarray) -> float:
    """The angle (deg) of the line D -> C from ``truth``; 180 where D is C."""
    d = C - D
    n = float(np.linalg.norm(d))
    return float(angle_error_deg(d / n, truth)) if n > 0 else 180.0


def shoot_rows(
    seed: int,
    scenes: int,
    views: int,
    masks: str,
    log: Any = None,
    config: str | None = None,
    scene: dict | None = None,
    scenario: str = "none",
) -> dict[str, np.ndarray]:
    """Every posed shoot of scenes ``seed .. seed + scenes - 1`` as ``harvestd eval
    tea`` builds and poses them (``config``: a service config whose pipeline section
    poses them, ``scene``: another crop's scene parameters, ``scenario``: one of eval
    tea's): ``X`` ``(N, len(FIGURES))`` (a fused shoot's detection score the mean of its
    views', :func:`pipeline.pose_risk.views_score`), ``angle_deg`` (a fused shoot's after
    the pipeline's view check, as it is published), ``trusted`` (the stem verdict), and
    the angle of the estimator's line with the true C (``angle_true_c_deg``) and with
    the true D (``angle_true_d_deg``)."""
    b = Benchmark(
        seed=seed,
        scenes=scenes,
        views=views,
        masks=masks,
        scene=scene or {},
        scenario=scenario,
        config=config,
    )
    pcfg = load_config(config).pipeline
    segmenter = None
    if masks == "model":
        from pipeline.segment import make_segmenter

        segmenter = make_segmenter(pcfg.segmenter, pcfg.profile)  # as the pipeline
    fuse = pcfg.fuse.for_segmenter(pcfg.segmenter.type if masks == "model" else None)
    pcfg = pcfg.model_copy(update={"fuse": fuse})
    params = harvestd_params(pcfg)
    own = pcfg.model_copy(update={"estimator": "harvestd"})
    X, ang, trusted, true_c, true_d = [], [], [], [], []
    t0 = time.perf_counter()
    for s in range(seed, seed + scenes):
        shoots, _ = scene_shoots(b, s, pcfg, segmenter)
        for f in shoots:
            pts = clean(f.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
            if len(pts) < max(pcfg.min_points, 10):
                continue
            line = estimate("harvestd", pts, UP, canopy=f.surroundings, seen_through=f.seen_through, **params)
            direction, _, _ = f.view_checked(line, own)  # fused: after the view check
            X.append(pose_figures(line, pts, UP, f.risk_det_score))
            ang.append(float(angle_error_deg(direction, f.direction)))
            info = line.info
            length, c_to_b = info["stem_length_m"], info.get("c_to_b_m")
            seen = stem_seen(length, pcfg.min_stem_length_m, c_to_b, pcfg.min_c_to_b_m)
            trusted.append(bool(seen))
            true_c.append(_line_angle(line.point, f.C, f.direction))
            true_d.append(_line_angle(f.D, line.stem_point, f.direction))
        if log:
            log(f"scene {s}: {len(ang)} shoots posed ({time.perf_counter() - t0:.1f} s)")
    return {
        "X": np.array(X, dtype=np.float64).reshape(-1, len(FIGURES)),
        "angle_deg": np.array(ang),
        "trusted": np.array(trusted, dtype=bool),
        "angle_true_c_deg": np.array(true_c),
        "angle_true_d_deg": np.array(true_d),
    }


def _refusal(a: np.ndarray, cut: np.ndarray) -> dict[str, Any]:
    kept = a[~cut]
    return {
        "refused": int(cut.sum()),
        "gross_caught": int((a[cut] > GROSS_DEG).sum()),
        "bad_caught": int((a[cut] > BAD_DEG).sum()),
        "good_lost": int((a[cut] <= BAD_DEG).sum()),
        "kept_mean_deg": float(kept.mean()) if len(kept) else float("nan"),
        "kept_max_deg": float(kept.max()) if len(kept) else float("nan"),
    }


def study(
    sets: dict[str, dict[str, np.ndarray]], max_risk: float = 0.5, refuse: tuple[float, ...] = (0.05, 0.1)
) -> dict[str, Any]:
    """The report on the trusted shoots of ``sets`` (name -> :func:`shoot_rows`)."""
    trusted = {k: {f: v[f][v["trusted"]] for f in v} for k, v in sets.items()}
    pooled = {f: np.concatenate([v[f] for v in trusted.values()]) for f in next(iter(trusted.values()))}
    bad = pooled["angle_deg"] > BAD_DEG
    out: dict[str, Any] = {
        "shoots": int(sum(len(v["angle_deg"]) for v in sets.values())),
        "trusted": int(len(bad)),
        "bad": int(bad.sum()),
        "max_risk": max_risk,
        "single_auc": {f: auc(bad, pooled["X"][:, j]) for j, f in enumerate(FIGURES)},
        "sets": {},
    }
    for name, v in trusted.items():
        a = v["angle_deg"]
        row: dict[str, Any] = {
            "trusted": int(len(a)),
            "bad": int((a > BAD_DEG).sum()),
            "gross": int((a > GROSS_DEG).sum()),
            "mean_deg": float(a.mean()) if len(a) else float("nan"),
            "mean_true_c_deg": float(v["angle_true_c_deg"].mean()) if len(a) else float("nan"),
            "mean_true_d_deg": float(v["angle_true_d_deg"].mean()) if len(a) else float("nan"),
        }
        others = [o for o in trusted if o != name]
        if others and len(a):
            Xtr = np.vstack([trusted[o]["X"] for o in others])
            ytr = np.concatenate([trusted[o]["angle_deg"] for o in others]) > BAD_DEG
            p = np.atleast_1d(PoseRisk.fit(Xtr, ytr).risk(v["X"]))
            row["auc"] = auc(a > BAD_DEG, p)
            row["above_max_risk"] = _refusal(a, p > max_risk)
            row["refuse"] = {f"{q:g}": _refusal(a, p >= np.quantile(p, 1.0 - q)) for q in refuse}
            out.setdefault("_per_shoot", []).extend(zip(p.tolist(), a.tolist(), strict=True))
        out["sets"][name] = row
    return out


def _refusal_line(what: str, c: dict[str, Any], s: dict[str, Any]) -> str:
    return (
        f"  {what} ({c['refused']}): gross {c['gross_caught']} of {s['gross']}, bad {c['bad_caught']} "
        f"of {s['bad']}, good lost {c['good_lost']} of {s['trusted'] - s['bad']}; the rest mean "
        f"{c['kept_mean_deg']:.2f}, max {c['kept_max_deg']:.1f} deg"
    )


def format_report(r: dict[str, Any]) -> str:
    lines = [
        f"{r['shoots']} shoots posed, {r['trusted']} trusted by the stem verdict, {r['bad']} of them "
        f"over {BAD_DEG} deg",
        "each figure alone (AUC, bad against good; < 0.5: smaller on the bad):",
        "  " + ", ".join(f"{f} {v:.2f}" for f, v in r["single_auc"].items()),
    ]
    for name, s in r["sets"].items():
        lines.append(
            f"set {name}: {s['trusted']} trusted, {s['bad']} bad, {s['gross']} gross (> {GROSS_DEG:g} deg); "
            f"mean {s['mean_deg']:.2f} deg, with the true C {s['mean_true_c_deg']:.2f}, "
            f"with the true D {s['mean_true_d_deg']:.2f}"
        )
        if "auc" in s:
            lines.append(f"  the score fitted on the other sets: AUC {s['auc']:.3f}")
            lines.append(_refusal_line(f"refusing above {r['max_risk']:g}", s["above_max_risk"], s))
            for q, c in s["refuse"].items():
                lines.append(_refusal_line(f"refusing the top {float(q):.0%}", c, s))
    return "\n".join(lines)


def draw_figure(r: dict[str, Any], path: str, views: int = 1, width: int = 640, height: int = 420) -> None:
    """Each trusted shoot as a dot: its risk (fitted on the other sets) across, its
    angle error up (log, 0.1-180 deg); red over 7.5 deg; the lines at ``max_risk`` and
    7.5 deg. Right of the vertical line: what the arm client refuses. ``views``: the
    views per scene the shoots were posed from, for the title."""
    import cv2

    pad_l, pad_r, pad_t, pad_b = 60, 20, 40, 50
    lo, hi = np.log10(0.1), np.log10(180.0)
    img = np.full((height, width, 3), 255, np.uint8)

    def xy(risk: float, deg: float) -> tuple[int, int]:
        fy = (np.log10(min(max(deg, 0.1), 180.0)) - lo) / (hi - lo)
        x = pad_l + risk * (width - pad_l - pad_r)
        return int(x), int(height - pad_b - fy * (height - pad_t - pad_b))

    grey, dark, font = (210, 210, 210), (40, 40, 40), cv2.FONT_HERSHEY_SIMPLEX
    for v in (0.1, 1.0, 10.0, 100.0):
        _, y = xy(0.0, v)
        cv2.line(img, (pad_l, y), (width - pad_r, y), grey, 1)
        cv2.putText(img, f"{v:g}", (pad_l - 40, y + 5), font, 0.45, dark, 1, cv2.LINE_AA)
    for v in (0.0, 0.25, 0.5, 0.75, 1.0):
        x, _ = xy(v, 0.1)
        cv2.line(img, (x, pad_t), (x, height - pad_b), grey, 1)
        cv2.putText(img, f"{v:g}", (x - 10, height - pad_b + 18), font, 0.45, dark, 1, cv2.LINE_AA)
    for risk, deg in r.get("_per_shoot", []):
        colour = (40, 40, 200) if deg > BAD_DEG else (180, 110, 30)
        cv2.circle(img, xy(risk, deg), 2, colour, -1, cv2.LINE_AA)
    x, _ = xy(r["max_risk"], 0.1)
    cv2.line(img, (x, pad_t), (x, height - pad_b), (60, 60, 60), 1, cv2.LINE_AA)
    _, y = xy(0.0, BAD_DEG)
    cv2.line(img, (pad_l, y), (width - pad_r, y), (80, 80, 220), 1, cv2.LINE_AA)
    n = len(r.get("_per_shoot", []))
    kind = "one-view" if views == 1 else f"fused ({views} views)"
    title = f"{n} trusted {kind} poses, each scored by a fit on the other sets"
    cv2.putText(img, title, (pad_l, 18), font, 0.5, dark, 1, cv2.LINE_AA)
    cv2.putText(img, "angle error (deg)", (8, pad_t - 6), font, 0.45, dark, 1, cv2.LINE_AA)
    label = f"pose risk (the arm client refuses above {r['max_risk']:g})"
    cv2.putText(img, label, (pad_l, height - 12), font, 0.45, dark, 1, cv2.LINE_AA)
    if not cv2.imwrite(path, img):
        raise OSError(f"could not write {path}")


def _commit() -> str | None:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parents[1],
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument(
        "--seeds", default=",".join(map(str, DEFAULT_SEEDS)), help="first scene of each set, comma-separated"
    )
    p.add_argument("--scenes", type=int, default=DEFAULT_SCENES, help="scenes per set")
    p.add_argument("--views", type=int, default=1)
    p.add_argument("--masks", choices=("gt", "model"), default="model")
    p.add_argument("--config", metavar="FILE", help="a service config whose pipeline poses the shoots")
    p.add_argument("--scene", metavar="FILE", help="another crop's scene parameters (as eval tea's)")
    p.add_argument("--scenario", default="none", choices=SCENARIOS, help="one of eval tea's scenarios")
    p.add_argument("--max-risk", type=float, default=0.5, help="the refusal the study scores")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--write", metavar="PATH", help="fit on every set and write the score there")
    p.add_argument("--figure", metavar="PNG", help="draw each shoot's risk against its error")
    a = p.parse_args(argv)
    try:
        seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds: expected comma-separated integers, got {a.seeds!r}")
    if not seeds or a.scenes < 1 or a.views < 1:
        p.error("--seeds needs one set or more, --scenes and --views must be >= 1")
    if not 0.0 < a.max_risk < 1.0:
        p.error(f"--max-risk: expected a chance between 0 and 1, got {a.max_risk}")

    def log(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    from drivers.errors import ConfigError
    from sim_drivers.scene import load_scene_file

    try:
        scene = load_scene_file(a.scene) if a.scene else {}
        sets = {
            f"{s}-{s + a.scenes - 1}": shoot_rows(
                s, a.scenes, a.views, a.masks, log, a.config, scene, a.scenario
            )
            for s in seeds
        }
    except (ValueError, OSError, ConfigError) as e:
        print(f"fit_pose_risk: {' '.join(str(e).split())}", file=sys.stderr)
        return 2
    r = study(sets, a.max_risk)
    if a.figure:
        draw_figure(r, a.figure, a.views)
    shown = {k: v for k, v in r.items() if not k.startswith("_")}
    print(json.dumps(shown, indent=1) if a.json else format_report(shown))
    if a.write:
        X = np.vstack([v["X"][v["trusted"]] for v in sets.values()])
        bad = np.concatenate([v["angle_deg"][v["trusted"]] for v in sets.values()]) > BAD_DEG
        fitted_on = {
            "tool": "tools/fit_pose_risk.py",
            "commit": _commit(),
            "seeds": seeds,
            "scenes": a.scenes,
            "views": a.views,
            "masks": a.masks,
            "config": a.config,
            "scene": a.scene,
            "scenario": a.scenario,
            "segmenter": "the configured default" if a.masks == "model" else "ground truth",
            "shoots": int(len(bad)),
            "bad_over_deg": BAD_DEG,
            "bad": int(bad.sum()),
        }
        PoseRisk.fit(X, bad, fitted_on).save(a.write)
        log(f"wrote {a.write} (fitted on {len(bad)} trusted shoots, {int(bad.sum())} over {BAD_DEG} deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
