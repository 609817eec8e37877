"""The aggregated statistics tables in the seed report's layout (statistics as rows, runs as columns)."""

from __future__ import annotations

import html
import json
from pathlib import Path

import pandas as pd

from semval.io import write_table, write_text
from semval.report.provenance import provenance_markdown
from semval.statistics import STAGES, rows_to_frame

# Row labels of the report's tables, in its order, and the column each reads.
REPORT_ROWS: tuple[tuple[str, str], ...] = (
    ("Status", "status"),
    ("Cameras", "cameras"),
    ("Images", "images"),
    ("Registered Images", "registered_images"),
    ("Points", "points"),
    ("Observations", "observations"),
    ("Mean Track Length", "mean_track_length"),
    ("Mean Observations per Image", "mean_observations_per_image"),
    ("Mean Re-projection Error", "mean_reprojection_error"),
    ("Semantic Consistency Constraint Violation Points", "violation_points"),
    ("Flagged Points", "flagged_points"),
    ("Outlier Images (suspected mis-registration)", "outlier_images"),
    ("Median Image Conflict Score", "median_image_score"),
    ("Points Removed", "points_removed"),
    ("Observations Removed", "observations_removed"),
    ("GT Median Camera Centre Error", "gt_median_centre_error"),
    ("GT Images Within Threshold", "gt_fraction_within"),
    ("GT Erroneous Points Fraction", "gt_erroneous_fraction"),
    ("Validator Precision (vs GT-erroneous points)", "precision"),
    ("Validator Recall", "recall"),
    ("GT-Correct Points Removed", "gt_correct_removed_points"),
    ("GT-Correct Points Removed Fraction", "gt_correct_removed_fraction"),
    ("Other Models", "other_models"),
    ("Failure Reason", "reason"),
)

STAGE_TITLES = {
    "raw": "Reconstruction Statistics for Raw Sparse Models",
    "consistent": "Reconstruction Statistics for Semantic Consistency Validated Sparse Models",
    "static": "Reconstruction Statistics for Motion Removed Sparse Models",
    "unoccluded": "Reconstruction Statistics for Occlusion Validated Sparse Models",
    "reprojection": "Reconstruction Statistics for the Semantic Reprojection Check",
    "validated": "Reconstruction Statistics for Fully Validated Sparse Models",
}


def _format(value) -> str:
    if value is None or (isinstance(value, float) and pd.isna(value)):
        return ""
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int) or (isinstance(value, float) and float(value).is_integer() and abs(value) > 100):
        return f"{int(value):,}"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


# Rows that mean something only in some stages' tables.
ROW_STAGES = {"violation_points": ("consistent", "validated"),
              "flagged_points": ("reprojection",), "outlier_images": ("reprojection",),
              "median_image_score": ("reprojection",)}


def stage_table(frame: pd.DataFrame, scene: str, stage: str) -> pd.DataFrame:
    """One report table: statistic rows x run columns (runs sorted by id)."""
    rows = frame[(frame.scene == scene) & (frame.stage == stage)].sort_values("run")
    shown = [(label, col) for label, col in REPORT_ROWS
             if col in rows.columns and rows[col].replace("", pd.NA).notna().any()
             and stage in ROW_STAGES.get(col, (stage,))]
    table = pd.DataFrame(
        {run: [_format(r[col]) for _, col in shown] for run, (_, r) in zip(rows.run, rows.iterrows())},
        index=[label for label, _ in shown])
    table.index.name = "Statistic"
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
        for stage in [s for s in STAGES if s in present] + sorted(present - set(STAGES)):
            out.append((scene, stage, stage_table(frame, scene, stage)))
    return out


def statistics_markdown(frame: pd.DataFrame) -> str:
    parts = ["# Reconstruction statistics", ""]
    last_scene = None
    for scene, stage, table in tables_by_scene(frame):
        if scene != last_scene:
            parts += [f"## Scene `{scene}`", ""]
            last_scene = scene
        parts += [f"### {STAGE_TITLES.get(stage, stage)} (`{stage}`)", "", _markdown(table), ""]
    return "\n".join(parts)


def statistics_html(frame: pd.DataFrame) -> str:
    style = ("body{font-family:sans-serif;margin:2em;max-width:80em}table{border-collapse:collapse;"
             "margin-bottom:2em}td,th{border-bottom:1px dashed #999;padding:.3em .8em;text-align:right}"
             "th:first-child,td:first-child{text-align:left}caption{font-weight:bold;padding:.5em}")
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>Reconstruction statistics</title>",
             f"<style>{style}</style></head><body><h1>Reconstruction statistics</h1>"]
    last_scene = None
    for scene, stage, table in tables_by_scene(frame):
        if scene != last_scene:
            parts.append(f"<h2>Scene <code>{html.escape(scene)}</code></h2>")
            last_scene = scene
        head = "".join(f"<th>{html.escape(str(c))}</th>" for c in ["Statistic", *table.columns])
        body = "".join("<tr>" + "".join(f"<td>{html.escape(v)}</td>" for v in [label, *values]) + "</tr>"
                       for label, values in zip(table.index, table.to_numpy().tolist()))
        caption = html.escape(f"{STAGE_TITLES.get(stage, stage)} ({stage})")
        parts.append(f"<table><caption>{caption}</caption><tr>{head}</tr>{body}</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def aggregate(tables: list[Path], output: Path, markdown: Path, html_path: Path, provenance: Path) -> pd.DataFrame:
    """The aggregate stage: every run's rows in one Parquet table plus the report tables."""
    frames = [pd.read_parquet(p) for p in tables]
    frame = rows_to_frame(pd.concat(frames, ignore_index=True).to_dict("records")) if frames \
        else rows_to_frame([])
    frame = frame.sort_values(["scene", "run"], kind="stable", ignore_index=True)
    write_table(frame, output)
    Path(markdown).parent.mkdir(parents=True, exist_ok=True)
    text, page = statistics_markdown(frame), statistics_html(frame)
    section = provenance_markdown(json.loads(Path(provenance).read_text()))
    text += "\n" + section
    page = page.replace("</body></html>", f"<pre>{html.escape(section)}</pre></body></html>")
    write_text(markdown, text)
    write_text(html_path, page)
    return frame
