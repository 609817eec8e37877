"""A model's registered cameras, read once from a reconstruction (:class:`ModelCameras`):
their ids and names, cam_from_world poses, projection centres, optical axes and intrinsics.
Every stage that needs cameras takes them from here: the registration verdict's per-image
poses, the GT comparison's table, the validators' centres by image id (and the model's
length unit, the median camera-to-point distance), the meshes' rays and the figures."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pycolmap

from semval.scale import median_depth


@dataclass(frozen=True)
class ModelCameras:
    """Every registered image of a model, in ``reg_image_ids`` order."""

    image_ids: np.ndarray  # (n,) int64
    names: tuple[str, ...]
    rotations: np.ndarray  # (n, 3, 3) cam_from_world
    translations: np.ndarray  # (n, 3) cam_from_world
    centres: np.ndarray  # (n, 3) projection centres
    views: np.ndarray  # (n, 3) optical axes in the world frame
    cameras: tuple[pycolmap.Camera, ...]  # each image's camera (intrinsics)

    @classmethod
    def of(cls, rec: pycolmap.Reconstruction) -> ModelCameras:
        images = [rec.image(i) for i in rec.reg_image_ids()]
        poses = [image.cam_from_world() for image in images]
        rotations = np.array([pose.rotation.matrix() for pose in poses], dtype=np.float64).reshape(-1, 3, 3)
        # each matrix column-major, as pycolmap hands it out (Eigen's layout): products with
        # it then round exactly as they do with pycolmap's own matrices
        rotations = np.swapaxes(np.ascontiguousarray(np.swapaxes(rotations, 1, 2)), 1, 2)
        return cls(np.array([image.image_id for image in images], dtype=np.int64),
                   tuple(image.name for image in images), rotations,
                   np.array([pose.translation for pose in poses], dtype=np.float64).reshape(-1, 3),
                   np.array([image.projection_center() for image in images], dtype=np.float64).reshape(-1, 3),
                   np.array([image.viewing_direction() for image in images], dtype=np.float64).reshape(-1, 3),
                   tuple(rec.cameras[image.camera_id] for image in images))

    @property
    def ups(self) -> np.ndarray:
        """Each image's up direction in the world (COLMAP's camera y axis points down the image)."""
        return -self.rotations[:, 1]

    def by_id(self) -> CameraCentres:
        return CameraCentres(self.image_ids, self.centres)

    def table(self) -> pd.DataFrame:
        """By image name: centre, view, up and the cam_from_world rotation (GT comparisons)."""
        return pd.DataFrame({"centre": list(self.centres), "view": list(self.views), "up": list(self.ups),
                             "cam_from_world_R": list(self.rotations)},
                            index=pd.Index(self.names, name="image_name"))


@dataclass(frozen=True)
class CameraCentres:
    """Projection centre of every registered image, by image id."""

    image_ids: np.ndarray  # (images,) int64
    centres: np.ndarray  # (images, 3) float64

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
    return source if isinstance(source, CameraCentres) else ModelCameras.of(source).by_id()


def median_distance(obs: pd.DataFrame, centres: CameraCentres) -> float:
    """Median camera-to-point distance over the observations (the model's length unit)."""
    if len(obs) == 0:
        return 0.0
    return median_depth(obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64), centres.lookup(obs["image_id"].to_numpy()))
