"""The observation table: one row per observation (track element) of every 3D point, labelled.

Observations are read in bulk from a binary model's files (``semval.model_files``: each
image's keypoints as one array, a Python step per image and per 3D point, none per
observation); a ``pycolmap.Reconstruction`` in memory, or a model that is not whole binary
files, is read through pycolmap, which exposes keypoints and points only object by object.
Both give the same arrays. Everything after the read is array work.

Pixel convention (COLMAP): the centre of the top-left pixel is at (0.5, 0.5), so a keypoint
at (x, y) lies in pixel column ``floor(x)``, row ``floor(y)``, and is inside an image of
width w and height h when ``0 <= x < w`` and ``0 <= y < h``. A keypoint outside its image,
or a label value that is not a class of the table, gets ``UNLABELLED_ID`` and the label
``"unlabelled"``; both are counted on the returned :class:`ObservationTable`.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pa_csv
import pycolmap

from semval.classes import UNLABELLED_ID
from semval.io import InputError, atomic_file, write_table
from semval.model_files import read_binary_observations
from semval.stages import CHECKED_STAGES

UNLABELLED = "unlabelled"

# The observation table build_observations makes: one row per observation of a 3D point
# (``confidence`` only with confidence maps, ``boundary_distance`` with a class partition).
OBSERVATION_DTYPES: dict[str, object] = {
    "point3D_id": np.int64, "image_id": np.uint32, "image_name": "category", "point2D_idx": np.uint32,
    "x": np.float64, "y": np.float64, "X": np.float64, "Y": np.float64, "Z": np.float64,
    "label_id": np.uint8, "label": "category", "confidence": np.float32, "boundary_distance": np.float32,
}
OBSERVATION_COLUMNS: tuple[str, ...] = tuple(OBSERVATION_DTYPES)

# What the validate stage adds: whether the observation's ray is occluded (the occlusion
# check) and, per checked stage, whether the stage drops the observation.
VALIDATION_DTYPES: dict[str, object] = {"occluded": bool, **{f"drop_{stage}": bool for stage in CHECKED_STAGES}}

# observations.parquet: every column in every run's file, a failed run's too (no confidences).
OBSERVATIONS_FILE_DTYPES: dict[str, object] = {
    **{c: t for c, t in OBSERVATION_DTYPES.items() if c != "confidence"}, **VALIDATION_DTYPES}

# Appendix "Semantically Labelled 3D Points" layout: CSV column <- observation column.
LABELLED_POINTS_COLUMNS: dict[str, str] = {
    "imageid": "image_id", "X2D": "x", "Y2D": "y", "X3D": "X", "Y3D": "Y", "Z3D": "Z",
    "INTENSITY": "label_id", "SEMANTIC_LABEL": "label",
}

# An image name -> a per-pixel array (label ids, or confidences) at the image's resolution.
PixelMaps = Mapping[str, np.ndarray] | Callable[[str], np.ndarray]

# Unbound accessors, mapped over the keypoints of an image without a Python-level loop.
_point2D_x = pycolmap.Point2D.x
_point2D_y = pycolmap.Point2D.y
_point2D_point3D_id = pycolmap.Point2D.point3D_id.fget
_point3D_xyz = pycolmap.Point3D.xyz.fget


@dataclass(frozen=True)
class ModelObservations:
    """The observations and 3D points of a model, as flat arrays."""

    image_ids: np.ndarray  # (images,) uint32, as the model lists them (ascending when read from files)
    image_names: list[str]  # (images,)
    image_sizes: np.ndarray  # (images, 2) width, height from the image's camera
    image_index: np.ndarray  # (observations,) row into the per-image arrays
    point2D_idx: np.ndarray  # (observations,) uint32
    xy: np.ndarray  # (observations, 2) float64 keypoint position
    point3D_id: np.ndarray  # (observations,) int64
    points3D_id: np.ndarray  # (points,) int64, ascending
    points_xyz: np.ndarray  # (points, 3) float64

    @property
    def num_observations(self) -> int:
        return len(self.point3D_id)


@dataclass(frozen=True)
class ObservationTable:
    """The observation table plus the counts of observations that could not be labelled."""

    frame: pd.DataFrame
    outside_image: int  # keypoints outside their image
    unknown_label: int  # label values that are not a class of the table




def read_model_observations(model: pycolmap.Reconstruction | Path | str) -> ModelObservations:
    """All observations of a model: a Reconstruction, or a directory (a whole binary model is
    read in bulk from its files, anything else through pycolmap)."""
    bulk = None if isinstance(model, pycolmap.Reconstruction) else read_binary_observations(Path(model))
    if bulk is not None:
        return ModelObservations(
            image_ids=bulk.image_ids, image_names=bulk.image_names, image_sizes=bulk.image_sizes,
            image_index=np.repeat(np.arange(len(bulk.image_ids), dtype=np.int32), bulk.counts),
            point2D_idx=bulk.point2D_idx, xy=bulk.xy, point3D_id=bulk.point3D_id,
            points3D_id=bulk.points3D_id, points_xyz=bulk.points_xyz)
    rec = model if isinstance(model, pycolmap.Reconstruction) else pycolmap.Reconstruction(str(model))
    images = [rec.image(image_id) for image_id in rec.reg_image_ids()]
    counts = [image.num_points3D for image in images]
    camera_ids = [image.camera_id for image in images]
    n_obs = sum(counts)
    point2D_idx = np.empty(n_obs, dtype=np.uint32)
    xy = np.empty((n_obs, 2), dtype=np.float64)
    point3D_id = np.empty(n_obs, dtype=np.int64)
    end = 0
    for image, count in zip(images, counts):
        start, end = end, end + count
        points2D = list(image.get_observation_points2D())  # one Python object per keypoint
        point2D_idx[start:end] = image.get_observation_point2D_idxs()
        xy[start:end, 0] = list(map(_point2D_x, points2D))
        xy[start:end, 1] = list(map(_point2D_y, points2D))
        point3D_id[start:end] = list(map(_point2D_point3D_id, points2D))
    points = rec.points3D
    ids = np.fromiter(points.keys(), dtype=np.int64, count=len(points))
    xyz = np.array(list(map(_point3D_xyz, points.values())), dtype=np.float64).reshape(-1, 3)
    order = np.argsort(ids)  # ascending id, the order COLMAP writes points3D.bin in
    return ModelObservations(
        image_ids=np.array([image.image_id for image in images], dtype=np.uint32),
        image_names=[image.name for image in images],
        image_sizes=np.array([(camera.width, camera.height) for camera in map(rec.camera, camera_ids)],
                             dtype=np.int64).reshape(-1, 2),
        image_index=np.repeat(np.arange(len(images), dtype=np.int32), counts),
        point2D_idx=point2D_idx, xy=xy, point3D_id=point3D_id,
        points3D_id=ids[order], points_xyz=xyz[order],
    )


def build_observations(
    model: pycolmap.Reconstruction | Path | str | ModelObservations,
    labels: PixelMaps,
    class_names: Sequence[str],
    confidences: PixelMaps | None = None,
    partition: np.ndarray | None = None,
) -> ObservationTable:
    """The labelled observation table of ``model`` (columns ``OBSERVATION_COLUMNS``).

    ``labels`` gives each image's label map (class ids indexing ``class_names``) at the image's
    resolution; ``confidences`` optionally gives same-sized per-pixel confidences, sampled at
    the same pixel (NaN outside the image). With ``partition`` (label id -> group id,
    :func:`semval.classes.group_partition`) the table gets ``boundary_distance``: how far the
    keypoint's pixel is from the nearest pixel of another class group, as a fraction of the
    image's longer side (segmentation is least reliable at class edges, where keypoints
    cluster; inf in an image of one group, NaN outside the image). Rows are in image order,
    then keypoint order.
    """
    if UNLABELLED in class_names:
        raise InputError(f"class name '{UNLABELLED}' is reserved for observations without a label")
    if len(class_names) >= UNLABELLED_ID:
        raise InputError(f"at most {UNLABELLED_ID} classes fit uint8 label ids, got {len(class_names)}")
    data = model if isinstance(model, ModelObservations) else read_model_observations(model)
    n_obs = data.num_observations
    samples = _sample_maps(data, labels, len(class_names), confidences, partition)
    label_id, confidence, boundary = samples.label_id, samples.confidence, samples.boundary
    point_row = _rows_of_points(data.points3D_id, data.point3D_id)
    xyz = data.points_xyz[point_row]
    label_codes = np.where(label_id == UNLABELLED_ID, len(class_names), label_id)
    columns = {
        "point3D_id": data.point3D_id,
        "image_id": data.image_ids[data.image_index],
        "image_name": pd.Categorical.from_codes(data.image_index, categories=data.image_names),
        "point2D_idx": data.point2D_idx,
        "x": data.xy[:, 0], "y": data.xy[:, 1],
        "X": xyz[:, 0], "Y": xyz[:, 1], "Z": xyz[:, 2],
        "label_id": label_id,
        "label": pd.Categorical.from_codes(label_codes, categories=[*class_names, UNLABELLED]),
    }
    if confidence is not None:
        columns["confidence"] = confidence
    if boundary is not None:
        columns["boundary_distance"] = boundary
    frame = pd.DataFrame(columns, copy=False)
    return ObservationTable(
        frame=frame, outside_image=int(n_obs - np.count_nonzero(samples.inside)), unknown_label=samples.unknown_label)


@dataclass
class _Samples:
    """Per observation, what its image's maps say at its keypoint's pixel."""

    label_id: np.ndarray  # uint8, UNLABELLED_ID outside the image or for an unknown class id
    confidence: np.ndarray | None
    boundary: np.ndarray | None  # distance to another class group, a share of the image's longer side
    inside: np.ndarray  # the keypoint lies inside its image
    unknown_label: int  # pixels whose class id is not one of the classes


def _sample_maps(data: ModelObservations, labels: PixelMaps, num_classes: int, confidences: PixelMaps | None,
                 partition: np.ndarray | None) -> _Samples:
    """Every image's label map (and confidence map, boundary distances) sampled at its
    observations' keypoints, one image at a time in the observations' order."""
    n_obs = data.num_observations
    out = _Samples(np.full(n_obs, UNLABELLED_ID, dtype=np.uint8),
                   np.full(n_obs, np.nan, dtype=np.float32) if confidences is not None else None,
                   np.full(n_obs, np.nan, dtype=np.float32) if partition is not None else None,
                   np.zeros(n_obs, dtype=bool), 0)
    bounds = np.searchsorted(data.image_index, np.arange(len(data.image_ids) + 1))
    observed = [i for i in range(len(data.image_ids)) if bounds[i + 1] > bounds[i]]
    names = [data.image_names[i] for i in observed]
    for i, label_map, confidence_map in zip(
        observed, _maps_in_order(labels, names), _maps_in_order(confidences, names)
    ):
        rows = slice(bounds[i], bounds[i + 1])
        width, height = (int(v) for v in data.image_sizes[i])
        if label_map.shape != (height, width):
            raise InputError(
                f"label map of {data.image_names[i]} has shape {label_map.shape}, the image is "
                f"{width}x{height}; label maps must be one channel at the image's resolution")
        x, y = data.xy[rows, 0], data.xy[rows, 1]
        in_image = (x >= 0) & (x < width) & (y >= 0) & (y < height)
        out.inside[rows] = in_image
        col = np.floor(x[in_image]).astype(np.intp)
        row = np.floor(y[in_image]).astype(np.intp)
        values = label_map[row, col]
        known = values < num_classes
        out.unknown_label += int(np.count_nonzero(~known))
        image_labels = np.full(len(x), UNLABELLED_ID, dtype=np.uint8)
        image_labels[np.flatnonzero(in_image)[known]] = values[known]
        out.label_id[rows] = image_labels
        if out.boundary is not None:
            image_boundary = np.full(len(x), np.nan, dtype=np.float32)
            image_boundary[in_image] = group_boundary_distance(label_map, partition)[row, col] / max(width, height)
            out.boundary[rows] = image_boundary
        if out.confidence is not None:
            if confidence_map.shape != (height, width):
                raise InputError(f"confidence map of {data.image_names[i]} is not {width}x{height}")
            image_confidence = np.full(len(x), np.nan, dtype=np.float32)
            image_confidence[in_image] = confidence_map[row, col]
            out.confidence[rows] = image_confidence
    return out


def group_boundary_distance(label_map: np.ndarray, partition: np.ndarray) -> np.ndarray:
    """Per pixel, the distance in pixels to the nearest pixel of another class group (inf: none)."""
    groups = cv2.LUT(np.ascontiguousarray(label_map, dtype=np.uint8), partition.astype(np.uint8))
    edge = np.zeros(groups.shape, dtype=bool)
    across = groups[:, 1:] != groups[:, :-1]
    edge[:, 1:] |= across
    edge[:, :-1] |= across
    across = groups[1:] != groups[:-1]
    edge[1:] |= across
    edge[:-1] |= across
    if not edge.any():
        return np.full(groups.shape, np.inf, dtype=np.float32)
    return cv2.distanceTransform((~edge).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)


def empty_observations() -> pd.DataFrame:
    """observations.parquet of a run without a model: every column, no row."""
    return pd.DataFrame({column: pd.Series(dtype=dtype) for column, dtype in OBSERVATIONS_FILE_DTYPES.items()})


def write_observations(frame: pd.DataFrame, path: Path) -> None:
    """Write ``observations.parquet`` atomically (categorical columns stay categorical); a
    table without every column of ``OBSERVATIONS_FILE_DTYPES`` is a bug, not a file."""
    missing = [column for column in OBSERVATIONS_FILE_DTYPES if column not in frame]
    if missing:
        raise ValueError(f"{path}: the observation table lacks {', '.join(missing)}")
    write_table(frame, path)


def read_observations(path: Path) -> pd.DataFrame:
    return pd.read_parquet(path)


def write_labelled_points_csv(frame: pd.DataFrame, path: Path) -> None:
    """Write the appendix CSV layout atomically, one row per observation.

    ``imageid`` is the COLMAP image id; ``INTENSITY`` is, as in the report's appendix, the
    value of the segmentation output at the keypoint (the label id; 255 when unlabelled).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    selected = frame[list(LABELLED_POINTS_COLUMNS.values())].set_axis(list(LABELLED_POINTS_COLUMNS), axis=1)
    table = pa.Table.from_pandas(selected, preserve_index=False)  # labels stay a dictionary
    with atomic_file(path) as tmp:
        pa_csv.write_csv(table, tmp, pa_csv.WriteOptions(quoting_style="needed"))


def _maps_in_order(maps: PixelMaps | None, names: Sequence[str]) -> Iterator[np.ndarray | None]:
    """The maps of ``names`` in order; files are decoded two at a time (cv2 releases the GIL)."""
    if maps is None:
        return iter([None] * len(names))
    if isinstance(maps, Mapping):
        missing = [n for n in names if n not in maps]
        if missing:
            raise InputError(f"no label map for image(s) {', '.join(missing[:5])}")
        return (maps[n] for n in names)
    return _prefetched(maps, names)


def _prefetched(load: Callable[[str], np.ndarray], names: Sequence[str], depth: int = 8) -> Iterator[np.ndarray]:
    """``load(name)`` for each name in order, at most ``depth`` maps ahead (bounded memory)."""
    with ThreadPoolExecutor(max_workers=2) as pool:
        pending: deque[Future] = deque()
        for name in names:
            pending.append(pool.submit(load, name))
            if len(pending) > depth:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()


def _rows_of_points(points3D_id: np.ndarray, wanted: np.ndarray) -> np.ndarray:
    """Row in ``points3D_id`` of each id in ``wanted``; a missing id means a corrupt model."""
    if len(points3D_id) == 0:
        if len(wanted):
            raise InputError("model is inconsistent: keypoints refer to 3D points but there are none")
        return np.empty(0, dtype=np.intp)
    if points3D_id.min() >= 0 and points3D_id.max() < 4 * len(points3D_id) + 1024:
        row_of_id = np.zeros(int(points3D_id.max()) + 1, dtype=np.intp)  # dense ids: a lookup table
        row_of_id[points3D_id] = np.arange(len(points3D_id))
        rows = row_of_id[np.clip(wanted, 0, len(row_of_id) - 1)]
    else:
        order = np.argsort(points3D_id)
        rows = order[np.minimum(np.searchsorted(points3D_id, wanted, sorter=order), len(order) - 1)]
    if np.any(points3D_id[rows] != wanted):
        raise InputError("model is inconsistent: an image keypoint refers to a missing 3D point")
    return rows
