"""The evaluation stages' files, in a module with no heavy imports (the command line builds
their flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import pairs_field, path_field, paths_field, value_field


@dataclass(frozen=True, kw_only=True)
class ScoreFiles:
    """One run against the scene's ground truth."""

    scene: str = value_field("the scene's name")
    run: str = value_field("the run's id")
    model: Path = path_field("the run's raw sparse/ model")
    observations: Path = path_field("the run's observations.parquet")
    ground_truth: Path = path_field("the scene's GT model or Strecha camera folder")
    output: Path = path_field("scoring.parquet (written)")
    points: Path | None = path_field("gt_points.parquet: the raw points' GT verdict (written)", optional=True)


@dataclass(frozen=True, kw_only=True)
class CompareFiles:
    """A scene's runs, their statistics, and the pairwise table and ranking made of them."""

    scene: str = value_field("the scene's name")
    run: list[list[str]] = pairs_field("a run id and its sparse/ model (repeat)")
    manifest: Path = path_field("the scene's image list")
    pairs: Path = path_field("pairs.parquet (written)")
    ranking: Path = path_field("ranking.parquet (written)")
    statistics: list[Path] = paths_field("the runs' statistics tables", positional=True)

    def models(self) -> dict[str, Path]:
        return {run: Path(model) for run, model in self.run}
