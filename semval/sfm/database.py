"""Reading a COLMAP database without changing it.

COLMAP writes to any database it opens (readers included), so every read here opens a
private copy beside the original: the scene's database, shared by every run, keeps its
content and timestamp.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap


@contextlib.contextmanager
def private_database(database: Path) -> Iterator[pycolmap.Database]:
    """``database`` opened from a private copy, removed on exit."""
    with tempfile.TemporaryDirectory(prefix=".database-", dir=Path(database).parent) as scratch:
        private = Path(scratch) / "database.db"
        shutil.copyfile(database, private)
        with pycolmap.Database.open(str(private)) as db:
            yield db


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
