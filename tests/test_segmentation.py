"""Segmentation stage on tiny ONNX models built here, whose class is a known function of colour.

The tiny network labels a pixel with the class whose centre value is nearest its red
channel, so the exact expected label map is known after any resize strategy.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import onnx
import pandas as pd
import pytest
import yaml
from onnx import TensorProto, helper

import semval
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_PALETTE, class_palette
from semval.io import write_bytes, write_table
from semval.semantics import model_file
from semval.semantics.config import SegmentationConfig
from semval.semantics.errors import SegmentationError
from semval.semantics.geometry import AxisCover, canvas_size, cover_axis
from semval.semantics.inference import InferenceOptions, OnnxSegmenter, winning_score
from semval.semantics.masks import MaskImporter
from semval.semantics.merge import merge_fraction_tables
from semval.semantics.outputs import blend_labels, write_outputs
from semval.semantics.presets import PRESETS, ModelEntry, model_entry_from_config
from semval.semantics.stage import chunk_items, label_source, segment_chunk

ROOT = Path(__file__).resolve().parents[1]
NUM_CLASSES = 4
CENTRES = np.linspace(0, 255, NUM_CLASSES).astype(np.float32)  # class c <=> red channel near CENTRES[c]
CLASS_NAMES = ("dark", "dim", "bright", "white")


def build_colour_model(path: Path, size=(48, 48), layout="NHWC", dtype="uint8", scores="uint8",
                       ids=True, channels=NUM_CLASSES, mean=None, std=None, dynamic_crop=False) -> Path:
    """ONNX model: scores_c = 255 - |R - CENTRES[c]| (uint8 or float), ids = argmax.

    ``mean``/``std`` make the graph undo the normalisation the stage must apply. ``channels``
    below NUM_CLASSES gives a model whose output disagrees with a 4-class entry;
    ``dynamic_crop`` declares a size-free input and halves the scores' width, a mismatch
    only a run can reveal.
    """
    h, w = size
    channel_axis = 3 if layout == "NHWC" else 1
    input_shape = [1, h, w, 3] if layout == "NHWC" else [1, 3, h, w]
    centre_shape = [1, 1, 1, channels] if layout == "NHWC" else [1, channels, 1, 1]
    per_channel = [1, 1, 1, 3] if layout == "NHWC" else [1, 3, 1, 1]
    init = [
        helper.make_tensor("centres", TensorProto.FLOAT, centre_shape, CENTRES[:channels].tolist()),
        helper.make_tensor("full", TensorProto.FLOAT, [], [255.0]),
        helper.make_tensor("start", TensorProto.INT64, [1], [0]),
        helper.make_tensor("end", TensorProto.INT64, [1], [1]),
        helper.make_tensor("axis", TensorProto.INT64, [1], [channel_axis]),
    ]
    nodes = [helper.make_node("Cast", ["image"], ["pixels"], to=TensorProto.FLOAT)]
    if mean is not None:
        init += [helper.make_tensor("std", TensorProto.FLOAT, per_channel, list(std)),
                 helper.make_tensor("mean", TensorProto.FLOAT, per_channel, list(mean))]
        nodes += [helper.make_node("Mul", ["pixels", "std"], ["scaled"]),
                  helper.make_node("Add", ["scaled", "mean"], ["raw"])]
    else:
        nodes.append(helper.make_node("Identity", ["pixels"], ["raw"]))
    nodes += [
        helper.make_node("Slice", ["raw", "start", "end", "axis"], ["red"]),
        helper.make_node("Sub", ["red", "centres"], ["diff"]),
        helper.make_node("Abs", ["diff"], ["distance"]),
        helper.make_node("Sub", ["full", "distance"], ["closeness"]),
        helper.make_node("ArgMax", ["closeness"], ["ids"], axis=channel_axis, keepdims=0),
    ]
    score_shape = [1, h, w, channels] if layout == "NHWC" else [1, channels, h, w]
    outputs = []
    if scores == "uint8":
        nodes.append(helper.make_node("Cast", ["closeness"], ["scores"], to=TensorProto.UINT8))
        outputs.append(helper.make_tensor_value_info("scores", TensorProto.UINT8, score_shape))
    elif scores == "float":
        nodes.append(helper.make_node("Identity", ["closeness"], ["scores"]))
        outputs.append(helper.make_tensor_value_info("scores", TensorProto.FLOAT, score_shape))
    if dynamic_crop:
        nodes[-1].output[0] = "uncropped"
        init += [helper.make_tensor("half", TensorProto.INT64, [1], [w // 2]),
                 helper.make_tensor("width_axis", TensorProto.INT64, [1], [2])]
        nodes.append(helper.make_node("Slice", ["uncropped", "start", "half", "width_axis"], ["scores"]))
        input_shape = [1, "height", "width", 3]
        outputs[-1] = helper.make_tensor_value_info("scores", outputs[-1].type.tensor_type.elem_type,
                                                    [1, "height", "any", channels])
    if ids:
        outputs.append(helper.make_tensor_value_info("ids", TensorProto.INT64, [1, h, w]))
    elem = TensorProto.UINT8 if dtype == "uint8" else TensorProto.FLOAT
    graph = helper.make_graph(nodes, "colour", [helper.make_tensor_value_info("image", elem, input_shape)],
                              outputs, init)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, path)
    return path


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def colour_entry(path: Path, size=(48, 48), layout="NHWC", dtype="uint8", scores=True, ids=True,
                 mean=None, std=None) -> ModelEntry:
    return ModelEntry(name="colour", file=path.name, path=str(path), sha256=sha256(path), input_name="image",
                      input_size=size, classes=CLASS_NAMES, groups={"ground": ("dark",)}, layout=layout,
                      dtype=dtype, mean=mean, std=std, ids_output="ids" if ids else None,
                      scores_output="scores" if scores else None)


def block_image(hw=(120, 200), block=20, offset=0, seed=0) -> tuple[np.ndarray, np.ndarray]:
    """RGB image of square blocks, each a random class; red = that class's centre (+ offset)."""
    rng = np.random.default_rng(seed)
    grid = rng.integers(0, NUM_CLASSES, size=(hw[0] // block + 1, hw[1] // block + 1))
    labels = np.kron(grid, np.ones((block, block), int))[:hw[0], :hw[1]]
    image = np.zeros(hw + (3,), np.uint8)
    image[..., 0] = np.clip(CENTRES[labels] + offset, 0, 255)
    image[..., 1] = 90  # green and blue must not matter
    return image, labels


def interior(labels: np.ndarray, margin: int) -> np.ndarray:
    """Pixels at least ``margin`` away from any class border (where resampling cannot blur)."""
    kernel = np.ones((2 * margin + 1, 2 * margin + 1), np.uint8)
    borders = np.zeros(labels.shape, np.uint8)
    borders[:, 1:] |= (labels[:, 1:] != labels[:, :-1])
    borders[1:, :] |= (labels[1:, :] != labels[:-1, :])
    return cv2.dilate(borders, kernel) == 0


# ---- geometry ----------------------------------------------------------------------------
def test_canvas_sizes_per_strategy():
    assert canvas_size("stretch", (360, 480), (513, 513)) == (513, 513)
    assert canvas_size("letterbox", (360, 480), (513, 513)) == (385, 513)
    assert canvas_size("tile", (360, 480), (513, 513)) == (513, 684)
    assert canvas_size("tile", (2048, 3072), (513, 513), scale=2.0) == (1026, 1539)
    with pytest.raises(SegmentationError, match="unknown resize strategy 'crop'"):
        canvas_size("crop", (10, 10), (5, 5))


def test_cover_axis_pads_centred_and_tiles_with_overlap():
    assert cover_axis(385, 513, 0.25) == AxisCover(64, 64, (0,))
    assert cover_axis(513, 513, 0.25) == AxisCover(0, 0, (0,))
    long_axis = cover_axis(684, 513, 0.25)
    assert long_axis.starts == (0, 171)
    starts = np.array(cover_axis(1539, 513, 0.25).starts)
    assert starts[0] == 0 and starts[-1] == 1539 - 513
    assert (np.diff(starts) <= 513 * 0.75).all()


# ---- inference: exact label maps on the colour model ---------------------------------------
MODEL_VARIANTS = {
    "nhwc-uint8-scores+ids": dict(layout="NHWC", dtype="uint8", scores="uint8", ids=True),
    "nhwc-uint8-ids-only": dict(layout="NHWC", dtype="uint8", scores=None, ids=True),
    "nchw-float-scores-normalised": dict(layout="NCHW", dtype="float32", scores="float", ids=False,
                                         mean=(120.0, 110.0, 100.0), std=(60.0, 50.0, 40.0)),
}
OPTION_VARIANTS = {
    "stretch-nearest": InferenceOptions(strategy="stretch", upsample="nearest"),
    "stretch-bilinear": InferenceOptions(strategy="stretch"),
    "letterbox": InferenceOptions(strategy="letterbox"),
    "tile": InferenceOptions(strategy="tile"),
    "tile-flip-multiscale": InferenceOptions(strategy="tile", flip=True, scales=(1.0, 1.7)),
}


@pytest.fixture(scope="module")
def colour_models(tmp_path_factory) -> dict[str, ModelEntry]:
    folder = tmp_path_factory.mktemp("models")
    entries = {}
    for name, variant in MODEL_VARIANTS.items():
        path = build_colour_model(folder / f"{name}.onnx", **variant)
        entries[name] = colour_entry(path, layout=variant["layout"], dtype=variant["dtype"],
                                     scores=variant["scores"] is not None, ids=variant["ids"],
                                     mean=variant.get("mean"), std=variant.get("std"))
    return entries


@pytest.mark.parametrize("options_name", OPTION_VARIANTS)
@pytest.mark.parametrize("model_name", MODEL_VARIANTS)
def test_every_strategy_recovers_the_exact_label_map(colour_models, model_name, options_name):
    image, expected = block_image()
    options = OPTION_VARIANTS[options_name]
    prediction = OnnxSegmenter(colour_models[model_name], options).predict(image)
    assert prediction.labels.shape == image.shape[:2] and prediction.labels.dtype == np.uint8
    # Borders may move by up to one canvas pixel: one canvas pixel is image/canvas image pixels.
    canvas = canvas_size(options.strategy, image.shape[:2], (48, 48), min(options.scales))
    margin = int(np.ceil(max(image.shape[0] / canvas[0], image.shape[1] / canvas[1]))) + 1
    keep = interior(expected, margin)
    assert keep.mean() > 0.2
    np.testing.assert_array_equal(prediction.labels[keep], expected[keep])
    has_scores = colour_models[model_name].scores_output is not None
    assert (prediction.confidence is not None) == has_scores


def test_tiling_seams_are_exact_with_many_windows(colour_models):
    """Canvas 3x the network in each direction: 4x7 windows, every seam inside the image."""
    image, expected = block_image(hw=(120, 200), block=10, seed=3)
    keep = interior(expected, 1)
    for name in ("nhwc-uint8-scores+ids", "nhwc-uint8-ids-only"):
        segmenter = OnnxSegmenter(colour_models[name], InferenceOptions(strategy="tile", scales=(3.0,)))
        np.testing.assert_array_equal(segmenter.predict(image).labels[keep], expected[keep])


def test_letterbox_padding_never_leaks_into_labels(colour_models):
    """Padding is black (class 0); a white wide image must come back all class 3, edge rows included."""
    image = np.full((50, 200, 3), 255, np.uint8)
    for options in (InferenceOptions(strategy="letterbox", upsample="nearest"), InferenceOptions(strategy="letterbox")):
        labels = OnnxSegmenter(colour_models["nhwc-uint8-scores+ids"], options).predict(image).labels
        assert (labels == 3).all()


def test_confidence_is_the_winning_score(colour_models):
    image, expected = block_image(offset=10)  # every pixel 10 off its class centre
    for options in (InferenceOptions(strategy="stretch", upsample="nearest"), InferenceOptions(strategy="tile", flip=True)):
        prediction = OnnxSegmenter(colour_models["nhwc-uint8-scores+ids"], options).predict(image)
        keep = interior(expected, 4) & (expected < 3)  # class 3 is clipped at 255
        assert np.abs(prediction.confidence[keep].astype(int) - 245).max() <= 1


def test_output_shape_mismatch_names_the_model_file(tmp_path):
    three_class = build_colour_model(tmp_path / "three.onnx", channels=3)
    with pytest.raises(SegmentationError, match=r"model .*three\.onnx: output 'scores' has shape") as error:
        OnnxSegmenter(colour_entry(three_class))
    assert "\n" not in str(error.value)
    small = build_colour_model(tmp_path / "small.onnx", size=(32, 32))
    with pytest.raises(SegmentationError, match=r"small\.onnx: input 'image' has shape \(1, 32, 32, 3\)"):
        OnnxSegmenter(colour_entry(small, size=(48, 48)))


def test_output_shape_checked_at_run_time_when_declared_dynamic(tmp_path):
    path = build_colour_model(tmp_path / "dynamic.onnx", ids=False, dynamic_crop=True)
    segmenter = OnnxSegmenter(colour_entry(path, ids=False))
    with pytest.raises(SegmentationError, match=r"dynamic\.onnx: output 'scores' has shape \(1, 48, 24, 4\)"):
        segmenter.predict(np.zeros((48, 48, 3), np.uint8))


def test_entry_must_name_an_existing_input(colour_models):
    entry = colour_models["nhwc-uint8-scores+ids"]
    with pytest.raises(SegmentationError, match="no input named 'pixels'"):
        OnnxSegmenter(ModelEntry(**{**entry.__dict__, "input_name": "pixels"}))


# ---- model files ----------------------------------------------------------------------------
def test_model_lookup_order_and_missing_file(tmp_path):
    project = tmp_path / "project"
    entry = ModelEntry(**{**PRESETS["ade20k"].__dict__, "file": "net.onnx"})
    with pytest.raises(SegmentationError, match=r"not found \(tried .*shared/models/net\.onnx, .*resources/models/net\.onnx\)"):
        model_file.locate_model(entry, project)
    resources = project / "resources" / "models" / "net.onnx"
    resources.parent.mkdir(parents=True)
    resources.write_bytes(b"r")
    assert model_file.locate_model(entry, project) == resources
    shared = tmp_path / "shared" / "models" / "net.onnx"
    shared.parent.mkdir(parents=True)
    shared.write_bytes(b"s")
    assert model_file.locate_model(entry, project) == shared
    explicit = ModelEntry(**{**entry.__dict__, "path": "elsewhere/net.onnx"})
    with pytest.raises(SegmentationError, match=r"tried .*project/elsewhere/net\.onnx\)"):
        model_file.locate_model(explicit, project)


def test_checksum_mismatch_names_file_and_both_sums(tmp_path):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"not the published model")
    wrong = "0" * 64
    with pytest.raises(SegmentationError) as error:
        model_file.verify_model(path, wrong)
    message = str(error.value)
    assert str(path) in message and wrong in message and sha256(path) in message


def test_checksum_is_cached_until_the_file_changes(tmp_path, monkeypatch):
    path = tmp_path / "model.onnx"
    path.write_bytes(b"version one")
    calls = []
    real = model_file.sha256_of
    monkeypatch.setattr(model_file, "sha256_of", lambda p: calls.append(p) or real(p))
    model_file.verify_model(path, sha256(path))
    model_file.verify_model(path, sha256(path))
    assert len(calls) == 1
    good = sha256(path)
    path.write_bytes(b"version two, longer")
    with pytest.raises(SegmentationError, match="checksum mismatch"):
        model_file.verify_model(path, good)


# ---- presets, config, groups ------------------------------------------------------------------
def test_preset_class_groups_defaults():
    assert PRESETS["cityscapes"].classes == CITYSCAPES_CLASSES
    assert PRESETS["cityscapes"].groups == CITYSCAPES_GROUPS
    ade = PRESETS["ade20k"]
    assert len(ade.classes) == 32 and ade.classes[0] == "other" and ade.classes[31] == "armchair"
    assert {"wall", "building", "house", "door"} <= set(ade.groups["opaque"])
    assert {"sky", "tree", "windowpane", "plant"} <= set(ade.groups["transparent"])
    assert set(ade.groups["dynamic"]) == {"person", "car", "sky"}
    assert {"road", "sidewalk", "floor", "grass", "earth", "field"} <= set(ade.groups["ground"])
    assert not set(ade.groups["opaque"]) & set(ade.groups["transparent"])


def test_group_override_replaces_named_groups_only():
    source_config = SegmentationConfig.from_mapping({"groups": {"opaque": ["building"]}})
    groups = source_config.resolve_groups(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS)
    assert groups["opaque"] == ("building",) and groups["dynamic"] == CITYSCAPES_GROUPS["dynamic"]
    bad = SegmentationConfig.from_mapping({"groups": {"opaque": ["castle"]}})
    with pytest.raises(SegmentationError, match=r"group 'opaque' names classes \['castle'\]"):
        bad.resolve_groups(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS)


def test_model_entry_overrides_and_unknown_fields():
    entry = model_entry_from_config({"preset": "cityscapes", "path": "x.onnx", "input_size": [257, 257]})
    assert entry.path == "x.onnx" and entry.input_size == (257, 257) and entry.classes == CITYSCAPES_CLASSES
    with pytest.raises(SegmentationError, match=r"unknown field\(s\) \['colour'\]"):
        model_entry_from_config({"preset": "cityscapes", "colour": 1})
    with pytest.raises(SegmentationError, match="unknown segmentation model preset 'coco'"):
        model_entry_from_config("coco")
    with pytest.raises(SegmentationError, match="layout must be NHWC or NCHW"):
        model_entry_from_config({"preset": "ade20k", "layout": "HWC"})


def test_schema_defaults_match_the_dataclass_and_examples_validate():
    jsonschema = pytest.importorskip("jsonschema")
    schema = yaml.safe_load((ROOT / "workflow" / "schemas" / "segmentation.schema.yaml").read_text())
    defaults = {key: spec["default"] for key, spec in schema["properties"].items()}
    parsed = SegmentationConfig.from_mapping(defaults)
    assert parsed == SegmentationConfig.from_mapping({})
    examples = sorted((ROOT / "config" / "examples").glob("*.yaml"))
    assert {p.stem for p in examples} >= {"camvid", "sceaux", "strecha-herzjesu", "strecha-fountain"}
    for path in examples:
        for scene in yaml.safe_load(path.read_text())["scenes"].values():
            # a synthetic scene without a block imports its own GT labels
            block = scene.get("segmentation", {})
            jsonschema.validate(block, schema)
            SegmentationConfig.from_mapping(block)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"strategy": "tile", "colour": True}, schema)
    jsonschema.validate({"masks": "m", "mapping": {7: 0, 8: 1}}, schema)


def test_unknown_config_key_is_an_error():
    with pytest.raises(SegmentationError, match=r"unknown key\(s\) \['stratgy'\]"):
        SegmentationConfig.from_mapping({"stratgy": "tile"})


def test_palettes():
    np.testing.assert_array_equal(class_palette(CITYSCAPES_CLASSES), CITYSCAPES_PALETTE)
    ade = class_palette(PRESETS["ade20k"].classes)
    assert ade.shape == (32, 3)
    np.testing.assert_array_equal(ade, class_palette(PRESETS["ade20k"].classes))


# ---- mask import ------------------------------------------------------------------------------
def write_mask(folder: Path, stem: str, mask: np.ndarray) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{stem}.png"
    cv2.imwrite(str(path), mask)
    return path


def test_blend_mixes_class_colours_and_keeps_unlabelled_pixels():
    image = np.full((4, 6, 3), (200, 100, 0), np.uint8)
    labels = np.zeros((4, 6), np.uint8)
    labels[:, 3:] = 1
    labels[0, 0] = 255
    palette = np.array([[0, 0, 255], [255, 255, 255]], np.uint8)
    blended = blend_labels(image, labels, palette).astype(int)
    np.testing.assert_allclose(blended[1, 0], (100, 50, 128), atol=1)
    np.testing.assert_allclose(blended[1, 4], (228, 178, 128), atol=1)
    np.testing.assert_array_equal(blended[0, 0], (200, 100, 0))


def test_written_visualisation_keeps_the_image_channel_order(tmp_path):
    """The vis JPEG is the RGB blend saved for viewers: a red class must read back red."""
    for name in ("labels", "confidence", "labels_vis"):
        (tmp_path / name).mkdir()
    image = np.zeros((16, 16, 3), np.uint8)
    labels = np.zeros((16, 16), np.uint8)
    fractions = write_outputs(tmp_path, "v", image, labels, None, np.array([[255, 0, 0], [0, 0, 255]], np.uint8))
    blue, green, red = cv2.imread(str(tmp_path / "labels_vis" / "v.jpg")).reshape(-1, 3).mean(0)
    assert red > 110 and blue < 20 and green < 20
    np.testing.assert_array_equal(fractions, [1.0, 0.0])


def test_winning_score_equals_take_along_axis_for_any_memory_layout():
    rng = np.random.default_rng(3)
    scores = rng.random((5, 7, 4), dtype=np.float32)
    ids = rng.integers(0, 4, size=(5, 7))
    expected = np.take_along_axis(scores, ids[..., None], -1)[..., 0]
    np.testing.assert_array_equal(winning_score(scores, ids), expected)
    transposed = np.ascontiguousarray(scores.transpose(2, 0, 1)).transpose(1, 2, 0)  # NCHW output seen as HWC
    np.testing.assert_array_equal(winning_score(transposed, ids), expected)
    np.testing.assert_array_equal(winning_score(scores[1:4, 2:], ids[1:4, 2:]), expected[1:4, 2:])


def test_mask_import_good_and_mapped(tmp_path):
    mask = np.array([[0, 10, 255], [18, 2, 0]], np.uint8)
    write_mask(tmp_path / "m", "frame", mask)
    plain = MaskImporter(tmp_path / "m", CITYSCAPES_CLASSES)
    np.testing.assert_array_equal(plain.load(Path("images/frame.jpg"), (2, 3)), mask)
    mapped = MaskImporter(tmp_path / "m", CITYSCAPES_CLASSES, {"0": 10, 10: 0, 18: 255, 2: 2})
    np.testing.assert_array_equal(mapped.load(Path("frame.png"), (2, 3)), [[10, 0, 255], [255, 2, 10]])


def test_mask_import_errors_name_the_file(tmp_path):
    folder = tmp_path / "m"
    write_mask(folder, "small", np.zeros((4, 5), np.uint8))
    write_mask(folder, "odd", np.array([[0, 19, 40]], np.uint8))
    write_mask(folder, "colour", np.zeros((2, 3, 3), np.uint8))
    importer = MaskImporter(folder, CITYSCAPES_CLASSES)
    with pytest.raises(SegmentationError, match=r"mask .*small\.png is 5x4 but image small\.jpg is 6x4"):
        importer.load(Path("small.jpg"), (4, 6))
    with pytest.raises(SegmentationError, match=r"mask .*odd\.png has unknown class ids \[19, 40\]"):
        importer.load(Path("odd.jpg"), (1, 3))
    with pytest.raises(SegmentationError, match=r"colour\.png is not a single-channel"):
        importer.load(Path("colour.jpg"), (2, 3))
    with pytest.raises(SegmentationError, match=r"no mask .*absent\.png for image absent\.jpg"):
        importer.load(Path("absent.jpg"), (2, 3))
    partial = MaskImporter(folder, CITYSCAPES_CLASSES, {0: 0, 19: 1})
    with pytest.raises(SegmentationError, match=r"odd\.png has unknown class ids \[40\]"):
        partial.load(Path("odd.jpg"), (1, 3))
    with pytest.raises(SegmentationError, match=r"mapping: 3 -> 19, but there are only 19 classes"):
        MaskImporter(folder, CITYSCAPES_CLASSES, {3: 19})


def test_mask_chunk_writes_outputs_without_confidence(tmp_path):
    image, labels = block_image(hw=(40, 60), block=10)
    images = tmp_path / "images"
    images.mkdir()
    cv2.imwrite(str(images / "a.jpg"), image[:, :, ::-1])
    write_mask(tmp_path / "gt", "a", labels.astype(np.uint8))
    table = segment_chunk([images / "a.jpg"], tmp_path / "out",
                          {"masks": str(tmp_path / "gt"), "classes": list(CLASS_NAMES)})
    written = cv2.imread(str(tmp_path / "out" / "labels" / "a.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(written, labels)
    assert not (tmp_path / "out" / "confidence" / "a.png").exists()
    assert cv2.imread(str(tmp_path / "out" / "labels_vis" / "a.jpg")).shape == (40, 60, 3)
    np.testing.assert_allclose(table["fraction"], np.bincount(labels.ravel(), minlength=4) / labels.size)


# ---- chunk entry point, tables, atomic writes --------------------------------------------------
@pytest.fixture()
def colour_scene(tmp_path, colour_models):
    images = tmp_path / "images"
    images.mkdir()
    expected = {}
    for index, hw in enumerate([(90, 120), (64, 64), (100, 70)]):
        image, labels = block_image(hw=hw, block=16, seed=index)
        cv2.imwrite(str(images / f"img{index}.png"), image[:, :, ::-1])
        expected[f"img{index}"] = labels
    entry = colour_models["nhwc-uint8-scores+ids"]
    model = {"path": entry.path, "sha256": entry.sha256, "input_name": "image", "input_size": [48, 48],
             "classes": list(CLASS_NAMES), "ids_output": "ids", "scores_output": "scores"}
    return sorted(images.glob("*.png")), expected, {"model": model}


def test_segment_chunk_outputs_and_fraction_table(tmp_path, colour_scene):
    paths, expected, config = colour_scene
    out = tmp_path / "results" / "scene"
    table = segment_chunk(paths, out, config, threads=1)
    assert list(table.columns) == ["image_name", "class_id", "class_name", "fraction"]
    assert len(table) == len(paths) * NUM_CLASSES
    np.testing.assert_allclose(table.groupby("image_name")["fraction"].sum(), 1.0)
    for path in paths:
        labels = cv2.imread(str(out / "labels" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED)
        confidence = cv2.imread(str(out / "confidence" / f"{path.stem}.png"), cv2.IMREAD_UNCHANGED)
        vis = cv2.imread(str(out / "labels_vis" / f"{path.stem}.jpg"))
        assert labels.shape == confidence.shape == vis.shape[:2] == expected[path.stem].shape
        assert labels.dtype == confidence.dtype == np.uint8
        keep = interior(expected[path.stem], 4)
        np.testing.assert_array_equal(labels[keep], expected[path.stem][keep])
        rows = table[table["image_name"] == path.name].sort_values("class_id")
        np.testing.assert_allclose(rows["fraction"], np.bincount(labels.ravel(), minlength=NUM_CLASSES) / labels.size)
    assert not list(out.rglob(".*")), "temp files left behind"


def test_confidence_output_can_be_switched_off(tmp_path, colour_scene):
    paths, expected, config = colour_scene
    out = tmp_path / "out"
    segment_chunk(paths[:1], out, {**config, "confidence": False})
    assert not list((out / "confidence").iterdir())
    labels = cv2.imread(str(out / "labels" / f"{paths[0].stem}.png"), cv2.IMREAD_UNCHANGED)
    keep = interior(expected[paths[0].stem], 4)
    np.testing.assert_array_equal(labels[keep], expected[paths[0].stem][keep])


def test_bad_image_stops_with_one_line_and_keeps_earlier_outputs(tmp_path, colour_scene):
    paths, _, config = colour_scene
    out = tmp_path / "out"
    other = out / "labels" / "other_chunk.png"
    other.parent.mkdir(parents=True)
    other.write_bytes(b"written by another job")
    broken = paths[0].parent / "broken.png"
    broken.write_bytes(b"\x89PNG truncated")
    with pytest.raises(SegmentationError) as error:
        segment_chunk([paths[0], broken, paths[1]], out, config)
    assert str(broken) in str(error.value) and "\n" not in str(error.value)
    assert cv2.imread(str(out / "labels" / f"{paths[0].stem}.png")) is not None
    assert not (out / "labels" / f"{paths[1].stem}.png").exists()
    assert other.read_bytes() == b"written by another job"


def test_bad_mask_mid_chunk_stops_with_one_line_and_keeps_earlier_outputs(tmp_path):
    """Masks are read on the I/O thread: its error must still stop the chunk with the file's name."""
    images = tmp_path / "images"
    images.mkdir()
    paths = []
    for index in range(4):
        image, labels = block_image(hw=(40, 60), block=10, seed=index)
        paths.append(images / f"m{index}.png")
        cv2.imwrite(str(paths[-1]), image[:, :, ::-1])
        write_mask(tmp_path / "gt", f"m{index}", labels.astype(np.uint8)[: 30 if index == 2 else 40])
    with pytest.raises(SegmentationError) as error:
        segment_chunk(paths, tmp_path / "out", {"masks": str(tmp_path / "gt"), "classes": list(CLASS_NAMES)})
    assert "m2.png is 60x30 but image" in str(error.value) and "\n" not in str(error.value)
    for stem in ("m0", "m1"):
        assert cv2.imread(str(tmp_path / "out" / "labels" / f"{stem}.png")) is not None
    assert not (tmp_path / "out" / "labels" / "m2.png").exists()


def test_missing_model_error_from_config(tmp_path, colour_scene):
    paths, _, config = colour_scene
    model = {**config["model"], "path": str(tmp_path / "gone.onnx")}
    with pytest.raises(SegmentationError, match=r"model file for 'custom' not found \(tried .*gone\.onnx\)"):
        segment_chunk(paths, tmp_path / "out", {"model": model})


def test_atomic_write_keeps_old_file_when_interrupted(tmp_path, monkeypatch):
    target = tmp_path / "labels.png"
    target.write_bytes(b"old")

    def killed(*_):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_bytes(target, b"new contents")
    assert target.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [target]


def test_chunks_and_merged_tables(tmp_path):
    assert chunk_items(list("abcde"), 2) == [["a", "b"], ["c", "d"], ["e"]]
    assert chunk_items([], 50) == []
    with pytest.raises(SegmentationError, match="chunk_size must be >= 1"):
        chunk_items(["a"], 0)
    first = pd.DataFrame({"image_name": ["b", "b"], "class_id": [0, 1], "class_name": ["x", "y"], "fraction": [.5, .5]})
    second = first.assign(image_name="a")
    write_table(second, tmp_path / "chunk1.parquet")
    merged = merge_fraction_tables([first, tmp_path / "chunk1.parquet"])
    assert merged["image_name"].tolist() == ["a", "a", "b", "b"]
    with pytest.raises(SegmentationError, match=r"images \['b'\] appear in more than one chunk table"):
        merge_fraction_tables([first, first])


def test_label_source_reports_groups_for_masks(tmp_path):
    (tmp_path / "m").mkdir()
    source = label_source({"masks": str(tmp_path / "m")})
    assert source.classes == CITYSCAPES_CLASSES and source.groups == CITYSCAPES_GROUPS


def test_png_writing_survives_pycolmap_imported_after_semval(tmp_path):
    pytest.importorskip("pycolmap")
    script = (
        "import sys, numpy as np\n"
        "import semval\n"
        "import pycolmap\n"
        "from pathlib import Path\n"
        "from semval.semantics.outputs import write_image_atomic\n"
        "write_image_atomic(Path(sys.argv[1]), np.arange(64, dtype=np.uint8).reshape(8, 8))\n"
    )
    target = tmp_path / "labels.png"
    result = subprocess.run([sys.executable, "-c", script, str(target)], cwd=ROOT, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    np.testing.assert_array_equal(cv2.imread(str(target), cv2.IMREAD_UNCHANGED),
                                  np.arange(64, dtype=np.uint8).reshape(8, 8))
    assert semval.__version__


def _chunk(images, manifest, chunk, chunks, folder):
    from semval.semantics.files import SegmentFiles

    return SegmentFiles(images=images, manifest=manifest, chunk=chunk, chunks=chunks, output_dir=folder,
                        output=folder.with_suffix(".parquet"), threads=1)


def test_more_images_than_the_planned_chunks_is_one_line_naming_the_fix(tmp_path):
    """Chunks are planned from the config before ingest; a manifest that needs more (a video
    header that undercounted) fails on the last planned chunk, and a chunk past the end of a
    shorter manifest is an empty table."""
    from semval.io import InputError
    from semval.semantics.chunks import segment_stage

    images = tmp_path / "images"
    images.mkdir()
    masks = tmp_path / "masks"
    masks.mkdir()
    names = [f"{i:04d}.png" for i in range(5)]
    for name in names:
        cv2.imwrite(str(images / name), np.zeros((8, 8, 3), np.uint8))
        cv2.imwrite(str(masks / name), np.zeros((8, 8), np.uint8))
    manifest = tmp_path / "manifest.csv"
    pd.DataFrame({"name": names, "width": 8, "height": 8, "sha1": ""}).to_csv(manifest, index=False)
    seg = {"masks": str(masks), "classes": "cityscapes", "chunk_size": 2}
    with pytest.raises(InputError, match=r"5 images need 3 chunks, 2 were planned.*set max_frames"):
        segment_stage(_chunk(images, manifest, 1, 2, tmp_path / "c1"), seg)
    table = segment_stage(_chunk(images, manifest, 3, 4, tmp_path / "c3"), seg)
    assert table.empty and pd.read_parquet(tmp_path / "c3.parquet").empty
    first = segment_stage(_chunk(images, manifest, 0, 3, tmp_path / "c0"), seg)
    assert sorted(first.image_name.unique()) == names[:2]
    assert sorted(p.name for p in (tmp_path / "c0" / "labels").iterdir()) == names[:2]
