"""The aggregated statistics tables in the seed report's layout (statistics as rows, runs as columns).

Row labels are the seed report's where a row is one of its rows ("Motion Points Removed",
"Semantic Consistency Constraint Violation Points", ...), with units added: px, m (the GT
frame) and deg. Numbers follow one rule (:func:`format_number`).
"""

from __future__ import annotations

import html
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from semval.io import write_table, write_text
from semval.report.provenance import provenance_html, provenance_markdown
from semval.stages import BY_NAME, CORRECTED_STAGES, MODEL_STAGES, in_report_order
from semval.statistics import rows_to_frame


def format_number(value: float) -> str:
    """3 significant figures, except that no digit before the decimal point is rounded away:
    from 1,000 up a whole number with thousands separators (1620.78 -> 1,621); below 0.001
    scientific (9.06e-05); 4.52556 -> 4.53, 1.0 -> 1.00, 0 -> 0."""
    value = float(value)
    if value == 0 or not math.isfinite(value):
        return f"{value:g}"
    if abs(value) >= 999.5:
        return f"{value:,.0f}"
    if abs(value) < 1e-3:
        return f"{value:.2e}"
    return f"{value:#.3g}".rstrip(".")


def _missing(value) -> bool:
    return value is None or (not isinstance(value, str) and pd.isna(value)) or value == ""


def _count(value) -> str:
    return "" if _missing(value) else f"{int(value):,}"


def _text(value) -> str:
    return "" if _missing(value) else str(value)


def _number(value) -> str:
    return "" if _missing(value) else format_number(value)


def _share(value, hits, total) -> str:
    """A share with its n: "1.00 (1 of 1)"; the share alone when the counts are not known."""
    if _missing(value):
        return "n/a (0 of 0)" if not _missing(total) and total == 0 else ""
    if _missing(hits) or _missing(total):
        return format_number(value)
    return f"{format_number(value)} ({int(hits):,} of {int(total):,})"


def _within(row: pd.Series) -> str:
    """GT images within the threshold as a count with the threshold in metres; falls back to a
    count from the fraction, then to the fraction, when a run's table lacks the columns."""
    fraction, total = row.get("gt_fraction_within"), row.get("gt_images")
    if _missing(fraction):
        return ""
    within = row.get("gt_images_within")
    if _missing(within) and not _missing(total):
        within = round(fraction * total)
    text = (f"{int(within):,} of {int(total):,}" if not _missing(within) and not _missing(total)
            else f"{format_number(fraction)} of the GT images")
    threshold = row.get("gt_threshold")
    return text if _missing(threshold) else f"{text} (< {format_number(threshold)} m)"


@dataclass(frozen=True)
class ReportRow:
    """One row of the report's tables: its label, the column that decides whether it is shown
    (a row whose column is empty for every run of a stage is hidden) and formats its cell, the
    stages whose tables show it (None: every stage), and ``cell`` for a cell that reads more
    than its column."""

    label: str
    column: str
    format: Callable[[object], str] = _text
    stages: tuple[str, ...] | None = None
    cell: Callable[[pd.Series], str] | None = None

    def show(self, row: pd.Series) -> str:
        return self.cell(row) if self.cell is not None else self.format(row.get(self.column))


# The report's rows in order: the seed's, then the check's flags, then GT and run figures.
REPORT_ROWS: tuple[ReportRow, ...] = (
    ReportRow("Status", "status"),
    ReportRow("Cameras", "cameras", _count),
    ReportRow("Images", "images", _count),
    ReportRow("Registered Images", "registered_images", _count),
    ReportRow("Points", "points", _count),
    ReportRow("Observations", "observations", _count),
    ReportRow("Mean Track Length", "mean_track_length", _number),
    ReportRow("Mean Observations per Image", "mean_observations_per_image", _number),
    ReportRow("Mean Re-projection Error (px)", "mean_reprojection_error", _number),
    ReportRow("Semantic Consistency Constraint Violation Points", "violation_points", _count, ("consistent",)),
    ReportRow("Points with an Observation Removed (consistency, motion or occlusion)", "violation_points", _count,
              ("validated",)),
    ReportRow("Motion Points Removed", "points_removed", _count, ("static",)),
    ReportRow("Points Removed", "points_removed", _count, tuple(s for s in CORRECTED_STAGES if s != "static")),
    ReportRow("Observations Removed", "observations_removed", _count, CORRECTED_STAGES),
    ReportRow("Points Flagged (not removed)", "flagged_points", _count, ("reprojection",)),
    ReportRow("Observations of Flagged Points (not removed)", "observations_removed", _count, ("reprojection",)),
    ReportRow("Outlier Images (suspected mis-registration)", "outlier_images", _count, ("reprojection",)),
    ReportRow("Median Image Conflict Score", "median_image_score", _number, ("reprojection",)),
    ReportRow("Suspected Mis-registered Images (verdict)", "suspected_misregistered_images", _count, ("raw",)),
    ReportRow("Images Moved by the Repair (repaired runs)", "repair_moved_images", _count, ("raw",)),
    ReportRow("GT Mis-registered Images", "gt_misregistered_images", _count, ("raw",)),
    ReportRow("GT Images Within Threshold", "gt_fraction_within", stages=("raw",), cell=_within),
    ReportRow("GT Median Camera Centre Error (m)", "gt_median_centre_error", _number, ("raw",)),
    ReportRow("GT 90th-percentile Camera Centre Error (m)", "gt_p90_centre_error", _number, ("raw",)),
    ReportRow("GT Max Camera Centre Error (m)", "gt_max_centre_error", _number, ("raw",)),
    ReportRow("GT Median Camera Rotation Error (deg)", "gt_median_rotation_error_deg", _number, ("raw",)),
    ReportRow("GT 90th-percentile Camera Rotation Error (deg)", "gt_p90_rotation_error_deg", _number, ("raw",)),
    ReportRow("GT Max Camera Rotation Error (deg)", "gt_max_rotation_error_deg", _number, ("raw",)),
    ReportRow("GT Erroneous Points", "gt_erroneous_points", _count, MODEL_STAGES),
    ReportRow("GT Erroneous Points Fraction", "gt_erroneous_fraction", _number, MODEL_STAGES),
    ReportRow("GT Erroneous Points, Were the Flagged Removed", "gt_erroneous_points", _count, ("reprojection",)),
    ReportRow("GT Erroneous Points Fraction, Were the Flagged Removed", "gt_erroneous_fraction", _number,
              ("reprojection",)),
    ReportRow("Validator Precision (vs GT-erroneous points)", "precision", cell=lambda r: _share(
        r.get("precision"), r.get("gt_true_positives"), r.get("gt_flagged_points"))),
    ReportRow("Validator Recall", "recall", cell=lambda r: _share(
        r.get("recall"), r.get("gt_true_positives"), r.get("raw_gt_erroneous_points"))),
    ReportRow("GT-Correct Points Removed", "gt_correct_removed_points", _count, CORRECTED_STAGES),
    ReportRow("GT-Correct Points Removed Fraction", "gt_correct_removed_fraction", _number, CORRECTED_STAGES),
    ReportRow("Other Models", "other_models", _count, ("raw",)),
    ReportRow("Failure Reason", "reason"),
)


def stage_table(frame: pd.DataFrame, scene: str, stage: str) -> pd.DataFrame:
    """One report table: statistic rows x run columns (runs sorted by id). A row is shown
    when its stage lists it and some run has a value."""
    scene_rows = frame[frame.scene == scene]
    raw = scene_rows[scene_rows.stage == "raw"].set_index("run")
    rows = scene_rows[scene_rows.stage == stage].sort_values("run")
    if "gt_erroneous_points" in raw:  # recall is measured against the raw model's GT-erroneous points
        rows = rows.assign(raw_gt_erroneous_points=rows.run.map(raw["gt_erroneous_points"]))
    shown = [spec for spec in REPORT_ROWS
             if (spec.stages is None or stage in spec.stages) and spec.column in rows.columns
             and not rows[spec.column].map(_missing).all()]
    table = pd.DataFrame({run: [spec.show(row) for spec in shown] for run, (_, row) in zip(rows.run, rows.iterrows())},
                         index=pd.Index([spec.label for spec in shown], name="Statistic"))
    return table


def _markdown(table: pd.DataFrame) -> str:
    header = "| " + " | ".join([table.index.name or "", *table.columns]) + " |"
    rule = "|" + "|".join(["---"] + ["---:"] * len(table.columns)) + "|"
    body = ["| " + " | ".join([label, *values]) + " |" for label, values in
            zip(table.index, table.to_numpy().tolist())]
    return "\n".join([header, rule, *body])


def tables_by_scene(frame: pd.DataFrame) -> list[tuple[str, str, pd.DataFrame]]:
    """(scene, stage, table) in scene order, then the report's stage order."""
    out = []
    for scene in sorted(frame.scene.unique()):
        present = set(frame[frame.scene == scene].stage)
        for stage in in_report_order(present):
            out.append((scene, stage, stage_table(frame, scene, stage)))
    return out


def _title(stage: str) -> str:
    return BY_NAME[stage].title if stage in BY_NAME else stage


def statistics_markdown(tables: list[tuple[str, str, pd.DataFrame]]) -> str:
    """statistics.md: every table of :func:`tables_by_scene`."""
    parts = ["# Reconstruction statistics", ""]
    last_scene = None
    for scene, stage, table in tables:
        if scene != last_scene:
            parts += [f"## Scene `{scene}`", ""]
            last_scene = scene
        parts += [f"### {_title(stage)} (`{stage}`)", ""]
        if stage in BY_NAME:
            parts += [BY_NAME[stage].note, ""]
        parts += [_markdown(table), ""]
    return "\n".join(parts)


def statistics_html(tables: list[tuple[str, str, pd.DataFrame]], provenance: str = "") -> str:
    """statistics.html: every table of :func:`tables_by_scene`, then ``provenance`` (an HTML fragment)."""
    style = ("body{font-family:sans-serif;margin:2em;max-width:80em}table{border-collapse:collapse;"
             "margin-bottom:2em}td,th{border-bottom:1px dashed #999;padding:.3em .8em;text-align:right}"
             "th:first-child,td:first-child{text-align:left}caption{font-weight:bold;padding:.5em}"
             "table.provenance td,table.provenance th{text-align:left}p.note{max-width:60em;color:#333}")
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>Reconstruction statistics</title>",
             f"<style>{style}</style></head><body><h1>Reconstruction statistics</h1>"]
    last_scene = None
    for scene, stage, table in tables:
        if scene != last_scene:
            parts.append(f"<h2>Scene <code>{html.escape(scene)}</code></h2>")
            last_scene = scene
        head = "".join(f"<th>{html.escape(str(c))}</th>" for c in ["Statistic", *table.columns])
        body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in [label, *values]) + "</tr>"
                       for label, values in zip(table.index, table.to_numpy().tolist()))
        caption = html.escape(f"{_title(stage)} ({stage})")
        note = f"<p class='note'>{html.escape(BY_NAME[stage].note)}</p>" if stage in BY_NAME else ""
        parts.append(f"{note}<table><caption>{caption}</caption><tr>{head}</tr>{body}</table>")
    parts += [provenance, "</body></html>"]
    return "\n".join(parts)


def aggregate(tables: list[Path], output: Path, markdown: Path, html_path: Path, provenance: Path) -> pd.DataFrame:
    """The aggregate stage: every run's rows in one Parquet table (scene, run, then report
    order of stages) plus the report tables and the provenance record."""
    frames = [pd.read_parquet(p) for p in tables]
    frame = rows_to_frame(pd.concat(frames, ignore_index=True).to_dict("records")) if frames \
        else rows_to_frame([])
    frame = frame.sort_values(["scene", "run", "stage"], kind="stable", ignore_index=True)
    write_table(frame, output)
    Path(markdown).parent.mkdir(parents=True, exist_ok=True)
    record = json.loads(Path(provenance).read_text())
    report_tables = tables_by_scene(frame)
    write_text(markdown, statistics_markdown(report_tables) + "\n" + provenance_markdown(record))
    write_text(html_path, statistics_html(report_tables, provenance_html(record)))
    return frame
