"""Conflicting views: image pairs the model places looking at the same surface that share
(almost) none of its points.

Evidence without capture order (Heinly et al. 2014, missing correspondences). When a fold lays
two places onto one, the cameras of both sides look at the same spot of the model, but each
observes only its own points there: the structure the places do not share (background,
context, objects) is triangulated twice, side by side, and never seen by the other side's
images. Two images that truly see one surface share many of its points (their matches were
triangulated together). So a pair whose overlap in the model is large and whose shared
points are few cannot both be placed right. The doppelganger structure itself does not show
it (its tracks were merged by the fold and are shared): the test needs some unique structure
in view, and a scene copied to the last brick gives none.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from semval.registration.pairs import Pose

OVERLAP_COLUMNS = ("image_name1", "image_name2", "visible", "shared", "conflicting")


def observation_matrix(poses: dict[str, Pose], point_ids: np.ndarray) -> np.ndarray:
    """Which image (column, in ``sorted(poses)`` order) observes which model point (row, in
    ``point_ids`` order, sorted: the model's own, :func:`semval.registration.pairs.point_array`)."""
    names = sorted(poses)
    observed = np.zeros((len(point_ids), len(names)), bool)
    for column, name in enumerate(names):
        ids = poses[name].point3D_ids
        observed[np.searchsorted(point_ids, ids[ids >= 0]), column] = True
    return observed


def visible_counts(poses: dict[str, Pose], xyz: np.ndarray, observed: np.ndarray, max_angle_deg: float,
                   depth_ratio: float) -> np.ndarray:
    """``visible[a, b]``: how many of image a's points image b would see as a does: in front
    of b and inside its frame, its ray within ``max_angle_deg`` of a's and its depth within
    ``depth_ratio`` of a's either way (views under which SIFT matches the same spot)."""
    names = sorted(poses)
    cos_max = np.cos(np.radians(max_angle_deg))
    centres = np.stack([poses[n].centre for n in names]) if names else np.zeros((0, 3))
    visible = np.zeros((len(names), len(names)), np.int64)
    for a in range(len(names)):
        X = xyz[observed[:, a]]
        if not len(X):
            continue
        ray_a = X - centres[a]
        depth_a = np.linalg.norm(ray_a, axis=1)
        for b, other in enumerate(names):
            if b == a:
                continue
            ray_b = X - centres[b]
            depth_b = np.linalg.norm(ray_b, axis=1)
            near = (((ray_a * ray_b).sum(axis=1) > cos_max * depth_a * depth_b)
                    & (depth_b < depth_ratio * depth_a) & (depth_b * depth_ratio > depth_a))
            if not near.any():
                continue
            camera = poses[other].camera
            uv = poses[other].project(X[near])
            visible[a, b] = int((np.isfinite(uv[:, 0]) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width)
                                 & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)).sum())
    return visible


def overlap_table(poses: dict[str, Pose], points: tuple[np.ndarray, np.ndarray], opts) -> pd.DataFrame:
    """Per pair of registered images that overlap in the model or share a point: ``visible``
    (each one's points the other would see, both ways), ``shared`` (points both observe) and
    ``conflicting``: at least ``conflict_min_visible`` visible, and fewer shared than
    ``conflict_max_shared`` of them."""
    names = sorted(poses)
    ids, xyz = points
    observed = observation_matrix(poses, ids)
    visible = visible_counts(poses, xyz, observed, opts.conflict_max_angle_deg, opts.conflict_depth_ratio)
    visible = visible + visible.T
    as_int = observed.astype(np.int32)
    shared = as_int.T @ as_int
    a, b = np.triu_indices(len(names), 1)
    keep = (visible[a, b] > 0) | (shared[a, b] > 0)
    a, b = a[keep], b[keep]
    labels = np.asarray(names, dtype=object)
    table = pd.DataFrame({"image_name1": labels[a], "image_name2": labels[b],
                          "visible": visible[a, b], "shared": shared[a, b]})
    table["conflicting"] = ((table["visible"] >= opts.conflict_min_visible)
                            & (table["shared"] < opts.conflict_max_shared * table["visible"]))
    return table[list(OVERLAP_COLUMNS)]


def conflicts_by_image(table: pd.DataFrame) -> dict[str, set[str]]:
    """Each image's conflicting partners."""
    out: dict[str, set[str]] = {}
    for a, b in table.loc[table["conflicting"], ["image_name1", "image_name2"]].itertuples(index=False):
        out.setdefault(a, set()).add(b)
        out.setdefault(b, set()).add(a)
    return out
