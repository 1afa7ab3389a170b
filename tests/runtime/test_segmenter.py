"""The ONNX segmenter: our metadata, class-map files for anyone's model, resizing, batching, every refusal.

The models are built here with ``onnx.helper``: a 1x1 convolution from the input channels to K scores,
with weights chosen so the expected labels are known exactly. No torch.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from vpr.runtime.class_map import CLASS_MAP_FORMAT, load_class_map
from vpr.runtime.classes import CLASS_IDS, CLASS_NAMES, NUM_CLASSES
from vpr.runtime.onnx_model import METADATA_KEY
from vpr.runtime.segmenter import SEGMENTER_FORMAT, Segmenter

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
H, W = 12, 16  # the test models' input size
SCALE = 1 / 255
MEAN = [0.485, 0.456, 0.406, 0.3]
STD = [0.229, 0.224, 0.225, 0.2]
MAX_DEPTH = 50.0
CAR, ROAD, BUILDING, SKY = CLASS_IDS["car"], CLASS_IDS["road"], CLASS_IDS["building"], CLASS_IDS["sky"]


def make_model(
    path: Path,
    weight: np.ndarray,
    bias: np.ndarray | None = None,
    *,
    size: tuple[int | str, int | str] = (H, W),
    batch: int | str = "batch",
    layout: str = "NCHW",
    out_layout: str = "NCHW",
    dtype: int = TensorProto.FLOAT,
    labels: bool = False,
    metadata: dict | str | None = None,
    input_name: str = "image",
    output_name: str = "logits",
    extra_input: bool = False,
) -> Path:
    """A 1x1 convolution ``scores[k] = sum_c weight[k, c] * x[c] + bias[k]`` as an ONNX file.

    ``layout``: the input's; ``dtype`` uint8 is cast to float inside; ``labels``: the model ends in ArgMax
    and gives int64 ``[B, H, W]``; ``metadata``: the ``graphvpr`` document (a dict, or raw text)."""
    k, c = weight.shape
    h, w = size
    bias = np.zeros(k, np.float32) if bias is None else bias
    nodes, x = [], input_name
    if dtype != TensorProto.FLOAT:
        nodes.append(helper.make_node("Cast", [x], ["as_float"], to=TensorProto.FLOAT))
        x = "as_float"
    if layout == "NHWC":
        nodes.append(helper.make_node("Transpose", [x], ["nchw"], perm=[0, 3, 1, 2]))
        x = "nchw"
    nodes.append(helper.make_node("Conv", [x, "w", "b"], ["scores"]))
    in_shape = [batch, c, h, w] if layout == "NCHW" else [batch, h, w, c]
    if labels:
        nodes.append(helper.make_node("ArgMax", ["scores"], [output_name], axis=1, keepdims=0))
        out = helper.make_tensor_value_info(output_name, TensorProto.INT64, [batch, h, w])
    elif out_layout == "NHWC":
        nodes.append(helper.make_node("Transpose", ["scores"], [output_name], perm=[0, 2, 3, 1]))
        out = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [batch, h, w, k])
    else:
        nodes.append(helper.make_node("Identity", ["scores"], [output_name]))
        out = helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [batch, k, h, w])
    inputs = [helper.make_tensor_value_info(input_name, dtype, in_shape)]
    if extra_input:
        inputs.append(helper.make_tensor_value_info("extra", TensorProto.FLOAT, [1]))
        nodes.append(helper.make_node("Identity", ["extra"], ["extra_out"]))
    graph = helper.make_graph(
        nodes,
        "conv",
        inputs,
        [out] + ([helper.make_tensor_value_info("extra_out", TensorProto.FLOAT, [1])] if extra_input else []),
        initializer=[
            helper.make_tensor("w", TensorProto.FLOAT, [k, c, 1, 1], np.asarray(weight, np.float32).ravel()),
            helper.make_tensor("b", TensorProto.FLOAT, [k], np.asarray(bias, np.float32)),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=9)
    if metadata is not None:
        prop = model.metadata_props.add()
        prop.key, prop.value = METADATA_KEY, metadata if isinstance(metadata, str) else json.dumps(metadata)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


def our_metadata(classes: list[int], channels: tuple[str, ...] = ("r", "g", "b"), **changes) -> dict:
    """The metadata ``vpr-export`` writes into our segmenters (``docs/segmenter.md``)."""
    n = len(channels)
    meta = {
        "format": SEGMENTER_FORMAT,
        "format_version": 1,
        "model_id": "seg-0123456789abcdef",
        "code_version": "0.1.0",
        "input": {
            "name": "image",
            "layout": "NCHW",
            "height": H,
            "width": W,
            "channels": list(channels),
            "scale": SCALE,
            "mean": MEAN[:n],
            "std": STD[:n],
            "max_depth": MAX_DEPTH,
        },
        "output": {"name": "logits", "kind": "logits"},
        "classes": classes,
        "class_names": [CLASS_NAMES[c] for c in classes],
        "metrics": {"miou": 0.5},
        "export_checks": {"max_abs_diff": 1e-6},
    }
    for key, value in changes.items():
        if isinstance(value, dict) and isinstance(meta.get(key), dict):
            meta[key] = {**meta[key], **value}
        else:
            meta[key] = value
    return meta


def write_map(path: Path, **changes) -> Path:
    """A class-map file for the NCHW float ``rgb_model`` below, with ``changes`` applied per section."""
    doc: dict = {
        "format": CLASS_MAP_FORMAT,
        "format_version": 1,
        "input": {"layout": "NCHW", "channels": ["r", "g", "b"], "scale": 1.0, "mean": [0, 0, 0], "std": [1, 1, 1]},
        "output": {"kind": "logits"},
        "classes": {"0": "road", "1": "car", "2": 2},
    }
    for key, value in changes.items():
        if value is None:
            doc.pop(key, None)
        elif isinstance(value, dict) and isinstance(doc.get(key), dict) and key != "classes":
            doc[key] = {k: v for k, v in {**doc[key], **value}.items() if v is not None}
        else:
            doc[key] = value
    path.write_text(json.dumps(doc))
    return path


def float32_formula(v: np.ndarray, c: int) -> np.ndarray:
    """The documented normalisation of colour channel ``c``, in float32, operation by operation."""
    return (v.astype(np.float32) * np.float32(SCALE) - np.float32(MEAN[c])) / np.float32(STD[c])


def depth_formula(d: np.ndarray) -> np.ndarray:
    d = np.where(np.isnan(d), 0, d).astype(np.float32)
    d = np.clip(d, np.float32(0), np.float32(MAX_DEPTH)) / np.float32(MAX_DEPTH)
    return (d - np.float32(MEAN[3])) / np.float32(STD[3])


@pytest.fixture
def rng():
    return np.random.default_rng(7)


@pytest.fixture
def rgb_model(tmp_path):
    """No metadata; scores = the r, g, b values (identity), so the label is the brightest channel."""
    return make_model(tmp_path / "rgb.onnx", np.eye(3))


# ---------------------------------------------------------------------------------------------------
# Our metadata


@pytest.mark.parametrize("channel", [0, 1, 2])
def test_our_normalisation_on_literal_pixels(tmp_path, rng, channel):
    # scores: [x_c, t] with t the normalised value of pixel value 100.5: pixels above 100 are car,
    # the rest road. A wrong scale, mean, std, or channel order moves that boundary.
    t = (100.5 * SCALE - MEAN[channel]) / STD[channel]
    weight = np.zeros((2, 3))
    weight[0, channel] = 1
    model = make_model(tmp_path / "m.onnx", weight, np.array([0, t]), metadata=our_metadata([CAR, ROAD]))
    seg = Segmenter(model, threads=1)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rgb[0, :6, channel] = [0, 99, 100, 101, 102, 255]
    labels = seg.segment(rgb)
    assert labels.shape == (H, W) and labels.dtype == np.uint8
    np.testing.assert_array_equal(labels, np.where(rgb[..., channel] > 100, CAR, ROAD))
    x = seg.preprocess([rgb])
    assert x.shape == (1, 3, H, W) and x.dtype == np.float32
    for c in range(3):
        np.testing.assert_array_equal(x[0, c], float32_formula(rgb[..., c], c))
        np.testing.assert_allclose(x[0, c], (rgb[..., c] / 255 - MEAN[c]) / STD[c], rtol=1e-6, atol=1e-6)


def test_depth_channel_nan_and_negative_are_zero_and_far_is_clipped(tmp_path, rng):
    # scores: [x_depth, t] with t the normalised value of 10 m: car beyond 10 m, road nearer or invalid.
    t = (10 / MAX_DEPTH - MEAN[3]) / STD[3]
    model = make_model(
        tmp_path / "rgbd.onnx",
        np.array([[0, 0, 0, 1], [0, 0, 0, 0]]),
        np.array([0, t]),
        metadata=our_metadata([CAR, ROAD], channels=("r", "g", "b", "depth")),
    )
    seg = Segmenter(model)
    assert seg.uses_depth and seg.info.uses_depth
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0, 30, (H, W)).astype(np.float32)
    literal = [np.nan, -3.0, 0.0, 9.0, 11.0, 49.0, 50.0, 80.0, np.inf, -np.inf]
    depth[0, : len(literal)] = literal
    labels = seg.segment(rgb, depth)
    valid = np.nan_to_num(depth, nan=0.0)
    np.testing.assert_array_equal(labels, np.where(valid > 10, CAR, ROAD))
    assert list(labels[0, : len(literal)]) == [ROAD, ROAD, ROAD, ROAD, CAR, CAR, CAR, CAR, CAR, ROAD]
    x = seg.preprocess([rgb], [depth])
    assert x.shape == (1, 4, H, W)
    np.testing.assert_array_equal(x[0, 3], depth_formula(depth))
    np.testing.assert_allclose(x[0, 3, 0, :3], [-MEAN[3] / STD[3]] * 3, rtol=1e-6)  # NaN, -3, 0 -> 0 m
    np.testing.assert_allclose(x[0, 3, 0, 6:9], [(1 - MEAN[3]) / STD[3]] * 3, rtol=1e-6)  # 50, 80, inf -> 50 m
    with pytest.raises(ValueError, match="model needs depth"):
        seg.segment(rgb)


def test_info_of_our_model(tmp_path):
    classes = list(range(NUM_CLASSES))
    model = make_model(tmp_path / "m.onnx", np.zeros((NUM_CLASSES, 3)), metadata=our_metadata(classes))
    info = Segmenter(model).info
    assert info.model_id == "seg-0123456789abcdef" and info.source == "metadata" and info.class_map is None
    assert info.code_version == "0.1.0" and info.raw["metrics"] == {"miou": 0.5}
    assert info.input.channels == ("r", "g", "b") and (info.input.height, info.input.width) == (H, W)
    assert info.input.batch is None and info.output.num_outputs == NUM_CLASSES and not info.uses_depth
    assert info.lookup.dtype == np.uint8 and list(info.lookup) == classes and info.class_names == CLASS_NAMES
    with pytest.raises(ValueError, match="read-only"):
        info.lookup[0] = 3


def test_a_depth_given_to_an_rgb_model_is_ignored(tmp_path, rng):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata=our_metadata([ROAD, CAR, SKY]))
    seg = Segmenter(model)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(seg.segment(rgb, np.full((H, W), np.nan, np.float32)), seg.segment(rgb))


# ---------------------------------------------------------------------------------------------------
# Resizing


def test_larger_frames_are_shrunk_to_the_model_and_labels_come_back_at_frame_size(tmp_path, rng):
    model = make_model(
        tmp_path / "m.onnx",
        np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]),
        metadata=our_metadata([ROAD, CAR, BUILDING, SKY], channels=("r", "g", "b", "depth")),
    )
    seg = Segmenter(model)
    assert seg.size == (W, H)
    small = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rgb = np.kron(small, np.ones((2, 2, 1), np.uint8))  # 2x2 blocks: INTER_AREA gives each block's value
    block_depth = rng.uniform(1, 40, (H, W)).astype(np.float32)
    depth = np.kron(block_depth, np.ones((2, 2), np.float32))
    depth[1::2, 1::2] = np.nan  # one invalid pixel per block: nearest neighbour never mixes it in
    labels = seg.segment(rgb, depth)
    assert labels.shape == (2 * H, 2 * W)
    at_model_size = seg.segment(small, block_depth)
    np.testing.assert_array_equal(labels, np.kron(at_model_size, np.ones((2, 2), np.uint8)))
    x = seg.preprocess([rgb], [depth])
    for c in range(3):
        np.testing.assert_array_equal(x[0, c], float32_formula(small[..., c], c))
    np.testing.assert_array_equal(x[0, 3], depth_formula(block_depth))


def test_smaller_frames_are_enlarged_and_labels_come_back_at_frame_size(tmp_path):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata=our_metadata([ROAD, CAR, BUILDING]))
    seg = Segmenter(model)
    rgb = np.zeros((6, 8, 3), np.uint8)
    rgb[:, :4, 0] = 255  # left half red, right half green
    rgb[:, 4:, 1] = 255
    labels = seg.segment(rgb)
    assert labels.shape == (6, 8)
    assert (labels[:, :3] == ROAD).all() and (labels[:, 5:] == CAR).all()
    odd = np.zeros((5, 40, 3), np.uint8)  # taller model, narrower frame: mixed scaling, any size back
    odd[..., 2] = 255
    assert (seg.segment(odd) == BUILDING).all() and seg.segment(odd).shape == (5, 40)


# ---------------------------------------------------------------------------------------------------
# Anyone's model with a class-map file


def test_nhwc_bgr_uint8_model_with_labels_output(tmp_path):
    # Scores: identity on the model's b, g, r channels, plus a fourth that wins only on bright white
    # (b + g + r - 400 > 255) and is not in the class map's table at all.
    weight = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1]])
    model = make_model(
        tmp_path / "u8.onnx", weight, np.array([0, 0, 0, -400]), layout="NHWC", dtype=TensorProto.UINT8, labels=True
    )
    cmap = tmp_path / "map.json"
    cmap.write_text(
        json.dumps(
            {
                "format": CLASS_MAP_FORMAT,
                "format_version": 1,
                "description": "a test model",
                "input": {"layout": "NHWC", "channels": ["b", "g", "r"], "dtype": "uint8"},
                "output": {"kind": "labels"},
                "classes": {"0": "road", "2": "building"},  # 1 (green) unlisted: void; 3: past the table
            }
        )
    )
    seg = Segmenter(model, class_map=cmap)
    assert seg.info.input.layout == "NHWC" and seg.info.input.dtype == "uint8" and seg.info.output.kind == "labels"
    assert seg.info.source == f"class map {cmap}" and seg.info.raw is None
    assert seg.model_id.startswith("map-") and len(seg.model_id) == 20
    rgb = np.zeros((H, W, 3), np.uint8)
    rgb[:3, :, 0] = 255  # red -> model channel 2 -> building
    rgb[3:6, :, 1] = 255  # green -> model channel 1 -> unlisted -> void
    rgb[6:9, :, 2] = 255  # blue -> model channel 0 -> road
    rgb[9:, :] = 255  # white -> index 3 -> void
    labels = seg.segment(rgb)
    expected = np.repeat([BUILDING, 0, ROAD, 0], 3)[:, None].repeat(W, axis=1)
    np.testing.assert_array_equal(labels, expected)
    x = seg.preprocess([rgb])
    assert x.dtype == np.uint8 and x.shape == (1, H, W, 3)
    np.testing.assert_array_equal(x[0], rgb[..., ::-1])


def test_nchw_float_model_with_logits_fixed_batch_and_sizes_from_the_model(tmp_path, rgb_model, rng):
    weight = np.vstack([np.eye(3), np.zeros((1, 3))])
    model = make_model(tmp_path / "fixed.onnx", weight, np.array([0, 0, 0, 0.5]), batch=1)
    cmap = write_map(tmp_path / "map.json", classes={"0": "road", "1": "car", "2": 2})  # 3 unlisted -> void
    seg = Segmenter(model, class_map=cmap)
    assert seg.info.input.batch == 1 and (seg.info.input.height, seg.info.input.width) == (H, W)
    assert seg.info.input.dtype == "float32" and list(seg.info.lookup) == [ROAD, CAR, BUILDING, 0]
    rgbs = [rng.integers(0, 2, (H, W, 3), dtype=np.uint8) for _ in range(3)]  # 0/1 values vs. the 0.5 bias
    many = seg.segment_batch(rgbs)
    for rgb, labels in zip(rgbs, many, strict=True):
        scores = np.concatenate([rgb.astype(np.float32), np.full((H, W, 1), 0.5, np.float32)], axis=2)
        np.testing.assert_array_equal(labels, seg.info.lookup[np.argmax(scores, axis=2)])
        np.testing.assert_array_equal(labels, seg.segment(rgb))
    assert (many[0] == 0).any()  # somewhere the unlisted channel won


def test_nhwc_logits_output(tmp_path, rng):
    model = make_model(tmp_path / "nhwc.onnx", np.eye(3), layout="NHWC", out_layout="NHWC")
    cmap = write_map(tmp_path / "map.json", input={"layout": "NHWC"})
    seg = Segmenter(model, class_map=cmap)
    assert seg.info.output.layout == "NHWC" and seg.info.output.num_outputs == 3
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    np.testing.assert_array_equal(seg.segment(rgb), np.array([ROAD, CAR, BUILDING], np.uint8)[np.argmax(rgb, axis=2)])


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_any_channel_order_with_depth_in_either_layout(tmp_path, rng, layout):
    channels = ["depth", "b", "r", "g"]
    model = make_model(tmp_path / "m.onnx", np.eye(3, 4), layout=layout, out_layout=layout)
    mean, std = [0.3, 0.406, 0.485, 0.456], [0.2, 0.225, 0.229, 0.224]
    cmap = write_map(
        tmp_path / "map.json",
        input={"layout": layout, "channels": channels, "scale": SCALE, "mean": mean, "std": std, "max_depth": 50},
    )
    seg = Segmenter(model, class_map=cmap)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)[:, ::-1]  # a view with a negative stride
    depth = rng.uniform(-5, 70, (H, W)).astype(np.float32)
    depth[::2, ::3] = np.nan
    x = seg.preprocess([rgb], [depth])[0]
    x = x if layout == "NCHW" else x.transpose(2, 0, 1)
    np.testing.assert_array_equal(x[0], depth_formula(depth))
    for j, c in ((1, 2), (2, 0), (3, 1)):  # model channel j holds colour c
        expected = (rgb[..., c].astype(np.float32) * np.float32(SCALE) - np.float32(mean[j])) / np.float32(std[j])
        np.testing.assert_array_equal(x[j], expected)
    assert seg.segment(rgb, depth).shape == (H, W)


@pytest.mark.parametrize("layout", ["NCHW", "NHWC"])
def test_uint8_inputs_get_the_raw_bytes_in_the_models_order(tmp_path, rng, layout):
    model = make_model(tmp_path / "m.onnx", np.eye(3), layout=layout, out_layout=layout, dtype=TensorProto.UINT8)
    base = {"layout": layout, "channels": ["g", "b", "r"], "scale": None, "mean": None, "std": None}
    seg = Segmenter(model, class_map=write_map(tmp_path / "map.json", input=base))
    assert seg.info.input.dtype == "uint8"  # from the model
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    x = seg.preprocess([rgb])[0]
    x = x if layout == "NCHW" else x.transpose(2, 0, 1)
    np.testing.assert_array_equal(x, rgb[..., [1, 2, 0]].transpose(2, 0, 1))
    lookup = np.array([ROAD, CAR, BUILDING], np.uint8)  # model channels g, b, r
    np.testing.assert_array_equal(seg.segment(rgb), lookup[np.argmax(rgb[..., [1, 2, 0]], axis=2)])


def test_a_class_map_overrides_the_metadata(tmp_path, rng):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata=our_metadata([ROAD, CAR, BUILDING]))
    cmap = write_map(tmp_path / "map.json", classes={"0": "sky", "1": "sky", "2": "pole"})
    seg = Segmenter(model, class_map=cmap)
    assert seg.info.source.startswith("class map") and seg.info.raw["model_id"] == "seg-0123456789abcdef"
    assert seg.model_id.startswith("map-") and seg.info.code_version == "0.1.0"
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    expected = np.array([SKY, SKY, CLASS_IDS["pole"]], np.uint8)[np.argmax(rgb, axis=2)]
    np.testing.assert_array_equal(seg.segment(rgb), expected)
    assert Segmenter(model, class_map=json.loads(cmap.read_text())).model_id == seg.model_id  # dict form


def test_a_model_with_free_spatial_size_takes_it_from_the_map(tmp_path, rng):
    model = make_model(tmp_path / "free.onnx", np.eye(3), size=("h", "w"))
    with pytest.raises(ValueError, match=r"input\.height is missing.*does not fix it"):
        Segmenter(model, class_map=write_map(tmp_path / "a.json"))
    seg = Segmenter(model, class_map=write_map(tmp_path / "b.json", input={"height": 6, "width": 8}))
    assert seg.size == (8, 6)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    assert seg.segment(rgb).shape == (H, W)


def test_the_documented_cityscapes_example_runs(tmp_path):
    text = (REPO / "docs" / "segmenter.md").read_text()
    block = re.search(r"<!-- example class map -->\s*```json\n(.*?)```", text, re.S)
    assert block, "docs/segmenter.md lost its worked class-map example"
    cmap = tmp_path / "cityscapes.json"
    cmap.write_text(block.group(1))
    doc, _ = load_class_map(cmap)
    names = ["road", "sidewalk", "building", "wall", "fence", "pole", "traffic_light", "traffic_sign"]
    names += ["vegetation", "terrain", "sky", "pedestrian", "pedestrian", "car", "car", "car", "void"]
    names += ["bicycle", "bicycle"]  # Cityscapes train ids 0..18; train (16) is left out: void
    assert [doc["classes"].get(str(i), "void") for i in range(19)] == names
    # A 19-class stand-in: score_i = -(x - c_i)^2 + x^2 = 2 c_i x - c_i^2 with c_i the normalised red of
    # pixel value 10 i, so train id i wins exactly where red is 10 i.
    spec = doc["input"]
    c = (np.arange(19) * 10.0 * spec["scale"] - spec["mean"][0]) / spec["std"][0]
    weight = np.zeros((19, 3))
    weight[:, 0] = 2 * c
    model = make_model(tmp_path / "cs.onnx", weight, -(c**2), size=(24, 32))
    seg = Segmenter(model, class_map=cmap)
    assert seg.size == (32, 24) and seg.info.class_names == tuple(names)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = (np.arange(48 * 64) // 2 % 19 * 10).reshape(48, 64)  # pairs of columns: 2x2 blocks shrink exactly
    rgb[1::2] = rgb[::2]
    ids = np.array([CLASS_IDS[n] for n in names], np.uint8)
    np.testing.assert_array_equal(seg.segment(rgb), ids[rgb[..., 0] // 10])


# ---------------------------------------------------------------------------------------------------
# Batches


def test_batch_equals_singles(tmp_path, rng):
    classes = list(range(NUM_CLASSES))
    model = make_model(
        tmp_path / "m.onnx",
        rng.standard_normal((NUM_CLASSES, 4)),
        rng.standard_normal(NUM_CLASSES),
        metadata=our_metadata(classes, channels=("r", "g", "b", "depth")),
    )
    seg = Segmenter(model)
    sizes = [(H, W), (2 * H, 2 * W), (7, 9), (H, W), (30, 20)]
    rgbs = [rng.integers(0, 256, (*s, 3), dtype=np.uint8) for s in sizes]
    depths = [rng.uniform(-1, 60, s).astype(np.float32) for s in sizes]
    many = seg.segment_batch(rgbs, depths, batch_size=2)
    assert [m.shape for m in many] == sizes
    for rgb, depth, labels in zip(rgbs, depths, many, strict=True):
        np.testing.assert_array_equal(labels, seg.segment(rgb, depth))
    assert len({int(v) for m in many for v in np.unique(m)}) > 3
    assert seg.segment_batch([]) == []


def test_argmax_matches_numpy_with_ties_and_many_classes(tmp_path, rng):
    from vpr.runtime.segmenter import _argmax_lookup

    for k in (1, 2, 18, 300):
        scores = rng.standard_normal((k, 5, 7)).astype(np.float32)
        scores[k // 2, :2] = scores[0, :2]  # ties: the first maximum wins, as np.argmax's
        scores = np.round(scores, 1)
        lookup = rng.integers(0, NUM_CLASSES, k).astype(np.uint8)
        np.testing.assert_array_equal(_argmax_lookup(scores, lookup), lookup[np.argmax(scores, axis=0)])


# ---------------------------------------------------------------------------------------------------
# Refusals


def test_missing_and_corrupt_model_files(tmp_path, rgb_model):
    with pytest.raises(FileNotFoundError, match="segmenter model file not found"):
        Segmenter(tmp_path / "none.onnx")
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model at all")
    with pytest.raises(ValueError, match=r"junk\.onnx is not a readable ONNX model"):
        Segmenter(junk)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(rgb_model.read_bytes()[:40])
    with pytest.raises(ValueError, match=r"cut\.onnx is not a readable ONNX model"):
        Segmenter(cut)
    with pytest.raises(FileNotFoundError, match="class-map file not found"):
        Segmenter(rgb_model, class_map=tmp_path / "none.json")


def test_a_model_with_neither_metadata_nor_map_is_refused(rgb_model):
    with pytest.raises(ValueError, match=r"no graphvpr segmenter metadata.*class-map file.*docs/segmenter\.md"):
        Segmenter(rgb_model)


def test_bad_json_in_the_class_map(tmp_path, rgb_model):
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "graphvpr-segmenter-map",')
    with pytest.raises(ValueError, match=r"bad\.json is not a valid JSON class-map file"):
        Segmenter(rgb_model, class_map=bad)
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="holds a JSON object"):
        Segmenter(rgb_model, class_map=bad)


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "graphvpr-onnx"}, r"format is \"graphvpr-onnx\", expected 'graphvpr-segmenter-map'"),
        ({"format_version": 2}, "format_version is 2; this runtime reads 1"),
        ({"colours": 3}, r"unknown field\(s\) colours"),
        ({"input": {"chanels": ["r", "g", "b"]}}, r"input\.chanels; input takes channels"),
        ({"output": {"knd": "logits"}}, r"output\.knd"),
        (
            {"classes": {"0": "trafic light"}},
            r"'trafic light', not one of our class names \(did you mean 'traffic_light'",
        ),
        ({"classes": {"0": "cat"}}, "valid: void, sky, building, road"),
        ({"classes": {"0": 18}}, "class names or ids 0..17"),
        ({"classes": {"0": True}}, "class names or ids 0..17"),
        ({"classes": {"road": 3}}, "'road' is not a model output index"),
        ({"classes": {"-1": 3}}, "not a model output index"),
        ({"classes": {}}, "classes is empty"),
        ({"classes": ["road"]}, "'classes' must be a JSON object"),
        ({"classes": {"5": "road"}}, "lists output index 5, but .* has 3 channels"),
        ({"input": None}, "'input' must be a JSON object"),
        ({"input": {"layout": "CHW"}}, r"input\.layout is \"CHW\"; valid: 'NCHW', 'NHWC'"),
        ({"input": {"layout": None}}, r"input\.layout is missing"),
        ({"input": {"channels": ["r", "g"]}}, r"input\.channels is \[\"r\", \"g\"\]"),
        ({"input": {"channels": ["r", "g", "b", "ir"]}}, r"input\.channels"),
        ({"input": {"dtype": "float16"}}, r"input\.dtype is \"float16\"; valid: 'float32', 'uint8'"),
        ({"input": {"dtype": "uint8"}}, r"input\.dtype is 'uint8', but .* is tensor\(float\)"),
        ({"input": {"mean": [0, 0]}}, r"input\.mean must be a list of 3 numbers"),
        ({"input": {"std": [1, 0, 1]}}, r"input\.std must be a list of 3 positive numbers"),
        ({"input": {"scale": None}}, r"input\.scale missing: a float32 input is normalised"),
        ({"input": {"scale": "1/255"}}, r"input\.scale must be a positive number"),
        ({"input": {"height": 10}}, r"input\.height is 10, but .* is \[\?, 3, 12, 16\]"),
        ({"input": {"width": 0}}, r"input\.width must be a positive integer"),
        ({"input": {"layout": "NHWC"}}, r"lists 3 channels .* with 16 channels in NHWC layout"),
        ({"input": {"channels": ["r", "g", "b", "depth"], "mean": [0] * 4, "std": [1] * 4}}, r"input\.max_depth"),
        (
            {"input": {"channels": ["r", "g", "b", "depth"], "mean": [0] * 4, "std": [1] * 4, "max_depth": 50}},
            r"lists 4 channels .* with 3 channels",
        ),
        ({"input": {"name": "img"}}, r"input\.name is \"img\", but .* has inputs \['image'\]"),
        ({"output": {"name": "out"}}, r"output\.name is \"out\", but .* has outputs \['logits'\]"),
        ({"output": {"kind": "labels"}}, "needs an integer output, but .* is tensor\\(float\\): use kind 'logits'"),
        ({"output": {"kind": "probabilities"}}, "valid: 'logits', 'labels'"),
        ({"output": {"layout": "HWC"}}, r"output\.layout is \"HWC\""),
    ],
)
def test_every_class_map_field_is_checked(tmp_path, rgb_model, changes, message):
    cmap = write_map(tmp_path / "map.json", **changes)
    with pytest.raises(ValueError, match=message) as err:
        Segmenter(rgb_model, class_map=cmap)
    assert str(cmap) in str(err.value) or "rgb.onnx" in str(err.value)


def test_uint8_and_labels_specific_refusals(tmp_path):
    u8 = make_model(tmp_path / "u8.onnx", np.eye(3), dtype=TensorProto.UINT8, labels=True)
    base = {"input": {"dtype": "uint8", "scale": None, "mean": None, "std": None}, "output": {"kind": "labels"}}
    assert Segmenter(u8, class_map=write_map(tmp_path / "ok.json", **base)).info.output.kind == "labels"
    cases = [
        ({"input": {**base["input"], "mean": [0, 0, 0]}}, r"input\.mean given for a uint8 input"),
        ({"output": {"kind": "logits"}}, "needs a float output, but .* is tensor\\(int64\\): use kind 'labels'"),
        ({"output": {"kind": "labels", "layout": "NCHW"}}, "output.layout applies to logits only"),
    ]
    for changes, message in cases:
        with pytest.raises(ValueError, match=message):
            Segmenter(u8, class_map=write_map(tmp_path / "bad.json", **{**base, **changes}))


def test_models_the_segmenter_cannot_feed(tmp_path):
    two = make_model(tmp_path / "two.onnx", np.eye(3), extra_input=True)
    with pytest.raises(ValueError, match=r"has 2 inputs \['image', 'extra'\]; a segmenter takes exactly one"):
        Segmenter(two, class_map=write_map(tmp_path / "map.json"))


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"format": "graphvpr-onnx"}, "not a graphvpr segmenter .* an embedder model goes to"),
        ({"format_version": 99}, "segmenter format version 99; .* upgrade graphvpr"),
        ({"model_id": None}, "no model_id"),
        ({"classes": [ROAD, CAR]}, "classes lists 2 output channels, but output 'logits' has 3"),
        ({"classes": [ROAD, CAR, 40]}, r"classes must list our class id \(0..17\)"),
        ({"class_names": ["road", "car", "sky"]}, "class_names .* disagree with this runtime's class table"),
        ({"input": {"name": "rgb"}}, r"input\.name is \"rgb\", but .* has inputs \['image'\]"),
        ({"input": {"height": 24}}, r"input\.height is 24, but .* is \[\?, 3, 12, 16\]"),
        ({"input": {"width": None}}, r"input\.width is missing"),
        ({"input": {"channels": ["r", "g", "b", "depth"]}}, "mean must be a list of 4"),
        ({"output": {"name": "scores"}}, r"output\.name is \"scores\", but .* has outputs \['logits'\]"),
        ({"output": {"name": "logits", "kind": "labels"}}, "output.kind is 'labels', which needs an integer output"),
    ],
)
def test_every_metadata_field_is_checked(tmp_path, changes, message):
    meta = our_metadata([ROAD, CAR, BUILDING])
    for key, value in changes.items():
        if value is None:
            del meta[key]
        elif isinstance(value, dict):
            meta[key] = {k: v for k, v in {**meta[key], **value}.items() if v is not None}
        else:
            meta[key] = value
    model = make_model(tmp_path / "meta.onnx", np.eye(3), metadata=meta)
    with pytest.raises(ValueError, match=message) as err:
        Segmenter(model)
    assert "meta.onnx" in str(err.value)


def test_unreadable_metadata(tmp_path):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata="{not json")
    with pytest.raises(ValueError, match=r"m\.onnx has unreadable graphvpr metadata"):
        Segmenter(model)


def test_bad_frames_are_refused(tmp_path, rng):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata=our_metadata([ROAD, CAR, BUILDING]))
    seg = Segmenter(model)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    bad_rgbs = [
        (rgb.astype(np.float32), r"\(H, W, 3\) uint8 .* shape \(12, 16, 3\) dtype float32"),
        (rgb[..., 0], r"shape \(12, 16\) dtype uint8"),
        (np.zeros((H, W, 4), np.uint8), r"shape \(12, 16, 4\)"),
        (np.zeros((0, W, 3), np.uint8), "rgb is empty"),
        ([[1, 2, 3]], "got list"),
    ]
    for bad, message in bad_rgbs:
        with pytest.raises(ValueError, match=message):
            seg.segment(bad)
    with pytest.raises(ValueError, match=r"depth must be an \(H, W\) float32 array in metres, .* float64"):
        seg.segment(rgb, np.zeros((H, W)))
    with pytest.raises(ValueError, match=r"depth \(6, 8\) and rgb \(12, 16\) differ in size"):
        seg.segment(rgb, np.zeros((6, 8), np.float32))
    with pytest.raises(ValueError, match=r"frame 1: rgb must be"):
        seg.segment_batch([rgb, rgb[..., :2]])
    with pytest.raises(ValueError, match="2 rgb images but 1 depth images"):
        seg.segment_batch([rgb, rgb], [None])
    with pytest.raises(ValueError, match="threads must be None"):
        Segmenter(model, threads=0)
    with pytest.raises(ValueError, match="batch_size must be >= 1"):
        seg.segment_batch([rgb], batch_size=0)


# ---------------------------------------------------------------------------------------------------
# The lean runtime and the training side


BLOCKED = r"""
import sys
import numpy as np
from vpr.runtime.segmenter import Segmenter
seg = Segmenter(sys.argv[1])
labels = seg.segment(np.zeros((24, 32, 3), np.uint8))
print(labels.shape, "torch" in sys.modules)
"""


def test_the_segmenter_runs_without_torch(tmp_path, without_torch):
    model = make_model(tmp_path / "m.onnx", np.eye(3), metadata=our_metadata([ROAD, CAR, BUILDING]))
    assert without_torch(BLOCKED, model, timeout=120) == "(24, 32) False"


def test_the_training_sides_normalise_is_ours(tmp_path, rng):
    """``vpr.models.seg_input.network_input`` and ``Segmenter.preprocess`` agree bit for bit on random frames."""
    pytest.importorskip("torch")  # the training side imports it
    if not (REPO / "models" / "train_seg.py").is_file():
        pytest.skip("models/train_seg.py is not there yet")
    from vpr.models.seg_input import network_input

    for channels in (("r", "g", "b"), ("r", "g", "b", "depth")):
        meta = our_metadata([ROAD, CAR, BUILDING], channels=channels)
        model = make_model(tmp_path / f"m{len(channels)}.onnx", np.eye(3, len(channels)), metadata=meta)
        seg = Segmenter(model)
        rgbs = list(rng.integers(0, 256, (3, H, W, 3), dtype=np.uint8))
        depths = list(rng.uniform(-5, 80, (3, H, W)).astype(np.float32))
        for d in depths:
            d[::3, ::4] = np.nan
            d[1, :3] = [np.inf, -np.inf, 0.0]
        ours = seg.preprocess(rgbs, depths)
        for b, (rgb, depth) in enumerate(zip(rgbs, depths, strict=True)):
            np.testing.assert_array_equal(network_input(rgb, depth, meta["input"]), ours[b])
