"""Validators: functions over the observation table that return the observations to drop.

Every validator has the form ``validator(obs, active=None) -> np.ndarray`` (one bool per
row, True = drop). ``active`` marks the observations still in the model, so validators
can run one after another on the same table without copying it (see
:func:`apply_in_sequence`); inactive rows never vote and are never marked.

Voting rules shared by the validators (documented in the issue and tested):

* **Unlabelled observations** (``label_id == UNLABELLED_ID``: keypoint outside the image
  or a value that is no class) do not vote for a point's label. Semantic consistency drops
  them, since they cannot be shown to agree with the point's label, so every observation
  kept by it carries the point's majority label.
* **Ties**: when two or more labels share the highest vote count the point has no
  majority. Semantic consistency drops such a point entirely (ambiguous, so a violation);
  motion removal removes it when any of the tied labels is dynamic (a point as much car
  as building is not trusted for static mapping).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence

import numpy as np
import pandas as pd

from semval.validation.points import label_votes

Validator = Callable[..., np.ndarray]  # validator(obs, active=mask) -> drop mask






def semantic_consistency(
    obs: pd.DataFrame, min_track_length: int = 2, active: np.ndarray | None = None
) -> np.ndarray:
    """Drop observations whose label differs from their point's majority label.

    A point left with fewer than ``min_track_length`` observations (so also a tied point,
    or one without labelled observations) loses all of them.
    """
    active = _active_mask(obs, active)
    votes = label_votes(obs, active)
    agrees = obs["label_id"].to_numpy() == votes.majority[votes.point_codes]
    # The kept observations of a point are exactly its ``top`` majority votes.
    long_enough = (votes.top >= min_track_length) & ~votes.tied
    return active & ~(agrees & long_enough[votes.point_codes])


def motion_removal(
    obs: pd.DataFrame, dynamic_ids: Collection[int], active: np.ndarray | None = None
) -> np.ndarray:
    """Drop every observation of points whose majority label (or a tied top label) is dynamic."""
    active = _active_mask(obs, active)
    votes = label_votes(obs, active)
    dynamic = np.zeros(votes.counts.shape[1], dtype=bool)
    ids = np.asarray([i for i in dynamic_ids if i < len(dynamic)], dtype=np.intp)
    dynamic[ids] = True
    dynamic_point = (votes.top_labels & dynamic).any(axis=1)
    return active & dynamic_point[votes.point_codes]


def apply_in_sequence(obs: pd.DataFrame, validators: Sequence[Validator]) -> np.ndarray:
    """Run validators one after another, each on the observations the previous ones kept."""
    drop = np.zeros(len(obs), dtype=bool)
    for validator in validators:
        drop |= validator(obs, active=~drop)
    return drop


def violation_points(obs: pd.DataFrame, drop: np.ndarray) -> int:
    """Number of points with at least one dropped observation."""
    return int(pd.unique(obs["point3D_id"].to_numpy()[drop]).size)


def group_label_ids(
    class_names: Sequence[str], groups: Mapping[str, Sequence[str]], group: str
) -> list[int]:
    """Label ids of the classes in ``groups[group]`` (an unknown class name is an error)."""
    index = {name: i for i, name in enumerate(class_names)}
    unknown = [name for name in groups[group] if name not in index]
    if unknown:
        raise ValueError(f"group '{group}' names classes not in the class table: {', '.join(unknown)}")
    return sorted(index[name] for name in groups[group])


def _active_mask(obs: pd.DataFrame, active: np.ndarray | None) -> np.ndarray:
    return np.ones(len(obs), dtype=bool) if active is None else np.asarray(active, dtype=bool)
