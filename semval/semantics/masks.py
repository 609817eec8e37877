"""Importing label maps the user already has (e.g. the synthetic scene's ground truth)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

from semval.classes import UNLABELLED_ID

from .errors import SegmentationError
from .inference import Prediction

_UNKNOWN = -1


class MaskImporter:
    """Reads ``<masks>/<image stem>.png`` (single channel, uint8 or uint16 ids) and maps its ids.

    Without ``mapping`` the PNG already holds ids of ``classes``. With it, every id present
    must be a key (ids are mapped, never passed through, so a partial mapping cannot
    silently mislabel). ``UNLABELLED_ID`` (255) is always allowed and stays unlabelled.
    """

    def __init__(self, masks_dir: Path, classes: tuple[str, ...], mapping: Mapping[int, int] | None = None):
        if not masks_dir.is_dir():
            raise SegmentationError(f"mask directory {masks_dir} does not exist; fix segmentation.masks")
        self.masks_dir = masks_dir
        self.classes = classes
        self.lookup = self._lookup_table(classes, mapping)

    @staticmethod
    def _lookup_table(classes: tuple[str, ...], mapping: Mapping[int, int] | None) -> np.ndarray:
        lookup = np.full(1 << 16, _UNKNOWN, np.int32)
        lookup[UNLABELLED_ID] = UNLABELLED_ID
        if mapping is None:
            lookup[:len(classes)] = np.arange(len(classes))
            return lookup
        for source, target in mapping.items():
            source, target = int(source), int(target)
            if not 0 <= source < lookup.size:
                raise SegmentationError(f"segmentation.mapping: source id {source} is outside 0..65535")
            if not (0 <= target < len(classes) or target == UNLABELLED_ID):
                raise SegmentationError(f"segmentation.mapping: {source} -> {target}, but there are only "
                                        f"{len(classes)} classes (use 0..{len(classes) - 1} or {UNLABELLED_ID})")
            lookup[source] = target
        return lookup

    def mask_path(self, image_path: Path) -> Path:
        return self.masks_dir / f"{image_path.stem}.png"

    def load(self, image_path: Path, image_hw: tuple[int, int]) -> np.ndarray:
        """uint8 class ids for the image at ``image_path`` whose size is ``image_hw``."""
        path = self.mask_path(image_path)
        if not path.is_file():
            raise SegmentationError(f"no mask {path} for image {image_path}; add it or remove the image")
        mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if mask is None or mask.ndim != 2 or mask.dtype not in (np.uint8, np.uint16):
            raise SegmentationError(f"mask {path} is not a single-channel 8/16-bit PNG of class ids; re-export it")
        if mask.shape != tuple(image_hw):
            raise SegmentationError(f"mask {path} is {mask.shape[1]}x{mask.shape[0]} but image {image_path} is "
                                    f"{image_hw[1]}x{image_hw[0]}; export masks at the image size")
        mapped = self.lookup[mask]
        if (mapped == _UNKNOWN).any():
            unknown = np.unique(mask[mapped == _UNKNOWN])
            raise SegmentationError(f"mask {path} has unknown class ids {unknown[:10].tolist()}; "
                                    f"extend segmentation.mapping or segmentation.classes")
        return mapped.astype(np.uint8)

    def prediction(self, image_path: Path, image_hw: tuple[int, int]) -> Prediction:
        """The mask as a stage prediction: labels only, masks carry no confidence."""
        return Prediction(self.load(image_path, image_hw), None)
