"""Export simulated frames as a training / evaluation dataset: YOLO-seg and COCO.

Image ``i`` of an export is frame 0 of a fresh scene built from seed ``seed + i`` (so
no two images share a scene), seen from a camera pose drawn for that image within
the profile's :data:`POSE_RANGES`. With ``profile="all"`` images cycle through every
profile of :func:`~sim_drivers.camera.scene_profiles` that has classes (not the
calibration board, which has nothing to label and is never exported). Everything is
a pure function of the arguments: the same call writes the same bytes, whatever
``workers`` is.

Layout under ``out_dir`` (``NNNNNN`` = the image index ``i``, split = train/val/test)::

    images/{split}/NNNNNN.png        colour, 8-bit RGB PNG
    depth/{split}/NNNNNN.png         sensor depth, 16-bit PNG in units of depth_scale
                                     (d405: 1e-4 m), 0 = no measurement
    labels/{split}/NNNNNN.txt        YOLO-seg: "class x1 y1 x2 y2 ..." per instance,
                                     normalised 0..1, one polygon per line
    annotations/instances_{split}.json   COCO instances, RLE masks
    data.yaml                        Ultralytics dataset file (path, splits, names)
    export.json                      what was exported: arguments, classes, counts

Classes are the global list of :mod:`sim_drivers.classes` (YOLO index = position,
COCO ``category_id`` = index + 1), so exports of different profiles merge.

Which instances: a scene target is exported when the profile's ground truth gives it
a class in that frame (``FrameTruth.labelled()``) and its visible mask has at least
``min_instance_px`` pixels (default 12: smaller masks are a few pixels of a target
mostly hidden, which neither format can describe as a useful polygon).

Masks: COCO gets the exact visible mask as uncompressed RLE (``counts`` as a list, as
``pycocotools.mask.frPyObjects`` takes it). YOLO gets a polygon from the outer
contour of the mask (``cv2.findContours``, external contours, vertices on the
boundary pixels' centres ``(u + 0.5, v + 0.5)`` in pixel-edge coordinates, where pixel
``u`` spans ``[u, u + 1)`` as in COCO and YOLO boxes). Ultralytics takes one polygon
per line, so a mask in several pieces (a stem crossed by a leaf) is joined into one
polygon: each further piece is linked to the nearest vertex of what is joined so far
by a zero-width cut walked there and back, as Ultralytics' own COCO converter does.
Holes inside a piece are filled. :func:`mask_polygon` also offers ``"largest"`` (the
biggest piece only); the export reports the polygon IoU against the masks it came
from (see ``docs/simulator.md`` for the figures).
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import shutil
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np
from scipy.ndimage import find_objects

from sim_drivers.classes import CLASSES, PROFILE_CLASSES, class_index, coco_categories, coco_category_id

SPLITS = ("train", "val", "test")
FORMATS = ("yolo", "coco")

#: ``profile="all"``: every profile of ``scene_profiles()`` with classes, one image each in turn
ALL_PROFILES = "all"

#: default smallest visible mask (pixels) that is exported as an instance
MIN_INSTANCE_PX = 12

#: what the export manages under ``out_dir`` (and removes first with ``overwrite``)
OUTPUTS = ("images", "depth", "labels", "annotations", "data.yaml", "export.json")


@dataclass(frozen=True)
class PoseRange:
    """Camera poses an export draws from, uniformly, per image: the camera's height
    above the scene's look-at point (metres), the tilt of its optical axis from
    straight down (degrees), and the 1-sigma pose jitter of
    :class:`~sim_drivers.camera.StaticView` (metres per axis; degrees about the
    camera's own axes, which also rolls the image)."""

    height_m: tuple[float, float]
    tilt_deg: tuple[float, float]
    jitter_m: float = 0.0
    jitter_deg: float = 0.0


#: per profile; a profile without an entry uses :func:`default_pose_range`. Tea: the
#: D405 sees 0.07-0.50 m, so 0.22-0.38 m above the canopy keeps the shoots and most of
#: the canopy in range at every tilt.
POSE_RANGES: Mapping[str, PoseRange] = {
    "tea": PoseRange(height_m=(0.22, 0.38), tilt_deg=(5.0, 35.0), jitter_m=0.02, jitter_deg=4.0),
}


def default_pose_range(default_view: tuple[float, float] = (0.30, 20.0)) -> PoseRange:
    """Poses around a profile's ``SceneProfile.default_view`` ``(height_m, tilt_deg)``:
    0.85-1.2 times its height, its tilt +-10 degrees (within SimCamera's 0-60)."""
    h, tilt = default_view
    return PoseRange(
        height_m=(0.85 * h, 1.2 * h),
        tilt_deg=(max(0.0, tilt - 10.0), min(60.0, tilt + 10.0)),
        jitter_m=0.05 * h,
        jitter_deg=3.0,
    )


def pose_range(profile: str) -> PoseRange:
    """The :class:`PoseRange` an export draws ``profile``'s camera poses from."""
    from sim_drivers.camera import scene_profiles

    if profile in POSE_RANGES:
        return POSE_RANGES[profile]
    return default_pose_range(getattr(scene_profiles()[profile], "default_view", (0.30, 20.0)))


# --------------------------------------------------------------------------- masks


def mask_contours(mask: np.ndarray) -> list[np.ndarray]:
    """External contours of a boolean ``(H, W)`` mask, each ``(K, 2)`` int32 pixel
    indices ``(u, v)`` of boundary pixels, the piece with the most pixels first."""
    padded = np.pad(mask.astype(np.uint8), 1)  # contours never touch the image edge
    found, _ = cv2.findContours(padded, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE, offset=(-1, -1))
    pieces = [c.reshape(-1, 2) for c in found]
    return sorted(pieces, key=piece_area_px, reverse=True)


def piece_area_px(contour: np.ndarray) -> float:
    """Approximate pixel count of the piece a contour of boundary-pixel centres
    outlines: its polygon area plus half its perimeter plus one (Pick's theorem for
    the pixels the outline runs through)."""
    c = np.asarray(contour, dtype=np.float32).reshape(-1, 1, 2)
    return float(cv2.contourArea(c) + cv2.arcLength(c, True) / 2 + 1)


def join_pieces(pieces: Sequence[np.ndarray]) -> np.ndarray:
    """One polygon ``(K, 2)`` through ``pieces`` (each ``(Ki, 2)``, the first the main
    one), grown like a minimum spanning tree: the piece nearest to the polygon so far
    is spliced in at the polygon's nearest vertex, walked round from its own nearest
    vertex and back along a zero-width cut. A rasterised cut covers about
    ``max(|du|, |dv|) - 1`` pixels that are not the mask's, so a piece smaller than its
    cut is left out (it would cost more IoU than it brings)."""
    poly = np.asarray(pieces[0])
    rest = [np.asarray(p) for p in pieces[1:]]
    areas = [piece_area_px(p) for p in rest]
    while rest:
        best = None  # (cut length, piece, vertex in piece, vertex in poly)
        for k, piece in enumerate(rest):
            d = np.abs(piece[:, None, :].astype(np.int64) - poly[None, :, :]).max(axis=-1)
            j, m = np.unravel_index(int(np.argmin(d)), d.shape)
            if d[j, m] - 1 < areas[k] and (best is None or d[j, m] < best[0]):
                best = (int(d[j, m]), k, int(j), int(m))
        if best is None:
            break
        _, k, j, m = best
        loop = np.roll(rest.pop(k), -j, axis=0)
        areas.pop(k)
        poly = np.concatenate([poly[: m + 1], loop, loop[:1], poly[m : m + 1], poly[m + 1 :]])
    return poly


def mask_polygon(mask: np.ndarray, multi_piece: str = "join") -> np.ndarray:
    """One polygon for a boolean ``(H, W)`` mask, ``(K, 2)`` float64 vertices in
    pixel-edge coordinates (the centres ``(u + 0.5, v + 0.5)`` of boundary pixels),
    K >= 3, or ``(0, 2)`` for an empty mask.

    ``multi_piece``: ``"join"`` links every piece of the mask into one polygon (see the
    module docstring), ``"largest"`` keeps the piece with the largest area.
    """
    if multi_piece not in ("join", "largest"):
        raise ValueError(f"multi_piece: expected 'join' or 'largest', got {multi_piece!r}")
    return polygon_of_pieces(mask_contours(mask), multi_piece)


def polygon_of_pieces(pieces: Sequence[np.ndarray], multi_piece: str = "join") -> np.ndarray:
    """:func:`mask_polygon` from the mask's :func:`mask_contours`."""
    if multi_piece not in ("join", "largest"):
        raise ValueError(f"multi_piece: expected 'join' or 'largest', got {multi_piece!r}")
    if not pieces:
        return np.zeros((0, 2))
    poly = join_pieces(pieces) if multi_piece == "join" else np.asarray(pieces[0])
    if len(poly) < 3:  # a straight line of pixels: repeat the end so it is a (thin) polygon
        poly = np.concatenate([poly, poly[::-1]])[:3] if len(poly) else poly
    return poly.astype(np.float64) + 0.5


def rasterise_polygon(poly: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Boolean ``(H, W)`` mask of a ``(K, 2)`` polygon in pixel-edge coordinates, the
    way a YOLO-seg trainer rasterises its labels (``cv2.fillPoly`` on ``floor``)."""
    out = np.zeros(shape, np.uint8)
    if len(poly):
        cv2.fillPoly(out, [np.floor(poly).astype(np.int32)], 1)
    return out.astype(bool)


def rle_encode(mask: np.ndarray) -> dict[str, Any]:
    """COCO uncompressed RLE of a boolean ``(H, W)`` mask: ``{"size": [H, W], "counts":
    [...]}``, run lengths in column-major order starting with a run of zeros."""
    return rle_encode_columns(mask, 0, mask.shape[1])


def rle_encode_columns(columns: np.ndarray, u0: int, width: int) -> dict[str, Any]:
    """The RLE of an ``(H, width)`` mask that is zero outside columns ``u0 ..
    u0 + columns.shape[1] - 1``, given only those columns (``(H, w)`` bool)."""
    h, w = columns.shape
    flat = np.asarray(columns, dtype=bool).ravel(order="F")
    edges = np.flatnonzero(flat[1:] != flat[:-1]) + 1
    runs = np.diff(np.concatenate([[0], edges, [flat.size]])).tolist() if flat.size else []
    if flat.size and flat[0]:
        runs.insert(0, 0)
    if not runs:
        runs = [0]
    runs[0] += u0 * h
    after = (width - u0 - w) * h
    if after:
        if flat.size and not flat[-1]:
            runs[-1] += after
        else:
            runs.append(after)
    return {"size": [int(h), int(width)], "counts": [int(r) for r in runs]}


def polygon_iou(poly: np.ndarray, mask: np.ndarray) -> float:
    """IoU of a polygon (pixel-edge coordinates) rasterised with
    :func:`rasterise_polygon` and a boolean mask of the same image."""
    raster = rasterise_polygon(poly, mask.shape)
    union = np.count_nonzero(raster | mask)
    return float(np.count_nonzero(raster & mask) / union) if union else 1.0


# --------------------------------------------------------------------------- splits


def split_sizes(n: int, split: Sequence[float]) -> tuple[int, int, int]:
    """How many of ``n`` images go to train, val and test for fractions ``split``
    (three numbers >= 0 that sum to 1): largest remainders, and at least one image
    for every non-zero fraction while ``n`` allows."""
    fractions = _check_split(split)
    want = [n * f for f in fractions]
    sizes = [math.floor(x) for x in want]
    keep_one = n >= sum(f > 0 for f in fractions)
    least = [1 if keep_one and f > 0 else 0 for f in fractions]
    sizes = [max(s, m) for s, m in zip(sizes, least, strict=True)]
    while sum(sizes) < n:
        k = max(range(3), key=lambda i: (want[i] - sizes[i], -i))
        sizes[k] += 1
    while sum(sizes) > n:  # only after raising small splits to one image
        k = max((i for i in range(3) if sizes[i] > least[i]), key=lambda i: (sizes[i] - want[i], i))
        sizes[k] -= 1
    return sizes[0], sizes[1], sizes[2]


def assign_splits(n: int, split: Sequence[float], seed: int) -> list[str]:
    """The split of each image index ``0 .. n-1``: :func:`split_sizes` of them in a
    seeded random order, so no split is one end of the seed range."""
    sizes = split_sizes(n, split)
    names = np.repeat(np.array(SPLITS), sizes)
    order = np.random.default_rng(np.random.SeedSequence([seed, n, 0x5B117])).permutation(n)
    out = np.empty(n, dtype=object)
    out[order] = names
    return [str(s) for s in out]


def _check_split(split: Sequence[float]) -> tuple[float, float, float]:
    try:
        values = tuple(float(f) for f in split)
    except (TypeError, ValueError):
        raise ValueError(f"split: expected three fractions train, val, test, got {split!r}") from None
    if len(values) != 3 or not all(math.isfinite(f) and f >= 0 for f in values):
        raise ValueError(f"split: expected three fractions >= 0 (train, val, test), got {split!r}")
    if abs(sum(values) - 1.0) > 1e-6:
        raise ValueError(f"split: the fractions must sum to 1, got {sum(values):g} from {split!r}")
    if values[0] == 0:
        raise ValueError("split: the train fraction must be above 0")
    return values  # type: ignore[return-value]


# --------------------------------------------------------------------------- one image


@dataclass(frozen=True)
class _Job:
    index: int
    split: str
    profile: str
    camera_kwargs: dict[str, Any]
    out_dir: str
    formats: tuple[str, ...]
    min_instance_px: int


def pose_kwargs(profile: str, seed: int, index: int) -> dict[str, Any]:
    """The camera pose of image ``index`` of an export with ``seed``: SimCamera
    keyword arguments drawn from the profile's :class:`PoseRange`."""
    r = pose_range(profile)
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 0xCA3]))
    return {
        "camera_height_m": round(float(rng.uniform(*r.height_m)), 4),
        "tilt_deg": round(float(rng.uniform(*r.tilt_deg)), 2),
        "jitter_m": r.jitter_m,
        "jitter_deg": r.jitter_deg,
    }


def camera_kwargs_for(
    profile: str, seed: int, index: int, camera_kwargs: Mapping[str, Any] | None
) -> dict[str, Any]:
    """All SimCamera arguments of image ``index``: the scene seed ``seed + index``, the
    drawn pose, and ``camera_kwargs`` on top (a pose key given there is used as is)."""
    kwargs: dict[str, Any] = {"profile": profile, "seed": seed + index, "realtime": False}
    kwargs.update(pose_kwargs(profile, seed, index))
    kwargs.update(camera_kwargs or {})
    kwargs["profile"], kwargs["seed"], kwargs["realtime"] = profile, seed + index, False
    return kwargs


def _render_one(job: _Job) -> dict[str, Any]:
    """Render image ``job.index``, write its image, depth and YOLO label files, and
    return its COCO image entry, annotations and statistics."""
    from sim_drivers.camera import SimCamera

    camera = SimCamera(name=f"export-{job.profile}", **job.camera_kwargs)
    frame = camera.frame_at(0)
    truth = camera.ground_truth(0)
    h, w = truth.instance_ids.shape
    name = f"{job.index:06d}"
    out = Path(job.out_dir)

    _write_png(out / "images" / job.split / f"{name}.png", frame.color[..., ::-1])
    _write_png(out / "depth" / job.split / f"{name}.png", frame.depth)

    inst = truth.instance_ids
    labelled = [t for t in truth.labelled() if t.instance_id > 0]
    slices = find_objects(inst, max_label=max([t.instance_id for t in labelled], default=0))
    lines: list[str] = []
    annotations: list[dict[str, Any]] = []
    ious: list[float] = []
    skipped = multi_piece = 0
    for t in labelled:
        cls = class_index(t.class_name)
        box = slices[t.instance_id - 1]
        if box is None:
            skipped += 1
            continue
        rows, cols = box
        crop = inst[rows, cols] == t.instance_id
        area = int(np.count_nonzero(crop))
        if area < job.min_instance_px:
            skipped += 1
            continue
        u0, v0 = cols.start, rows.start
        if "yolo" in job.formats:
            pieces = mask_contours(crop)
            multi_piece += len(pieces) > 1
            poly = polygon_of_pieces(pieces)
            ious.append(polygon_iou(poly, crop))
            xy = np.clip((poly + (u0, v0)) / (w, h), 0.0, 1.0).ravel()
            lines.append(f"{cls} " + " ".join(f"{v:.6f}" for v in xy))
        if "coco" in job.formats:
            column_mask = np.zeros((h, cols.stop - cols.start), bool)
            column_mask[rows] = crop
            annotations.append(
                {
                    "category_id": coco_category_id(t.class_name),
                    "segmentation": rle_encode_columns(column_mask, u0, w),
                    "area": area,
                    "bbox": [u0, v0, cols.stop - u0, rows.stop - v0],
                    "iscrowd": 0,
                    "sim_instance_id": int(t.instance_id),
                }
            )
    if "yolo" in job.formats:
        label = out / "labels" / job.split / f"{name}.txt"
        label.write_text("".join(line + "\n" for line in lines))

    K = truth.intrinsics
    image = {
        "id": job.index + 1,
        "file_name": f"{name}.png",
        "width": int(w),
        "height": int(h),
        "profile": job.profile,
        "scene_seed": int(job.camera_kwargs["seed"]),
        "seq": 0,
        "depth_file": f"depth/{job.split}/{name}.png",
        "depth_scale": float(frame.depth_scale),
        "intrinsics": {"fx": K.fx, "fy": K.fy, "cx": K.cx, "cy": K.cy},
        "T_world_camera": np.round(truth.T_world_camera, 9).tolist(),
        **_reported_pose(truth),
        "camera": {k: v for k, v in job.camera_kwargs.items() if k not in ("profile", "seed", "realtime")},
    }
    classes = [class_index(t.class_name) for t in labelled]
    return {
        "split": job.split,
        "image": image,
        "annotations": annotations,
        "n_instances": len(lines) if "yolo" in job.formats else len(annotations),
        "skipped_small": skipped,
        "multi_piece": multi_piece,
        "polygon_ious": ious,
        "classes": classes,
    }


def _reported_pose(truth: Any) -> dict[str, Any]:
    """The pose the frame carries where the camera path makes it differ from the true one."""
    reported = getattr(truth, "T_world_camera_reported", None)
    if reported is None or np.array_equal(reported, truth.T_world_camera):
        return {}
    return {"T_world_camera_reported": np.round(reported, 9).tolist()}


def _write_png(path: Path, image: np.ndarray) -> None:
    # compression level fixed so the bytes do not depend on OpenCV's default
    if not cv2.imwrite(str(path), image, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"export: could not write {path}")


# --------------------------------------------------------------------------- the dataset


@dataclass
class ExportSummary:
    """What :func:`export_dataset` wrote.

    Attributes:
        out_dir: the dataset root.
        n_images: images written; ``split_sizes`` per split.
        n_instances: instances labelled (each one line of YOLO and one COCO annotation);
            ``class_counts`` per class name.
        skipped_small: labelled targets left out for a mask under ``min_instance_px``.
        multi_piece: exported instances whose mask is in several pieces.
        polygon_iou_mean, polygon_iou_min: IoU of each YOLO polygon, rasterised back,
            with its mask (None without YOLO labels).
        seconds, images_per_s: wall time of the export.
    """

    out_dir: str
    n_images: int
    split_sizes: dict[str, int]
    n_instances: int
    class_counts: dict[str, int]
    skipped_small: int
    multi_piece: int
    polygon_iou_mean: float | None
    polygon_iou_min: float | None
    seconds: float = 0.0
    images_per_s: float = 0.0
    profiles: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


class ProgressBar:
    """A carriage-return progress bar: ``label [#####.....] 12/100 3.4 img/s eta 26 s``,
    redrawn at most ``max_hz`` times a second, ended with a newline by :meth:`close`."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None, max_hz: float = 8.0) -> None:
        self.total, self.label = total, label
        self.stream = stream if stream is not None else sys.stderr
        self._start = time.monotonic()
        self._last = -1.0
        self._period = 1.0 / max_hz
        self.done = 0

    def update(self, done: int) -> None:
        self.done = done
        now = time.monotonic()
        if done < self.total and now - self._last < self._period:
            return
        self._last = now
        elapsed = now - self._start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("nan")
        filled = round(30 * done / self.total) if self.total else 30
        bar = "#" * filled + "." * (30 - filled)
        eta_text = f"eta {eta:4.0f} s" if math.isfinite(eta) else "eta    ? s"
        self.stream.write(f"\r{self.label} [{bar}] {done}/{self.total} {rate:5.2f} img/s {eta_text}")
        self.stream.flush()

    def close(self) -> None:
        self._last = -1.0  # always draw the final state
        self.update(self.done)
        self.stream.write("\n")
        self.stream.flush()


def export_profiles(profile: str) -> list[str]:
    """The profiles an export of ``profile`` cycles through (``"all"``: every one with
    classes to label, so a profile without any, such as the calibration board, never
    changes what "all" exports); ``ValueError`` naming the exportable ones for an
    unknown profile or one without classes."""
    from sim_drivers.camera import scene_profiles

    names = list(scene_profiles())
    labelled = [name for name in names if PROFILE_CLASSES.get(name)]
    if profile == ALL_PROFILES:
        return labelled
    if profile not in names:
        raise ValueError(
            f"profile: unknown profile {profile!r} (available: {', '.join([*labelled, ALL_PROFILES])})"
        )
    if profile not in labelled:
        raise ValueError(
            f"profile: the {profile} profile has no classes to label, so there is no dataset to export "
            f"(exportable: {', '.join([*labelled, ALL_PROFILES])}); `harvestd sim snapshot` shows its frames"
        )
    return [profile]


def export_dataset(
    profile: str,
    n: int,
    out_dir: str | os.PathLike,
    seed: int = 0,
    split: Sequence[float] = (0.8, 0.1, 0.1),
    camera_kwargs: Mapping[str, Any] | None = None,
    progress: bool | TextIO = True,
    formats: Iterable[str] = FORMATS,
    min_instance_px: int = MIN_INSTANCE_PX,
    workers: int = 1,
    overwrite: bool = False,
) -> ExportSummary:
    """Write ``n`` simulated images with YOLO-seg and COCO labels under ``out_dir``.

    Args:
        profile: a scene profile (``"tea"``, ...) or ``"all"`` (images cycle through
            every profile of ``scene_profiles()`` with classes; see :func:`export_profiles`).
        n: number of images, >= 1.
        out_dir: dataset root; created, and it must hold none of :data:`OUTPUTS`
            unless ``overwrite`` (which removes those first, nothing else).
        seed: image ``i`` is a scene built from ``seed + i``; its pose is drawn from
            ``(seed, i)``; the split assignment from ``(seed, n)``.
        split: train, val, test fractions (sum 1; see :func:`split_sizes`).
        camera_kwargs: extra :class:`~sim_drivers.camera.SimCamera` arguments for
            every image (``sensor``, ``width``, ``height``, ``scene``, ...); a pose key
            (``camera_height_m``, ``tilt_deg``, ``jitter_m``, ``jitter_deg``) given here
            replaces the drawn one.
        progress: a progress bar on stderr (True), on a given stream, or none (False).
        formats: any of ``"yolo"`` (labels/ and data.yaml) and ``"coco"``
            (annotations/); images and depth are always written.
        min_instance_px: smallest visible mask exported as an instance.
        workers: processes rendering in parallel (1: in this process). The output
            does not depend on it.
        overwrite: replace an earlier export in ``out_dir``.

    Returns:
        an :class:`ExportSummary`. Raises ``ValueError`` for a bad argument,
        ``drivers.ConfigError`` for camera arguments SimCamera refuses, and
        ``FileExistsError`` when ``out_dir`` holds an export and not ``overwrite``.
    """
    from sim_drivers.camera import SimCamera

    started = time.monotonic()
    profiles = export_profiles(profile)
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n: expected a number of images >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed: expected an integer >= 0, got {seed!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers: expected an integer >= 1, got {workers!r}")
    formats = tuple(formats)
    unknown = [f for f in formats if f not in FORMATS]
    if unknown:
        raise ValueError(f"formats: unknown format {unknown[0]!r} (available: {', '.join(FORMATS)})")
    n, seed = int(n), int(seed)
    fractions = _check_split(split)
    splits = assign_splits(n, fractions, seed)
    for p in profiles:  # SimCamera checks its arguments without building a scene
        SimCamera(**camera_kwargs_for(p, seed, 0, camera_kwargs))

    out = Path(out_dir)
    _prepare_out_dir(out, overwrite)
    used = [s for s in SPLITS if s in splits]
    for s in used:
        (out / "images" / s).mkdir(parents=True)
        (out / "depth" / s).mkdir(parents=True)
        if "yolo" in formats:
            (out / "labels" / s).mkdir(parents=True)
    if "coco" in formats:
        (out / "annotations").mkdir()

    jobs = [
        _Job(
            index=i,
            split=splits[i],
            profile=profiles[i % len(profiles)],
            camera_kwargs=camera_kwargs_for(profiles[i % len(profiles)], seed, i, camera_kwargs),
            out_dir=str(out),
            formats=formats,
            min_instance_px=int(min_instance_px),
        )
        for i in range(n)
    ]
    bar = None
    if progress:
        stream = None if progress is True else progress
        bar = ProgressBar(n, f"export {profile}", stream)  # type: ignore[arg-type]
        bar.update(0)
    results = []
    try:
        for done, result in enumerate(_run_jobs(jobs, workers), start=1):
            results.append(result)
            if bar:
                bar.update(done)
    finally:
        if bar:
            bar.close()

    summary = _summarise(out, results, profiles)
    if "coco" in formats:
        for s in used:
            _write_coco(out / "annotations" / f"instances_{s}.json", [r for r in results if r["split"] == s])
    if "yolo" in formats:
        _write_data_yaml(out, used)
    manifest = {
        "generator": "harvestd sim export",
        "profile": profile,
        "profiles": profiles,
        "n": n,
        "seed": seed,
        "split": list(fractions),
        "camera_kwargs": dict(camera_kwargs or {}),
        "formats": list(formats),
        "min_instance_px": int(min_instance_px),
        "classes": list(CLASSES),
        "split_sizes": summary.split_sizes,
        "n_instances": summary.n_instances,
        "class_counts": summary.class_counts,
        "skipped_small": summary.skipped_small,
        "multi_piece": summary.multi_piece,
        "polygon_iou_mean": summary.polygon_iou_mean,
        "polygon_iou_min": summary.polygon_iou_min,
    }
    (out / "export.json").write_text(json.dumps(manifest, indent=2) + "\n")
    summary.seconds = time.monotonic() - started
    summary.images_per_s = n / summary.seconds if summary.seconds > 0 else 0.0
    return summary


def _prepare_out_dir(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"out_dir: {out} exists and is not a directory")
    present = [name for name in OUTPUTS if (out / name).exists()]
    if present and not overwrite:
        raise FileExistsError(
            f"out_dir: {out} already holds an export ({', '.join(present)}); "
            "choose a new directory or pass overwrite=True"
        )
    for name in present:
        target = out / name
        shutil.rmtree(target) if target.is_dir() else target.unlink()
    out.mkdir(parents=True, exist_ok=True)


def _run_jobs(jobs: list[_Job], workers: int) -> Iterable[dict[str, Any]]:
    if workers == 1 or len(jobs) == 1:
        yield from map(_render_one, jobs)
        return
    # spawn: Open3D and OpenCV hold threads that a fork would copy in a bad state
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context) as pool:
        yield from pool.map(_render_one, jobs)


def _summarise(out: Path, results: list[dict[str, Any]], profiles: list[str]) -> ExportSummary:
    ious = [v for r in results for v in r["polygon_ious"]]
    counts = {name: 0 for name in CLASSES}
    for r in results:
        for c in r["classes"]:
            counts[CLASSES[c]] += 1
    return ExportSummary(
        out_dir=str(out),
        n_images=len(results),
        split_sizes={s: sum(r["split"] == s for r in results) for s in SPLITS},
        n_instances=sum(r["n_instances"] for r in results),
        class_counts={k: v for k, v in counts.items() if v},
        skipped_small=sum(r["skipped_small"] for r in results),
        multi_piece=sum(r["multi_piece"] for r in results),
        polygon_iou_mean=float(np.mean(ious)) if ious else None,
        polygon_iou_min=float(np.min(ious)) if ious else None,
        profiles=profiles,
    )


def _write_coco(path: Path, results: list[dict[str, Any]]) -> None:
    images, annotations = [], []
    for r in sorted(results, key=lambda r: r["image"]["id"]):
        images.append(r["image"])
        for a in r["annotations"]:
            annotations.append({"id": len(annotations) + 1, "image_id": r["image"]["id"], **a})
    doc = {
        "info": {"description": "harvestd simulator export", "version": "1"},
        "licenses": [],
        "images": images,
        "annotations": annotations,
        "categories": coco_categories(),
    }
    path.write_text(json.dumps(doc, separators=(",", ":")))


def _write_data_yaml(out: Path, splits: list[str]) -> None:
    lines = [
        "# Ultralytics dataset written by `harvestd sim export`. `path` is where it was",
        "# written; edit it (or pass data= with a new path) after moving the dataset.",
        f"path: {json.dumps(str(out.resolve()))}",
    ]
    lines += [f"{s}: images/{s}" for s in splits]
    if "val" not in splits:  # Ultralytics requires a val key
        lines.append("val: images/train  # this export has no val split")
    lines += ["names:"] + [f"  {i}: {name}" for i, name in enumerate(CLASSES)]
    (out / "data.yaml").write_text("\n".join(lines) + "\n")
