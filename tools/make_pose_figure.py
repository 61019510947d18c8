"""Draw fused tea-shoot clouds with their true (red) and estimated (blue) pose lines,
like the tea seed's Figure 13, into ``docs/img/tea-pose-fused.png``.

    python tools/make_pose_figure.py [--seed 3] [--views 3] [--shoots 4,9,12,15] [--out PATH]
    python tools/make_pose_figure.py --vote [--seed 3] [--out docs/img/tea-mask-vote.png]
    python tools/make_pose_figure.py --piece-drop [--shoots 5/1,7/1,10/7,3/10] [--out PATH]
    python tools/make_pose_figure.py --continued [--shoots 1/11,14/3,7/18,7/17] [--out PATH]
    python tools/make_pose_figure.py --views-own [--shoots 513/4,537/1,422/4,426/5] [--out PATH]
    python tools/make_pose_figure.py --see-through [--shoots 401/17,747/2,639/16,726/17] [--out PATH]
    python tools/make_pose_figure.py --rival [--shoots 308/12,531/9,738/7,1207/10] [--out PATH]

Each panel is one shoot of a simulated scene as ``harvestd eval tea`` builds it
(D405 views on an arc, ground-truth masks, flying-pixel rejection, fusion in the world
frame with the reported poses, voxel + SOR), seen from the side: an orthographic view
along the horizontal direction in which the cloud is thinnest, world up at the top.
Points are shaded by depth (near is light). Red: the simulator's line D->C, blue:
``harvestd``'s, each drawn from a little above its D to a little beyond its C; the
last panel is the scene's worst shoot; the caption gives the angle and the
line-to-line distance errors (Eqs. 18-19). Open3D's offscreen renderer needs a GPU
that this project's machines lack, so this is plain numpy + OpenCV drawing.

``--vote`` draws the mask vote at work instead (``pipeline.fuse.mask_vote``): the
bundled model's masks, the four shoots of the scene that lost the largest share of
their fused points to it, the points it took out in red, and in orange those that went
only with their view's whole piece (``piece_drop_share``); grey the line harvestd fits
without the vote, blue with it.

``--piece-drop`` draws the shoots (``--shoots`` ``seed/shoot`` pairs, the bundled
model's masks) where a view's whole piece went (``mask_vote.piece_drop_share``): red
the points the point vote took, orange those that went only with their piece; grey
the line harvestd fits with the point vote alone, blue with the piece dropped (the
default: three it mends and one it spoils, 3/10, where the dropped view held the
stem's foot).

``--views-own`` draws the views' own poses (``pipeline.core.view_check``) on shoots
whose views agree with each other and not with the fused pose: orange each view's own
axis through the fused D, grey the fused line, blue the line the target takes (the
views' mean axis); ``--shoots`` takes ``seed/shoot`` pairs (the default: three it
mends and one it does not, 426/5, where the views agree on the wrong line).

``--see-through`` draws a hidden stem turned out of space a view saw through
(``fit_harvestd``'s ``seen_through``, ``pipeline.see_through``): orange the prior's
hidden stretch (down the bud's axis, or straight down under a hanging leaf) that a view
saw the canopy behind, light blue the stretch turned into the space no view saw into,
grey the line with the prior, blue with the turn; ``--shoots`` takes ``seed/shoot``
pairs (the default: three it mends and one it helps little, 726/17).

``--rival`` draws the second apex taken from a near-equal rival that stands
(``fit_harvestd``'s step 3d, ``apex_rival_m``): grey the line with the rule off, blue
with it, light blue the second apex's move; ``--shoots`` takes ``seed/shoot`` pairs
(the default: four tuning shoots it mended, ground-truth masks).

``--continued`` draws the stem continued down the bud's axis (``fit_harvestd``'s step
6c, ``bud_stem_m``) on shoots of the tuning scenes whose stem no view saw: grey the
line harvestd fits without the continuation (``bud_stem_m=0``), blue with it, light
blue the stretch C moved; ``--shoots`` takes ``seed/shoot`` pairs (the default: three
it mends and one it spoils, 7/17, where ``T2``'s branch is the leaf's).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from pipeline.clean import clean
from pipeline.config import PipelineConfig
from pipeline.core import harvestd_params
from pipeline.metrics import angle_error_deg, line_distance
from pipeline.tea import estimate
from service.eval_tea import Benchmark, scene_shoots

PANEL = 420
RED = (40, 40, 230)  # BGR
BLUE = (230, 110, 30)
GREY = (150, 150, 150)
LIGHT_BLUE = (240, 200, 120)
ORANGE = (0, 150, 255)


def side_view(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(right, up, towards_viewer)`` unit vectors: world z up, looking along the
    horizontal direction in which the cloud is thinnest."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    w, v = np.linalg.eigh(np.cov(xy.T))
    thin = np.array([*v[:, np.argmin(w)], 0.0])
    up = np.array([0.0, 0.0, 1.0])
    return np.cross(up, thin), up, thin


def panel(
    points: np.ndarray,
    lines: list[tuple[np.ndarray, np.ndarray, tuple]],
    caption: str,
    marked: np.ndarray | None = None,
    marked2: np.ndarray | None = None,
) -> np.ndarray:
    """One ``(PANEL, PANEL, 3)`` BGR image: the cloud, the ``marked`` points (red
    crosses, drawn over it), the ``marked2`` points (orange crosses) and the lines
    ``(start, end, colour)``."""
    right, up, towards = side_view(points)
    marked = np.zeros((0, 3)) if marked is None else marked
    marked2 = np.zeros((0, 3)) if marked2 is None else marked2
    every = np.vstack([points, marked, marked2] + [np.stack([a, b]) for a, b, _ in lines])
    uv = np.stack([every @ right, -(every @ up)], axis=1)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    scale = 0.82 * PANEL / max(float((hi - lo).max()), 1e-6)
    centre = (lo + hi) / 2

    def px(p: np.ndarray) -> np.ndarray:
        q = np.stack([p @ right, -(p @ up)], axis=-1)
        return np.rint((q - centre) * scale + PANEL / 2).astype(np.int32)

    img = np.full((PANEL, PANEL, 3), 255, np.uint8)
    depth = points @ towards
    order = np.argsort(depth)  # far first, near drawn over it
    shade = (depth[order] - depth.min()) / max(float(np.ptp(depth)), 1e-9)
    colours = np.stack([60 + 60 * shade, 120 + 100 * shade, 40 + 60 * shade], axis=1).astype(np.uint8)
    for (u, v), c in zip(px(points[order]), colours, strict=True):
        cv2.circle(img, (int(u), int(v)), 2, tuple(int(x) for x in c), -1, cv2.LINE_AA)
    for pts, colour in ((marked2, ORANGE), (marked, RED)):
        for u, v in px(pts):
            cv2.drawMarker(img, (int(u), int(v)), colour, cv2.MARKER_TILTED_CROSS, 5, 1, cv2.LINE_AA)
    for a, b, colour in lines:
        (u0, v0), (u1, v1) = px(np.stack([a, b]))
        cv2.line(img, (int(u0), int(v0)), (int(u1), int(v1)), colour, 2, cv2.LINE_AA)
    cv2.putText(img, caption, (10, PANEL - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (30, 30, 30), 1, cv2.LINE_AA)
    return img


def segment(D: np.ndarray, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The line D->C drawn from 40 % of |DC| above D to 40 % beyond C."""
    return D - 0.4 * (C - D), C + 0.4 * (C - D)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3, help="scene seed (3: a tuning scene, not the benchmark's)")
    ap.add_argument("--views", type=int, default=3)
    ap.add_argument(
        "--shoots", default="", help="shoot ids, comma-separated (default: four spread over the row)"
    )
    ap.add_argument("--vote", action="store_true", help="the mask vote on the bundled model's masks")
    ap.add_argument(
        "--continued", action="store_true", help="the stem continued down the bud's axis (seed/shoot pairs)"
    )
    ap.add_argument(
        "--out",
        help="default: docs/img/tea-pose-fused.png, tea-mask-vote.png with --vote, "
        "tea-stem-continued.png with --continued, tea-views-own.png with --views-own, "
        "tea-see-through.png with --see-through, tea-rival-apex.png with --rival",
    )
    ap.add_argument(
        "--views-own",
        action="store_true",
        help="the views' own poses turning a fused one (seed/shoot pairs)",
    )
    ap.add_argument(
        "--piece-drop",
        action="store_true",
        help="a view's whole piece dropped by the mask vote (seed/shoot pairs, model masks)",
    )
    ap.add_argument(
        "--see-through",
        action="store_true",
        help="a hidden stem turned out of space a view saw through (seed/shoot pairs)",
    )
    ap.add_argument(
        "--rival",
        action="store_true",
        help="the second apex taken from a near-equal rival that stands (seed/shoot pairs)",
    )
    args = ap.parse_args(argv)
    if args.rival:
        picks = [
            tuple(int(x) for x in p.split("/"))
            for p in (args.shoots or "308/12,531/9,738/7,1207/10").split(",")
        ]
        return rival_figure(picks, args.views, args.out or "docs/img/tea-rival-apex.png")
    if args.see_through:
        picks = [
            tuple(int(x) for x in p.split("/"))
            for p in (args.shoots or "401/17,747/2,639/16,726/17").split(",")
        ]
        return see_through_figure(picks, args.views, args.out or "docs/img/tea-see-through.png")
    if args.views_own:
        picks = [
            tuple(int(x) for x in p.split("/")) for p in (args.shoots or "513/4,537/1,422/4,426/5").split(",")
        ]
        return views_figure(picks, args.views, args.out or "docs/img/tea-views-own.png")
    if args.piece_drop:
        picks = [tuple(int(x) for x in p.split("/")) for p in (args.shoots or "5/1,7/1,10/7,3/10").split(",")]
        return piece_drop_figure(picks, args.views, args.out or "docs/img/tea-piece-drop.png")
    if args.vote:
        return vote_figure(args.seed, args.views, args.out or "docs/img/tea-mask-vote.png")
    if args.continued:
        picks = [
            tuple(int(x) for x in p.split("/")) for p in (args.shoots or "1/11,14/3,7/18,7/17").split(",")
        ]
        return continued_figure(picks, args.views, args.out or "docs/img/tea-stem-continued.png")
    args.out = args.out or "docs/img/tea-pose-fused.png"

    pcfg = PipelineConfig()
    shoots, _ = scene_shoots(Benchmark(views=args.views), args.seed, pcfg, None)
    up = np.array([0.0, 0.0, 1.0])
    posed = {}
    for s in shoots:
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        if len(pts) >= pcfg.min_points:
            line = estimate("harvestd", pts, up, canopy=s.surroundings)
            posed[s.shoot] = (s, pts, line, float(angle_error_deg(line.direction, s.direction)))
    if args.shoots:
        wanted = [int(k) for k in args.shoots.split(",")]
    else:  # three spread over the row and the scene's worst, as the seed's figure shows failures
        worst = max(posed, key=lambda k: posed[k][3])
        wanted = [k for k in sorted(posed) if k != worst][:: max(len(posed) // 3, 1)][:3] + [worst]
    tiles = []
    for k in wanted:
        s, pts, line, a = posed[k]
        d = 1e3 * float(line_distance(line.point, line.direction, s.D, s.direction))
        caption = f"shoot {k}, {s.n_views} views, {len(pts)} pts: {a:.1f} deg, {d:.2f} mm"
        lines = [(*segment(s.D, s.C), RED), (*segment(line.point, line.stem_point), BLUE)]
        tiles.append(panel(pts, lines, caption))
    write_grid(tiles, args.out)
    print(f"wrote {args.out} ({len(wanted)} shoots of scene {args.seed})")


def write_grid(tiles: list[np.ndarray], path: str) -> None:
    """Two panels a row, a thin frame round them, written to ``path``."""
    while len(tiles) % 2:
        tiles.append(np.full_like(tiles[0], 255))
    grid = np.vstack([np.hstack(tiles[i : i + 2]) for i in range(0, len(tiles), 2)])
    cv2.rectangle(grid, (0, 0), (grid.shape[1] - 1, grid.shape[0] - 1), (200, 200, 200), 1)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), grid)


def vote_figure(seed: int, views: int, path: str) -> None:
    """The four shoots of scene ``seed`` (bundled model's masks) whose fused points the
    mask vote thinned most: kept points shaded, voted-out ones red (orange: gone with
    their view's whole piece), the true line red, harvestd's without the vote grey and
    with it blue."""
    from pipeline.segment import make_segmenter

    pcfg = PipelineConfig()
    shoots, _ = scene_shoots(
        Benchmark(views=views, masks="model"), seed, pcfg, make_segmenter(pcfg.segmenter)
    )
    voted = [s for s in shoots if s.voted_out is not None and len(s.voted_out)]
    voted.sort(key=lambda s: -len(s.voted_out) / (len(s.voted_out) + len(s.points)))
    tiles = []
    for s in voted[:4]:
        lines, errs = _before_after(s, np.vstack([s.points, s.voted_out]), pcfg)
        share = 100 * len(s.voted_out) / (len(s.voted_out) + len(s.points))
        caption = f"shoot {s.shoot}: {share:.0f} % voted out, {errs[0]:.1f} -> {errs[1]:.1f} deg"
        whole = s.piece_dropped if s.piece_dropped is not None else np.zeros((0, 3))
        point_only = s.voted_out[~_rows_in(s.voted_out, whole)]
        tiles.append(panel(s.points, lines, caption, point_only, whole))
    if not tiles:
        raise SystemExit(f"make_pose_figure: the vote took nothing out in scene {seed}")
    write_grid(tiles, path)
    print(f"wrote {path} ({len(tiles)} shoots of scene {seed}, bundled model's masks)")


def _before_after(s, before: np.ndarray, pcfg: PipelineConfig) -> tuple[list, list[float]]:
    """The lines of a before / after panel of the fused shoot ``s``: the truth red,
    harvestd's on the ``before`` cloud grey and on ``s.points`` blue, posed as ``eval
    tea`` poses them (cleaned, the surroundings, the views' free space, the pipeline's
    harvestd parameters); and the two angle errors (deg)."""
    up = np.array([0.0, 0.0, 1.0])
    kw = {"canopy": s.surroundings, "seen_through": s.seen_through, **harvestd_params(pcfg)}
    lines, errs = [(*segment(s.D, s.C), RED)], []
    for cloud, colour in ((before, GREY), (s.points, BLUE)):
        pts = clean(cloud, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        line = estimate("harvestd", pts, up, **kw)
        lines.append((*segment(line.point, line.stem_point), colour))
        errs.append(float(angle_error_deg(line.direction, s.direction)))
    return lines, errs


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``(len(a),)`` bool: which rows of ``a`` are rows of ``b`` (exact)."""
    if not len(b):
        return np.zeros(len(a), dtype=bool)
    v = [("", a.dtype)] * a.shape[1]
    rows_a = np.ascontiguousarray(a).view(v).ravel()
    return np.isin(rows_a, np.ascontiguousarray(b, dtype=a.dtype).view(v).ravel())


def continued_figure(picks: list[tuple[int, int]], views: int, path: str) -> None:
    """The shoots ``(seed, shoot)`` (ground-truth masks): the true line red, harvestd's
    without the stem's continuation grey and with it blue, the stretch C moved light
    blue."""
    pcfg = PipelineConfig()
    up = np.array([0.0, 0.0, 1.0])
    tiles = []
    for i, seed, k, s in _picked_shoots(picks, views):
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        cut = estimate("harvestd", pts, up, canopy=s.surroundings, bud_stem_m=0.0)
        line = estimate("harvestd", pts, up, canopy=s.surroundings)
        errs = [float(angle_error_deg(x.direction, s.direction)) for x in (cut, line)]
        lines = [
            (cut.stem_point, line.stem_point, LIGHT_BLUE),
            (*segment(s.D, s.C), RED),
            (*segment(cut.point, cut.stem_point), GREY),
            (*segment(line.point, line.stem_point), BLUE),
        ]
        seen = 1e3 * line.info["stem_length_m"]
        more = 1e3 * line.info.get("stem_continued_m", 0.0)
        caption = f"{seed}/{k}: stem {seen:.0f} + {more:.0f} mm, {errs[0]:.1f} -> {errs[1]:.1f} deg"
        tiles.append((i, panel(pts, lines, caption)))
    write_grid([t for _, t in sorted(tiles, key=lambda t: t[0])], path)
    print(f"wrote {path} ({len(tiles)} shoots: {', '.join(f'{a}/{b}' for a, b in picks)})")


def _picked_shoots(picks: list[tuple[int, int]], views: int, masks: str = "gt"):
    """``(index in picks, seed, shoot id, FusedShoot)`` of each ``(seed, shoot)`` pick
    (ground-truth masks, or ``masks="model"``: the bundled model's), each scene fused
    once."""
    pcfg = PipelineConfig()
    segmenter = None
    if masks == "model":
        from pipeline.segment import make_segmenter

        segmenter = make_segmenter(pcfg.segmenter)
    for seed in sorted({sd for sd, _ in picks}):
        shoots, _ = scene_shoots(Benchmark(views=views, masks=masks), seed, pcfg, segmenter)
        by_id = {s.shoot: s for s in shoots}
        for sd, k in picks:
            if sd != seed:
                continue
            if k not in by_id:
                raise SystemExit(f"make_pose_figure: no shoot {k} fused in scene {seed}")
            yield picks.index((sd, k)), seed, k, by_id[k]


def piece_drop_figure(picks: list[tuple[int, int]], views: int, path: str) -> None:
    """The shoots ``(seed, shoot)`` (bundled model's masks) with a view's piece dropped
    whole: kept points shaded, the point vote's red, the dropped piece's orange; the
    true line red, harvestd's with the point vote alone grey and with the drop blue."""
    pcfg = PipelineConfig()
    tiles = []
    for i, seed, k, s in _picked_shoots(picks, views, masks="model"):
        if s.piece_dropped is None or not len(s.piece_dropped):
            raise SystemExit(f"make_pose_figure: shoot {seed}/{k} lost no whole piece")
        lines, errs = _before_after(s, np.vstack([s.points, s.piece_dropped]), pcfg)
        point_only = s.voted_out[~_rows_in(s.voted_out, s.piece_dropped)]
        caption = f"shoot {seed}/{k}: {s.n_views} views, {errs[0]:.1f} -> {errs[1]:.1f} deg"
        tiles.append((i, panel(s.points, lines, caption, point_only, s.piece_dropped)))
    write_grid([t for _, t in sorted(tiles, key=lambda t: t[0])], path)
    print(f"wrote {path} ({len(tiles)} shoots, bundled model's masks)")


def _two_poses(picks: list[tuple[int, int]], views: int, off, on):
    """For each ``(seed, shoot)`` pick (ground-truth masks): ``(index in picks, seed,
    shoot id, FusedShoot, cleaned points, pose, pose)``, harvestd's two poses taken with
    the pipeline's parameters, the surroundings, and the keywords ``off(shoot)`` and
    ``on(shoot)`` give."""
    pcfg = PipelineConfig()
    params = harvestd_params(pcfg)
    up = np.array([0.0, 0.0, 1.0])
    for i, seed, k, s in _picked_shoots(picks, views):
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        a, b = (estimate("harvestd", pts, up, canopy=s.surroundings, **params, **kw(s)) for kw in (off, on))
        yield i, seed, k, s, pts, a, b


def see_through_figure(picks: list[tuple[int, int]], views: int, path: str) -> None:
    """The shoots ``(seed, shoot)`` (ground-truth masks): the true line red, harvestd's
    with the hidden stem's prior grey and with the stem turned out of the space a view
    saw through blue; the prior's hidden stretch orange, the turned one light blue."""
    tiles = []

    def seen(s) -> dict:
        return {"seen_through": s.seen_through}

    for i, seed, k, s, pts, prior, turned in _two_poses(picks, views, lambda s: {}, seen):
        if "hidden_turned_deg" not in turned.info:
            raise SystemExit(f"make_pose_figure: no hidden stem of {seed}/{k} was turned")
        start = turned.info["hidden_start"]
        errs = [float(angle_error_deg(x.direction, s.direction)) for x in (prior, turned)]
        lines = [
            (start, prior.stem_point, ORANGE),
            (start, turned.stem_point, LIGHT_BLUE),
            (*segment(s.D, s.C), RED),
            (*segment(prior.point, prior.stem_point), GREY),
            (*segment(turned.point, turned.stem_point), BLUE),
        ]
        turn = turned.info["hidden_turned_deg"]
        caption = f"{seed}/{k}: turned {turn:.0f} deg, {errs[0]:.1f} -> {errs[1]:.1f} deg"
        tiles.append((i, panel(pts, lines, caption)))
    write_grid([t for _, t in sorted(tiles, key=lambda t: t[0])], path)
    print(f"wrote {path} ({len(tiles)} shoots: {', '.join(f'{a}/{b}' for a, b in picks)})")


def rival_figure(picks: list[tuple[int, int]], views: int, path: str) -> None:
    """The shoots ``(seed, shoot)`` (ground-truth masks): the true line red, harvestd's
    with the rival rule off grey and on blue, the second apex's move light blue."""
    tiles = []

    def on(s) -> dict:
        return {"seen_through": s.seen_through}

    def off(s) -> dict:
        return {**on(s), "apex_rival_m": 0.0}

    for i, seed, k, s, pts, plain, line in _two_poses(picks, views, off, on):
        if "rival_apex_moved_m" not in line.info:
            raise SystemExit(f"make_pose_figure: the rival rule did not move {seed}/{k}'s second apex")
        errs = [float(angle_error_deg(x.direction, s.direction)) for x in (plain, line)]
        lines = [
            (plain.keypoints[1], line.keypoints[1], LIGHT_BLUE),
            (*segment(s.D, s.C), RED),
            (*segment(plain.point, plain.stem_point), GREY),
            (*segment(line.point, line.stem_point), BLUE),
        ]
        moved = 1e3 * line.info["rival_apex_moved_m"]
        caption = f"{seed}/{k}: apex moved {moved:.0f} mm, {errs[0]:.1f} -> {errs[1]:.1f} deg"
        tiles.append((i, panel(pts, lines, caption)))
    write_grid([t for _, t in sorted(tiles, key=lambda t: t[0])], path)
    print(f"wrote {path} ({len(tiles)} shoots: {', '.join(f'{a}/{b}' for a, b in picks)})")


def views_figure(picks: list[tuple[int, int]], views: int, path: str) -> None:
    """The shoots ``(seed, shoot)`` (ground-truth masks): the true line red, each view's
    own axis through the fused D orange, the fused line grey, the line the target takes
    blue (the views' mean axis where they agree with each other and not with it)."""
    from pipeline.core import view_check

    pcfg = PipelineConfig()
    up = np.array([0.0, 0.0, 1.0])
    tiles = []
    for i, seed, k, s in _picked_shoots(picks, views):
        pts = clean(s.points, pcfg.voxel_m, pcfg.sor.neighbors, pcfg.sor.std_ratio)
        line = estimate("harvestd", pts, up, canopy=s.surroundings)
        axis, spread = view_check(s.pieces or [], line.direction, pcfg)
        spread_txt = "" if spread is None else f", spread {spread:.1f}"
        reach = float(np.linalg.norm(line.stem_point - line.point))
        D = line.point
        lines = [(*segment(s.D, s.C), RED)]
        own = [p.own_axis for p in s.pieces or [] if p.own_axis is not None]
        lines += [(*segment(D, D + reach * a), ORANGE) for a in own]
        lines.append((*segment(D, line.stem_point), GREY))
        taken = line.direction if axis is None else axis
        lines.append((*segment(D, D + reach * taken), BLUE))
        errs = [float(angle_error_deg(x, s.direction)) for x in (line.direction, taken)]
        verdict = "taken" if axis is not None else "kept"
        caption = f"{seed}/{k}: {errs[0]:.1f} -> {errs[1]:.1f} deg ({verdict}{spread_txt})"
        tiles.append((i, panel(pts, lines, caption)))
    write_grid([t for _, t in sorted(tiles, key=lambda t: t[0])], path)
    print(f"wrote {path} ({len(tiles)} shoots: {', '.join(f'{a}/{b}' for a, b in picks)})")


if __name__ == "__main__":
    main()
