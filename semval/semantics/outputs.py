"""Per-image outputs, written so a killed job never leaves a valid-looking partial file, and
the reader every later stage uses for the label maps."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from semval.classes import UNLABELLED_ID
from semval.io import write_bytes

from .errors import SegmentationError

VIS_ALPHA = 0.5
JPEG_QUALITY = 90


def write_image_atomic(path: Path, image: np.ndarray, params: tuple[int, ...] = ()) -> None:
    """Encode by ``path``'s extension (image in OpenCV channel order) and write atomically."""
    ok, encoded = cv2.imencode(path.suffix, image, list(params))
    if not ok:
        raise SegmentationError(f"cannot encode {path}; check the output format")
    write_bytes(path, encoded.tobytes())


def colour_table(palette: np.ndarray) -> np.ndarray:
    """cv2.LUT table (256 x 1 x 3, RGB) for a label image replicated to three channels."""
    table = np.zeros((256, 1, 3), np.uint8)
    table[:len(palette), 0] = palette
    return table


def blend_labels(image_rgb: np.ndarray, labels: np.ndarray, palette: np.ndarray) -> np.ndarray:
    """Image with class colours blended in; unlabelled pixels keep the image.

    cv2.LUT on the replicated label image is several times faster than NumPy fancy
    indexing, which matters because this runs beside inference on every image.
    """
    coloured = cv2.LUT(cv2.merge([labels, labels, labels]), colour_table(palette))
    blended = cv2.addWeighted(image_rgb, 1.0 - VIS_ALPHA, coloured, VIS_ALPHA, 0.0)
    unlabelled = labels == UNLABELLED_ID
    if unlabelled.any():
        blended[unlabelled] = image_rgb[unlabelled]
    return blended


def write_outputs(out_dir: Path, stem: str, image_rgb: np.ndarray, labels: np.ndarray,
                  confidence: np.ndarray | None, palette: np.ndarray) -> np.ndarray:
    """labels/{stem}.png, confidence/{stem}.png (when given) and labels_vis/{stem}.jpg.

    Returns the image's class fractions, so all per-image work after inference happens
    on the caller's I/O thread.
    """
    write_image_atomic(out_dir / "labels" / f"{stem}.png", labels)
    if confidence is not None:
        write_image_atomic(out_dir / "confidence" / f"{stem}.png", confidence)
    vis = cv2.cvtColor(blend_labels(image_rgb, labels, palette), cv2.COLOR_RGB2BGR)
    write_image_atomic(out_dir / "labels_vis" / f"{stem}.jpg", vis, (cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY))
    return class_fractions(labels, len(palette))


def class_fractions(labels: np.ndarray, num_classes: int) -> np.ndarray:
    """Fraction of the image's pixels per class id (unlabelled pixels count in the total only)."""
    counts = np.bincount(labels.ravel(), minlength=256)[:num_classes]
    return counts / labels.size


def label_loader(labels_dir: Path) -> Callable[[str], np.ndarray]:
    """Image name -> label map read from ``{labels_dir}/{image_stem}.png`` as stored (uint8 ids)."""
    labels_dir = Path(labels_dir)

    def load(image_name: str) -> np.ndarray:
        path = labels_dir / f"{Path(image_name).with_suffix('').as_posix()}.png"
        label_map = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if label_map is None:
            raise SegmentationError(f"{path}: label image missing or unreadable; run the segmentation stage")
        if label_map.ndim != 2:
            raise SegmentationError(f"{path}: label image must have one channel of class ids, not {label_map.shape}")
        return label_map

    return load

