"""``points_all.ply``: every raw 3D point of a run with what each stage and the ground truth say of it.

One binary little-endian PLY per run, to open in CloudCompare or MeshLab and filter or colour
by its scalar fields (the header's comments repeat this):

* ``x``, ``y``, ``z`` (double): the point in the run's frame (registration.json's
  ``gt_alignment`` maps it into the GT frame);
* ``red``, ``green``, ``blue`` (uchar): the point's colour from the images (COLMAP's);
* ``label`` (uchar): the majority label id of its observations, as in ``points_raw.ply``
  (255: unlabelled or tied);
* ``drop_mask`` (uchar): bit k set when stage k's model no longer has the point (every
  observation dropped, or fewer than two left), bits in :data:`semval.stages.CHECKED_STAGES` order: 1
  consistent, 2 static, 4 unoccluded, 8 reprojection, 16 validated;
* ``flag_mask`` (uchar): the same bits, set when stage k dropped at least one of the point's
  observations (what the GT scoring counts as that validator's flag);
* ``track_length`` (int): observations in the raw model; ``point3D_id`` (int): its COLMAP id,
  the key of observations.parquet and gt_points.parquet;
* ``gt_erroneous`` (int, scenes with ground truth only): 1 GT-erroneous, 0 GT-correct, -1 not
  evaluable (fewer than two observations in GT images).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.classes import UNLABELLED_ID
from semval.stages import CHECKED_STAGES
from semval.validation.ply import write_ply
from semval.validation.points import effective_drop, flagged_points, label_votes, point_codes

_FIELDS = [("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1"),
           ("label", "u1"), ("drop_mask", "u1"), ("flag_mask", "u1"), ("track_length", "<i4"),
           ("point3D_id", "<i4")]


def point_cloud(rec: pycolmap.Reconstruction | None, obs: pd.DataFrame,
                gt_points: pd.DataFrame | None = None) -> np.ndarray:
    """The PLY's vertices (a structured array, by point3D_id) of every point of ``rec``;
    ``gt_points`` (gt_points.parquet) adds ``gt_erroneous``."""
    dtype = np.dtype(_FIELDS + ([("gt_erroneous", "<i4")] if gt_points is not None else []))
    ids = np.array(sorted(rec.point3D_ids()) if rec is not None else [], dtype=np.int64)
    vertices = np.zeros(len(ids), dtype=dtype)
    if not len(ids):
        return vertices
    points = [rec.points3D[int(i)] for i in ids]
    xyz = np.array([p.xyz for p in points])
    colour = np.array([p.color for p in points], dtype=np.uint8)
    vertices["x"], vertices["y"], vertices["z"] = xyz.T
    vertices["red"], vertices["green"], vertices["blue"] = colour.T
    vertices["track_length"] = [p.track.length() for p in points]
    vertices["point3D_id"] = ids
    codes, obs_ids = point_codes(obs)
    row = pd.Index(obs_ids).get_indexer(ids)  # the point's row in the per-point arrays, -1: no observation
    seen = row >= 0
    vertices["label"] = UNLABELLED_ID
    vertices["label"][seen] = label_votes(obs).majority[row[seen]]
    drop_mask, flag_mask = np.zeros(len(obs_ids), np.uint8), np.zeros(len(obs_ids), np.uint8)
    for bit, stage in enumerate(CHECKED_STAGES):
        drop = obs[f"drop_{stage}"].to_numpy(dtype=bool)
        removed = ~flagged_points(codes, ~effective_drop(obs, drop), len(obs_ids))
        drop_mask |= removed.astype(np.uint8) << bit
        flag_mask |= flagged_points(codes, drop, len(obs_ids)).astype(np.uint8) << bit
    vertices["drop_mask"][seen] = drop_mask[row[seen]]
    vertices["flag_mask"][seen] = flag_mask[row[seen]]
    if gt_points is not None:
        verdict = gt_points.set_index("point3D_id").reindex(ids)
        evaluable = verdict["gt_evaluable"].fillna(False).to_numpy(dtype=bool)
        erroneous = verdict["gt_erroneous"].fillna(False).to_numpy(dtype=bool)
        vertices["gt_erroneous"] = np.where(evaluable, erroneous.astype(np.int32), -1)
    return vertices


def header_comments(gt: bool) -> list[str]:
    """The PLY header's comment lines: what every field means."""
    bits = ", ".join(f"{1 << k} {stage}" for k, stage in enumerate(CHECKED_STAGES))
    return ["semval points_all: every raw 3D point of the run, in the run's frame",
            "red green blue: the point's colour from the images",
            f"label: majority label id of its observations ({UNLABELLED_ID} = unlabelled or tied)",
            f"drop_mask: bit set when the stage's model no longer has the point; bits {bits}",
            "flag_mask: same bits, set when the stage dropped at least one of its observations",
            "track_length: observations in the raw model; point3D_id: its COLMAP id",
            "gt_erroneous: 1 GT-erroneous, 0 GT-correct, -1 not evaluable" if gt
            else "no ground truth: no gt_erroneous field"]


def points_all_stage(model: Path, observations: Path, gt_points: Path | None, output: Path) -> int:
    """The points_all stage: write the run's points_all.ply; return how many points it holds."""
    from semval.sfm.mapping import load_model

    verdict = pd.read_parquet(gt_points) if gt_points is not None else None
    vertices = point_cloud(load_model(model), pd.read_parquet(observations), verdict)
    write_ply(output, header_comments(verdict is not None), vertices)
    logger.info("%s: %d points%s", output, len(vertices),
                "" if verdict is None else f", {int((vertices['gt_erroneous'] == 1).sum())} GT-erroneous")
    return len(vertices)
