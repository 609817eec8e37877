"""The segment stage's job logic: one chunk of a scene's images through its label source."""

from __future__ import annotations

from pathlib import Path

import semval  # noqa: F401  (import order: cv2 before pycolmap)
import pandas as pd

from semval.ingest import read_manifest
from semval.io import InputError
from semval.segmentation import (SegmentationConfig, chunk_items, merge_fraction_tables,
                                 segment_chunk, write_parquet_atomic)


def scene_segmentation(scene_cfg: dict, synthetic_dir: Path | None = None) -> dict:
    """The scene's ``segmentation:`` block; a synthetic scene that names no model imports its
    own GT labels (Cityscapes trainIds) as masks."""
    block = dict(scene_cfg.get("segmentation") or {})
    if "synthetic" in scene_cfg and synthetic_dir is not None and not {"model", "masks"} & set(block):
        block.update(masks=str(Path(synthetic_dir).resolve() / "labels"), classes="cityscapes")
    return block


def chunk_count(manifest: Path, seg_cfg: dict) -> int:
    """How many ``segment`` jobs the scene has (chunks of ``chunk_size`` images)."""
    size = SegmentationConfig.from_mapping(seg_cfg).chunk_size
    return len(chunk_items(read_manifest(manifest)["name"].tolist(), size))


def segment_stage(seg_cfg: dict, image_dir: Path, manifest: Path, chunk: int, scene_dir: Path,
                  output: Path, threads: int) -> pd.DataFrame:
    """Label chunk ``chunk`` of the manifest into scene_dir/{labels,confidence,labels_vis}."""
    names = read_manifest(manifest)["name"].tolist()
    chunks = chunk_items(names, SegmentationConfig.from_mapping(seg_cfg).chunk_size)
    if not 0 <= chunk < len(chunks):
        raise InputError(f"{manifest}: chunk {chunk} does not exist ({len(chunks)} chunks); rerun ingest")
    table = segment_chunk([Path(image_dir) / n for n in chunks[chunk]], Path(scene_dir), seg_cfg, threads)
    write_parquet_atomic(table, Path(output))
    print(f"[segment] chunk {chunk}: {len(chunks[chunk])} images", flush=True)
    return table


def merge_stage(tables: list[Path], output: Path) -> pd.DataFrame:
    """The scene's class pixel fractions per image, from its chunk tables."""
    merged = merge_fraction_tables(tables)
    write_parquet_atomic(merged, Path(output))
    return merged
