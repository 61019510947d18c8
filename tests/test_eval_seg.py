"""``harvestd eval seg``: the COCO harness scores a perfect segmenter 1, an empty one 0,
and prints the documented JSON object."""

from __future__ import annotations

import json

import numpy as np
import pytest
from faster_coco_eval.core import mask as coco_mask

from pipeline.instances import Instance
from service import eval_seg
from service.cli import main
from sim_drivers.classes import CLASSES
from sim_drivers.export import export_dataset


@pytest.fixture(scope="module")
def test_set(tmp_path_factory):
    out = tmp_path_factory.mktemp("evalseg") / "tea"
    export_dataset(
        "tea", 2, out, seed=eval_seg.TEST_SEED, split=(1.0, 0.0, 0.0), progress=False, formats=("coco",)
    )
    return out


class TruthSegmenter:
    """Returns the ground truth of each image in turn (the harness reads images in order)."""

    def __init__(self, root, drop_class: str | None = None) -> None:
        doc = json.loads((root / "annotations" / "instances_train.json").read_text())
        self.per_image = []
        for img in doc["images"]:
            inst = []
            for a in doc["annotations"]:
                if a["image_id"] != img["id"] or CLASSES[a["category_id"] - 1] == drop_class:
                    continue
                m = (
                    coco_mask.decode(coco_mask.frPyObjects(a["segmentation"], img["height"], img["width"]))
                    > 0
                )
                x, y, w, h = a["bbox"]
                inst.append(
                    Instance(
                        CLASSES[a["category_id"] - 1], 0.9, (x, y, x + w, y + h), m[y : y + h, x : x + w]
                    )
                )
            self.per_image.append(inst)
        self.calls = 0

    def segment(self, color, depth_m):
        assert color.ndim == 3 and depth_m.shape == color.shape[:2] and np.isnan(depth_m).any()
        self.calls += 1
        return self.per_image[self.calls - 1]


def test_ground_truth_scores_1_and_a_missing_class_scores_0_for_that_class(test_set):
    r = eval_seg.evaluate("tea", TruthSegmenter(test_set), data=test_set, split="train")
    assert r["n_images"] == 2
    for k in ("box", "mask"):
        assert r[k]["map50"] == pytest.approx(1.0) and r[k]["map50_95"] == pytest.approx(1.0)
    r = eval_seg.evaluate("tea", TruthSegmenter(test_set, drop_class="tea_Y"), data=test_set, split="train")
    assert r["per_class"]["tea_Y"] == {"box_ap50": 0.0, "mask_ap50": 0.0}
    assert r["per_class"]["tea_I"]["mask_ap50"] == pytest.approx(1.0)
    table = eval_seg.format_table(r)
    assert "mask mAP50" in table and "tea_V AP50" in table


def test_cli_json_is_one_object_with_the_documented_keys(test_set, capsys):
    rc = main(["eval", "seg", "--profile", "tea", "--data", str(test_set), "--split", "train", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"profile", "n_images", "box", "mask", "per_class"}
    assert out["profile"] == "tea" and out["n_images"] == 2
    assert set(out["per_class"]) == {"tea_Y", "tea_I", "tea_V"}
    for v in (out["box"]["map50"], out["mask"]["map50_95"], out["per_class"]["tea_I"]["mask_ap50"]):
        assert 0.0 <= v <= 1.0


def test_cli_refuses_a_missing_model_in_one_line(test_set, capsys):
    rc = main(["eval", "seg", "--profile", "tea", "--data", str(test_set), "--model", "/nonexistent.onnx"])
    assert rc == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no ONNX file at /nonexistent.onnx" in err


def test_cli_takes_an_input_size_and_the_pipelines_single_label_scoring(test_set, capsys):
    args = ["eval", "seg", "--profile", "tea", "--data", str(test_set), "--split", "train", "--json"]
    assert main(args) == 0
    default = json.loads(capsys.readouterr().out)
    assert main([*args, "--imgsz", "320", "--single-label"]) == 0
    out = json.loads(capsys.readouterr().out)
    # shoots at 0.4x the size the model wants, one class per box: clearly worse (0.34 against 0.91)
    assert out["n_images"] == 2 and 0.0 <= out["mask"]["map50"] < default["mask"]["map50"] - 0.2
    assert main([*args, "--imgsz", "480x16"]) == 2
    assert "--imgsz: expected S or HxW" in capsys.readouterr().err
