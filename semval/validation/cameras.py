"""A model's cameras as arrays: each registered image's projection centre by image id,
looked up per observation in one step, and the model's length unit (the median
camera-to-point distance) that relative tolerances are fractions of."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pycolmap

from semval.scale import median_depth


@dataclass(frozen=True)
class CameraCentres:
    """Projection centre of every registered image, by image id."""

    image_ids: np.ndarray  # (images,) int64
    centres: np.ndarray  # (images, 3) float64

    @classmethod
    def from_reconstruction(cls, rec: pycolmap.Reconstruction) -> CameraCentres:
        ids = list(rec.reg_image_ids())
        centres = [rec.image(i).projection_center() for i in ids]
        return cls(np.asarray(ids, dtype=np.int64), np.asarray(centres, dtype=np.float64).reshape(-1, 3))

    def lookup(self, image_id: np.ndarray) -> np.ndarray:
        """(N, 3) centre of each image id; an unknown id is an error (table from another model)."""
        image_id = np.asarray(image_id, dtype=np.int64)
        if len(self.image_ids) and self.image_ids.min() >= 0 and self.image_ids.max() < 8 * len(self.image_ids) + 1024:
            row_of_id = np.full(int(self.image_ids.max()) + 2, -1, dtype=np.int64)  # dense ids: a table
            row_of_id[self.image_ids] = np.arange(len(self.image_ids))
            rows = row_of_id[np.clip(image_id, 0, len(row_of_id) - 1)] if len(image_id) else image_id
            if np.any(rows < 0):
                raise ValueError("observation table refers to images that are not registered in the model")
            return self.centres[rows]
        order = np.argsort(self.image_ids)
        sorted_ids = self.image_ids[order]
        pos = np.minimum(np.searchsorted(sorted_ids, image_id), len(sorted_ids) - 1)
        if len(image_id) and (len(sorted_ids) == 0 or np.any(sorted_ids[pos] != image_id)):
            raise ValueError("observation table refers to images that are not registered in the model")
        return self.centres[order[pos]]


def as_centres(source: CameraCentres | pycolmap.Reconstruction) -> CameraCentres:
    return source if isinstance(source, CameraCentres) else CameraCentres.from_reconstruction(source)


def median_distance(obs: pd.DataFrame, centres: CameraCentres) -> float:
    """Median camera-to-point distance over the observations (the model's length unit)."""
    if len(obs) == 0:
        return 0.0
    return median_depth(obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64), centres.lookup(obs["image_id"].to_numpy()))
