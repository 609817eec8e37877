"""The mesh stage's files, in a module with no heavy imports (the command line builds the
stage's flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field, value_field


@dataclass(frozen=True, kw_only=True)
class MeshFiles:
    """The stage's inputs and outputs; the GT pair only for scenes with a GT mesh."""

    scene: str = value_field("the scene's name")
    run: str = value_field("the run's id")
    model: Path = path_field("the run's raw sparse/ model (camera centres)")
    observations: Path = path_field("the run's observations.parquet")
    output_dir: Path = path_field("mesh/: {stage}-{mesher}.ply")
    table: Path = path_field("mesh.parquet")
    ground_truth: Path | None = path_field("GT cameras (scenes with a GT mesh)", optional=True)
    ground_truth_mesh: Path | None = path_field("the GT mesh (PLY)", optional=True)
    fused: Path | None = path_field("the dense rule's fused/ model (meshed as `fused`)", optional=True)


@dataclass(frozen=True, kw_only=True)
class DenseFiles:
    """One run's dense reconstruction."""

    model: Path = path_field("the run's validated/ model")
    images: Path = path_field("the scene's ingested images")
    workspace: Path = path_field("dense/: undistorted images, depth maps (written)")
    fused: Path = path_field("fused/: the fused points as a COLMAP model (written)")
