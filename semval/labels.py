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


def chunk_count(image_count: int, seg_cfg: dict) -> int:
    """How many ``segment`` jobs a scene of ``image_count`` images has."""
    size = SegmentationConfig.from_mapping(seg_cfg).chunk_size
    return max(1, -(-image_count // size))


def segment_stage(seg_cfg: dict, image_dir: Path, manifest: Path, chunk: int, planned: int,
                  scene_dir: Path, output: Path, threads: int) -> pd.DataFrame:
    """Label chunk ``chunk`` of the manifest into scene_dir/{labels,confidence,labels_vis}.

    The chunks are planned from the image count known before ingest; a chunk past the
    manifest's end (images skipped as corrupt, a video shorter than its header said) is an
    empty table, and images past the planned chunks are an error naming the fix.
    """
    names = read_manifest(manifest)["name"].tolist()
    config = SegmentationConfig.from_mapping(seg_cfg)
    chunks = chunk_items(names, config.chunk_size)
    if chunk == planned - 1 and len(chunks) > planned:
        raise InputError(f"{manifest}: {len(names)} images need {len(chunks)} chunks, {planned} were "
                         "planned from the config (a video's header undercounts?); set max_frames")
    paths = [Path(image_dir) / n for n in chunks[chunk]] if chunk < len(chunks) else []
    table = segment_chunk(paths, Path(scene_dir), seg_cfg, threads)
    write_parquet_atomic(table, Path(output))
    print(f"[segment] chunk {chunk}: {len(paths)} images", flush=True)
    return table


def merge_stage(tables: list[Path], output: Path) -> pd.DataFrame:
    """The scene's class pixel fractions per image, from its chunk tables."""
    merged = merge_fraction_tables(tables)
    write_parquet_atomic(merged, Path(output))
    return merged
