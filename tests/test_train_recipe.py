"""The training recipe's data step (tools/train_seg.py): tiles, polygons, oversampling.

Only the crop step runs here (it needs OpenCV and numpy, not torch): a small COCO
export is written by hand, cut into tiles, and the YOLO labels read back."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim_drivers.classes import CLASSES
from sim_drivers.export import rle_encode

REPO = Path(__file__).resolve().parents[1]


def _recipe():
    spec = importlib.util.spec_from_file_location("train_seg", REPO / "tools" / "train_seg.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _export(root: Path, squares: list[tuple[str, int, int, int]], h: int = 200, w: int = 400) -> Path:
    """A one-image COCO export with square masks ``(class, x0, y0, side)``."""
    (root / "images" / "train").mkdir(parents=True)
    (root / "annotations").mkdir()
    img = np.full((h, w, 3), 90, np.uint8)
    anns = []
    for i, (name, x0, y0, side) in enumerate(squares):
        m = np.zeros((h, w), bool)
        m[y0 : y0 + side, x0 : x0 + side] = True
        img[m] = (40 * i + 50, 200, 60)
        anns.append(
            {
                "id": i + 1,
                "image_id": 1,
                "category_id": CLASSES.index(name) + 1,
                "segmentation": rle_encode(m),
            }
        )
    cv2.imwrite(str(root / "images" / "train" / "000000.png"), img)
    coco = {"images": [{"id": 1, "file_name": "000000.png", "height": h, "width": w}], "annotations": anns}
    (root / "annotations" / "instances_train.json").write_text(json.dumps(coco))
    (root / "export.json").write_text(json.dumps({"classes": list(CLASSES)}))
    return root


def _labels(out: Path) -> dict[str, list[list[float]]]:
    return {
        p.stem: [[float(v) for v in line.split()] for line in p.read_text().splitlines()]
        for p in sorted((out / "labels" / "train").glob("*.txt"))
    }


def test_tiles_keep_masks_at_scale_and_polygons_match_them(tmp_path):
    rec = _recipe()
    exp = _export(tmp_path / "exp", [("tea_Y", 20, 30, 40), ("corn_leaf", 300, 120, 50)])
    counts = rec.make_crops([exp], tmp_path / "crops", scale=0.5, crop=100, min_keep=0.3)
    # 400x200 at 0.5 is 200x100: two 100 px tiles side by side.
    assert counts["train"] == 2 and counts["repeated"] == 0
    labels = _labels(tmp_path / "crops")
    assert sorted(labels) == ["exp_000000_0_0", "exp_000000_0_100"]
    (left,) = labels["exp_000000_0_0"]
    (right,) = labels["exp_000000_0_100"]
    assert int(left[0]) == CLASSES.index("tea_Y") and int(right[0]) == CLASSES.index("corn_leaf")
    # The tea square (20..60, 30..70 at full size) is 10..30, 15..35 in the left tile.
    xy = np.array(left[1:]).reshape(-1, 2) * 100
    assert xy[:, 0].min() == pytest.approx(10, abs=1.0) and xy[:, 0].max() == pytest.approx(30, abs=1.0)
    assert xy[:, 1].min() == pytest.approx(15, abs=1.0) and xy[:, 1].max() == pytest.approx(35, abs=1.0)
    # The corn square (300..350, 120..170) is 50..75, 60..85 in the right tile.
    xy = np.array(right[1:]).reshape(-1, 2) * 100
    assert xy[:, 0].min() == pytest.approx(50, abs=1.0) and xy[:, 1].max() == pytest.approx(85, abs=1.0)
    assert "tea_Y" in (tmp_path / "crops" / "data.yaml").read_text()


def test_a_mask_mostly_outside_a_tile_is_left_out_of_it(tmp_path):
    rec = _recipe()
    # 40 px wide at full size, 80..120 straddles the tile edge at 100 (scale 1, crop 100,
    # width 200: tiles at 0 and 100): 20 px each side, kept in both at min_keep 0.3 ...
    exp = _export(tmp_path / "exp", [("tea_I", 80, 10, 40)], h=100, w=200)
    rec.make_crops([exp], tmp_path / "a", scale=1.0, crop=100, min_keep=0.3)
    assert all(len(v) == 1 for v in _labels(tmp_path / "a").values())
    # ... and in neither at min_keep 0.6.
    rec.make_crops([exp], tmp_path / "b", scale=1.0, crop=100, min_keep=0.6)
    assert all(len(v) == 0 for v in _labels(tmp_path / "b").values())


def test_repeat_oversamples_only_train_tiles_holding_the_class(tmp_path):
    rec = _recipe()
    exp = _export(tmp_path / "exp", [("tea_V", 20, 30, 40), ("tea_Y", 300, 120, 50)])
    counts = rec.make_crops(
        [exp], tmp_path / "crops", scale=0.5, crop=100, min_keep=0.3, repeat={"tea_V": 3}
    )
    labels = _labels(tmp_path / "crops")
    assert counts["train"] == 4 and counts["repeated"] == 2
    assert sorted(labels) == ["exp_000000_0_0", "exp_000000_0_0_r1", "exp_000000_0_0_r2", "exp_000000_0_100"]
    assert labels["exp_000000_0_0_r2"] == labels["exp_000000_0_0"]
    assert (tmp_path / "crops" / "images" / "train" / "exp_000000_0_0_r2.png").exists()


def test_repeat_arguments_are_checked():
    rec = _recipe()
    assert rec.parse_repeat(["tea_V=3", "pansy=2"], list(CLASSES)) == {"tea_V": 3, "pansy": 2}
    with pytest.raises(SystemExit, match="CLASS=K"):
        rec.parse_repeat(["tea_V"], list(CLASSES))
    with pytest.raises(SystemExit, match="unknown class 'tea_X'"):
        rec.parse_repeat(["tea_X=2"], list(CLASSES))


def test_init_from_the_bundled_onnx_rebuilds_the_same_network(tmp_path):
    """``--init MODEL.onnx``: the BatchNorms rebuilt from the folded convs give back the
    exported network (eval mode). Needs the training environment (torch + ultralytics);
    skipped in the runtime one; ``TRAINVENV/bin/python -m pytest --noconftest
    tests/test_train_recipe.py`` runs it (with scipy and pytest in that venv)."""
    torch = pytest.importorskip("torch", reason="torch is the training environment's, not the runtime's")
    pytest.importorskip("ultralytics", reason="the training environment's, not the runtime's")
    import onnxruntime as ort

    rec = _recipe()
    rec.offline_ultralytics(tmp_path)
    model_path = REPO / "pipeline" / "models" / "harvestd-seg-n.onnx"
    names = json.loads(model_path.with_suffix(".json").read_text())["classes"]
    rng = np.random.default_rng(0)
    calib = []
    for i in range(3):
        p = tmp_path / f"calib{i}.png"
        cv2.imwrite(str(p), rng.integers(0, 255, (160, 224, 3), dtype=np.uint8))
        calib.append(p)
    out = rec.init_from_onnx(model_path, "yolov8n-seg.yaml", names, calib, tmp_path / "init.pt")
    from ultralytics import YOLO

    assert YOLO(str(out)).task == "segment"  # else Ultralytics validates it as a detector
    net = torch.load(out, weights_only=False)["model"].eval()
    bn = next(m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d))
    assert not torch.allclose(bn.running_var, torch.ones_like(bn.running_var))  # measured, not identity
    x = rng.random((1, 3, 192, 256), dtype=np.float32)
    with torch.no_grad():
        (y, proto), _ = net(torch.from_numpy(x))  # ((boxes, scores, coefficients), prototypes)
    sess = ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])
    ref, ref_proto = sess.run(None, {sess.get_inputs()[0].name: x})
    for got, want in ((y.numpy(), ref), (proto.numpy(), ref_proto)):
        assert got.shape == want.shape
        assert np.abs(got - want).max() <= 1e-3 * np.abs(want).max()
    bad = tmp_path / "other.onnx"
    with pytest.raises(ValueError, match="expected"):
        rec.init_from_onnx(model_path, "yolov8s-seg.yaml", names, calib, bad)
