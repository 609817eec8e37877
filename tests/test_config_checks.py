"""Config checks that stop a wrong result before any job: ground truth read when the config is
loaded, scene names that would share the aggregate outputs' folders, a segmentation block with
both masks and a model, and a cut model file whose configured sha256 matches."""

from __future__ import annotations

import hashlib
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml
from conftest import ROOT
from onnx import TensorProto, helper

from semval.config import RESULTS_ENTRIES, block_defaults, config_error
from semval.evaluation.ground_truth import ground_truth_errors, load_ground_truth
from semval.io import InputError
from semval.semantics.errors import SegmentationError
from semval.semantics.inference import OnnxSegmenter
from semval.semantics.model_file import verify_model
from semval.semantics.presets import ModelEntry

SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]
RUNS = {"seeds": [0], "mappers": ["incremental"]}


def _images(folder: Path, names=("img_0.jpg", "img_1.jpg", "img_2.jpg")) -> Path:
    folder.mkdir(parents=True)
    for name in names:
        cv2.imwrite(str(folder / name), np.full((8, 8, 3), 128, np.uint8))
    return folder


def _strecha(folder: Path, names=("img_0.jpg", "img_1.jpg")) -> Path:
    folder.mkdir(parents=True)
    for name in names:
        (folder / f"{name}.camera").write_text("500 0 4\n0 500 4\n0 0 1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n0 0 0\n8 8\n")
    return folder


def _binary_model(folder: Path) -> Path:
    """A model with every binary file: a two-camera rig, frames, images with points2D, a track."""
    rec = pycolmap.Reconstruction()
    for camera_id in (1, 2):
        rec.add_camera(pycolmap.Camera(model="OPENCV" if camera_id == 1 else "SIMPLE_RADIAL", width=80, height=60,
                                       params=[90, 90, 40, 30, 0.1, 0, 0, 0] if camera_id == 1 else [90, 40, 30, 0.1],
                                       camera_id=camera_id))
    rig = pycolmap.Rig(rig_id=1)
    rig.add_ref_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 1))
    rig.add_sensor(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, 2), pycolmap.Rigid3d(pycolmap.Rotation3d(), [0.5, 0, 0]))
    rec.add_rig(rig)
    frame = pycolmap.Frame(frame_id=1, rig_id=1)
    frame.rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(), [0, 0, 1])
    for image_id in (1, 2):
        frame.add_data_id(pycolmap.data_t(pycolmap.sensor_t(pycolmap.SensorType.CAMERA, image_id), image_id))
    rec.add_frame(frame)
    for image_id in (1, 2):
        points = pycolmap.Point2DList([pycolmap.Point2D(np.array([10.0 * k, 5.0])) for k in range(3)])
        rec.add_image(pycolmap.Image(name=f"img_{image_id - 1}.jpg", camera_id=image_id, image_id=image_id,
                                     frame_id=1, points2D=points))
    track = pycolmap.Track()
    for image_id in (1, 2):
        track.add_element(image_id, 0)
    rec.add_point3D(np.array([0.0, 0.0, 5.0]), track, np.array([1, 2, 3], np.uint8))
    folder.mkdir(parents=True)
    rec.write_binary(str(folder))
    return folder


# ---- ground truth: the loaders name the broken file ------------------------------------------

@pytest.mark.parametrize("content", [b"2759.48 0 1520.69\nnot a number\n", b"\xff\xfe\x00 binary junk"])
def test_corrupt_strecha_camera_file_is_one_line_naming_it(tmp_path, content):
    folder = _strecha(tmp_path / "gt")
    (folder / "img_1.jpg.camera").write_bytes(content)
    with pytest.raises(InputError, match=r"img_1\.jpg\.camera: not a Strecha camera file .*; copy it again"):
        load_ground_truth(folder)


def test_whole_binary_models_load_with_and_without_rigs(tmp_path):
    """The length check reads COLMAP's format as pycolmap writes it (a format change fails here)."""
    model = _binary_model(tmp_path / "model")
    gt = load_ground_truth(model)
    assert gt.num_images() == 2 and gt.num_points3D() == 1 and len(gt.rigs) == 1
    for name in ("rigs.bin", "frames.bin"):  # a model from before COLMAP 3.12
        (model / name).unlink()
    assert load_ground_truth(model).num_images() == 2


@pytest.mark.parametrize("name", ["cameras.bin", "rigs.bin", "frames.bin", "images.bin", "points3D.bin"])
@pytest.mark.parametrize("cut", ["half", "last byte", "extra byte"])
def test_truncated_binary_model_file_is_one_line_naming_it(tmp_path, name, cut):
    """pycolmap raises naming no file, reads a file cut near its end as if whole, or (a count read
    past the end) loops for ever; each file's length is checked before it reads them."""
    model = _binary_model(tmp_path / "model")
    data = (model / name).read_bytes()
    (model / name).write_bytes({"half": data[: len(data) // 2], "last byte": data[:-1], "extra byte": data + b"\0"}[cut])
    with pytest.raises(InputError, match=rf"^{re.escape(str(model / name))}: truncated or corrupt COLMAP model file"):
        load_ground_truth(model)


@pytest.mark.parametrize("name", ["images.bin", "points3D.bin"])
@pytest.mark.parametrize("cut", ["half", "last byte", "extra byte"])
def test_the_bulk_observation_reader_gives_up_on_a_file_not_whole(tmp_path, name, cut):
    """The validate stage reads observations straight from the files; one cut short or too
    long is not read (None: the stage reads through pycolmap, after the file check names it)."""
    from semval.model_files import read_binary_observations

    model = _binary_model(tmp_path / "model")
    assert read_binary_observations(model) is not None
    data = (model / name).read_bytes()
    (model / name).write_bytes({"half": data[: len(data) // 2], "last byte": data[:-1], "extra byte": data + b"\0"}[cut])
    assert read_binary_observations(model) is None


def test_a_binary_model_without_its_cameras_names_the_missing_file(tmp_path):
    model = _binary_model(tmp_path / "model")
    (model / "cameras.bin").unlink()
    with pytest.raises(InputError, match=r"cameras\.bin: missing from the COLMAP model"):
        load_ground_truth(model)


# ---- ground truth: checked when the config is loaded -------------------------------------------

def test_ground_truth_is_checked_when_the_config_is_loaded(tmp_path):
    images = _images(tmp_path / "images")
    corrupt = _strecha(tmp_path / "corrupt")
    (corrupt / "img_0.jpg.camera").write_text("1 2 3\n")
    scenes = {
        "good": {"images": str(images), "ground_truth": str(_strecha(tmp_path / "good"))},
        "missing": {"images": str(images), "ground_truth": str(tmp_path / "nowhere")},
        "corrupt": {"images": str(images), "ground_truth": str(corrupt)},
        "names": {"images": str(images), "ground_truth": str(_strecha(tmp_path / "names", ["0000.jpg"]))},
        # a video's frame names are known only after ingest; a missing image folder is ingest's to report
        "video": {"video": str(tmp_path / "v.mp4"), "ground_truth": str(tmp_path / "names")},
        "no_folder": {"images": str(tmp_path / "gone"), "ground_truth": str(tmp_path / "names")},
        "no_gt": {"images": str(images)},
    }
    errors = ground_truth_errors({"scenes": scenes})
    assert sorted(errors) == ["corrupt", "missing", "names"]
    assert errors["missing"] == (f"config error at 'scenes.missing.ground_truth': {tmp_path / 'nowhere'}: "
                                 "ground truth not found; fix the scene's `ground_truth:` path")
    assert f"{corrupt / 'img_0.jpg.camera'}: not a Strecha camera file" in errors["corrupt"]
    assert "no image names in common with the scene (e.g. '0000.jpg' vs 'img_0.jpg')" in errors["names"]
    assert all("\n" not in line for line in errors.values())


def test_the_ground_truth_check_reads_each_model_once_per_fingerprint(tmp_path, monkeypatch):
    """Every snakemake call (-n and --lint too) checks the ground truth; its answers are kept
    per fingerprint of the GT files and the image names, so a model is read once."""
    import os

    import semval.evaluation.ground_truth as ground_truth_module

    images = _images(tmp_path / "images")
    good, bad = _strecha(tmp_path / "good"), _strecha(tmp_path / "bad", ["0000.jpg"])
    scenes = {"good": {"images": str(images), "ground_truth": str(good)},
              "bad": {"images": str(images), "ground_truth": str(bad)}}
    reads = []
    check = ground_truth_module._ground_truth_problem
    monkeypatch.setattr(ground_truth_module, "_ground_truth_problem", lambda scene: reads.append(scene) or check(scene))
    cache = tmp_path / "results" / ".ground-truth-checks"
    first = ground_truth_errors({"scenes": scenes}, cache=cache)
    assert sorted(first) == ["bad"] and len(reads) == 2
    # the passed check comes from the cache; a failed one is made again (the user fixes it next)
    assert ground_truth_errors({"scenes": scenes}, cache=cache) == first and len(reads) == 3
    assert reads[-1]["ground_truth"] == str(bad)
    # a changed file (or a newer copy of it) is read again
    camera = next(good.glob("*.camera"))
    os.utime(camera, ns=(camera.stat().st_atime_ns, camera.stat().st_mtime_ns + 10**9))
    assert ground_truth_errors({"scenes": scenes}, cache=cache) == first and len(reads) == 5
    camera.write_text("1 2 3\n")
    assert sorted(ground_truth_errors({"scenes": scenes}, cache=cache)) == ["bad", "good"] and len(reads) == 7
    # a read-only results folder: the check is made and nothing is kept
    assert ground_truth_errors({"scenes": scenes}, cache=tmp_path / "file-not-dir" / "x") == \
        ground_truth_errors({"scenes": scenes})


def test_a_synthetic_scene_with_a_ground_truth_is_a_config_error():
    """The workflow scores a synthetic scene against its rendered cameras: the path would be ignored."""
    problem = config_error({"scenes": {"sq": {"synthetic": {}, "ground_truth": "gt"}}})
    assert problem.startswith("config error at 'scenes.sq.ground_truth': a synthetic scene is scored")


def _write_config(workdir: Path, scenes: dict) -> Path:
    path = workdir / "config.yaml"
    path.write_text(yaml.safe_dump({"scenes": scenes, "runs": RUNS}))
    return path


def _snakemake(workdir: Path, config: Path, *extra) -> subprocess.CompletedProcess:
    return subprocess.run([*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config), "--cores", "2",
                           *extra], capture_output=True, text=True, timeout=600)


def test_missing_ground_truth_stops_the_run_before_any_job(tmp_path):
    """Not a MissingInputException (which names no key) and before any job; the check does not
    depend on which results exist, so earlier results cannot make it "Nothing to be done"."""
    images = _images(tmp_path / "images")
    config = _write_config(tmp_path, {"good": {"images": str(images)},
                                      "bad": {"images": str(images), "ground_truth": "nowhere"}})
    out = _snakemake(tmp_path, config)
    terminal = out.stdout + out.stderr
    line = "config error at 'scenes.bad.ground_truth': nowhere: ground truth not found; fix the scene's `ground_truth:` path"
    assert out.returncode != 0 and "MissingInputException" not in terminal
    assert terminal.splitlines().index(line) < terminal.splitlines().index("Building DAG of jobs...")
    assert not (tmp_path / "results").exists()


def test_with_keep_going_only_the_scene_with_bad_ground_truth_fails(tmp_path):
    images = _images(tmp_path / "images")
    config = _write_config(tmp_path, {"good": {"images": str(images)},
                                      "bad": {"images": str(images), "ground_truth": "nowhere"}})
    out = _snakemake(tmp_path, config, "-k", "--until", "ingest", "ground_truth_error")
    line = "config error at 'scenes.bad.ground_truth': nowhere: ground truth not found"
    assert out.returncode != 0
    assert any(row.startswith(f"error: {line}") for row in (out.stdout + out.stderr).splitlines())
    assert line in (tmp_path / "results" / "bad" / "logs" / "ground_truth.log").read_text()
    assert (tmp_path / "results" / "good" / "manifest.csv").exists(), "the other scene ran"


# ---- scene names and segmentation blocks ---------------------------------------------------------

@pytest.mark.parametrize("name", ["report", "logs", "benchmarks", "statistics.parquet", "Report"])
def test_scene_names_of_the_aggregate_outputs_are_a_config_error(name):
    problem = config_error({"scenes": {"ok": {"images": "x"}, name: {"images": "x"}}})
    assert problem.startswith(f"config error at 'scenes.{name}': results/{name} would be the workflow's own output")
    assert problem.endswith("; rename the scene") and "\n" not in problem


def test_reserved_scene_names_are_what_the_rules_write_under_results():
    texts = [(ROOT / "Snakefile").read_text(), *(p.read_text() for p in (ROOT / "workflow" / "rules").glob("*.smk"))]
    written = {match for text in texts for match in re.findall(r'"results/([^"{/]+)', text)}
    assert written == set(RESULTS_ENTRIES)


def test_masks_and_model_in_one_segmentation_block_is_a_config_error():
    both = {"scenes": {"s": {"images": "x", "segmentation": {"masks": "m", "model": "ade20k"}}}}
    assert config_error(both) == ("config error at 'scenes.s.segmentation': both `masks` and `model` are set, "
                                  "and masks switch the model off; keep one of them")
    with pytest.raises(ValueError, match="both `masks` and `model`"):
        block_defaults("scene", both["scenes"]["s"])
    for block in ({"masks": "m"}, {"model": "ade20k"}, {"masks": None, "model": "ade20k"}):
        assert config_error({"scenes": {"s": {"images": "x", "segmentation": block}}}) is None


@pytest.mark.parametrize("name, scene, key", [
    ("report", {"images": "x"}, "scenes.report"),
    ("s", {"images": "x", "segmentation": {"masks": "m", "model": "ade20k"}}, "scenes.s.segmentation"),
    ("sq", {"synthetic": {}, "ground_truth": "gt"}, "scenes.sq.ground_truth"),
])
def test_scene_config_errors_are_one_line_before_any_job(tmp_path, name, scene, key):
    out = _snakemake(tmp_path, _write_config(tmp_path, {name: scene}), "-n")
    lines = [row for row in (out.stdout + out.stderr).splitlines() if row.startswith(f"config error at '{key}'")]
    assert out.returncode != 0 and len(lines) == 1, out.stderr[-2000:]
    assert {p.name for p in tmp_path.iterdir()} <= {"config.yaml", ".snakemake"}


# ---- a model file that matches its sha256 but does not load ---------------------------------------

def _cut_model(tmp_path: Path) -> tuple[Path, str]:
    """A tiny ONNX network cut in half, and the sha256 of the cut file (as a user would configure it)."""
    graph = helper.make_graph([helper.make_node("Identity", ["image"], ["ids"])], "tiny",
                              [helper.make_tensor_value_info("image", TensorProto.UINT8, [1, 8, 8, 3])],
                              [helper.make_tensor_value_info("ids", TensorProto.UINT8, [1, 8, 8, 3])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    path = tmp_path / "cut.onnx"
    data = model.SerializeToString()
    path.write_bytes(data[: len(data) // 2])
    return path, hashlib.sha256(path.read_bytes()).hexdigest()


def test_a_cut_model_whose_sha256_matches_is_one_line_naming_it(tmp_path):
    import onnxruntime as ort

    from semval.semantics.model_file import open_session

    path, sha256 = _cut_model(tmp_path)
    verify_model(path, sha256)  # the configured checksum is the cut file's
    with pytest.raises(SegmentationError, match=rf"^model {re.escape(str(path))}: onnxruntime cannot load the file "
                                                r"\(.*\); download or convert it again \(docs/method.md, Segmentation\)"):
        open_session(path, ort.SessionOptions(), ["CPUExecutionProvider"])


def test_the_segmenter_reports_a_cut_model_in_one_line(tmp_path):
    path, sha256 = _cut_model(tmp_path)
    entry = ModelEntry(name="tiny", file=path.name, path=str(path), sha256=sha256, input_name="image",
                       input_size=(8, 8), classes=("a", "b"), groups={}, ids_output="ids")
    with pytest.raises(SegmentationError, match=r"cut\.onnx: onnxruntime cannot load the file"):
        OnnxSegmenter(entry)
