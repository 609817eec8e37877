"""Whether the files of a binary COLMAP model are whole, before pycolmap reads them.

pycolmap reads a binary file cut short without complaint (the missing bytes read as zeros),
raises naming no file, or loops for ever on a record count read past the file's end. So
each file's record counts must add up to its length first: a walk over the records that
reads only the counts and the variable-length parts.
"""

from __future__ import annotations

import struct
from pathlib import Path

import pycolmap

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
        if (folder / name).is_file() and not _whole(folder / name, read, min_record):
            return folder / name
    return None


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


def _whole(path: Path, read, min_record: int) -> bool:
    """The counts in the file add up to its length. ``read`` steps over one record of at least
    ``min_record`` bytes."""
    cursor = _Cursor(path.read_bytes())
    try:
        for _ in range(cursor.count(min_record)):
            read(cursor)
        return cursor.at == len(cursor.data)
    except (struct.error, ValueError):  # past the end, a name without its end, no such camera model
        return False


def _camera(c: _Cursor) -> None:
    _, model_id, _, _ = c.take("iiQQ")
    c.skip(8 * len(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId(model_id), 1.0, 1, 1).params))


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
