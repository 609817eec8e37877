"""Ground-truth cameras: a COLMAP model, or Strecha ``*.camera`` files converted to one."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from semval.io import InputError

STRECHA_SUFFIX = ".camera"


def read_strecha_cameras(folder: Path) -> pycolmap.Reconstruction:
    """Strecha's ``NNNN.jpg.camera`` files (K, distortion, R, C, size) as a COLMAP model.

    The projection is ``K R^T [I | -C]``: world-to-camera rotation ``R^T``, translation
    ``-R^T C``. Each image gets its own PINHOLE camera (the files give one K each).
    """
    files = sorted(Path(folder).glob(f"*{STRECHA_SUFFIX}"))
    rec = pycolmap.Reconstruction()
    for image_id, path in enumerate(files, start=1):
        values = np.array(path.read_text().split(), dtype=float)
        if values.size != 9 + 3 + 9 + 3 + 2:
            raise InputError(f"{path}: not a Strecha camera file (K, distortion, R, C, width height)")
        K = values[:9].reshape(3, 3)
        R = values[12:21].reshape(3, 3)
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


def load_ground_truth(path: Path) -> pycolmap.Reconstruction:
    """A scene's ``ground_truth``: a COLMAP model folder (binary or text) or Strecha cameras."""
    path = Path(path)
    if not path.is_dir():
        raise InputError(f"{path}: ground truth not found; fix the scene's `ground_truth:` path")
    if any(path.glob(f"*{STRECHA_SUFFIX}")):
        return read_strecha_cameras(path)
    if not ((path / "images.bin").exists() or (path / "images.txt").exists()):
        raise InputError(f"{path}: neither a COLMAP model (images.bin/images.txt) nor Strecha "
                         "*.camera files; point `ground_truth:` at one")
    return pycolmap.Reconstruction(str(path))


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
