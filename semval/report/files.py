"""The report stages' files, in a module with no heavy imports (the command line builds
their flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field, paths_field, value_field


@dataclass(frozen=True, kw_only=True)
class StatisticsFiles:
    """One run's statistics table and the tables it is made of."""

    scene: str = value_field("the scene's name")
    run: str = value_field("the run's id")
    model: Path = path_field("the run's raw sparse/ model")
    result: Path = path_field("the run's reconstruction.json")
    output: Path = path_field("statistics.parquet (written)")
    gating: str = value_field("the run's mapping variant")
    registration: Path = path_field("the run's registration.parquet")
    scoring: Path | None = path_field("the run's GT scoring table", optional=True)
    mesh: Path | None = path_field("the run's mesh.parquet (meshing.enabled)", optional=True)
    stage_tables: list[Path] = paths_field("rows of the validated stages", positional=True)


@dataclass(frozen=True, kw_only=True)
class PointsAllFiles:
    """Every raw point of a run with its stage and GT fields, as one PLY."""

    model: Path = path_field("the run's raw sparse/ model")
    observations: Path = path_field("the run's observations.parquet")
    gt_points: Path | None = path_field("the run's gt_points.parquet (scenes with GT)", optional=True)
    output: Path = path_field("points_all.ply (written)")


@dataclass(frozen=True, kw_only=True)
class ProvenanceFiles:
    """The provenance record and where the synthetic scenes' masks are."""

    results: Path = path_field("the results folder (synthetic scenes' masks)")
    output: Path = path_field("provenance.json (written)")


@dataclass(frozen=True, kw_only=True)
class AggregateFiles:
    """Every run's statistics in one table, and the report tables."""

    tables: list[Path] = paths_field("the runs' statistics tables", positional=True)
    output: Path = path_field("statistics.parquet (written)")
    markdown: Path = path_field("statistics.md (written)")
    html_path: Path = path_field("statistics.html (written)", flag="--html")
    provenance: Path = path_field("provenance.json")


@dataclass(frozen=True, kw_only=True)
class ReportFiles:
    """The HTML report and its figures; the scenes' files come as the report rule's manifest
    (semval.report.inputs)."""

    statistics: Path = path_field("statistics.parquet")
    provenance: Path = path_field("provenance.json (config, versions, models)")
    output: Path = path_field("index.html (written)")
    figures: Path = path_field("figures/ (written)")


@dataclass(frozen=True, kw_only=True)
class SummaryFiles:
    """Where the tables and report are."""

    results: Path = path_field("the results folder")


@dataclass(frozen=True, kw_only=True)
class ScreenshotFiles:
    """A small PNG of the top of the report."""

    page: Path = path_field("the report (results/report/index.html)")
    output: Path = path_field("the PNG (written)")
    width: int = value_field("window width (px)", type=int)
    height: int = value_field("window height (px): the part of the page shown", type=int)
    max_bytes: int = value_field("shrink the PNG until it is this small", type=int)
