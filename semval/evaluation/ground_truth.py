"""Ground-truth cameras: a COLMAP model, or Strecha ``*.camera`` files converted to one."""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from semval.io import InputError, source_fingerprint, write_text
from semval.model_files import REQUIRED_BINARY_FILES, broken_model_file, broken_text_model_file
from semval.sfm.ingest import folder_images

STRECHA_SUFFIX = ".camera"
STRECHA_VALUES = 9 + 3 + 9 + 3 + 2  # K, distortion, R, C, width height


def read_strecha_cameras(folder: Path) -> pycolmap.Reconstruction:
    """Strecha's ``NNNN.jpg.camera`` files (K, distortion, R, C, size) as a COLMAP model.

    The projection is ``K R^T [I | -C]``: world-to-camera rotation ``R^T``, translation
    ``-R^T C``. Each image gets its own PINHOLE camera (the files give one K each).
    """
    files = sorted(Path(folder).glob(f"*{STRECHA_SUFFIX}"))
    rec = pycolmap.Reconstruction()
    for image_id, path in enumerate(files, start=1):
        values = _strecha_values(path)
        K = values[:9].reshape(3, 3)
        R = values[12:21].reshape(3, 3)
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-4) and np.linalg.det(R) > 0):
            raise InputError(f"{path}: its R (numbers 13-21) is not a rotation (R R^T is not the identity "
                             "or its determinant not 1); copy the file again from the dataset")
        centre = values[21:24]
        width, height = int(values[24]), int(values[25])
        camera = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                                 params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=image_id)
        rec.add_camera_with_trivial_rig(camera)
        rotation = R.T
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation), -rotation @ centre)
        name = path.name[: -len(STRECHA_SUFFIX)]
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=image_id, image_id=image_id),
                                         pose)
    return rec


def _strecha_values(path: Path) -> np.ndarray:
    """The file's numbers; a cut or garbled file is an error naming it, not a traceback."""
    try:
        values = np.array(path.read_text().split(), dtype=float)
    except (ValueError, UnicodeDecodeError):
        values = np.array([])
    if values.size != STRECHA_VALUES or not np.isfinite(values).all() or min(values[24:]) < 1:
        raise InputError(f"{path}: not a Strecha camera file ({STRECHA_VALUES} numbers: K, distortion, R, C, "
                         "width height); copy it again from the dataset")
    return values


def _read_binary_model(path: Path) -> pycolmap.Reconstruction:
    """A binary COLMAP model, each of whose files first proves whole (semval.model_files)."""
    missing = [name for name in REQUIRED_BINARY_FILES if not (path / name).is_file()]
    if missing:
        raise InputError(f"{path / missing[0]}: missing from the COLMAP model; export the whole model")
    broken = broken_model_file(path)
    if broken is not None:
        raise InputError(f"{broken}: truncated or corrupt COLMAP model file (its bytes do not hold the "
                         "records it announces); export the model again")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises whatever its reader hits
        raise InputError(f"{path}: corrupt COLMAP model ({_first_line(err)}); export the model again") from None


def _first_line(err: Exception) -> str:
    return (str(err).strip().splitlines() or [type(err).__name__])[0]


def load_ground_truth(path: Path) -> pycolmap.Reconstruction:
    """A scene's ``ground_truth``: a COLMAP model folder (binary or text) or Strecha cameras."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: ground truth not found; fix the scene's `ground_truth:` path")
    if any(path.glob(f"*{STRECHA_SUFFIX}")):
        return read_strecha_cameras(path)
    if (path / "images.bin").exists():
        return _read_binary_model(path)
    if not (path / "images.txt").exists():
        raise InputError(f"{path}: neither a COLMAP model (images.bin/images.txt) nor Strecha "
                         "*.camera files; point `ground_truth:` at one")
    broken = broken_text_model_file(path)
    if broken is not None:
        raise InputError(f"{broken}: truncated COLMAP text model file (it holds fewer records than it "
                         "announces, or an image without its points line); export the model again")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises whatever its reader hits
        raise InputError(f"{path}: unreadable COLMAP text model ({_first_line(err)}); "
                         "export the model again") from None


def check_common_images(gt: pycolmap.Reconstruction, image_names: list[str], path: Path) -> int:
    """How many scene images the GT knows; none in common is an input error."""
    known = {image.name for image in gt.images.values()}
    common = len(known.intersection(image_names))
    if common == 0:
        example = next(iter(sorted(known)), "none")
        raise InputError(f"{path}: ground truth has no image names in common with the scene "
                         f"(e.g. '{example}' vs '{image_names[0] if image_names else 'none'}'); "
                         "it must use the scene's image file names")
    return common


def ground_truth_errors(config: Mapping[str, Any], cache: Path | None = None) -> dict[str, str]:
    """Scene -> one line, for each ``ground_truth:`` that is missing, does not read, or shares
    no image name with the scene's image folder: read when the config is loaded, so that this
    shows before any job rather than after the whole pipeline. With ``cache`` (a folder), a
    passed check is kept per fingerprint of what it read (the GT files, the folder's image
    names, the checking code), so a million-point model is read once, not on every call."""
    problems = {name: _cached_problem(scene, cache) for name, scene in sorted(config["scenes"].items())
                if "ground_truth" in scene}
    return {name: f"config error at 'scenes.{name}.ground_truth': {problem}"
            for name, problem in problems.items() if problem}


def _cached_problem(scene: Mapping[str, Any], cache: Path | None) -> str | None:
    if cache is None:
        return _ground_truth_problem(scene)
    code = [Path(__file__), Path(__file__).parents[1] / "model_files.py"]
    key = hashlib.sha1(json.dumps([
        str(scene["ground_truth"]), source_fingerprint([scene["ground_truth"]]),
        _folder_images(scene.get("images")), [hashlib.sha1(p.read_bytes()).hexdigest() for p in code]]
    ).encode()).hexdigest()
    entry = Path(cache) / f"{key}.json"
    if entry.is_file():
        return None
    problem = _ground_truth_problem(scene)
    if problem is None:  # only a passed check is kept: a failed one stops the run before it writes
        with contextlib.suppress(OSError):  # a read-only or full results folder: check again next time
            write_text(entry, json.dumps({"ground_truth": str(scene["ground_truth"]), "passed": True}))
    return problem


def _ground_truth_problem(scene: Mapping[str, Any]) -> str | None:
    path = Path(scene["ground_truth"])
    try:
        gt = load_ground_truth(path)
        # Only an image folder's names are known now: ingest names a video's frames, and the
        # score stage compares those (a synthetic scene has no `ground_truth:`).
        if names := _folder_images(scene.get("images")):
            check_common_images(gt, names, path)
    except InputError as err:
        return str(err)
    return None


def _folder_images(folder: str | None) -> list[str]:
    """The image file names in an ``images:`` folder; none for another source, or for a
    missing folder (the ingest job reports it)."""
    return [] if folder is None else [p.name for p in folder_images(Path(folder))]
