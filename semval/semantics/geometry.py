"""Where an image goes inside the network's fixed input: canvas size, padding and windows.

Every strategy is the same pipeline with a different canvas: the image is resized to a
canvas, the canvas is centred in zero-padding when it is smaller than the network input,
and covered by overlapping network-sized windows when it is larger.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import SegmentationError

STRATEGIES = ("stretch", "letterbox", "tile")


def canvas_size(strategy: str, image_hw: tuple[int, int], model_hw: tuple[int, int],
                scale: float = 1.0) -> tuple[int, int]:
    """(height, width) the image is resized to before it meets the network.

    stretch: the network size (aspect changes); letterbox: largest aspect-keeping fit
    inside it; tile: smallest aspect-keeping cover of it, i.e. short side at network size.
    ``scale`` multiplies the canvas (multi-scale inference; >1 means more windows).
    """
    (h, w), (mh, mw) = image_hw, model_hw
    if strategy == "stretch":
        return max(1, round(mh * scale)), max(1, round(mw * scale))
    if strategy == "letterbox":
        factor = min(mh / h, mw / w) * scale
    elif strategy == "tile":
        factor = max(mh / h, mw / w) * scale
    else:
        raise SegmentationError(f"unknown resize strategy {strategy!r}; choose one of {list(STRATEGIES)}")
    return max(1, round(h * factor)), max(1, round(w * factor))


@dataclass(frozen=True)
class AxisCover:
    """Padding before/after a canvas axis and the window starts on the padded axis."""

    pad_before: int
    pad_after: int
    starts: tuple[int, ...]


def cover_axis(length: int, window: int, overlap: float) -> AxisCover:
    """Centre-pad a short axis; cover a long one with evenly spaced windows overlapping >= ``overlap``."""
    if length <= window:
        pad = window - length
        return AxisCover(pad // 2, pad - pad // 2, (0,))
    stride = window * (1.0 - overlap)
    count = math.ceil((length - window) / stride) + 1
    starts = np.round(np.linspace(0, length - window, count)).astype(int)
    return AxisCover(0, 0, tuple(int(s) for s in starts))


def window_weights(size: int) -> np.ndarray:
    """Sine-squared taper: a window's centre counts most, its edges (where context is missing) least."""
    return (np.sin(np.pi * (np.arange(size) + 0.5) / size) ** 2).astype(np.float32)
