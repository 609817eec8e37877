"""Tiny hand-built reconstructions and label maps with answers known by construction."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pandas as pd
import pycolmap

WIDTH, HEIGHT = 8, 6
CLASS_NAMES = ("road", "building", "car", "sky")
GROUPS = {"dynamic": ("car", "sky"), "opaque": ("building",)}
ROAD, BUILDING, CAR, SKY = range(4)

# A track element: (image index, x, y).
Track = Sequence[tuple[int, float, float]]


def image_name(index: int) -> str:
    return f"frame_{index:02d}.jpg"


def hand_model(tracks: Sequence[Track], num_images: int = 3) -> pycolmap.Reconstruction:
    """One camera of WIDTH x HEIGHT, ``num_images`` images, point k = ``tracks[k]``.

    Every image also gets one keypoint with no 3D point, which the table must skip.
    Point k sits at (k, 10 k, 100 k) with colour (k, 2 k, 3 k).
    """
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 10.0, WIDTH, HEIGHT)
    rec.add_camera_with_trivial_rig(camera)
    keypoints: list[list[tuple[float, float]]] = [[(1.5, 1.5)] for _ in range(num_images)]
    elements = []
    for track in tracks:
        elements.append([])
        for image, x, y in track:
            elements[-1].append((image, len(keypoints[image])))
            keypoints[image].append((x, y))
    for i in range(num_images):
        image = pycolmap.Image(
            name=image_name(i), keypoints=np.array(keypoints[i], dtype=np.float64),
            camera_id=1, image_id=i + 1)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([float(i), 0.0, 0.0]))
        rec.add_image_with_trivial_frame(image, pose)
    for k, track_elements in enumerate(elements):
        track = pycolmap.Track()
        for image, point2D_idx in track_elements:
            track.add_element(image + 1, point2D_idx)
        rec.add_point3D(np.array([k, 10.0 * k, 100.0 * k]), track, np.array([k, 2 * k, 3 * k], np.uint8))
    return rec


def column_label_maps(column_labels: Sequence[int], num_images: int = 3) -> dict[str, np.ndarray]:
    """Label maps whose label depends only on the pixel column: ``column_labels[col]``."""
    row = np.asarray(column_labels, dtype=np.uint8)
    assert row.shape == (WIDTH,)
    return {image_name(i): np.tile(row, (HEIGHT, 1)) for i in range(num_images)}


def votes_frame(tracks: Sequence[Sequence[int]]) -> pd.DataFrame:
    """A minimal observation table: point k has one row per label id in ``tracks[k]``."""
    point_ids = [k + 1 for k, labels in enumerate(tracks) for _ in labels]
    label_ids = [label for labels in tracks for label in labels]
    return pd.DataFrame({
        "point3D_id": np.array(point_ids, dtype=np.int64),
        "label_id": np.array(label_ids, dtype=np.uint8),
    })
