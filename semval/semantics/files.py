"""The segmentation stages' files, in a module with no heavy imports (the command line builds
their flags from these fields, semval.stage_files)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from semval.stage_files import path_field, paths_field, value_field


@dataclass(frozen=True, kw_only=True)
class SegmentFiles:
    """One chunk of a scene's images and its label maps."""

    images: Path = path_field("the scene's ingested images")
    manifest: Path = path_field("the image list")
    chunk: int = value_field("this chunk's index, from 0", type=int)
    chunks: int = value_field("chunks planned for the scene", type=int)
    output_dir: Path = path_field("the chunk's labels/, confidence/, labels_vis/ (written)")
    output: Path = path_field("the chunk's class fractions table (written)")
    threads: int = value_field("inference threads", type=int)


@dataclass(frozen=True, kw_only=True)
class ClassFractionsFiles:
    """A scene's chunks merged: its class fractions and its label folders."""

    chunks: list[Path] = paths_field("chunk tables, each beside its chunk folder", positional=True)
    output: Path = path_field("the scene's class fractions table (written)")
    labels: Path = path_field("labels/ (written)")
    confidence: Path = path_field("confidence/ (written)")
    labels_vis: Path = path_field("labels_vis/ (written)")
