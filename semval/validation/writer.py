"""The one writer of corrected models, and the composition of the validation stages.

A drop mask (one bool per row of the observation table) is applied to a copy of the
run's raw Reconstruction with pycolmap: whole points first (``delete_point3D``, one call
per point: measured 1.7 us per point against 2.5 us per observation, 14 us per point of
track length 5.6, for ``delete_observation``), then the single observations of the points
that stay. COLMAP keeps no point with fewer than two observations (its
``delete_observation`` deletes such a point), so :func:`effective_drop` extends a mask the
same way beforehand; the written model then equals the table with the effective mask
applied, which :func:`table_statistics` reports.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval.io import write_model
from semval.statistics import statistics_row
from semval.validation.points import effective_drop, flagged_points, point_codes
from semval.validation.validators import (
    LabelEvidence,
    SkyAtInfinity,
    Validator,
    apply_in_sequence,
    motion_removal,
    semantic_consistency,
    violation_points,
)

VALIDATED = "validated"




def apply_drop(
    rec: pycolmap.Reconstruction, obs: pd.DataFrame, drop: np.ndarray
) -> pycolmap.Reconstruction:
    """A copy of ``rec`` without the dropped observations (``obs`` must be ``rec``'s table)."""
    if len(obs) != rec.compute_num_observations():
        raise ValueError(
            f"observation table has {len(obs)} rows but the model {rec.compute_num_observations()} "
            "observations; build the table from this model")
    drop = effective_drop(obs, np.asarray(drop, dtype=bool))
    codes, point_ids = point_codes(obs)
    whole_point = ~flagged_points(codes, ~drop, len(point_ids))
    corrected = pycolmap.Reconstruction(rec)
    for point3D_id in point_ids[whole_point].tolist():
        corrected.delete_point3D(point3D_id)
    single = drop & ~whole_point[codes]
    for image_id, point2D_idx in zip(
        obs["image_id"].to_numpy()[single].tolist(), obs["point2D_idx"].to_numpy()[single].tolist()
    ):
        corrected.delete_observation(image_id, point2D_idx)
    return corrected


def correct_model(
    rec: pycolmap.Reconstruction, obs: pd.DataFrame, drop: np.ndarray, model_dir: Path
) -> pycolmap.Reconstruction:
    """Apply ``drop`` to a copy of ``rec``, write it to ``model_dir``, and return it."""
    corrected = apply_drop(rec, obs, drop)
    write_model(corrected, model_dir)
    return corrected


def table_statistics(obs: pd.DataFrame, drop: np.ndarray | None = None) -> dict[str, float | int]:
    """Points, observations and mean track length of the model the writer makes from ``drop``."""
    kept = ~effective_drop(obs, drop) if drop is not None else np.ones(len(obs), dtype=bool)
    points = int(pd.unique(obs["point3D_id"].to_numpy()[kept]).size)
    observations = int(np.count_nonzero(kept))
    return {
        "points": points, "observations": observations,
        "mean_track_length": observations / points if points else 0.0,
    }


def validation_steps(dynamic_ids: Collection[int], min_track_length: int = 2,
                     evidence: LabelEvidence | None = None, sky: SkyAtInfinity | None = None) -> dict[str, Validator]:
    """The stage name and validator of each validation step, in the validated model's order.

    A later step (occlusion, reprojection) is one more entry: it becomes its own stage on the
    raw model and joins the ``validated`` sequence.
    """
    return {
        "consistent": partial(semantic_consistency, min_track_length=min_track_length, evidence=evidence),
        "static": partial(motion_removal, dynamic_ids=tuple(dynamic_ids), evidence=evidence, sky=sky),
    }


def stage_masks(obs: pd.DataFrame, steps: Mapping[str, Validator]) -> dict[str, np.ndarray]:
    """Each step's drop mask on the raw table, plus ``validated``: all steps in sequence."""
    masks = {stage: validator(obs, active=None) for stage, validator in steps.items()}
    masks[VALIDATED] = apply_in_sequence(obs, list(steps.values()))
    return masks


def write_stage_models(
    rec: pycolmap.Reconstruction,
    obs: pd.DataFrame,
    model_dirs: Mapping[str, Path],
    masks: Mapping[str, np.ndarray],
    **row_fields,
) -> tuple[list[dict], dict[str, pycolmap.Reconstruction]]:
    """Write ``model_dirs[stage]`` for each mask; statistics rows and models per stage.

    ``row_fields`` (scene, run, mapper, seed) go to :func:`semval.statistics.statistics_row`;
    points_removed and observations_removed are relative to the raw ``rec``.
    """
    rows, models = [], {}
    for stage, drop in masks.items():
        corrected = correct_model(rec, obs, drop, Path(model_dirs[stage]))
        rows.append(statistics_row(
            corrected, stage=stage, reference=rec,
            violation_points=violation_points(obs, drop), **row_fields))
        models[stage] = corrected
    return rows, models
