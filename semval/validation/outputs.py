"""The validate stage's files, in a module with no heavy imports: the command line builds the
stage's arguments from these fields for every command it parses (semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from semval.stage_files import path_field, value_field
from semval.stages import CORRECTED_STAGES


@dataclass(frozen=True, kw_only=True)
class ValidateFiles:
    """Which run the validate stage reads: its raw model, its record and the scene's labels."""

    scene: str = value_field("the scene's name")
    run: str = value_field("the run's id")
    model: Path = path_field("the run's raw sparse/ model")
    result: Path = path_field("the run's reconstruction.json")
    labels: Path = path_field("the scene's labels/ directory")

    @classmethod
    def in_folder(cls, scene: str, run_dir: Path, labels: Path) -> ValidateFiles:
        """The workflow's layout: run ``run_dir.name`` of ``scene`` in ``run_dir``."""
        run_dir = Path(run_dir)
        return cls(scene=scene, run=run_dir.name, model=run_dir / "sparse", result=run_dir / "reconstruction.json",
                   labels=Path(labels))


@dataclass(frozen=True, kw_only=True)
class ValidationOutputs:
    """Every file and folder the validate stage writes (the rule's outputs, given by the rule)."""

    observations: Path = path_field("observations.parquet: every observation, its label and stage flags")
    csv: Path = path_field("labelled_points.csv")
    consistent: Path = path_field("the consistent/ model")
    static: Path = path_field("the static/ model")
    unoccluded: Path = path_field("the unoccluded/ model")
    validated: Path = path_field("the validated/ model: the validators in sequence")
    surfaces: Path = path_field("surfaces.ply: the occlusion check's carved surfaces")
    ply_occluded: Path = path_field("points_occluded.ply")
    reprojection_images: Path = path_field("reprojection_images.parquet")
    reprojection_points: Path = path_field("reprojection_points.parquet")
    rows: Path = path_field("validation.parquet: the stages' statistics rows")
    ply_raw: Path = path_field("points_raw.ply")
    ply_validated: Path = path_field("points_validated.ply")

    @classmethod
    def names(cls) -> list[str]:
        return [field.name for field in fields(cls)]

    @classmethod
    def in_folder(cls, run_dir: Path) -> ValidationOutputs:
        """The workflow's layout under ``results/{scene}/runs/{run}/``."""
        run_dir = Path(run_dir)
        return cls(
            observations=run_dir / "observations.parquet", csv=run_dir / "labelled_points.csv",
            **{stage: run_dir / stage for stage in CORRECTED_STAGES},
            surfaces=run_dir / "surfaces.ply", ply_occluded=run_dir / "points_occluded.ply",
            reprojection_images=run_dir / "reprojection_images.parquet",
            reprojection_points=run_dir / "reprojection_points.parquet",
            rows=run_dir / "validation.parquet", ply_raw=run_dir / "points_raw.ply",
            ply_validated=run_dir / "points_validated.ply")

    def model(self, stage: str) -> Path:
        return getattr(self, stage)
