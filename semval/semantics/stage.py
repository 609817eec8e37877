"""Entry points for the workflow's ``segment`` rule: one job labels one chunk of images."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import pandas as pd
from tqdm import tqdm

from semval.classes import class_palette

from .config import SegmentationConfig, resolve_path
from .errors import SegmentationError
from .inference import OnnxSegmenter, Prediction
from .masks import MaskImporter
from .merge import FRACTION_COLUMNS, OUTPUT_DIRS
from .model_file import PROJECT_ROOT
from .outputs import write_outputs
from .presets import model_entry_from_config

MAX_PENDING_WRITES = 2

T = TypeVar("T")


@dataclass
class LabelSource:
    """Either a network or a mask folder, with the label space and groups of its ids."""

    classes: tuple[str, ...]
    groups: dict[str, tuple[str, ...]]
    segmenter: OnnxSegmenter | None = None
    masks: MaskImporter | None = None
    write_confidence: bool = True

    def start(self, image_path: Path, image_rgb: np.ndarray) -> Callable[[], Prediction]:
        """Run the network's part now; return the rest (argmax and resize, or the mask read)."""
        if self.masks is not None:
            return partial(self.masks.prediction, image_path, image_rgb.shape[:2])
        return partial(self.segmenter.finish, self.segmenter.infer(image_rgb), self.write_confidence)


def label_source(seg_config: Mapping[str, Any] | SegmentationConfig, threads: int = 1,
                 project_root: Path = PROJECT_ROOT) -> LabelSource:
    """Build the job's one label source (loads and verifies the model once). A relative mask
    folder is one of the working directory, where Snakemake runs its jobs and checks their
    inputs; a relative model path one of ``project_root``, where the models are looked up."""
    config = seg_config if isinstance(seg_config, SegmentationConfig) else SegmentationConfig.from_mapping(seg_config)
    classes, groups = config.label_space()
    if config.masks is not None:
        importer = MaskImporter(resolve_path(config.masks, Path.cwd()), classes, config.mapping)
        return LabelSource(classes, groups, masks=importer)
    segmenter = OnnxSegmenter(model_entry_from_config(config.model), config.inference, threads, project_root)
    return LabelSource(classes, groups, segmenter=segmenter, write_confidence=config.confidence)


def read_image_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise SegmentationError(f"cannot read image {path}: missing or not a decodable image; fix or remove it")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def segment_images(image_paths: Sequence[Path], out_dir: Path, source: LabelSource) -> pd.DataFrame:
    """Label and write each image; a failure stops the chunk but keeps what earlier images wrote.

    The main thread only runs the network. One I/O thread reads the next image and
    finishes the previous ones (argmax, resize, blend, encode, write), which cv2 and
    NumPy do without the GIL, so the stage keeps pace with bare inference. At most
    ``MAX_PENDING_WRITES`` images wait for it, so a slow disk cannot pile score volumes up.
    Returns the long fraction table: one row per image and class id (all classes, zeros
    included) with columns image_name (file name), class_id, class_name, fraction of the
    image's pixels. Unlabelled pixels (255) appear in no row, so fractions may sum below 1.
    """
    paths = [Path(p) for p in image_paths]
    for name in OUTPUT_DIRS:
        (out_dir / name).mkdir(parents=True, exist_ok=True)
    palette = class_palette(source.classes)
    fractions: list[np.ndarray] = []
    with ThreadPoolExecutor(max_workers=1) as io_thread:
        pending: deque[Future] = deque()
        next_image = io_thread.submit(read_image_rgb, paths[0]) if paths else None
        for index, path in enumerate(tqdm(paths, desc="segment", unit="image", mininterval=5.0)):
            image = next_image.result()
            if index + 1 < len(paths):
                next_image = io_thread.submit(read_image_rgb, paths[index + 1])
            finish = source.start(path, image)
            pending.append(io_thread.submit(finish_and_write, out_dir, path.stem, image, finish, palette))
            if len(pending) > MAX_PENDING_WRITES:
                fractions.append(pending.popleft().result())
        fractions.extend(write.result() for write in pending)
    return fraction_table([p.name for p in paths], fractions, source.classes)


def finish_and_write(out_dir: Path, stem: str, image_rgb: np.ndarray, finish: Callable[[], Prediction],
                     palette: np.ndarray) -> np.ndarray:
    """The I/O thread's share of one image; returns its class fractions."""
    prediction = finish()
    return write_outputs(out_dir, stem, image_rgb, prediction.labels, prediction.confidence, palette)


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
