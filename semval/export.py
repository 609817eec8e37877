"""PLY export of a model's 3D points coloured by their semantic label.

Each point takes the majority label of the observations the model keeps (the label every
kept observation carries after semantic consistency); a tied or unlabelled point gets
``unlabelled_colour``. The binary PLY stores x, y, z (double), red, green, blue and the
label id (uchar, 255 = unlabelled), readable by Open3D, MeshLab and CloudCompare.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from semval.io import write_bytes
from semval.classes import UNLABELLED_ID
from semval.correct import effective_drop
from semval.validators import label_votes

_VERTEX = np.dtype([
    ("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1"),
])


def labelled_points(obs: pd.DataFrame, drop: np.ndarray | None = None) -> pd.DataFrame:
    """One row per point the model keeps after ``drop``: point3D_id, X, Y, Z, label_id."""
    active = ~effective_drop(obs, drop) if drop is not None else np.ones(len(obs), dtype=bool)
    votes = label_votes(obs, active)
    kept_points = np.bincount(votes.point_codes[active], minlength=len(votes.top)) > 0
    # Point codes are numbered in order of first appearance, so a new code marks a first row.
    codes = votes.point_codes
    first_row = np.flatnonzero(np.r_[True, codes[1:] > np.maximum.accumulate(codes)[:-1]]) if len(codes) else codes
    rows = first_row[kept_points]
    return pd.DataFrame({
        "point3D_id": obs["point3D_id"].to_numpy()[rows],
        "X": obs["X"].to_numpy()[rows], "Y": obs["Y"].to_numpy()[rows], "Z": obs["Z"].to_numpy()[rows],
        "label_id": votes.majority[kept_points].astype(np.uint8),
    })


def write_labelled_ply(
    obs: pd.DataFrame,
    path: Path,
    palette: np.ndarray,
    drop: np.ndarray | None = None,
    unlabelled_colour: tuple[int, int, int] = (0, 0, 0),
) -> int:
    """Write the kept points coloured by ``palette[label_id]`` atomically; return how many."""
    points = labelled_points(obs, drop)
    label_id = points["label_id"].to_numpy()
    colours = np.vstack([np.asarray(palette, dtype=np.uint8), np.uint8(unlabelled_colour)])
    colour_row = np.where(label_id < len(palette), label_id, len(palette))
    vertices = np.empty(len(points), dtype=_VERTEX)
    vertices["x"], vertices["y"], vertices["z"] = points["X"], points["Y"], points["Z"]
    vertices["red"], vertices["green"], vertices["blue"] = colours[colour_row].T
    vertices["label"] = label_id
    header = "\n".join([
        "ply", "format binary_little_endian 1.0",
        f"comment semval points coloured by label; label {UNLABELLED_ID} = unlabelled",
        f"element vertex {len(vertices)}",
        "property double x", "property double y", "property double z",
        "property uchar red", "property uchar green", "property uchar blue",
        "property uchar label", "end_header\n",
    ]).encode("ascii")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, header + vertices.tobytes())
    return len(vertices)
