"""Whether the files of a binary COLMAP model are whole, before pycolmap reads them.

pycolmap reads a binary file cut short without complaint (the missing bytes read as zeros),
raises naming no file, or loops for ever on a record count read past the file's end. So
each file's record counts must add up to its length first: a walk over the records that
reads only the counts and the variable-length parts.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# rigs.bin and frames.bin are absent from models older than COLMAP 3.12
REQUIRED_BINARY_FILES = ("cameras.bin", "images.bin", "points3D.bin")


# Text model files, the header comment COLMAP writes with their record count, and how many
# lines a record takes (an image is a pose line and a points line, which may be empty).
_TEXT_RECORDS = {"cameras.txt": ("cameras", 1), "images.txt": ("images", 2), "points3D.txt": ("points", 1),
                 "rigs.txt": ("rigs", 1), "frames.txt": ("frames", 1)}


def broken_text_model_file(folder: Path) -> Path | None:
    """The first file of the text model in ``folder`` that is not whole, or None. pycolmap
    reads a file cut at a line break as a smaller model: an images.txt whose lines do not
    pair up, or any file with fewer records than its ``# Number of ...: N`` header says."""
    for name, (noun, lines_per_record) in _TEXT_RECORDS.items():
        path = Path(folder) / name
        if not path.is_file():
            continue
        lines = path.read_text(errors="replace").splitlines()
        data = [line for line in lines if not line.startswith("#")]
        if lines_per_record == 1:
            data = [line for line in data if line.strip()]
        declared = next((_count(line, noun) for line in lines if line.startswith(f"# Number of {noun}:")), None)
        if len(data) % lines_per_record or (declared is not None and len(data) != declared * lines_per_record):
            return path
    return None


def _count(header: str, noun: str) -> int | None:
    """N of COLMAP's ``# Number of {noun}: N[, ...]`` header line."""
    value = header[len(f"# Number of {noun}:"):].split(",")[0].strip()
    return int(value) if value.isdigit() else None


def broken_model_file(folder: Path) -> Path | None:
    """The first file of the binary model in ``folder`` that is missing or not whole, or None."""
    folder = Path(folder)
    for name in REQUIRED_BINARY_FILES:
        if not (folder / name).is_file():
            return folder / name
    for name, (read, min_record) in _BINARY_RECORDS.items():
        if (folder / name).is_file() and _records(folder / name, read, min_record) is None:
            return folder / name
    return None


def binary_model_counts(folder: Path) -> tuple[int, int, int] | None:
    """Registered images, points and observations (track elements) of the binary model in
    ``folder``; None when a file is missing or its records do not end with it. What a write
    can get wrong (a file cut short, records lost) shows here without a second read: the small
    files are walked record by record, points3D.bin is counted by its header and its size (a
    point takes 51 bytes, each of its observations 8 more), the one file too large to walk fast."""
    folder = Path(folder)
    if any(not (folder / name).is_file() for name in REQUIRED_BINARY_FILES):
        return None
    records = {name: _records(folder / name, read, min_record)
               for name, (read, min_record) in _BINARY_RECORDS.items()
               if name != "points3D.bin" and (folder / name).is_file()}
    if None in records.values():
        return None
    points_file = folder / "points3D.bin"
    with points_file.open("rb") as head:
        header = head.read(8)
    if len(header) < 8:
        return None
    (points,) = struct.unpack("<Q", header)
    observations, rest = divmod(points_file.stat().st_size - 8 - 51 * points, 8)
    if observations < 0 or rest:
        return None
    return records["images.bin"], points, observations


class _Cursor:
    """Reads little-endian values from a model file's bytes; past the end is struct.error."""

    def __init__(self, data: bytes):
        self.data, self.at = data, 0

    def take(self, fmt: str) -> tuple:
        values = struct.unpack_from("<" + fmt, self.data, self.at)
        self.at += struct.calcsize("<" + fmt)
        return values

    def skip(self, size: int) -> None:
        self.at += size

    def count(self, min_record: int, fmt: str = "Q") -> int:
        """A record count, which must fit in the bytes left (a garbled one would loop for ever)."""
        (n,) = self.take(fmt)
        if n * min_record > len(self.data) - self.at:
            raise struct.error("count beyond the end")
        return n


def _records(path: Path, read, min_record: int) -> int | None:
    """The file's record count, or None when the counts do not add up to its length
    (``read`` steps over one record of at least ``min_record`` bytes)."""
    cursor = _Cursor(path.read_bytes())
    try:
        records = cursor.count(min_record)
        for _ in range(records):
            read(cursor)
        return records if cursor.at == len(cursor.data) else None
    except (struct.error, ValueError):  # past the end, a name without its end, no such camera model
        return None


def _camera(c: _Cursor) -> tuple[int, int, int]:
    """Steps over one camera; its id, width and height (the parameter count is pycolmap's, loaded
    here so that the modules every job imports do not load it)."""
    import pycolmap

    camera_id, model_id, width, height = c.take("iiQQ")
    c.skip(8 * len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params))
    return camera_id, width, height


def _rig(c: _Cursor) -> None:
    _, sensors = c.take("II")
    if sensors:
        c.skip(8)  # the reference sensor's type and id
        for _ in range(sensors - 1):
            _, _, has_pose = c.take("iIB")
            c.skip(56 if has_pose else 0)  # sensor_from_rig: quaternion and translation


def _frame(c: _Cursor) -> None:
    c.skip(4 + 4 + 56)  # frame and rig ids, rig_from_world
    c.skip(16 * c.count(16, "I"))  # data ids: sensor type and id, data id


def _image(c: _Cursor) -> None:
    c.skip(4 + 56 + 4)  # image id, cam_from_world, camera id
    c.at = c.data.index(b"\0", c.at) + 1  # past the name
    c.skip(24 * c.count(24))  # points2D: x, y, point3D id


def _point(c: _Cursor) -> None:
    c.skip(8 + 24 + 3 + 8)  # id, xyz, rgb, error
    c.skip(8 * c.count(8))  # track: image id, point2D index


# Each file's record reader and least record size, in the order pycolmap reads them.
_BINARY_RECORDS = {"cameras.bin": (_camera, 24), "rigs.bin": (_rig, 8), "frames.bin": (_frame, 68),
                   "images.bin": (_image, 73), "points3D.bin": (_point, 51)}


# A keypoint in images.bin: position and its 3D point's id (all ones: none).
_POINT2D = np.dtype([("x", "<f8"), ("y", "<f8"), ("point3D_id", "<u8")])
_NO_POINT3D = np.uint64(2**64 - 1)


@dataclass(frozen=True)
class BinaryObservations:
    """A whole binary model's observations and points as arrays, read in bulk from its files
    (:func:`read_binary_observations`)."""

    image_ids: np.ndarray  # (images,) uint32, ascending
    image_names: list[str]
    image_sizes: np.ndarray  # (images, 2) width, height of each image's camera
    counts: np.ndarray  # (images,) observations per image
    point2D_idx: np.ndarray  # (observations,) uint32
    xy: np.ndarray  # (observations, 2) float64
    point3D_id: np.ndarray  # (observations,) int64
    points3D_id: np.ndarray  # (points,) int64, ascending
    points_xyz: np.ndarray  # (points, 3) float64


def read_binary_observations(folder: Path) -> BinaryObservations | None:
    """The observations of the binary model in ``folder``, each image's keypoints read as one
    array (one Python step per image and per point, none per observation); None where the
    model is not a whole binary one (read it with pycolmap instead)."""
    folder = Path(folder)
    try:
        return _read_observations(folder)
    except (OSError, struct.error, ValueError, KeyError):  # not there, cut short, garbled
        return None


def _read_observations(folder: Path) -> BinaryObservations:
    cameras = _Cursor((folder / "cameras.bin").read_bytes())
    sizes = {camera_id: (width, height) for camera_id, width, height in
             (_camera(cameras) for _ in range(cameras.count(24)))}
    _ended(cameras)
    images = _Cursor((folder / "images.bin").read_bytes())
    ids, names, image_sizes, counts, idx, xy, point3D = [], [], [], [], [], [], []
    for _ in range(images.count(73)):
        (image_id,) = images.take("I")
        images.skip(56)
        (camera_id,) = images.take("I")
        end = images.data.index(b"\0", images.at)
        names.append(images.data[images.at:end].decode())
        images.at = end + 1
        (keypoints,) = images.take("Q")
        records = np.frombuffer(images.data, _POINT2D, keypoints, images.at)
        images.skip(_POINT2D.itemsize * keypoints)
        observed = np.flatnonzero(records["point3D_id"] != _NO_POINT3D)
        ids.append(image_id)
        image_sizes.append(sizes[camera_id])
        counts.append(len(observed))
        idx.append(observed.astype(np.uint32))
        xy.append(np.column_stack([records["x"][observed], records["y"][observed]]))
        point3D.append(records["point3D_id"][observed].astype(np.int64))
    points = _Cursor((folder / "points3D.bin").read_bytes())
    point_ids, point_xyz = _point_positions(points)
    _ended(images)
    _ended(points)
    order = np.argsort(ids, kind="stable")  # ascending image id, as pycolmap lists a read model's images
    by_id = np.argsort(point_ids)
    return BinaryObservations(
        image_ids=np.array(ids, dtype=np.uint32)[order], image_names=[names[i] for i in order],
        image_sizes=np.array(image_sizes, dtype=np.int64).reshape(-1, 2)[order],
        counts=np.array(counts, dtype=np.int64)[order],
        point2D_idx=np.concatenate([idx[i] for i in order]) if ids else np.empty(0, np.uint32),
        xy=np.concatenate([xy[i] for i in order]) if ids else np.empty((0, 2)),
        point3D_id=np.concatenate([point3D[i] for i in order]) if ids else np.empty(0, np.int64),
        points3D_id=point_ids[by_id], points_xyz=point_xyz[by_id])


def _point_positions(points: _Cursor) -> tuple[np.ndarray, np.ndarray]:
    """Every point record's id and position: one Python step per record finds where the next
    starts (after its track), then both are gathered from the bytes at those offsets at once."""
    n_points = points.count(51)
    track_length = struct.Struct("<Q").unpack_from
    starts, at = [], points.at
    for _ in range(n_points):
        starts.append(at)
        at += 51 + 8 * track_length(points.data, at + 43)[0]  # id, xyz, rgb, error, then the track
    points.at = at
    if at > len(points.data):
        raise struct.error("a track beyond the end")
    raw = np.frombuffer(points.data, np.uint8)
    offsets = np.asarray(starts, dtype=np.int64)[:, None]
    ids = raw[offsets + np.arange(8)].copy().view("<u8").ravel().astype(np.int64)
    xyz = raw[offsets + np.arange(8, 32)].copy().view("<f8").reshape(-1, 3)
    return ids, xyz


def _ended(cursor: _Cursor) -> None:
    if cursor.at != len(cursor.data):
        raise ValueError("records do not end with the file")
