"""Atomic file and directory writes, so a killed job never leaves a valid-looking partial output.

Every stage imports this module, the light ones too: it loads no library beyond cv2 (loaded by
the package first anyway), so a job that writes only text or tables pays nothing more at
start-up.
"""

from __future__ import annotations

import contextlib
import errno
import glob
import hashlib
import os
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import cv2

from semval.model_files import binary_model_counts

if TYPE_CHECKING:
    import numpy as np
    import pandas as pd
    import pycolmap


class InputError(ValueError):
    """Bad user input: the message is one line naming the file or key and the fix."""


@contextlib.contextmanager
def atomic_directory(final: Path):
    """Yield a temporary sibling directory; rename it to ``final`` only if the block succeeds.

    An existing ``final`` is replaced only after the new one is complete.
    """
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(final)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        final.rename(old)
        tmp.rename(final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        tmp.rename(final)


def source_files(paths) -> list[str]:
    """Every file under ``paths``: files as given, folders listed recursively (hidden files
    left out), missing paths dropped so that the stage reading them reports them in one line."""
    files = []
    for path in map(Path, paths):
        if path.is_file():
            files.append(str(path))
        elif path.is_dir():
            files += sorted(str(f) for f in path.rglob("*")
                            if f.is_file() and not any(part.startswith(".") for part in f.relative_to(path).parts))
    return files


def source_fingerprint(paths) -> str:
    """A digest of the name, size and modification time of every file under ``paths``, so any
    change to a source (a file replaced by an older copy too) changes it."""
    digest = hashlib.sha1()
    for name in source_files(paths):
        stat = os.stat(name)
        digest.update(f"{name}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    return digest.hexdigest()


def write_model(rec: pycolmap.Reconstruction, model_dir: Path) -> None:
    """Write ``rec`` as a COLMAP binary model to ``model_dir`` atomically, checked first.

    pycolmap reports no write error: on a full disk it leaves empty or truncated files. A
    model whose files are not whole, or do not hold the images, points and observations
    written (counted by a walk over their records, not a second read), is a disk error
    naming ``model_dir``, and the previous model (or none) stays in place.
    """
    model_dir = Path(model_dir)
    with atomic_directory(model_dir) as tmp:
        rec.write_binary(str(tmp))
        if binary_model_counts(tmp) != _counts(rec):
            raise failed_write(model_dir, tmp.parent, "the COLMAP model written there is not whole or lost records")


def failed_write(output: Path, disk: Path, what: str) -> OSError:
    """The error for a write a library did not report (or died of): a full disk, the usual
    cause, when ``disk`` has little room left, else an I/O error; both name ``output``."""
    if shutil.disk_usage(disk).free < 64 * 2**20:
        return OSError(errno.ENOSPC, f"No space left on device ({what})", str(output))
    return OSError(errno.EIO, what, str(output))


def _counts(rec: pycolmap.Reconstruction) -> tuple[int, int, int]:
    return rec.num_reg_images(), rec.num_points3D(), rec.compute_num_observations()


def write_image(path: Path, image: np.ndarray, jpeg_quality: int = 95) -> None:
    """Encode with OpenCV (by the file's suffix) and write atomically."""
    path = Path(path)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix, image, params)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image")
    write_bytes(path, buf.tobytes())


@contextlib.contextmanager
def atomic_file(final: Path):
    """Yield a hidden temporary path beside ``final``; rename it over ``final`` only if the
    block succeeds (atomic on POSIX). A failed or interrupted write (full disk, signal)
    leaves the old file, or none, and no temporary file."""
    final = Path(final)
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_leftovers(final)
    tmp = final.with_name(f".{final.name}.tmp-{os.getpid()}")
    try:
        yield tmp
        tmp.replace(final)
    finally:
        _remove_leftovers(final)


def _remove_leftovers(final: Path) -> None:
    """Temporary files or folders of ``final`` (SQLite adds -wal and -shm beside a database):
    only one job writes an output at a time, so any found belong to a killed or failed writer."""
    name = glob.escape(final.name)
    for leftover in [*final.parent.glob(f".{name}.tmp-*"), *final.parent.glob(f".{name}.old-*")]:
        if leftover.is_dir() and not leftover.is_symlink():
            shutil.rmtree(leftover, ignore_errors=True)
        else:
            leftover.unlink(missing_ok=True)


def write_bytes(path: Path, data: bytes) -> None:
    with atomic_file(path) as tmp:
        tmp.write_bytes(data)


def link_or_copy(source: Path, target: Path) -> None:
    """Hard-link ``source`` as ``target`` (no second copy on disk), or copy it across devices."""
    try:
        os.link(source, target)
    except OSError as err:
        if err.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
            raise
        shutil.copy2(source, target)


def write_text(path: Path, text: str) -> None:
    write_bytes(path, text.encode())


def write_table(frame: pd.DataFrame, path: Path) -> None:
    """Write a Parquet table atomically (categorical columns stay categorical)."""
    write_bytes(path, frame.to_parquet(index=False))


def read_manifest(path: Path) -> pd.DataFrame:
    """A scene's manifest.csv (the ingest stage's image list: name, width, height, sha1)."""
    import pandas as pd

    return pd.read_csv(path, dtype={"name": str, "sha1": str})
