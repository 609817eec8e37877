"""The validate stage: label every observation of a run, apply the validators, write corrected models.

Stages, each a drop mask over the observation table (semval.validation.validators), each model
written from the raw one as in the seed report's separate tables: ``consistent``
(semantic consistency), ``static`` (motion removal), ``unoccluded`` (points seen through
opaque surfaces built from the run's own points) and ``validated`` (all steps in order).
The semantic reprojection check is reported as a ``reprojection`` row (flags, no model).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from semval import logger
from semval.cameras import CameraCentres, ModelCameras, median_distance
from semval.classes import class_palette, group_partition
from semval.config import options_from_config
from semval.io import atomic_directory, write_table
from semval.semantics.config import SegmentationConfig
from semval.semantics.outputs import label_loader
from semval.sfm.mapping import load_model, read_run_result
from semval.stages import CORRECTED_STAGES
from semval.statistics import rows_to_frame, statistics_row
from semval.validation.observations import (
    build_observations,
    empty_observations,
    write_labelled_points_csv,
    write_observations,
)
from semval.validation.occlusion import OcclusionOptions, cast_occlusion
from semval.validation.outputs import ValidateFiles, ValidationOutputs
from semval.validation.ply import write_flagged_ply, write_labelled_ply
from semval.validation.points import triangulation_angles
from semval.validation.reprojection import ReprojectionOptions, reprojection_check
from semval.validation.surfaces import PlaneOptions, build_surfaces, write_surfaces_ply
from semval.validation.validators import LabelEvidence, SkyAtInfinity, group_label_ids
from semval.validation.writer import stage_masks, validation_steps, write_stage_models


@dataclass(frozen=True)
class ValidationOptions:
    """The config's ``validation`` block (defaults and their measured reasons: the schema)."""

    min_track_length: int
    occlusion_tolerance_fraction: float
    reprojection_point_threshold: float
    outlier_z: float
    occlusion_min_fraction: float | None
    occlusion_min_support: float | None
    surface_cell_fraction: float
    label_boundary_fraction: float
    reprojection_neighbourhood_fraction: float
    sky_min_triangulation_deg: float | None

    @classmethod
    def from_config(cls, block: dict | None = None) -> ValidationOptions:
        return options_from_config(cls, "validation", block)

    def occlusion(self) -> OcclusionOptions:
        return OcclusionOptions(tolerance_fraction=self.occlusion_tolerance_fraction,
                                min_fraction=self.occlusion_min_fraction,
                                min_support=self.occlusion_min_support)

    def evidence(self, partition) -> LabelEvidence:
        return LabelEvidence(partition=partition, min_boundary_distance=self.label_boundary_fraction)

    def sky(self, obs: pd.DataFrame, centres: CameraCentres, sky_ids: tuple[int, ...]) -> SkyAtInfinity | None:
        """Which points labelled ``sky_ids`` are at a finite depth (None: the seed's rule, sky
        is always dynamic)."""
        if self.sky_min_triangulation_deg is None:
            return None
        angles = triangulation_angles(obs, centres.lookup(obs["image_id"].to_numpy()))
        return SkyAtInfinity(sky_ids, angles >= self.sky_min_triangulation_deg)

    def planes(self) -> PlaneOptions:
        return PlaneOptions(cell_fraction=self.surface_cell_fraction)

    def reprojection(self) -> ReprojectionOptions:
        return ReprojectionOptions(point_threshold=self.reprojection_point_threshold, image_z=self.outlier_z,
                                   neighbourhood_fraction=self.reprojection_neighbourhood_fraction)


def sky_ids(classes, dynamic: list[int]) -> tuple[int, ...]:
    """The dynamic classes that are sky: at infinity, not moving (motion removal keeps them at
    a finite depth), and hiding nothing behind them (the reprojection check)."""
    return tuple(i for i in dynamic if classes[i] == "sky")


def validate_run(files: ValidateFiles, outputs: ValidationOutputs, segmentation: dict | None,
                 options: ValidationOptions) -> pd.DataFrame:
    """Write the run's observation table, labelled CSV, corrected models, PLYs and stage rows
    (``segmentation``: the scene's resolved segmentation block, for its label space)."""
    scene, run, model_dir = files.scene, files.run, files.model
    result = read_run_result(files.result)
    rec = load_model(model_dir)
    fields = dict(scene=scene, run=run, mapper=result.mapper, seed=result.seed)
    if rec is None:  # a failed run: empty outputs, rows that say so
        empty = empty_observations()
        write_observations(empty, outputs.observations)
        write_labelled_points_csv(empty, outputs.csv)
        for stage in CORRECTED_STAGES:
            with atomic_directory(outputs.model(stage)):
                pass
        for path in (outputs.ply_raw, outputs.ply_validated, outputs.ply_occluded, outputs.surfaces):
            write_labelled_ply(empty.assign(label_id=np.uint8(0)), path, class_palette(()))
        for path in (outputs.reprojection_images, outputs.reprojection_points):
            write_table(pd.DataFrame(), path)
        rows = [statistics_row(None, stage=s, status="failed", reason=result.reason, **fields)
                for s in (*CORRECTED_STAGES, "reprojection")]
        frame = rows_to_frame(rows)
        write_table(frame, outputs.rows)
        return frame

    fields["status"] = result.status  # a partial run's stages are partial too
    classes, groups = SegmentationConfig.from_mapping(segmentation or {}).label_space()
    labels = label_loader(Path(files.labels))
    partition = group_partition(classes, groups)
    evidence = options.evidence(partition)
    table = build_observations(model_dir, labels, classes, partition=partition)  # read in bulk from its files
    obs = table.frame
    dynamic = group_label_ids(classes, groups, "dynamic")
    sky = sky_ids(classes, dynamic)
    opaque = group_label_ids(classes, groups, "opaque")
    palette = class_palette(classes)

    centres = ModelCameras.of(rec).by_id()
    surfaces = build_surfaces(obs, opaque, options.planes(), scale=median_distance(obs, centres))
    occlusion = cast_occlusion(obs, centres, surfaces, opaque, options.occlusion())
    steps = {**validation_steps(dynamic, options.min_track_length, evidence, options.sky(obs, centres, sky)),
             "unoccluded": occlusion}
    masks = stage_masks(obs, steps)
    write_surfaces_ply(occlusion.scene.surfaces, outputs.surfaces, palette)
    rows, _ = write_stage_models(rec, obs, {stage: outputs.model(stage) for stage in masks}, masks, **fields)
    for row in rows:
        row.update(outside_image=table.outside_image, unknown_label=table.unknown_label)
    obs["occluded"] = occlusion.occluded
    write_flagged_ply(obs, masks["unoccluded"], outputs.ply_occluded)

    # People and cars hide what is behind them, so they are no evidence of a conflict.
    hiders = [i for i in dynamic if i not in sky]
    check = reprojection_check(obs, rec, labels, occlusion.scene, occlusion.tolerance, options.reprojection(),
                               num_classes=len(classes), ignore_ids=hiders, active=~masks["validated"],
                               evidence=evidence)
    write_table(check.images, outputs.reprojection_images)
    write_table(check.points, outputs.reprojection_points)
    summary = check.summary()
    rows.append(statistics_row(rec, stage="reprojection", reference=rec, **fields,
                               flagged_points=summary["flagged_points"],
                               outlier_images=summary["outlier_images"],
                               median_image_score=summary["median_image_score"]))
    rows[-1]["observations_removed"] = summary["observations_removed"]
    for stage, drop in {**masks, "reprojection": check.drop}.items():
        obs[f"drop_{stage}"] = drop
    write_observations(obs, outputs.observations)
    write_labelled_points_csv(obs, outputs.csv)
    write_labelled_ply(obs, outputs.ply_raw, palette)
    write_labelled_ply(obs, outputs.ply_validated, palette, drop=masks["validated"])
    frame = rows_to_frame(rows)
    write_table(frame, outputs.rows)
    logger.info("%s/%s: occlusion: %d of the fitted surface cells carved as seen-through",
                scene, run, occlusion.carved_cells)
    logger.info("%s/%s: %d observations, %s", scene, run, len(obs),
                ", ".join(f"{r['stage']} {r['points']} points" for r in rows))
    return frame
