"""Semantic segmentation stage: a class id per pixel of every image, from ONNX or from masks."""


from .config import SegmentationConfig
from .errors import SegmentationError
from .inference import InferenceOptions, OnnxSegmenter, Prediction
from .masks import MaskImporter
from .model_file import locate_model, verify_model
from .presets import ADE20K31_CLASSES, ADE20K31_GROUPS, GROUP_NAMES, PRESETS, ModelEntry, model_entry_from_config
from .stage import (
                    FRACTION_COLUMNS,
                    LabelSource,
                    chunk_items,
                    label_source,
                    merge_fraction_tables,
                    segment_chunk,
                    segment_images,
)

__all__ = [
    "ADE20K31_CLASSES", "ADE20K31_GROUPS", "FRACTION_COLUMNS", "GROUP_NAMES",
    "InferenceOptions", "LabelSource", "MaskImporter", "ModelEntry", "OnnxSegmenter", "PRESETS",
    "Prediction", "SegmentationConfig", "SegmentationError", "chunk_items", "label_source",
    "locate_model", "merge_fraction_tables", "model_entry_from_config", "segment_chunk",
    "segment_images", "verify_model",
]
