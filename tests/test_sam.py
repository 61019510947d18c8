"""SAM-style runner on a tiny random-weight encoder / decoder pair with the official
ONNX signature, built here with ``onnx.helper``.

The tiny decoder turns the box prompt back into original pixels (dividing by
``1024 / max(H, W)``, as SAM's decoder does when it un-pads and resizes) and returns
four masks: the box grown by 0, 4, 8 and 12 pixels. Its predicted IoUs are fixed with
a small random-weight term from the embeddings, so the best mask is the third. A
runner that scales prompts wrongly, or picks the wrong mask, returns another box.
"""

from __future__ import annotations

import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

from pipeline.onnx_runtime import ModelError  # noqa: E402
from pipeline.sam import SamModel, box_to_prompt, resized_shape  # noqa: E402

GROW_PX = (0.0, 4.0, 8.0, 12.0)
IOU = (0.2, 0.5, 0.9, 0.1)


def _save(graph, path) -> None:
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))


def build_encoder(path, rng: np.random.Generator) -> None:
    """[1, 3, 1024, 1024] -> average pool 16 -> random 1x1 conv -> [1, 256, 64, 64]."""
    w = numpy_helper.from_array(rng.normal(size=(256, 3, 1, 1)).astype(np.float32), "w")
    nodes = [
        helper.make_node("AveragePool", ["image"], ["pooled"], kernel_shape=[16, 16], strides=[16, 16]),
        helper.make_node("Conv", ["pooled", "w"], ["image_embeddings"]),
    ]
    graph = helper.make_graph(
        nodes,
        "tiny_sam_encoder",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 1024, 1024])],
        [helper.make_tensor_value_info("image_embeddings", TensorProto.FLOAT, [1, 256, 64, 64])],
        [w],
    )
    _save(graph, path)


def build_decoder(path, rng: np.random.Generator) -> None:
    """The official decoder signature; masks = the prompt box grown by GROW_PX."""
    c = numpy_helper.from_array
    inits = [
        c(np.array(1024.0, np.float32), "long_side"),
        c(np.array(0, np.int64), "i0"),
        c(np.array(1, np.int64), "i1"),
        c(np.array(0.5, np.float32), "half"),
        c(np.array(0.0, np.float32), "zero_f"),
        c(np.array(0, np.int64), "zero_i"),
        c(np.array(1, np.int64), "one_i"),
        c(np.array(GROW_PX, np.float32).reshape(4, 1, 1), "grow"),
        c(np.array([IOU], np.float32), "iou_base"),
        c((0.01 * rng.normal(size=(256, 4))).astype(np.float32), "w_iou"),
        c(np.array([1, 4, 256, 256], np.int64), "low_res_shape"),
        c(np.array([1, 4], np.int64), "n_masks"),
        c(np.array([0], np.int64), "ax0"),
    ]
    n = helper.make_node
    nodes = [
        n("Gather", ["orig_im_size", "i0"], ["h"]),
        n("Gather", ["orig_im_size", "i1"], ["w"]),
        n("Max", ["h", "w"], ["long"]),
        n("Div", ["long_side", "long"], ["scale"]),
        n("Div", ["point_coords", "scale"], ["coords"]),  # [1, N, 2] original pixels
        n("Gather", ["coords", "i0"], ["p0"], axis=1),  # [1, 2] top-left
        n("Gather", ["coords", "i1"], ["p1"], axis=1),  # [1, 2] bottom-right
        n("Gather", ["p0", "i0"], ["x0"], axis=1),
        n("Gather", ["p0", "i1"], ["y0"], axis=1),
        n("Gather", ["p1", "i0"], ["x1"], axis=1),
        n("Gather", ["p1", "i1"], ["y1"], axis=1),
        n("Cast", ["w"], ["w_i"], to=TensorProto.INT64),
        n("Cast", ["h"], ["h_i"], to=TensorProto.INT64),
        n("Range", ["zero_i", "w_i", "one_i"], ["xr"]),
        n("Range", ["zero_i", "h_i", "one_i"], ["yr"]),
        n("Cast", ["xr"], ["xf"], to=TensorProto.FLOAT),
        n("Cast", ["yr"], ["yf"], to=TensorProto.FLOAT),
        n("Add", ["xf", "half"], ["xs_flat"]),
        n("Add", ["yf", "half"], ["ys_flat"]),
        n("Unsqueeze", ["xs_flat", "ax0"], ["xs_row"]),  # [1, W]
        n("Unsqueeze", ["xs_row", "ax0"], ["xs"]),  # [1, 1, W]
        n("Unsqueeze", ["ys_flat", "one_ax"], ["ys_col"]),  # [H, 1]
        n("Unsqueeze", ["ys_col", "ax0"], ["ys"]),  # [1, H, 1]
        n("Sub", ["x0", "grow"], ["gx0"]),  # [4, 1, 1]
        n("Add", ["x1", "grow"], ["gx1"]),
        n("Sub", ["y0", "grow"], ["gy0"]),
        n("Add", ["y1", "grow"], ["gy1"]),
        n("Sub", ["xs", "gx0"], ["dl"]),
        n("Sub", ["gx1", "xs"], ["dr"]),
        n("Sub", ["ys", "gy0"], ["dt"]),
        n("Sub", ["gy1", "ys"], ["db"]),
        n("Min", ["dl", "dr", "dt", "db"], ["m4"]),  # [4, H, W]
        n("Unsqueeze", ["m4", "ax0"], ["masks"]),
        n("GlobalAveragePool", ["image_embeddings"], ["gap"]),
        n("Flatten", ["gap"], ["feat"]),
        n("MatMul", ["feat", "w_iou"], ["iou_noise"]),
        n("Tanh", ["iou_noise"], ["iou_t"]),
        n("Mul", ["iou_t", "half"], ["iou_s"]),
        n("Mul", ["iou_s", "zero_f_small"], ["iou_z"]),
        n("Add", ["iou_base", "iou_z"], ["iou_predictions"]),
        n("ConstantOfShape", ["low_res_shape"], ["low_res_masks"]),
    ]
    inits += [c(np.array([1], np.int64), "one_ax"), c(np.array(0.1, np.float32), "zero_f_small")]
    f = TensorProto.FLOAT
    inputs = [
        helper.make_tensor_value_info("image_embeddings", f, [1, 256, 64, 64]),
        helper.make_tensor_value_info("point_coords", f, [1, "num_points", 2]),
        helper.make_tensor_value_info("point_labels", f, [1, "num_points"]),
        helper.make_tensor_value_info("mask_input", f, [1, 1, 256, 256]),
        helper.make_tensor_value_info("has_mask_input", f, [1]),
        helper.make_tensor_value_info("orig_im_size", f, [2]),
    ]
    outputs = [
        helper.make_tensor_value_info("masks", f, [1, 4, "H", "W"]),
        helper.make_tensor_value_info("iou_predictions", f, [1, 4]),
        helper.make_tensor_value_info("low_res_masks", f, [1, 4, 256, 256]),
    ]
    _save(helper.make_graph(nodes, "tiny_sam_decoder", inputs, outputs, inits), path)


@pytest.fixture(scope="module")
def sam_pair(tmp_path_factory):
    d = tmp_path_factory.mktemp("sam")
    rng = np.random.default_rng(0)
    build_encoder(d / "encoder.onnx", rng)
    build_decoder(d / "decoder.onnx", rng)
    return d / "encoder.onnx", d / "decoder.onnx"


def test_prompt_is_the_box_corners_scaled_to_the_longest_side_and_labelled_2_3():
    coords, labels = box_to_prompt((100, 50, 300, 200), 480, 848, 1024)
    nh, nw = resized_shape(480, 848, 1024)
    assert (nh, nw) == (580, 1024)
    np.testing.assert_allclose(
        coords[0], [[100 * 1024 / 848, 50 * 580 / 480], [300 * 1024 / 848, 200 * 580 / 480]]
    )
    np.testing.assert_array_equal(labels, [[2, 3]])


def test_encoder_input_is_resized_normalised_and_padded_and_embeddings_have_sam_shape(sam_pair):
    sam = SamModel(*sam_pair)
    image = np.full((480, 848, 3), 128, np.uint8)
    x = sam.preprocess(image)
    assert x.shape == (1, 3, 1024, 1024) and x.dtype == np.float32
    assert np.all(x[0, :, 580:, :] == 0)  # bottom padding
    np.testing.assert_allclose(
        x[0, :, 0, 0], (128 - np.array([123.675, 116.28, 103.53])) / [58.395, 57.12, 57.375], rtol=1e-5
    )
    emb = sam.encode(image)
    assert emb.shape == (1, 256, 64, 64)


@pytest.mark.parametrize("hw", [(480, 848), (360, 640), (600, 400)])
def test_box_prompt_comes_back_in_original_pixels_and_the_best_predicted_mask_is_kept(sam_pair, hw):
    sam = SamModel(*sam_pair)
    h, w = hw
    rng = np.random.default_rng(1)
    image = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    box = np.array([[40.0, 30.0, 180.0, 140.0], [w - 120.0, h - 100.0, w - 20.0, h - 10.0]])
    inst = sam.segment(image, box, ["a", "b"], np.array([0.9, 0.8]))
    assert [i.class_name for i in inst] == ["a", "b"]
    grow = GROW_PX[int(np.argmax(IOU))]  # the third mask: the box grown by 8 px
    for i, b in zip(inst, box, strict=True):
        want = (max(b[0] - grow, 0), max(b[1] - grow, 0), min(b[2] + grow, w), min(b[3] + grow, h))
        assert np.allclose(i.box, want, atol=1.01), (i.box, want)
        assert i.mask.shape == (i.box[3] - i.box[1], i.box[2] - i.box[0]) and i.mask.all()
        full, iou = sam.segment_box(b)
        assert full.shape == (h, w) and iou == pytest.approx(0.9, abs=0.06)


def test_a_decoder_without_the_official_names_is_refused_naming_them(tmp_path, sam_pair):
    encoder, _ = sam_pair
    with pytest.raises(ModelError, match="point_coords.*found inputs image"):
        SamModel(encoder, encoder)
