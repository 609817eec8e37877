"""The validate stage's files, in a module with no heavy imports: the command line builds the
stage's arguments from these names for every command it parses."""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path

from semval.stages import CORRECTED_STAGES


@dataclass(frozen=True)
class ValidationOutputs:
    """Every file and folder the validate stage writes (the rule's outputs, given by the rule)."""

    observations: Path
    csv: Path
    consistent: Path
    static: Path
    unoccluded: Path
    validated: Path
    surfaces: Path
    ply_occluded: Path
    reprojection_images: Path
    reprojection_points: Path
    rows: Path
    ply_raw: Path
    ply_validated: Path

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
