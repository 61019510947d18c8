"""YOLO ONNX runtime: golden match against Ultralytics' own predict, layouts, errors.

The golden file (tests/data/golden/golden.json) was made once by
``tools/make_golden.py``: Ultralytics ``predict(retina_masks=True)`` on the bundled
ONNX and the committed images. Our numpy decode of the same ONNX must find the same
detections (box IoU >= 0.99, mask IoU >= 0.98). The layout tests run tiny ONNX
graphs (built here with ``onnx.helper``) whose outputs are constants in each
exporter's layout.
"""

from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.config import PipelineConfig, YoloSegmenterConfig
from pipeline.onnx_runtime import ModelError, resolve_providers
from pipeline.segment import BUNDLED_MODEL_PATH, BUNDLED_MODELS, YoloSegmenter, make_segmenter
from pipeline.yolo import YoloModel, letterbox_geometry, nms

GOLDEN = Path(__file__).parent / "data" / "golden"


def rle_decode(rle: dict) -> np.ndarray:
    h, w = rle["size"]
    counts = np.asarray(rle["counts"], dtype=np.int64)
    values = np.zeros(len(counts), dtype=bool)
    values[1::2] = True
    return np.repeat(values, counts).reshape(w, h).T


def box_iou(a, b) -> float:
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@pytest.fixture(scope="module")
def golden():
    data = json.loads((GOLDEN / "golden.json").read_text())
    sha = hashlib.sha256(BUNDLED_MODEL_PATH.read_bytes()).hexdigest()
    assert sha == data["model_sha256"], "the bundled model changed: rerun tools/make_golden.py"
    return data


def test_decode_matches_ultralytics_predict_on_the_committed_images(golden):
    model = YoloModel(BUNDLED_MODEL_PATH)
    box_ious, mask_ious, n = [], [], 0
    for name, want in golden["images"].items():
        rgb = cv2.imread(str(GOLDEN / name))[..., ::-1].copy()
        got = model(rgb, conf=golden["conf"], iou=golden["iou"])
        assert len(got) == len(want["scores"]), name
        inst = got.instances()
        used: set[int] = set()
        for wb, ws, wc, wm in zip(want["boxes"], want["scores"], want["classes"], want["masks"], strict=True):
            ious = [
                box_iou(wb, gb) if k not in used and got.class_ids[k] == wc else 0
                for k, gb in enumerate(got.boxes)
            ]
            k = int(np.argmax(ious))
            used.add(k)
            assert got.scores[k] == pytest.approx(ws, abs=2e-3)
            box_ious.append(ious[k])
            full = inst[k].full_mask(want["height"], want["width"])
            ref = rle_decode(wm)
            mask_ious.append((full & ref).sum() / max((full | ref).sum(), 1))
            n += 1
    assert n >= 10, "the golden images should hold a fair number of detections"
    print(
        f"golden: {n} detections, box IoU min {min(box_ious):.4f}, mask IoU min {min(mask_ious):.4f} "
        f"mean {np.mean(mask_ious):.4f}"
    )
    assert min(box_ious) >= 0.99
    assert min(mask_ious) >= 0.98


def test_letterbox_places_the_image_as_ultralytics_does():
    g = letterbox_geometry(480, 848, 384, 640)
    assert (g.new_h, g.new_w, g.top, g.left) == (362, 640, 11, 0)
    g = letterbox_geometry(333, 500, 640, 640)
    assert (g.new_h, g.new_w, g.top, g.left) == (426, 640, 107, 0)
    g = letterbox_geometry(480, 848, 640, 640, auto_stride=32)  # dynamic input: pad to the stride only
    assert (g.in_h, g.in_w, g.top) == (384, 640, 11)


def test_nms_drops_overlaps_above_the_threshold_and_keeps_score_order():
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [20, 20, 30, 30], [0, 0, 10, 9.9]], np.float32)
    scores = np.array([0.5, 0.9, 0.3, 0.4], np.float32)
    np.testing.assert_array_equal(nms(boxes, scores, 0.7), [1, 2])
    np.testing.assert_array_equal(nms(boxes, scores, 0.995), [1, 0, 3, 2])


def test_unavailable_providers_are_skipped_with_a_warning_and_cpu_ends_the_list(caplog):
    with caplog.at_level(logging.WARNING):
        got = resolve_providers(["tensorrt", "cuda", "cpu"], available=["CPUExecutionProvider"])
    assert got == ["CPUExecutionProvider"]
    assert "TensorrtExecutionProvider is not available" in caplog.text
    assert resolve_providers(["cuda"], ["CUDAExecutionProvider", "CPUExecutionProvider"]) == [
        "CUDAExecutionProvider",
        "CPUExecutionProvider",
    ]
    with pytest.raises(ModelError, match="unknown execution provider 'gpu'"):
        resolve_providers(["gpu"])


# ------------------------------------------------------------------ synthetic layouts

onnx = pytest.importorskip("onnx")


def constant_model(
    path: Path, outputs: dict[str, np.ndarray], names: dict | None = None, hw=(64, 64), meta=None
):
    """An ONNX with input images [1, 3, H, W] and constant outputs (the exporter's layout)."""
    from onnx import TensorProto, helper, numpy_helper

    nodes = [
        helper.make_node("Constant", [], [k], value=numpy_helper.from_array(v.astype(np.float32)))
        for k, v in outputs.items()
    ]
    graph = helper.make_graph(
        nodes,
        "const",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, *hw])],
        [helper.make_tensor_value_info(k, TensorProto.FLOAT, list(v.shape)) for k, v in outputs.items()],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    props = dict(meta or {})
    if names is not None:
        props["names"] = repr(names)
    for k, v in props.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, str(path))
    return path


def test_v8_detection_layout_with_names_from_metadata(tmp_path):
    # two boxes of class 1 overlapping (one suppressed), one of class 0 on top of them (kept)
    rows = np.array(
        [
            [20, 20, 10, 10, 0.1, 0.9],
            [21, 20, 10, 10, 0.1, 0.8],
            [20, 20, 10, 10, 0.7, 0.2],
            [50, 50, 4, 4, 0.1, 0.2],
        ]
    )
    path = constant_model(tmp_path / "v8.onnx", {"output0": rows.T[None]}, {0: "bud", 1: "leaf"})
    m = YoloModel(path)
    assert (m.layout, m.task, m.names) == ("v8", "detect", ["bud", "leaf"])
    img = np.zeros((32, 64, 3), np.uint8)  # letterboxed x1 into 64x64: 16 rows of padding on top
    d = m(img, conf=0.25, iou=0.7)
    assert [m.names[c] for c in d.class_ids] == ["leaf", "bud"]
    np.testing.assert_allclose(d.boxes[0], [15, 0, 25, 9], atol=1e-4)  # y -1 clipped to 0
    np.testing.assert_allclose(d.scores, [0.9, 0.7], atol=1e-6)
    with pytest.raises(ModelError, match="detection model"):
        YoloSegmenter(YoloSegmenterConfig(model=str(path)))


def test_multi_label_keeps_every_class_above_conf_each_suppressed_within_its_class(tmp_path):
    rows = np.array(
        [
            [20, 20, 10, 10, 0.6, 0.5],  # unsure between the classes
            [21, 20, 10, 10, 0.1, 0.4],  # the same object, worse: suppressed within class 1
            [50, 50, 4, 4, 0.2, 0.3],
        ]
    )
    path = constant_model(tmp_path / "v8.onnx", {"output0": rows.T[None]}, {0: "bud", 1: "leaf"})
    m = YoloModel(path)
    img = np.zeros((64, 64, 3), np.uint8)
    one = m(img, conf=0.25, iou=0.7)  # predict: the best class of each box
    np.testing.assert_allclose(one.scores, [0.6, 0.4, 0.3], atol=1e-6)
    np.testing.assert_array_equal(one.class_ids, [0, 1, 1])
    many = m(img, conf=0.25, iou=0.7, multi_label=True)  # Ultralytics' validator
    np.testing.assert_allclose(many.scores, [0.6, 0.5, 0.3], atol=1e-6)
    np.testing.assert_array_equal(many.class_ids, [0, 1, 1])
    np.testing.assert_allclose(many.boxes[0], many.boxes[1])  # one box, two labels
    rows5 = np.zeros((50, 7))
    rows5[0] = [32, 32, 8, 8, 0.8, 0.5, 0.75]
    m5 = YoloModel(constant_model(tmp_path / "v5.onnx", {"output0": rows5[None]}))
    np.testing.assert_allclose(m5(img, conf=0.25).scores, [0.6], atol=1e-6)
    d5 = m5(img, conf=0.25, multi_label=True)
    np.testing.assert_allclose(d5.scores, [0.6, 0.4], atol=1e-6)
    np.testing.assert_array_equal(d5.class_ids, [1, 0])


def test_v5_layout_multiplies_objectness_and_class_scores(tmp_path):
    rows = np.zeros((50, 7))  # anchors on the long axis, as in a real export
    rows[:3] = [[32, 32, 8, 8, 0.9, 0.5, 0.9], [32, 32, 8, 8, 0.2, 0.1, 0.9], [10, 10, 4, 4, 0.5, 0.6, 0.1]]
    path = constant_model(tmp_path / "v5.onnx", {"output0": rows[None]})
    m = YoloModel(path)
    assert (m.layout, m.nc, m.names) == ("v5", 2, ["0", "1"])
    d = m(np.zeros((64, 64, 3), np.uint8), conf=0.25)
    np.testing.assert_allclose(d.scores, [0.81, 0.30], atol=1e-6)
    np.testing.assert_array_equal(d.class_ids, [1, 0])
    np.testing.assert_allclose(d.boxes[0], [28, 28, 36, 36], atol=1e-5)


def test_end2end_layout_is_only_thresholded(tmp_path):
    rows = np.array([[10, 10, 20, 20, 0.9, 1], [11, 10, 20, 20, 0.8, 1], [0, 0, 5, 5, 0.1, 0]])
    path = constant_model(
        tmp_path / "e2e.onnx", {"output0": rows[None]}, {0: "a", 1: "b"}, meta={"end2end": "True"}
    )
    m = YoloModel(path)
    d = m(np.zeros((64, 64, 3), np.uint8), conf=0.25)
    assert m.layout == "end2end" and len(d) == 2  # no NMS: both overlapping boxes stay


def test_v8_segmentation_layout_gives_box_cropped_masks(tmp_path):
    nm = 2
    protos = np.zeros((1, nm, 16, 16), np.float32)
    protos[0, 0, 4:12, 4:12] = 1.0  # a square in the middle of the 64x64 input
    protos[0, 1] = -0.5
    rows = np.array([[32, 32, 40, 40, 0.9, 1.0, 1.0]])  # box 12..52, coef: +proto0 +proto1
    path = constant_model(tmp_path / "seg.onnx", {"output0": rows.T[None], "output1": protos}, {0: "x"})
    seg = make_segmenter(
        PipelineConfig.model_validate(
            {"segmenter": {"type": "yolo", "model": str(path), "class_map": {"x": "tea_Y"}}}
        ).segmenter
    )
    (inst,) = seg.segment(np.zeros((64, 64, 3), np.uint8), None)
    assert inst.class_name == "tea_Y" and inst.box == (12, 12, 52, 52)
    assert inst.mask.shape == (40, 40)
    full = inst.full_mask(64, 64)
    assert full[20:44, 20:44].all() and not full[:12].any() and not full[:, 52:].any()


def test_a_model_that_does_not_fit_is_refused_naming_expected_and_found(tmp_path):
    path = constant_model(tmp_path / "bad.onnx", {"out": np.zeros((1, 3, 5, 7), np.float32)})
    with pytest.raises(ModelError, match=r"expected a prediction output \[1, C, N\].*found inputs images"):
        YoloModel(path)
    path = constant_model(tmp_path / "small.onnx", {"output0": np.zeros((1, 4, 100), np.float32)})
    with pytest.raises(ModelError, match=r"expected output0 as \[1, 4\+nc, N\].*found output0 \[1, 4, 100\]"):
        YoloModel(path)
    with pytest.raises(ModelError, match="no ONNX file"):
        YoloModel(tmp_path / "missing.onnx")


def test_the_bundled_model_is_the_default_segmenter_and_finds_shoots_in_a_simulated_frame():
    from pipeline.core import Pipeline
    from sim_drivers.camera import SimCamera

    config = PipelineConfig()
    assert config.segmenter.type == "yolo" and config.segmenter.model == "bundled"
    pipeline = Pipeline(config)
    cam = SimCamera(name="yolo-test", profile="tea", seed=3_000_000, realtime=False)
    frame = cam.frame_at(0)
    instances = pipeline.segmenter.segment(frame.color, frame.depth_m())
    truth = cam.ground_truth(0)
    assert len(instances) >= 0.5 * len(truth.labelled())
    assert {i.class_name for i in instances} <= {"tea_Y", "tea_I", "tea_V"}
    result = pipeline.process(frame)
    assert result.targets and all(t.class_name.startswith("tea_") for t in result.targets)


def test_the_int8_model_is_made_from_the_bundled_one_and_finds_what_it_finds(golden):
    int8 = BUNDLED_MODELS["bundled-int8"]
    card = json.loads(int8.with_suffix(".json").read_text())
    assert card["source_sha256"] == hashlib.sha256(BUNDLED_MODEL_PATH.read_bytes()).hexdigest(), (
        "the bundled model changed: rerun tools/quantize_model.py"
    )
    f32, i8 = YoloModel(BUNDLED_MODEL_PATH), YoloModel(int8)
    assert i8.names == f32.names and i8.nm == f32.nm
    matched = total = 0
    for name in golden["images"]:
        rgb = cv2.imread(str(GOLDEN / name))[..., ::-1].copy()
        a, b = f32(rgb, conf=0.25), i8(rgb, conf=0.25)
        for box, cls in zip(a.boxes, a.class_ids, strict=True):
            ious = [box_iou(box, other) for other, c in zip(b.boxes, b.class_ids, strict=True) if c == cls]
            matched += max(ious, default=0.0) >= 0.5
        total += len(a)
    # quantization moves scores near the threshold: most, not all, detections survive it
    assert total > 30 and matched >= 0.85 * total, (matched, total)
    seg = make_segmenter(YoloSegmenterConfig(model="bundled-int8"))
    assert seg.detector.model.path == int8


def test_a_tea_pipeline_keeps_the_tea_classes_of_a_model_that_knows_other_crops(tmp_path):
    from pipeline.core import Pipeline

    protos = np.ones((1, 1, 16, 16), np.float32)
    # two boxes far apart: one a tea shoot, one (by its best score) a corn leaf
    rows = np.array([[16, 16, 12, 12, 0.9, 0.1, 1.0], [48, 48, 12, 12, 0.2, 0.8, 1.0]])
    outputs = {"output0": rows.T[None].astype(np.float32), "output1": protos}
    mixed = constant_model(tmp_path / "mixed.onnx", outputs, {0: "tea_Y", 1: "corn_leaf"})
    other = constant_model(tmp_path / "other.onnx", outputs, {0: "bud", 1: "leaf"})
    image = np.zeros((64, 64, 3), np.uint8)

    def classes(path, profile, **seg):
        cfg = YoloSegmenterConfig(model=str(path), **seg)
        return sorted(i.class_name for i in make_segmenter(cfg, profile).segment(image, None))

    assert classes(mixed, None) == ["corn_leaf", "tea_Y"]  # no profile: every class
    assert classes(mixed, "tea") == ["tea_Y"]
    assert classes(mixed, "tea", classes=("corn_leaf",)) == ["corn_leaf"]  # said outright: that
    assert classes(other, "tea") == ["bud", "leaf"]  # none of tea's names: the model's own
    cfg = PipelineConfig.model_validate({"segmenter": {"type": "yolo", "model": str(mixed)}})
    assert Pipeline(cfg).segmenter.detector.keep == [0]
