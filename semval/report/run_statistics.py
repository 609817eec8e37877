"""The statistics stage: a run's ``raw`` row, its validated stages' rows, and the verdict and
GT columns (the rows themselves: :mod:`semval.statistics`)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from semval.io import write_table
from semval.registration.scores import gt_scores
from semval.report.files import StatisticsFiles
from semval.statistics import rows_to_frame, statistics_row

# Figures of the run's observation table (the validate stage puts them on its stage rows).
OBSERVATION_TABLE_COLUMNS: tuple[str, ...] = ("outside_image", "unknown_label")

# Scoring columns -> statistics columns: the n behind each stage's validator precision
# (precision = gt_true_positives / gt_flagged_points; recall's n is the raw row's
# gt_erroneous_points). Renamed because ``flagged_points`` is the reprojection check's own count.
SCORING_COUNTS = {"flagged_points": "gt_flagged_points", "true_positives": "gt_true_positives"}


def run_statistics(files: StatisticsFiles) -> pd.DataFrame:
    """The statistics stage: the run's ``raw`` row followed by the rows of the validated
    stages (``files.stage_tables``). Values of the run as a whole (mapping, the verdict's suspected
    mis-registered images, with ``scoring`` the GT camera errors, the observation table's
    figures) are on every row, so a filter on one stage loses nothing; ``scoring`` (the run's
    GT scoring table, scenes with ground truth) adds per stage the GT-erroneous points and
    each validator's precision/recall with their counts; ``mesh`` (mesh.parquet) each mesher's
    F-score, area and free-space share on the raw and validated rows."""
    from semval.sfm.mapping import load_model, read_run_result

    result = read_run_result(files.result)
    rec = load_model(files.model)
    stage_rows = [r for table in files.stage_tables for r in pd.read_parquet(table).to_dict("records")]
    run_level = {"gating": files.gating, "reason": result.reason, "other_models": result.other_models,
                 "mapping_seconds": result.seconds, "repair": result.repair, "repair_path": result.repair_path,
                 "repair_passes": result.repair_passes,
                 "model_seed": result.seed if result.model_seed is None else result.model_seed,
                 **registration_columns(pd.read_parquet(files.registration)),
                 **{c: stage_rows[0][c] for c in OBSERVATION_TABLE_COLUMNS
                    if stage_rows and c in stage_rows[0]}}
    by_stage = {}
    if files.scoring is not None:
        from semval.evaluation.scoring import camera_error_columns, statistics_extra

        scores = pd.read_parquet(files.scoring)
        if rec is not None:
            run_level.update(camera_error_columns(scores))
        by_stage = statistics_extra(scores)
        counts = scores.set_index("stage")[[c for c in SCORING_COUNTS if c in scores]]
        for stage, values in counts.rename(columns=SCORING_COUNTS).to_dict("index").items():
            by_stage.setdefault(stage, {}).update(values)
    if files.mesh is not None:
        for stage, values in mesh_statistics(files.mesh).items():
            by_stage.setdefault(stage, {}).update(values)
    raw = statistics_row(rec, scene=files.scene, run=files.run, mapper=result.mapper, seed=result.seed,
                         stage="raw", status=result.status)
    rows = [{**r, **run_level, **by_stage.get(r["stage"], {})} for r in [raw, *stage_rows]]
    frame = rows_to_frame(rows)
    write_table(frame, files.output)
    return frame


def registration_columns(verdict: pd.DataFrame) -> dict:
    """The run's verdict figures: suspected mis-registered images and image groups, the images a
    repaired run's repair moved, and with ground truth how many images are really off."""
    registered = verdict[verdict["registered"]]
    columns = {"suspected_misregistered_images": int(registered["misregistered"].sum()),
               "registration_groups": int(registered["group"].nunique()),
               "ambiguous_images": int((verdict["verdict"] == "ambiguous").sum())}
    if "moved_by_repair" in verdict:  # a repaired run: the images its repair moved from their raw places
        columns["repair_moved_images"] = int(verdict["moved_by_repair"].sum())
    if "gt_misregistered" in verdict:
        columns["gt_misregistered_images"] = int(registered["gt_misregistered"].sum())
        # in an even split either group may be called the reference: the groups must be right
        scores = gt_scores(verdict)
        columns.update(verdict_precision=scores["precision"], verdict_recall=scores["recall"])
    return columns


# mesh.parquet columns -> statistics columns {mesher}_{column} on the raw and validated rows.
MESH_STATISTICS_COLUMNS: tuple[str, ...] = ("fscore", "area", "free_space_share")


def mesh_statistics(table: pd.DataFrame | Path) -> dict[str, dict]:
    """Stage -> the mesh columns of that stage's statistics row."""
    frame = pd.read_parquet(table) if not isinstance(table, pd.DataFrame) else table
    out: dict[str, dict] = {}
    for row in frame.to_dict("records"):
        out.setdefault(row["stage"], {}).update({f"{row['mesher']}_{c}": row[c] for c in MESH_STATISTICS_COLUMNS})
    return out
