"""The structure-from-motion stages' files, in a module with no heavy imports (the command
line builds their flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field, paths_field, value_field


@dataclass(frozen=True, kw_only=True)
class IngestFiles:
    """Where one scene's source is copied or extracted to."""

    scene: str = value_field("the scene's name")
    images: Path = path_field("the scene's images/ folder (written)")
    manifest: Path = path_field("the image list (written)")
    synthetic: Path | None = path_field("the rendered scene (synthetic scenes)", optional=True)


@dataclass(frozen=True, kw_only=True)
class ExtractFiles:
    """One chunk of a scene's images, extracted on one thread into its own database."""

    images: Path = path_field("the scene's ingested images")
    manifest: Path = path_field("the image list")
    chunk: int = value_field("this chunk's index, from 0", type=int)
    chunks: int = value_field("how many chunks the images are split into", type=int)
    output: Path = path_field("the chunk's database")


@dataclass(frozen=True, kw_only=True)
class FeaturesFiles:
    """The scene's matched database, from the chunk databases (or, run by hand, the images)."""

    scene: str = value_field("the scene's name")
    chunks: list[Path] | None = paths_field(
        "the extract-features databases (in any order); without them the images are extracted here, "
        "in --threads chunks at once", optional=True)
    images: Path | None = path_field("(without --chunks) the images", optional=True)
    manifest: Path | None = path_field("(without --chunks) the image list", optional=True)
    database: Path = path_field("database.db (written)")
    summary: Path = path_field("the database's JSON summary (written)")
    threads: int = value_field("matching processes (one matching thread each: the database is the same for any "
                               "count)", type=int)


@dataclass(frozen=True, kw_only=True)
class ReconstructFiles:
    """One seeded mapping run."""

    database: Path = path_field("the database the run maps")
    images: Path = path_field("the scene's ingested images")
    output: Path = path_field("the run's sparse/ model (written)")
    result: Path = path_field("the run's reconstruction.json (written)")
    mapper: str = value_field("incremental or global")
    seed: int = value_field("the mapper's random seed", type=int)
    threads: int = value_field("mapping threads", type=int)


@dataclass(frozen=True, kw_only=True)
class GateFiles:
    """A scene's database and its semantically gated copy."""

    scene: str = value_field("the scene's name")
    database: Path = path_field("the scene's matched database")
    labels: Path = path_field("the scene's labels/ directory")
    output: Path = path_field("the gated database (written)")
    stats: Path = path_field("one-row Parquet table (written)")
    pairs: Path = path_field("per-pair Parquet table (written)")

