"""A scene's segment jobs: chunk planning, one chunk through its label source (the merge:
:mod:`semval.semantics.merge`)."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from semval import logger
from semval.io import InputError, atomic_directory, read_manifest, write_table
from semval.semantics.config import SegmentationConfig
from semval.semantics.files import SegmentFiles
from semval.semantics.stage import chunk_items, segment_chunk


def chunk_count(image_count: int, seg_cfg: dict) -> int:
    """How many ``segment`` jobs a scene of ``image_count`` images has."""
    size = SegmentationConfig.from_mapping(seg_cfg).chunk_size
    return max(1, -(-image_count // size))


def segment_stage(files: SegmentFiles, segmentation: dict) -> pd.DataFrame:
    """Label chunk ``files.chunk`` of the manifest into files.output_dir/{labels,confidence,labels_vis}
    (``segmentation``: the scene's resolved segmentation block).

    The chunks are planned from the image count known before ingest; a chunk past the
    manifest's end (images skipped as corrupt, a video shorter than its header said) is an
    empty table, and images past the planned chunks are an error naming the fix.
    """
    names = read_manifest(files.manifest)["name"].tolist()
    config = SegmentationConfig.from_mapping(segmentation)
    chunks = chunk_items(names, config.chunk_size)
    chunk, planned = files.chunk, files.chunks
    if chunk == planned - 1 and len(chunks) > planned:
        raise InputError(f"{files.manifest}: {len(names)} images need {len(chunks)} chunks, {planned} were "
                         "planned from the config (a video's header undercounts?); set max_frames")
    paths = [Path(files.images) / n for n in chunks[chunk]] if chunk < len(chunks) else []
    with atomic_directory(Path(files.output_dir)) as tmp:  # a failed or killed job leaves no partial chunk
        table = segment_chunk(paths, tmp, segmentation, files.threads)
    write_table(table, Path(files.output))
    logger.info("chunk %d: %d images", chunk, len(paths))
    return table
