"""Validators: functions over the observation table that return the observations to drop.

Every validator has the form ``validator(obs, active=None) -> np.ndarray`` (one bool per
row, True = drop). ``active`` marks the observations still in the model, so validators
can run one after another on the same table without copying it (see
:func:`apply_in_sequence`); inactive rows never vote and are never marked.

Voting rules shared by the validators (documented in docs/method.md and tested):

* **Evidence** (:class:`LabelEvidence`): an observation's label votes only when it is
  labelled and its keypoint is not within ``min_boundary_distance`` of another class group
  in its label map (keypoints lie on class edges, where segmentation is least reliable).
  Labels are compared by class group (:func:`semval.classes.group_partition`): ``wall``
  against ``building`` is no conflict, ``building`` against ``vegetation`` is.
* **Unlabelled observations** (keypoint outside the image, or a value that is no class)
  never vote, and semantic consistency drops them, since they cannot be shown to agree.
* **Ties**: when two or more groups share the highest vote count the point has no
  majority, so no observation can be shown to be the wrong one: semantic consistency keeps
  them all; motion removal removes the point when any of the tied labels is dynamic (a
  point as much car as building is not trusted for static mapping).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from semval.classes import UNLABELLED_ID
from semval.validation.points import LabelVotes, label_votes, reliable_votes

Validator = Callable[..., np.ndarray]  # validator(obs, active=mask) -> drop mask


@dataclass(frozen=True)
class LabelEvidence:
    """Which observations' labels are evidence, and how labels are compared."""

    partition: np.ndarray | None  # label id -> group id (group_partition); None: by class
    min_boundary_distance: float  # of the image's longer side (validation.label_boundary_fraction)


def semantic_consistency(
    obs: pd.DataFrame, min_track_length: int = 2, active: np.ndarray | None = None,
    evidence: LabelEvidence | None = None,
) -> np.ndarray:
    """Drop observations whose label contradicts their point's majority label.

    Only evidence votes and only evidence can contradict; unlabelled observations are
    dropped. A point left with fewer than ``min_track_length`` observations loses all of them.
    """
    active = _active_mask(obs, active)
    partition = evidence.partition if evidence is not None else None
    voting = active & reliable_votes(obs, evidence.min_boundary_distance if evidence is not None else 0.0)
    votes = label_votes(obs, voting, partition)
    codes = votes.point_codes
    labels = obs["label_id"].to_numpy()
    grouped = partition[labels] if partition is not None else labels
    has_majority = (votes.top > 0) & ~votes.tied
    contradicts = voting & has_majority[codes] & (grouped != votes.majority[codes])
    drop = active & ((labels == UNLABELLED_ID) | contradicts)
    kept = np.bincount(codes[active & ~drop], minlength=len(votes.top))
    return active & (drop | (kept < min_track_length)[codes])


@dataclass(frozen=True)
class SkyAtInfinity:
    """Sky is dynamic only at infinity: a point labelled sky that its cameras triangulate at a
    finite depth is a roof line, chimney or finial the network called sky, not the sky."""

    sky_ids: tuple[int, ...]  # the dynamic classes that are sky
    finite: np.ndarray  # per point (point_codes order): triangulated at a finite depth


def motion_removal(
    obs: pd.DataFrame, dynamic_ids: Collection[int], active: np.ndarray | None = None,
    evidence: LabelEvidence | None = None, sky: SkyAtInfinity | None = None,
) -> np.ndarray:
    """Drop every observation of points whose majority label (or a tied top label) is dynamic.

    The majority is taken over the point's evidence. A point with no evidence (every keypoint
    near a class edge, such as a roof line against the sky) whose labels say dynamic is not
    removed outright: only its dynamic-labelled observations are dropped. With ``sky``, a
    finite point's sky label is no reason to drop anything.
    """
    active = _active_mask(obs, active)
    reliable = active & reliable_votes(obs, evidence.min_boundary_distance if evidence is not None else 0.0)
    by_evidence = label_votes(obs, reliable)
    codes = by_evidence.point_codes
    drop = active & _moving(by_evidence, dynamic_ids, sky)[codes]
    if not reliable[active].all():
        no_evidence = (by_evidence.top == 0) & _moving(label_votes(obs, active), dynamic_ids, sky)
        labels = obs["label_id"].to_numpy()
        dynamic_label = np.isin(labels, np.asarray(list(dynamic_ids), dtype=labels.dtype))
        if sky is not None:
            dynamic_label &= ~(np.isin(labels, np.asarray(sky.sky_ids, dtype=labels.dtype)) & sky.finite[codes])
        drop |= active & no_evidence[codes] & dynamic_label
    return drop


def _moving(votes: LabelVotes, dynamic_ids: Collection[int], sky: SkyAtInfinity | None) -> np.ndarray:
    """Per point: a top label is dynamic (sky counting only for points at infinity)."""
    if sky is None:
        return _dynamic_top(votes, dynamic_ids)
    others = [i for i in dynamic_ids if i not in sky.sky_ids]
    return _dynamic_top(votes, others) | (_dynamic_top(votes, sky.sky_ids) & ~sky.finite)


def _dynamic_top(votes: LabelVotes, dynamic_ids: Collection[int]) -> np.ndarray:
    dynamic = np.zeros(votes.counts.shape[1], dtype=bool)
    ids = np.asarray([i for i in dynamic_ids if i < len(dynamic)], dtype=np.intp)
    dynamic[ids] = True
    return (votes.top_labels & dynamic).any(axis=1)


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
