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

from semval.classes import UNLABELLED_ID
from semval.io import write_bytes
from semval.validation.points import effective_drop, first_rows, flagged_points, label_votes, point_codes

_VERTEX = np.dtype([
    ("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
    ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("label", "u1"),
])


def labelled_points(obs: pd.DataFrame, drop: np.ndarray | None = None) -> pd.DataFrame:
    """One row per point the model keeps after ``drop``: point3D_id, X, Y, Z, label_id."""
    active = ~effective_drop(obs, drop) if drop is not None else np.ones(len(obs), dtype=bool)
    votes = label_votes(obs, active)
    kept_points = flagged_points(votes.point_codes, active, len(votes.top))
    rows = first_rows(votes.point_codes)[kept_points]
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
    vertices = np.empty(len(points), dtype=_VERTEX)
    vertices["x"], vertices["y"], vertices["z"] = points["X"], points["Y"], points["Z"]
    vertices["red"], vertices["green"], vertices["blue"] = label_colours(label_id, palette, unlabelled_colour).T
    vertices["label"] = label_id
    write_ply(path, f"semval points coloured by label; label {UNLABELLED_ID} = unlabelled", vertices)
    return len(vertices)


def label_colours(labels: np.ndarray, palette: np.ndarray, fallback=(0, 0, 0)) -> np.ndarray:
    """RGB rows of ``palette`` per label id; ids beyond it (unlabelled) get ``fallback``."""
    colours = np.vstack([np.asarray(palette, dtype=np.uint8), np.uint8(fallback)])
    return colours[np.where(labels < len(palette), labels, len(palette))]


_PLY_TYPES = {"f8": "double", "f4": "float", "u1": "uchar", "i4": "int"}


def _ply_properties(dtype: np.dtype) -> list[str]:
    """PLY property lines of a structured dtype. A sub-array field is a list whose length is
    stored in the field just before it (``n: u1, vertex_indices: 3 x i4``)."""
    lines: list[str] = []
    for name in dtype.names:
        field = dtype.fields[name][0]
        if field.subdtype is None:
            lines.append(f"property {_PLY_TYPES[field.str[1:]]} {name}")
        else:
            length_type = lines.pop().split()[1]
            lines.append(f"property list {length_type} {_PLY_TYPES[field.subdtype[0].str[1:]]} {name}")
    return lines


def write_ply(path: Path, comment: str | list[str], vertex: np.ndarray, face: np.ndarray | None = None) -> None:
    """Binary little-endian PLY of structured arrays, atomically; the header is derived from
    their dtypes, so it cannot disagree with the data. ``comment``: one line or several."""
    elements = [("vertex", vertex)] + ([("face", face)] if face is not None else [])
    comments = [comment] if isinstance(comment, str) else comment
    header = ["ply", "format binary_little_endian 1.0", *(f"comment {line}" for line in comments)]
    for name, array in elements:
        header += [f"element {name} {len(array)}", *_ply_properties(array.dtype)]
    header.append("end_header\n")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_bytes(path, "\n".join(header).encode("ascii") + b"".join(array.tobytes() for _, array in elements))


def write_flagged_ply(obs: pd.DataFrame, drop: np.ndarray, path: Path,
                      flagged_colour=(255, 0, 0), other_colour=(160, 160, 160)) -> int:
    """PLY of the table's points, points with a dropped observation in red; returns the count."""
    codes, ids = point_codes(obs)
    flagged = flagged_points(codes, drop, len(ids))
    xyz = obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)[first_rows(codes)]
    vertex = np.empty(len(ids), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                       ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    vertex["x"], vertex["y"], vertex["z"] = xyz.T
    colour = np.where(flagged[:, None], np.uint8(flagged_colour), np.uint8(other_colour)).astype(np.uint8)
    vertex["red"], vertex["green"], vertex["blue"] = colour.T
    write_ply(path, "semval points, occlusion-flagged in red", vertex)
    return len(vertex)
