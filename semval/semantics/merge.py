"""The class_fractions stage: a scene's chunk tables and label folders merged into one, in a
module without the inference stack (the merge reads tables and links files)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import pandas as pd

from semval.io import atomic_directory, link_or_copy, write_table
from semval.semantics.errors import SegmentationError

OUTPUT_DIRS = ("labels", "confidence", "labels_vis")
FRACTION_COLUMNS = ("image_name", "class_id", "class_name", "fraction")


def merge_fraction_tables(tables: Iterable[pd.DataFrame | Path]) -> pd.DataFrame:
    """One per-scene table from chunk tables (frames or Parquet files); an image may appear once."""
    frames = [pd.read_parquet(t) if isinstance(t, (str, Path)) else t for t in tables]
    merged = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(FRACTION_COLUMNS))
    duplicated = merged.duplicated(["image_name", "class_id"])
    if duplicated.any():
        names = sorted(merged.loc[duplicated, "image_name"].unique())[:5]
        raise SegmentationError(f"images {names} appear in more than one chunk table; check the chunking")
    return merged.sort_values(["image_name", "class_id"], ignore_index=True)


def merge_stage(chunks: list[Path], output: Path, labels: Path, confidence: Path, labels_vis: Path
                ) -> pd.DataFrame:
    """The scene's class fractions per image and its labels/, confidence/ and labels_vis/ folders.

    Each chunk table ``chunk-NNNN.parquet`` stands beside its folder ``chunk-NNNN/`` (the
    segment rule's two outputs). The scene folders hold hard links to the chunks' files (a
    copy where the filesystem has none), each folder written complete or not at all.
    """
    merged = merge_fraction_tables(chunks)
    for name, final in zip(OUTPUT_DIRS, (labels, confidence, labels_vis)):
        with atomic_directory(Path(final)) as tmp:
            for table in chunks:
                folder = Path(table).with_suffix("") / name
                for source in sorted(folder.iterdir()) if folder.is_dir() else ():
                    link_or_copy(source, tmp / source.name)
    write_table(merged, Path(output))
    return merged
