"""The statistics stage: a run's ``raw`` row, its validated stages' rows, and the verdict and
GT columns (the rows themselves: :mod:`semval.statistics`)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from semval.io import write_table
from semval.registration.verdict import gt_scores
from semval.statistics import rows_to_frame, statistics_row


def run_statistics(scene: str, run: str, model_dir: Path, result_path: Path, output: Path,
                   stage_tables: list[Path], gating: str, registration: Path,
                   scoring: Path | None = None) -> pd.DataFrame:
    """The statistics stage: the run's ``raw`` row followed by the rows of the validated
    stages (``stage_tables``). ``registration`` (the run's verdict) adds the suspected
    mis-registered images to the raw row; ``scoring`` (the run's GT scoring table, scenes with
    ground truth) adds the GT camera errors to the raw row and, per stage, the GT-erroneous
    fraction and each validator's precision/recall."""
    from semval.sfm.mapping import load_model, read_run_result

    result = read_run_result(result_path)
    rec = load_model(model_dir)
    extra = {"gating": gating, "reason": result.reason, "other_models": result.other_models,
             "mapping_seconds": result.seconds, "repair": result.repair,
             **registration_columns(pd.read_parquet(registration))}
    row = statistics_row(rec, scene=scene, run=run, mapper=result.mapper, seed=result.seed,
                         stage="raw", status=result.status, **extra)
    rows = [row] + [{**r, "gating": gating}
                    for table in stage_tables for r in pd.read_parquet(table).to_dict("records")]
    if scoring is not None:
        from semval.evaluation.scoring import camera_error_columns, statistics_extra

        if rec is not None:
            row.update(camera_error_columns(scoring))
        by_stage = statistics_extra(scoring)
        for r in rows:
            r.update(by_stage.get(r["stage"], {}))
    frame = rows_to_frame(rows)
    write_table(frame, output)
    return frame


def registration_columns(verdict: pd.DataFrame) -> dict:
    """The raw row's verdict figures: suspected mis-registered images and image groups, and with
    ground truth how many images are really off."""
    registered = verdict[verdict["registered"]]
    columns = {"suspected_misregistered_images": int(registered["misregistered"].sum()),
               "registration_groups": int(registered["group"].nunique()),
               "ambiguous_images": int((verdict["verdict"] == "ambiguous").sum())}
    if "gt_misregistered" in verdict:
        columns["gt_misregistered_images"] = int(registered["gt_misregistered"].sum())
        # in an even split either group may be called the reference: the groups must be right
        scores = gt_scores(verdict)
        columns.update(verdict_precision=scores["precision"], verdict_recall=scores["recall"])
    return columns
