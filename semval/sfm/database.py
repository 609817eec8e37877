"""A COLMAP database read without changing it, or edited as a copy.

COLMAP writes to any database it opens (readers included), so every read here opens a
private copy beside the original, and every edit is made to a copy that replaces its
output only when complete: the scene's database, shared by every run, keeps its content
and timestamp.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval.io import atomic_file


@contextlib.contextmanager
def private_database(database: Path) -> Iterator[pycolmap.Database]:
    """``database`` opened from a private copy, removed on exit."""
    with tempfile.TemporaryDirectory(prefix=".database-", dir=Path(database).parent) as scratch:
        private = Path(scratch) / "database.db"
        shutil.copyfile(database, private)
        with pycolmap.Database.open(str(private)) as db:
            yield db


@contextlib.contextmanager
def edited_copy(database: Path, output: Path) -> Iterator[Path]:
    """A copy of ``database`` to edit (its path), which becomes ``output`` only when the block
    ends without an error (semval.io.atomic_file)."""
    with atomic_file(Path(output)) as tmp:
        shutil.copyfile(database, tmp)
        yield tmp


def copy_database(database: Path, output: Path) -> None:
    """An unchanged copy (not a link: whatever opens it writes to it)."""
    with edited_copy(database, output):
        pass


def verified_pair_counts(database: Path) -> tuple[list[str], pd.DataFrame]:
    """The names of ``database``'s images (sorted), and its verified pairs: image_name1,
    image_name2 (ordered by image id), inliers."""
    with private_database(database) as db:
        names = {int(im.image_id): im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    ids = [pycolmap.pair_id_to_image_pair(int(p)) for p in pair_ids]
    table = pd.DataFrame({"image_name1": [names[a] for a, _ in ids], "image_name2": [names[b] for _, b in ids],
                          "inliers": np.asarray(counts, dtype=np.int64)})
    return sorted(names.values()), table[table["inliers"] > 0].reset_index(drop=True)


def match_matrix(pairs: pd.DataFrame, column: str = "inliers_after",
                 image_names: Sequence[str] | None = None) -> pd.DataFrame:
    """Images x images inlier counts (symmetric, 0 where no pair) from a pair table.

    ``column``: ``inliers_before`` or ``inliers_after``; ``image_names`` fixes the order
    (default: every image named in the table, sorted).
    """
    if image_names is None:
        image_names = sorted(set(pairs["image_name1"]) | set(pairs["image_name2"]))
    names = list(image_names)
    index = {n: i for i, n in enumerate(names)}
    matrix = np.zeros((len(names), len(names)), dtype=np.int64)
    i = pairs["image_name1"].map(index)
    j = pairs["image_name2"].map(index)
    known = (i.notna() & j.notna()).to_numpy()
    i = i[known].astype(np.intp).to_numpy()
    j = j[known].astype(np.intp).to_numpy()
    values = pairs[column].to_numpy()[known]
    matrix[i, j] = values
    matrix[j, i] = values
    return pd.DataFrame(matrix, index=names, columns=names)


def database_match_matrix(database: Path) -> pd.DataFrame:
    """Images x images inlier counts of ``database``'s verified pairs (read from a private copy)."""
    names, pairs = verified_pair_counts(database)
    return match_matrix(pairs.rename(columns={"inliers": "inliers_after"}), "inliers_after", names)
