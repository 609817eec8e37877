"""Print where the demo's tables and report are, and each run's headline figures."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from semval.report.tables import format_number


def summarise(results: Path) -> str:
    results = Path(results)
    table = results / "statistics.parquet"
    if not table.exists():
        return f"no statistics yet: {table} is missing (run the workflow first)"
    frame = pd.read_parquet(table)
    raw = frame[frame.stage == "raw"]
    lines = [f"statistics table: {table}",
             f"report tables:    {results / 'report' / 'statistics.md'} (and .html)"]
    index = results / "report" / "index.html"
    if index.exists():
        lines.append(f"report:           {index}")
    lines.append("")
    cols = [c for c in ("scene", "run", "status", "registered_images", "images", "suspected_misregistered_images",
                        "repair_moved_images",
                        "points", "mean_reprojection_error", "gt_images_within", "gt_median_centre_error",
                        "gt_max_centre_error") if c in raw.columns]
    shown = raw[cols].copy()
    if "repair_moved_images" in shown:  # a repaired run's count; mapped runs have none
        shown["repair_moved_images"] = shown["repair_moved_images"].map(lambda n: "-" if pd.isna(n) else f"{int(n)}")
    lines.append(shown.to_string(index=False, float_format=format_number))
    return "\n".join(lines)



def print_summary(results: Path) -> None:
    """The lines ``make demo`` ends with: where everything is, each run's headline figures and
    every scene's ranking."""
    from semval.report.html import ranking_summary

    print(summarise(results), flush=True)
    print(ranking_summary(results), flush=True)
