"""Model entries: what the stage must know about an ONNX segmentation network.

A preset describes one of the networks in ``../shared/models``; a configuration may
override any field, so a user can swap in another export without touching code.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS

from .errors import SegmentationError

GROUP_NAMES = ("opaque", "transparent", "dynamic", "ground")

ADE20K31_CLASSES: tuple[str, ...] = (
    "other", "wall", "building", "sky", "floor", "tree", "ceiling", "road", "bed",
    "windowpane", "grass", "cabinet", "sidewalk", "person", "earth", "door", "table",
    "mountain", "plant", "curtain", "chair", "car", "water", "painting", "sofa", "shelf",
    "house", "sea", "mirror", "rug", "field", "armchair",
)

# Same roles as CITYSCAPES_GROUPS: windows, vegetation and reflecting surfaces never
# occlude reliably; "dynamic" keeps the seed's rule that sky is never a stable 3D point.
ADE20K31_GROUPS: dict[str, tuple[str, ...]] = {
    "opaque": ("wall", "building", "ceiling", "door", "house", "cabinet", "shelf",
               "painting", "table", "bed"),
    "transparent": ("sky", "tree", "windowpane", "plant", "curtain", "mirror", "water", "sea"),
    "dynamic": ("sky", "person", "car"),
    "ground": ("road", "sidewalk", "floor", "grass", "earth", "field", "rug"),
}


@dataclass(frozen=True)
class ModelEntry:
    """One ONNX network: file, checksum, input contract, outputs and label space.

    ``input_size`` is (height, width). Outputs follow the input layout: per-class scores
    are [1,H,W,C] for NHWC and [1,C,H,W] for NCHW; class ids are [1,H,W].
    ``mean``/``std`` (RGB, 0-255 scale) are applied by the stage when set; both shared
    models do their scaling inside the graph and take raw uint8.
    """

    name: str
    file: str
    sha256: str
    input_name: str
    input_size: tuple[int, int]
    classes: tuple[str, ...]
    groups: Mapping[str, tuple[str, ...]]
    layout: str = "NHWC"
    dtype: str = "uint8"
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None
    ids_output: str | None = None
    scores_output: str | None = None
    path: str | None = None

    def __post_init__(self) -> None:
        if self.layout not in ("NHWC", "NCHW"):
            raise SegmentationError(f"model '{self.name}': layout must be NHWC or NCHW, got {self.layout!r}")
        if self.dtype not in ("uint8", "float32"):
            raise SegmentationError(f"model '{self.name}': dtype must be uint8 or float32, got {self.dtype!r}")
        if self.ids_output is None and self.scores_output is None:
            raise SegmentationError(f"model '{self.name}': set ids_output or scores_output (or both)")
        validate_groups(self.groups, self.classes, f"model '{self.name}'")


def validate_groups(groups: Mapping[str, tuple[str, ...]], classes: tuple[str, ...], owner: str) -> None:
    """Group names and their members must exist, or the validators would silently skip them."""
    unknown_groups = sorted(set(groups) - set(GROUP_NAMES))
    if unknown_groups:
        raise SegmentationError(f"{owner}: unknown class group(s) {unknown_groups}; use {list(GROUP_NAMES)}")
    for group, members in groups.items():
        missing = sorted(set(members) - set(classes))
        if missing:
            raise SegmentationError(f"{owner}: group '{group}' names classes {missing} that are not in its class list")


PRESETS: dict[str, ModelEntry] = {
    "cityscapes": ModelEntry(
        name="cityscapes",
        file="cityscapes-deeplab-edgetpu-slim.onnx",
        sha256="03d7b73d9f35213835c6cf8ae252f1202e08a1a6ab5da024671756120e3ec710",
        input_name="MobilenetEdgeTPU/MobilenetEdgeTPU/input",
        input_size=(513, 513),
        classes=CITYSCAPES_CLASSES,
        groups=CITYSCAPES_GROUPS,
        ids_output="ArgMax",
        scores_output="ResizeBilinear_1",
    ),
    "ade20k": ModelEntry(
        name="ade20k",
        file="ade20k31-mosaic-r4.onnx",
        sha256="468041fa6e4f20c7ce6bc5da3efa33156595070e9bc5ba0fcfa8c680d79c3203",
        input_name="PreprocessedImageTensor",
        input_size=(512, 512),
        classes=ADE20K31_CLASSES,
        groups=ADE20K31_GROUPS,
        ids_output="SemanticPredictions",
    ),
}

_TUPLE_FIELDS = ("input_size", "classes", "mean", "std")


def model_entry_from_config(model: str | Mapping[str, Any]) -> ModelEntry:
    """``model: cityscapes`` or ``model: {preset: cityscapes, <field>: <override>, ...}``.

    Without ``preset`` the mapping must give every required field itself. Class groups
    are overridden with ``segmentation.groups`` (one place for both models and masks).
    """
    if isinstance(model, str):
        return preset(model)
    overrides = dict(model)
    base = overrides.pop("preset", None)
    known = {f.name for f in dataclasses.fields(ModelEntry)} - {"groups"}
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise SegmentationError(f"segmentation.model: unknown field(s) {unknown}; known: {sorted(known)}")
    for name in _TUPLE_FIELDS:
        if overrides.get(name) is not None:
            overrides[name] = tuple(overrides[name])
    if base is None:
        overrides.setdefault("name", "custom")
        if overrides.get("path"):
            overrides.setdefault("file", Path(overrides["path"]).name)
        overrides.setdefault("groups", {})
        try:
            return ModelEntry(**overrides)
        except TypeError as exc:
            raise SegmentationError(f"segmentation.model without preset: {exc}") from None
    return dataclasses.replace(preset(base), **overrides)


def preset(name: str) -> ModelEntry:
    try:
        return PRESETS[name]
    except KeyError:
        raise SegmentationError(f"unknown segmentation model preset {name!r}; choose one of {sorted(PRESETS)}") from None
