"""Dataset export and the ``harvestd sim`` commands.

A small tea export is read back the way a trainer and an evaluator would: the files
are where Ultralytics and COCO tools look, the pixels are the simulator's frames, the
YOLO polygons rasterised with ``cv2.fillPoly`` cover the ground-truth masks, the COCO
file loads in faster-coco-eval and scores the ground truth against itself at mAP
1.0, and the same seed writes the same bytes however many processes render.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from faster_coco_eval import COCO, COCOeval_faster
from faster_coco_eval.core import mask as coco_mask

from sim_drivers import tea
from sim_drivers.camera import SimCamera, scene_profiles
from sim_drivers.classes import CLASSES, PROFILE_CLASSES, class_index, coco_category_id
from sim_drivers.export import (
    MIN_INSTANCE_PX,
    assign_splits,
    camera_kwargs_for,
    export_dataset,
    export_profiles,
    mask_polygon,
    polygon_iou,
    rasterise_polygon,
    rle_encode,
    split_sizes,
)

N = 6
SEED = 11
SMALL = {"width": 424, "height": 240}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "tea"
    export_dataset("tea", N, out, seed=SEED, camera_kwargs=SMALL, progress=False)
    return out


def image_files(root: Path, split: str) -> list[Path]:
    return sorted((root / "images" / split).glob("*.png"))


def index_of(path: Path) -> int:
    return int(path.stem)


@functools.cache
def truth_of(index: int):
    """The camera the exporter used for image ``index``, rebuilt here, and its truth."""
    cam = SimCamera(**camera_kwargs_for("tea", SEED, index, SMALL))
    return cam, cam.ground_truth(0)


def exported_truths(truth) -> list:
    """The labelled targets an export writes, in the order it writes them."""
    return [t for t in truth.labelled() if np.count_nonzero(truth.instance_ids == t.instance_id) >= 12]


def read_yolo(path: Path, width: int, height: int) -> list[tuple[int, np.ndarray]]:
    out = []
    for line in path.read_text().splitlines():
        values = line.split()
        xy = np.array(values[1:], dtype=np.float64).reshape(-1, 2) * (width, height)
        out.append((int(values[0]), xy))
    return out


def tree_digest(root: Path, skip: tuple[str, ...] = ()) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file() and p.name not in skip
    }


# --------------------------------------------------------------------------- layout


def test_the_layout_is_ultralytics_and_coco_with_the_requested_split(dataset):
    train, val, test = split_sizes(N, (0.8, 0.1, 0.1))
    assert (train, val, test) == (4, 1, 1)
    seen = []
    for split, size in zip(("train", "val", "test"), (train, val, test), strict=True):
        images = image_files(dataset, split)
        assert len(images) == size
        for img in images:
            assert (dataset / "depth" / split / img.name).is_file()
            assert (dataset / "labels" / split / f"{img.stem}.txt").is_file()
        assert (dataset / "annotations" / f"instances_{split}.json").is_file()
        seen += [index_of(p) for p in images]
    assert sorted(seen) == list(range(N))
    assert [s for s in assign_splits(N, (0.8, 0.1, 0.1), SEED)].count("train") == 4


def test_data_yaml_names_the_global_classes_and_existing_splits(dataset):
    data = yaml.safe_load((dataset / "data.yaml").read_text())
    assert Path(data["path"]) == dataset.resolve()
    assert data["names"] == dict(enumerate(CLASSES))
    for split in ("train", "val", "test"):
        assert (Path(data["path"]) / data[split]).is_dir()


def test_images_and_depth_are_the_simulated_frames_in_rgb_and_16_bit(dataset):
    img = image_files(dataset, "train")[0]
    cam, _ = truth_of(index_of(img))
    frame = cam.frame_at(0)
    bgr = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(dataset / "depth" / "train" / img.name), cv2.IMREAD_UNCHANGED)
    assert bgr.shape == (240, 424, 3) and bgr.dtype == np.uint8
    np.testing.assert_array_equal(bgr[..., ::-1], frame.color)
    assert depth.dtype == np.uint16
    np.testing.assert_array_equal(depth, frame.depth)


def test_every_image_is_a_fresh_scene_and_pose(dataset):
    coco = [
        json.loads((dataset / "annotations" / f"instances_{s}.json").read_text()) for s in ("train", "val")
    ]
    images = [im for doc in coco for im in doc["images"]]
    assert len({im["scene_seed"] for im in images}) == len(images)
    assert {im["scene_seed"] - (im["id"] - 1) for im in images} == {SEED}
    assert len({json.dumps(im["T_world_camera"]) for im in images}) == len(images)


# --------------------------------------------------------------------------- YOLO


def test_yolo_polygons_rasterised_back_cover_the_ground_truth_masks(dataset):
    ious = []
    for split in ("train", "val", "test"):
        for img in image_files(dataset, split):
            _, truth = truth_of(index_of(img))
            h, w = truth.instance_ids.shape
            labels = read_yolo(dataset / "labels" / split / f"{img.stem}.txt", w, h)
            targets = exported_truths(truth)
            assert len(labels) == len(targets) > 0
            for (cls, xy), t in zip(labels, targets, strict=True):
                assert cls == class_index(t.class_name)
                assert np.all((xy >= 0) & (xy <= (w, h)))
                raster = np.zeros((h, w), np.uint8)
                cv2.fillPoly(raster, [np.floor(xy).astype(np.int32)], 1)
                mask = truth.instance_ids == t.instance_id
                ious.append(np.count_nonzero(raster.astype(bool) & mask) / np.count_nonzero(raster | mask))
    ious = np.array(ious)
    assert np.median(ious) == 1.0
    assert ious.mean() >= 0.99, ious.mean()
    assert np.mean(ious >= 0.9) >= 0.98, np.sort(ious)[:10]  # a far-split mask may lose a piece


def test_a_mask_in_two_pieces_becomes_one_polygon_that_covers_both():
    mask = np.zeros((40, 60), bool)
    mask[5:20, 5:25] = True
    mask[8:18, 30:40] = True  # 5 px to the right of the first piece
    joined, largest = mask_polygon(mask, "join"), mask_polygon(mask, "largest")
    assert polygon_iou(joined, mask) > 0.98
    assert polygon_iou(largest, mask) == pytest.approx(300 / 400)
    assert polygon_iou(mask_polygon(mask[:, :26]), mask[:, :26]) == 1.0


def test_a_piece_smaller_than_its_cut_is_left_out():
    mask = np.zeros((80, 80), bool)
    mask[5:30, 5:30] = True
    mask[70:72, 70:72] = True  # 4 px, 40 px away: joining it would add ~40 px
    poly = mask_polygon(mask)
    assert rasterise_polygon(poly, mask.shape).sum() == 625


# --------------------------------------------------------------------------- COCO


def test_coco_loads_and_the_ground_truth_scores_map_1_against_itself(dataset):
    path = dataset / "annotations" / "instances_train.json"
    gt = COCO(str(path))
    doc = json.loads(path.read_text())
    assert [c["name"] for c in doc["categories"]] == list(CLASSES)
    assert all(a["iscrowd"] == 0 for a in doc["annotations"])
    dets = [
        {k: a[k] for k in ("image_id", "category_id", "segmentation", "bbox")} | {"score": 1.0}
        for a in doc["annotations"]
    ]
    dt = gt.loadRes(copy.deepcopy(dets))
    for iou_type in ("bbox", "segm"):
        ev = COCOeval_faster(gt, dt, iou_type, print_function=lambda *a, **k: None)
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
        assert ev.stats[0] == pytest.approx(1.0) and ev.stats[1] == pytest.approx(1.0), iou_type


def test_coco_masks_boxes_and_areas_are_exactly_the_ground_truth(dataset):
    doc = json.loads((dataset / "annotations" / "instances_val.json").read_text())
    (image,) = doc["images"]
    _, truth = truth_of(image["id"] - 1)
    anns = [a for a in doc["annotations"] if a["image_id"] == image["id"]]
    targets = exported_truths(truth)
    assert len(anns) == len(targets)
    for a, t in zip(anns, targets, strict=True):
        mask = truth.instance_ids == t.instance_id
        rle = coco_mask.frPyObjects(a["segmentation"], image["height"], image["width"])
        np.testing.assert_array_equal(coco_mask.decode(rle).astype(bool), mask)
        vs, us = np.nonzero(mask)
        assert a["bbox"] == [us.min(), vs.min(), us.max() + 1 - us.min(), vs.max() + 1 - vs.min()]
        assert a["bbox"] == [*t.box_xyxy[:2], t.box_xyxy[2] - t.box_xyxy[0], t.box_xyxy[3] - t.box_xyxy[1]]
        assert a["area"] == mask.sum()
        assert a["category_id"] == coco_category_id(t.class_name)


def test_rle_matches_the_coco_reference_encoder():
    rng = np.random.default_rng(0)
    for mask in (
        rng.random((7, 5)) > 0.5,
        np.ones((4, 3), bool),
        np.zeros((4, 3), bool),
        np.eye(6, dtype=bool),
    ):
        ours = coco_mask.frPyObjects(rle_encode(mask), *mask.shape)
        ref = coco_mask.encode(np.asfortranarray(mask.astype(np.uint8)))
        assert ours["counts"] == ref["counts"]


# --------------------------------------------------------------------------- determinism, profiles


def test_the_same_seed_writes_the_same_bytes_with_any_number_of_workers(dataset, tmp_path):
    again = tmp_path / "again"
    export_dataset("tea", N, again, seed=SEED, camera_kwargs=SMALL, progress=False, workers=2)
    assert tree_digest(again, skip=("data.yaml",)) == tree_digest(dataset, skip=("data.yaml",))
    other = tmp_path / "other"
    export_dataset("tea", 1, other, seed=SEED + 100, camera_kwargs=SMALL, progress=False)
    first = cv2.imread(str(image_files(other, "train")[0]))
    assert not any(np.array_equal(first, cv2.imread(str(p))) for p in image_files(dataset, "train"))


def test_all_cycles_through_every_profile_with_the_global_class_list(tmp_path):
    profiles = export_profiles("all")
    n = len(profiles) + 1
    export_dataset("all", n, tmp_path / "all", camera_kwargs=SMALL, progress=False, split=(1, 0, 0))
    doc = json.loads((tmp_path / "all" / "annotations" / "instances_train.json").read_text())
    assert [im["profile"] for im in doc["images"]] == [profiles[i % len(profiles)] for i in range(n)]
    for a in doc["annotations"]:
        profile = doc["images"][a["image_id"] - 1]["profile"]
        assert CLASSES[a["category_id"] - 1] in PROFILE_CLASSES[profile]


def test_every_profile_has_its_classes_in_the_global_list():
    assert set(tea.CLASSES) == set(PROFILE_CLASSES["tea"])
    for name in scene_profiles():
        assert name in PROFILE_CLASSES, f"add profile {name!r} to sim_drivers.classes.PROFILE_CLASSES"
        assert set(PROFILE_CLASSES[name]) <= set(CLASSES)
    assert MIN_INSTANCE_PX >= 1


def test_an_earlier_export_is_not_overwritten_without_asking(dataset, tmp_path):
    with pytest.raises(FileExistsError, match="already holds an export"):
        export_dataset("tea", 1, dataset, camera_kwargs=SMALL, progress=False)
    with pytest.raises(ValueError, match="split"):
        export_dataset("tea", 2, tmp_path / "x", split=(0.5, 0.2, 0.2), progress=False)


# --------------------------------------------------------------------------- CLI


def test_sim_snapshot_writes_colour_depth_and_overlay_side_by_side(harvestd_exe, tmp_path):
    out = tmp_path / "frame.png"
    cmd = [harvestd_exe, "sim", "snapshot", "--profile", "tea", "--out", str(out), "--width", "424"]
    proc = subprocess.run(
        [*cmd, "--height", "240", "--seed", "2"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr
    image = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert image.shape == (240, 3 * 424, 3)
    cam = SimCamera(profile="tea", seed=2, realtime=False, **SMALL)
    np.testing.assert_array_equal(image[:, :424, ::-1], cam.frame_at(0).color)


def test_sim_export_with_a_bad_profile_exits_2_with_one_line(harvestd_exe, tmp_path):
    out = tmp_path / "ds"
    cmd = [harvestd_exe, "sim", "export", "--profile", "rice", "--n", "2", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("harvestd: config error: --profile: unknown profile 'rice' (available: tea")
    assert lines[0].endswith(", all)")
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--split", "0.9,0.2,0.1"], "harvestd: config error: --split: the fractions must sum to 1"),
        (["--split", "0.9,0.1"], "harvestd: config error: --split: expected three numbers"),
        (["--n", "0"], "harvestd: config error: --n: must be at least 1"),
        (["--width", "424"], "harvestd: config error: --width: give --width and --height together"),
        (["--width", "400", "--height", "300"], "harvestd: config error: --width: d405 has no 400x300 mode"),
        (["--sensor", "kinect"], "harvestd: config error: --sensor: unknown sensor model 'kinect'"),
        (["--n", "two"], "harvestd sim export: error: argument --n: invalid int value: 'two'"),
    ],
)
def test_sim_export_argument_errors_are_one_line_and_exit_2(tmp_path, capsys, args, fragment):
    from service.cli import main

    out = tmp_path / "ds"
    argv = ["sim", "export", "--profile", "tea", "--n", "2", "--out", str(out), *args]
    try:
        rc = main(argv)
    except SystemExit as e:  # argparse's own errors exit from inside parse_args
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.splitlines()) == 1 and err.startswith(fragment), err
    assert not out.exists()


def test_sim_export_renders_the_crop_of_scene_and_records_it(tmp_path, capsys):
    from service.cli import main

    def export(out, *extra):
        small = ["--width", "424", "--height", "240", "--formats", "coco", "--quiet"]
        return main(["sim", "export", "--profile", "tea", "--n", "1", "--out", str(out), *small, *extra])

    crop = tmp_path / "crop.yaml"
    crop.write_text("stem_length_mm: [50, 60]\nbud_length_mm: [26, 30]\n")
    assert export(tmp_path / "default") == 0 and export(tmp_path / "crop", "--scene", str(crop)) == 0
    capsys.readouterr()
    record = json.loads((tmp_path / "crop" / "export.json").read_text())
    assert record["camera_kwargs"]["scene"] == {"stem_length_mm": [50, 60], "bud_length_mm": [26, 30]}
    assert "scene" not in json.loads((tmp_path / "default" / "export.json").read_text())["camera_kwargs"]
    images = [next((tmp_path / n / "images" / "train").iterdir()).read_bytes() for n in ("default", "crop")]
    assert images[0] != images[1]  # the same seed and pose, another crop

    bad = {
        "typo.yaml": ("stem_lenght_mm: [50, 60]\n", "--scene.stem_lenght_mm: unknown tea scene parameter"),
        "reversed.yaml": ("bud_length_mm: [30, 26]\n", "--scene.bud_length_mm: expected 0 < lo <= hi"),
        "list.yaml": ("[50, 60]\n", "--scene: "),
    }
    for name, (text, fragment) in bad.items():
        (tmp_path / name).write_text(text)
        out = tmp_path / f"ds-{name}"
        rc = export(out, "--scene", str(tmp_path / name))
        err = capsys.readouterr().err
        assert rc == 2 and len(err.splitlines()) == 1, (name, err)
        assert err.startswith("harvestd: config error: " + fragment), (name, err)
        assert not out.exists()
