"""The validate stage: label every observation of a run, apply the validators, write corrected models.

Stages, each a drop mask over the observation table (semval.validators), each model
written from the raw one as in the seed report's separate tables: ``consistent``
(semantic consistency), ``static`` (motion removal), ``unoccluded`` (points seen through
opaque surfaces built from the run's own points) and ``validated`` (all steps in order).
The semantic reprojection check is reported as a ``reprojection`` row (flags, no model).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import semval  # noqa: F401  (import order: cv2 before pycolmap)
import numpy as np
import pandas as pd

from semval.classes import class_palette
from semval.correct import stage_masks, validation_steps, write_stage_models
from semval.export import write_labelled_ply
from semval.io import atomic_directory
from semval.observations import (OBSERVATION_COLUMNS, build_observations, label_loader,
                                 write_labelled_points_csv, write_observations)
from semval.occlusion import CameraCentres, OcclusionCheck, OcclusionOptions, median_distance, write_flagged_ply
from semval.reprojection import ReprojectionOptions, reprojection_check
from semval.surfaces import PlaneOptions, build_surfaces, write_surfaces_ply
from semval.segmentation import SegmentationConfig
from semval.sfm import load_model, read_run_result
from semval.statistics import rows_to_frame, statistics_row, write_table
from semval.validators import group_label_ids

VALIDATED_STAGES = ("consistent", "static", "unoccluded", "validated")
EXTRA_OUTPUTS = ("points_occluded.ply", "surfaces.ply")


@dataclass(frozen=True)
class ValidationOptions:
    """The config's ``validation`` block: the thresholds a user may tune per scene.

    The occlusion defaults are measured, not the seed's rule (any observation behind a
    surface at 2% of the median distance): on the real Strecha scenes, whose runs are
    correct, that rule removed 13-30% of the points; a tolerance of 5% and at least half
    of a point's observations occluded removes 1-8% there and keeps precision 0.90 on the
    folded synthetic square (README, Validation; bench/bench_occlusion.py, tolerance part).
    """

    min_track_length: int = 2
    occlusion_tolerance_fraction: float = 0.05  # of the median camera-to-point distance
    reprojection_point_threshold: float = 0.5
    outlier_z: float = 3.5
    occlusion_min_fraction: float | None = 0.5  # None: one occluded observation flags the point
    surface_cell_fraction: float = PlaneOptions.cell_fraction  # plane occupancy cell, of the median distance

    def occlusion(self) -> OcclusionOptions:
        if self.occlusion_min_fraction is None:
            return OcclusionOptions(tolerance_fraction=self.occlusion_tolerance_fraction)
        return OcclusionOptions(tolerance_fraction=self.occlusion_tolerance_fraction, min_occluded=None,
                                min_fraction=self.occlusion_min_fraction)

    def planes(self) -> PlaneOptions:
        return PlaneOptions(cell_fraction=self.surface_cell_fraction)

    def reprojection(self) -> ReprojectionOptions:
        return ReprojectionOptions(point_threshold=self.reprojection_point_threshold, image_z=self.outlier_z)


def validate_run(scene: str, run: str, model_dir: Path, result_path: Path, labels_dir: Path,
                 seg_cfg: dict | None, run_dir: Path, options: ValidationOptions = ValidationOptions()
                 ) -> pd.DataFrame:
    """Write the run's observation table, labelled CSV, corrected models, PLYs and stage rows."""
    run_dir = Path(run_dir)
    result = read_run_result(result_path)
    rec = load_model(model_dir)
    fields = dict(scene=scene, run=run, mapper=result.mapper, seed=result.seed)
    if rec is None:  # a failed run: empty outputs, rows that say so
        empty = pd.DataFrame(columns=list(OBSERVATION_COLUMNS))
        write_observations(empty, run_dir / "observations.parquet")
        write_labelled_points_csv(empty, run_dir / "labelled_points.csv")
        for stage in VALIDATED_STAGES:
            with atomic_directory(run_dir / stage):
                pass
        for name in ("points_raw.ply", "points_validated.ply", *EXTRA_OUTPUTS):
            write_labelled_ply(empty.assign(label_id=np.uint8(0)), run_dir / name, class_palette(()))
        for name in ("reprojection_images.parquet", "reprojection_points.parquet"):
            write_table(pd.DataFrame(), run_dir / name)
        rows = [statistics_row(None, stage=s, status="failed", reason=result.reason, **fields)
                for s in (*VALIDATED_STAGES, "reprojection")]
        frame = rows_to_frame(rows)
        write_table(frame, run_dir / "validation.parquet")
        return frame

    classes, groups = SegmentationConfig.from_mapping(seg_cfg or {}).label_space()
    labels = label_loader(Path(labels_dir))
    table = build_observations(rec, labels, classes)
    obs = table.frame
    dynamic = group_label_ids(classes, groups, "dynamic")
    opaque = group_label_ids(classes, groups, "opaque")
    palette = class_palette(classes)

    centres = CameraCentres.from_reconstruction(rec)
    surfaces = build_surfaces(obs, opaque, scale=median_distance(obs, centres), plane_options=options.planes())
    write_surfaces_ply(surfaces, run_dir / "surfaces.ply", palette)
    occlusion = OcclusionCheck(centres, surfaces, opaque, options.occlusion())
    steps = {**validation_steps(dynamic, options.min_track_length), "unoccluded": occlusion}
    masks = stage_masks(obs, steps)
    rows, _ = write_stage_models(rec, obs, run_dir, masks, **fields)
    for row in rows:
        row.update(outside_image=table.outside_image, unknown_label=table.unknown_label)
    obs["occluded"] = occlusion.observe(obs)
    write_flagged_ply(obs, masks["unoccluded"], run_dir / "points_occluded.ply")

    # People and cars hide what is behind them, so they are no evidence of a conflict.
    hiders = [i for i in dynamic if classes[i] != "sky"]
    check = reprojection_check(obs, rec, labels, occlusion.scene, num_classes=len(classes), ignore_ids=hiders,
                               options=options.reprojection(), active=~masks["validated"])
    write_table(check.images, run_dir / "reprojection_images.parquet")
    write_table(check.points, run_dir / "reprojection_points.parquet")
    summary = check.summary()
    rows.append(statistics_row(rec, stage="reprojection", reference=rec, **fields,
                               flagged_points=summary["flagged_points"],
                               outlier_images=summary["outlier_images"],
                               median_image_score=summary["median_image_score"]))
    rows[-1]["observations_removed"] = summary["observations_removed"]
    for stage, drop in {**masks, "reprojection": check.drop}.items():
        obs[f"drop_{stage}"] = drop
    write_observations(obs, run_dir / "observations.parquet")
    write_labelled_points_csv(obs, run_dir / "labelled_points.csv")
    write_labelled_ply(obs, run_dir / "points_raw.ply", palette)
    write_labelled_ply(obs, run_dir / "points_validated.ply", palette, drop=masks["validated"])
    frame = rows_to_frame(rows)
    write_table(frame, run_dir / "validation.parquet")
    print(f"[validate] {scene}/{run}: {len(obs)} observations, "
          + ", ".join(f"{r['stage']} {r['points']} points" for r in rows), flush=True)
    return frame
