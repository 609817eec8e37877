"""Per-point logic over the observation table: point codes, label votes, effective drops.

Every consumer that groups observations by 3D point (validators, the model writer, PLYs,
figures, scoring) goes through here, so all share one voting rule and one notion of which
observations a written model keeps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from semval.classes import UNLABELLED_ID

COLMAP_MIN_TRACK_LENGTH = 2

def point_codes(obs: pd.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Per observation the row of its point, and the point ids in order of first appearance."""
    return pd.factorize(obs["point3D_id"].to_numpy(), sort=False)


def triangulation_angles(obs: pd.DataFrame, centres: np.ndarray) -> np.ndarray:
    """Per point (:func:`point_codes` order), the widest angle in degrees between two of its
    observation rays, ``centres`` being each observation's camera centre. Found in two passes
    (the ray farthest from the rays' mean direction, then the ray farthest from that one):
    exact for two rays, and never more than the true widest angle."""
    codes, ids = point_codes(obs)
    if not len(ids):
        return np.zeros(0)
    towards = centres - obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)
    towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-300)
    mean = np.column_stack([np.bincount(codes, weights=towards[:, k], minlength=len(ids)) for k in range(3)])
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    by_point = np.argsort(codes, kind="stable")
    starts = np.searchsorted(codes[by_point], np.arange(len(ids)))  # every point has an observation
    extreme = _argmin_per_point(np.einsum("ij,ij->i", towards, mean[codes]), by_point, starts)
    cosine = np.einsum("ij,ij->i", towards, towards[extreme[codes]])
    widest = np.minimum.reduceat(cosine[by_point], starts)
    return np.degrees(np.arccos(np.clip(widest, -1.0, 1.0)))


def _argmin_per_point(values: np.ndarray, by_point: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Per point, the observation row with the smallest value (``by_point``: the rows ordered
    by point, ``starts``: where each point's rows begin)."""
    smallest = np.minimum.reduceat(values[by_point], starts)
    point_of_row = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(by_point))))
    at_min = np.flatnonzero(values[by_point] == smallest[point_of_row])  # ascending, so by point
    first = at_min[np.r_[True, point_of_row[at_min[1:]] != point_of_row[at_min[:-1]]]]
    return by_point[first]


def first_rows(codes: np.ndarray) -> np.ndarray:
    """The first observation row of each point (codes as :func:`point_codes` numbers them)."""
    first = np.full(int(codes.max(initial=-1)) + 1, len(codes), dtype=np.int64)
    np.minimum.at(first, codes, np.arange(len(codes)))
    return first


def flagged_points(codes: np.ndarray, drop: np.ndarray, num_points: int) -> np.ndarray:
    """Per point: at least one of its observations is in ``drop`` (what a validator flags)."""
    return np.bincount(codes[np.asarray(drop, dtype=bool)], minlength=num_points) > 0


@dataclass(frozen=True)
class LabelVotes:
    """Per point: how many active, labelled observations voted for each label id."""

    point_codes: np.ndarray  # (observations,) row of each observation's point in ``counts``
    counts: np.ndarray  # (points, classes) vote counts
    top: np.ndarray  # (points,) highest vote count (0: no labelled observation)
    majority: np.ndarray  # (points,) label id with the most votes, UNLABELLED_ID if tied or none
    tied: np.ndarray  # (points,) bool: two or more labels share the highest count

    @property
    def top_labels(self) -> np.ndarray:
        """(points, classes) bool: the label has the highest count (ties: several per row)."""
        return (self.counts == self.top[:, None]) & (self.top[:, None] > 0)


def label_votes(obs: pd.DataFrame, active: np.ndarray | None = None,
                partition: np.ndarray | None = None) -> LabelVotes:
    """Count the label votes of every point's active observations (one bincount).

    With ``partition`` (:func:`semval.classes.group_partition`) labels vote by class group:
    ``majority`` is then the id that stands for the winning group.
    """
    codes, _ = point_codes(obs)
    label_id = obs["label_id"].to_numpy()
    if partition is not None:
        label_id = partition[label_id]
    voting = label_id != UNLABELLED_ID
    if active is not None:
        voting &= active
    num_points = int(codes.max()) + 1 if len(codes) else 0
    num_classes = int(label_id[voting].max()) + 1 if voting.any() else 1
    counts = np.bincount(
        codes[voting] * num_classes + label_id[voting].astype(np.int64),
        minlength=num_points * num_classes,
    ).reshape(num_points, num_classes)
    top = counts.max(axis=1) if num_points else np.zeros(0, dtype=np.int64)
    tied = (counts == top[:, None]).sum(axis=1) > 1
    majority = np.where(tied | (top == 0), UNLABELLED_ID, counts.argmax(axis=1) if num_points else 0)
    return LabelVotes(point_codes=codes, counts=counts, top=top, majority=majority, tied=tied)


def reliable_votes(obs: pd.DataFrame, min_boundary_distance: float) -> np.ndarray:
    """Per observation: its label is evidence (labelled, and not within ``min_boundary_distance``
    of another class group, as a fraction of the image's longer side). Without a
    ``boundary_distance`` column every labelled observation is evidence."""
    labelled = obs["label_id"].to_numpy() != UNLABELLED_ID
    if "boundary_distance" not in obs or not min_boundary_distance:
        return labelled
    return labelled & (obs["boundary_distance"].to_numpy() >= min_boundary_distance)


def effective_drop(obs: pd.DataFrame, drop: np.ndarray) -> np.ndarray:
    """``drop`` plus every observation of points it leaves with fewer than two observations."""
    codes, ids = point_codes(obs)
    kept = np.bincount(codes[~drop], minlength=len(ids))
    return drop | (kept < COLMAP_MIN_TRACK_LENGTH)[codes]
