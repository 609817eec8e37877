"""Entry points for the workflow's ``segment`` rule: one job labels one chunk of images."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, TypeVar

import cv2
import numpy as np
import pandas as pd

import semval  # noqa: F401  (cv2 before any pycolmap; see semval/__init__.py)

from .config import SegmentationConfig, resolve_path
from .errors import SegmentationError
from .inference import OnnxSegmenter, Prediction
from .masks import MaskImporter
from .model_file import PROJECT_ROOT
from .outputs import class_fractions, class_palette, write_atomic, write_outputs
from .presets import model_entry_from_config

OUTPUT_DIRS = ("labels", "confidence", "labels_vis")
FRACTION_COLUMNS = ("image_name", "class_id", "class_name", "fraction")

T = TypeVar("T")


@dataclass
class LabelSource:
    """Either a network or a mask folder, with the label space and groups of its ids."""

    classes: tuple[str, ...]
    groups: dict[str, tuple[str, ...]]
    segmenter: OnnxSegmenter | None = None
    masks: MaskImporter | None = None
    write_confidence: bool = True

    def label(self, image_path: Path, image_rgb: np.ndarray) -> Prediction:
        if self.masks is not None:
            return Prediction(self.masks.load(image_path, image_rgb.shape[:2]), None)
        prediction = self.segmenter.predict(image_rgb)
        return prediction if self.write_confidence else Prediction(prediction.labels, None)


def label_source(seg_config: Mapping[str, Any] | SegmentationConfig, threads: int = 1,
                 project_root: Path = PROJECT_ROOT) -> LabelSource:
    """Build the job's one label source (loads and verifies the model once)."""
    config = seg_config if isinstance(seg_config, SegmentationConfig) else SegmentationConfig.from_mapping(seg_config)
    if config.masks is not None:
        classes, defaults = config.mask_classes()
        importer = MaskImporter(resolve_path(config.masks, project_root), classes, config.mapping)
        return LabelSource(classes, config.resolve_groups(classes, defaults), masks=importer)
    entry = model_entry_from_config(config.model)
    segmenter = OnnxSegmenter(entry, config.inference, threads, project_root)
    return LabelSource(entry.classes, config.resolve_groups(entry.classes, entry.groups),
                       segmenter=segmenter, write_confidence=config.confidence)


def read_image_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SegmentationError(f"cannot read image {path}: missing or not a decodable image; fix or remove it")
    return np.ascontiguousarray(image[:, :, ::-1])


def segment_images(image_paths: Sequence[Path], out_dir: Path, source: LabelSource) -> pd.DataFrame:
    """Label and write each image; a failure stops the chunk but keeps what earlier images wrote.

    Reading the next image and writing the previous outputs run on one I/O thread while
    the network works (cv2 releases the GIL), so the stage keeps pace with bare inference.
    Returns the long fraction table: one row per image and class id (all classes, zeros
    included) with columns image_name (file name), class_id, class_name, fraction of the
    image's pixels. Unlabelled pixels (255) appear in no row, so fractions may sum below 1.
    """
    paths = [Path(p) for p in image_paths]
    for name in OUTPUT_DIRS:
        (out_dir / name).mkdir(parents=True, exist_ok=True)
    palette = class_palette(source.classes)
    fractions = []
    with ThreadPoolExecutor(max_workers=1) as io_thread:
        writes = []
        next_image = io_thread.submit(read_image_rgb, paths[0]) if paths else None
        for index, path in enumerate(paths):
            image = next_image.result()
            if index + 1 < len(paths):
                next_image = io_thread.submit(read_image_rgb, paths[index + 1])
            prediction = source.label(path, image)
            writes.append(io_thread.submit(write_outputs, out_dir, path.stem, image, prediction.labels,
                                           prediction.confidence, palette))
            fractions.append(class_fractions(prediction.labels, len(source.classes)))
        for write in writes:
            write.result()
    return fraction_table([p.name for p in paths], fractions, source.classes)


def segment_chunk(image_paths: Sequence[Path], out_dir: Path, seg_config: Mapping[str, Any],
                  threads: int = 1, project_root: Path = PROJECT_ROOT) -> pd.DataFrame:
    """The ``segment`` rule's job: labels/, confidence/, labels_vis/ under ``out_dir``; returns fractions."""
    return segment_images(image_paths, out_dir, label_source(seg_config, threads, project_root))


def fraction_table(image_names: Sequence[str], fractions: Sequence[np.ndarray],
                   classes: tuple[str, ...]) -> pd.DataFrame:
    count = len(classes)
    return pd.DataFrame({
        "image_name": np.repeat(np.asarray(image_names, dtype=object), count),
        "class_id": np.tile(np.arange(count, dtype=np.int16), len(image_names)),
        "class_name": np.tile(np.asarray(classes, dtype=object), len(image_names)),
        "fraction": np.concatenate(fractions) if fractions else np.zeros(0),
    }, columns=list(FRACTION_COLUMNS))


def chunk_items(items: Sequence[T], chunk_size: int) -> list[list[T]]:
    """Consecutive chunks of at most ``chunk_size`` items (the workflow's job granularity)."""
    if chunk_size < 1:
        raise SegmentationError(f"segmentation.chunk_size must be >= 1, got {chunk_size}")
    return [list(items[i:i + chunk_size]) for i in range(0, len(items), chunk_size)]


def merge_fraction_tables(tables: Iterable[pd.DataFrame | Path]) -> pd.DataFrame:
    """One per-scene table from chunk tables (frames or Parquet files); an image may appear once."""
    frames = [pd.read_parquet(t) if isinstance(t, (str, Path)) else t for t in tables]
    merged = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=list(FRACTION_COLUMNS))
    duplicated = merged.duplicated(["image_name", "class_id"])
    if duplicated.any():
        names = sorted(merged.loc[duplicated, "image_name"].unique())[:5]
        raise SegmentationError(f"images {names} appear in more than one chunk table; check the chunking")
    return merged.sort_values(["image_name", "class_id"], ignore_index=True)


def write_parquet_atomic(table: pd.DataFrame, path: Path) -> None:
    """Parquet written like the images: complete or not at all."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, table.to_parquet(index=False))
