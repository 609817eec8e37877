"""The per-scene ``segmentation:`` block (schema: workflow/schemas/segmentation.schema.yaml)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema

from semval.config import block_defaults

from .errors import SegmentationError
from .inference import InferenceOptions
from .presets import model_entry_from_config, preset, validate_groups

# The keys of the block the label space (class names and groups) rests on: all that
# validation and gating read, so that regrouping the classes reruns no segmentation and a
# labelling setting reruns those stages only through the label maps it changes.
LABEL_SPACE_KEYS = ("model", "masks", "classes", "groups")

@dataclass(frozen=True)
class SegmentationConfig:
    """The parsed block; keys it does not set take segmentation.schema.yaml's defaults.

    ``masks`` switches from inference to mask import; ``classes`` (a preset name or a list
    of names in id order) and ``mapping`` (PNG id -> class id) belong to mask import.
    ``groups`` replaces the named class groups of the preset.
    """

    model: str | Mapping[str, Any]
    strategy: str
    scales: tuple[float, ...]
    flip: bool
    tile_overlap: float
    upsample: str
    confidence: bool
    chunk_size: int
    masks: str | None
    classes: str | tuple[str, ...]
    mapping: Mapping[int, int] | None
    groups: Mapping[str, tuple[str, ...]] | None

    @classmethod
    def from_mapping(cls, block: Mapping[str, Any] | None) -> SegmentationConfig:
        block = dict(block or {})
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(block) - known)
        if unknown:
            raise SegmentationError(f"segmentation: unknown key(s) {unknown}; known: {sorted(known)}")
        try:
            block = block_defaults("segmentation", block)
        except jsonschema.ValidationError as err:
            key = ".".join(str(p) for p in err.absolute_path)
            raise SegmentationError(f"segmentation.{key}: {err.message}") from None
        if "scales" in block:
            block["scales"] = tuple(float(s) for s in block["scales"])
        if isinstance(block.get("classes"), list):
            block["classes"] = tuple(block["classes"])
        if block.get("groups") is not None:
            block["groups"] = {g: tuple(members) for g, members in block["groups"].items()}
        return cls(**block)

    @property
    def inference(self) -> InferenceOptions:
        return InferenceOptions(strategy=self.strategy, scales=self.scales, flip=self.flip,
                                tile_overlap=self.tile_overlap, upsample=self.upsample)

    def mask_classes(self) -> tuple[tuple[str, ...], Mapping[str, tuple[str, ...]]]:
        """Class names and default groups of the imported masks."""
        if isinstance(self.classes, str):
            entry = preset(self.classes)
            return entry.classes, entry.groups
        return tuple(self.classes), {}

    def label_space(self) -> tuple[tuple[str, ...], dict[str, tuple[str, ...]]]:
        """Class names (in id order) and class groups of the label images, without loading a model."""
        if self.masks is not None:
            classes, defaults = self.mask_classes()
        else:
            entry = model_entry_from_config(self.model)
            classes, defaults = entry.classes, entry.groups
        return classes, self.resolve_groups(classes, defaults)

    def resolve_groups(self, classes: tuple[str, ...], defaults: Mapping[str, tuple[str, ...]],
                       ) -> dict[str, tuple[str, ...]]:
        groups = {**defaults, **(self.groups or {})}
        validate_groups(groups, classes, "segmentation.groups")
        return groups


def resolve_path(path: str | Path, root: Path) -> Path:
    """A config path: absolute, or relative to ``root``."""
    path = Path(path)
    return path if path.is_absolute() else root / path


# The keys the label maps rest on: all but the grouping (the segment stage reads these).
LABELLING_KEYS = tuple(field.name for field in dataclasses.fields(SegmentationConfig) if field.name != "groups")


def scene_segmentation(scene_cfg: dict, synthetic_dir: Path | None = None) -> dict:
    """The scene's ``segmentation:`` block; a synthetic scene that names no model imports its
    own GT labels (Cityscapes trainIds) as masks."""
    block = dict(scene_cfg.get("segmentation") or {})
    if "synthetic" in scene_cfg and synthetic_dir is not None and not {"model", "masks"} & set(block):
        # relative, as the workflow's own paths are: a project moved elsewhere reruns nothing
        block.update(masks=str(Path(synthetic_dir) / "labels"), classes="cityscapes")
    return block
