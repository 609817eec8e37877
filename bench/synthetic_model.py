"""A pycolmap model assembled from observation arrays, shared by the validation benches."""

from __future__ import annotations

import numpy as np
import pycolmap


def model_from_observations(camera: pycolmap.Camera, poses: list[pycolmap.Rigid3d], xyz: np.ndarray,
                            obs_point: np.ndarray, obs_image: np.ndarray, obs_xy: np.ndarray,
                            untriangulated_ratio: float, rng: np.random.Generator) -> pycolmap.Reconstruction:
    """One camera, an image per pose (``frame_00000.jpg``...; ``poses`` are cam_from_world) and
    a point per row of ``xyz`` whose track is its observations: observation k is point
    ``obs_point[k]`` seen in image ``obs_image[k]`` (0-based) at ``obs_xy[k]``. Each image also
    gets ``untriangulated_ratio`` times as many keypoints without a 3D point, at random."""
    num_images = len(poses)
    by_image = np.argsort(obs_image, kind="stable")
    per_image = np.bincount(obs_image, minlength=num_images)
    image_start = np.cumsum(per_image) - per_image
    point2D_idx = np.empty(len(obs_point), dtype=np.int64)
    point2D_idx[by_image] = np.arange(len(obs_point)) - np.repeat(image_start, per_image)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    size = (camera.width, camera.height)
    for i, pose in enumerate(poses):
        rows = by_image[image_start[i]:image_start[i] + per_image[i]]
        extra = rng.random((int(per_image[i] * untriangulated_ratio), 2)) * size
        image = pycolmap.Image(name=f"frame_{i:05d}.jpg", keypoints=np.vstack([obs_xy[rows], extra]),
                               camera_id=camera.camera_id, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pose)
    order = np.argsort(obs_point, kind="stable")
    bounds = np.searchsorted(obs_point[order], np.arange(len(xyz) + 1))
    image_ids, indices = (obs_image[order] + 1).tolist(), point2D_idx[order].tolist()
    grey = np.full(3, 128, dtype=np.uint8)
    for p in range(len(xyz)):
        track = pycolmap.Track()
        for k in range(bounds[p], bounds[p + 1]):
            track.add_element(image_ids[k], indices[k])
        rec.add_point3D(xyz[p], track, grey)
    return rec
