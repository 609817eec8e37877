"""Cityscapes class table (trainIds), its palette, and the class groups the validators use."""

from __future__ import annotations

import numpy as np

CITYSCAPES_CLASSES: tuple[str, ...] = (
    "road", "sidewalk", "building", "wall", "fence", "pole", "traffic light",
    "traffic sign", "vegetation", "terrain", "sky", "person", "rider", "car",
    "truck", "bus", "train", "motorcycle", "bicycle",
)
CITYSCAPES_ID = {name: i for i, name in enumerate(CITYSCAPES_CLASSES)}

# Official Cityscapes colours (RGB), in trainId order.
CITYSCAPES_PALETTE = np.array(
    [
        (128, 64, 128), (244, 35, 232), (70, 70, 70), (102, 102, 156), (190, 153, 153),
        (153, 153, 153), (250, 170, 30), (220, 220, 0), (107, 142, 35), (152, 251, 152),
        (70, 130, 180), (220, 20, 60), (255, 0, 0), (0, 0, 142), (0, 0, 70),
        (0, 60, 100), (0, 80, 100), (0, 0, 230), (119, 11, 32),
    ],
    dtype=np.uint8,
)

# Label id given to an observation that cannot be labelled (keypoint outside its image).
UNLABELLED_ID = 255

# Groups of the seed report's method; "dynamic" is the report's list verbatim.
CITYSCAPES_GROUPS: dict[str, tuple[str, ...]] = {
    "opaque": ("building", "wall", "fence"),
    "transparent": ("vegetation", "sky", "pole", "traffic light", "traffic sign"),
    "dynamic": ("sky", "person", "rider", "car", "truck", "bus", "train", "motorcycle", "bicycle"),
    "ground": ("road", "sidewalk", "terrain"),
}


def palette_for(num_classes: int, known: np.ndarray | None = None) -> np.ndarray:
    """A fixed RGB palette with ``num_classes`` rows; ``known`` rows are used first."""
    rng = np.random.default_rng(12345)
    colours = rng.integers(40, 256, size=(max(num_classes, 1), 3), dtype=np.uint8)
    if known is not None:
        n = min(len(known), num_classes)
        colours[:n] = known[:n]
    return colours


def class_palette(classes: tuple[str, ...]) -> np.ndarray:
    """RGB rows per class id: the Cityscapes colours for Cityscapes classes, a fixed palette otherwise."""
    known = CITYSCAPES_PALETTE if tuple(classes) == CITYSCAPES_CLASSES else None
    return palette_for(len(classes), known)


# The order in which a class that is in two groups (Cityscapes' sky: transparent and dynamic)
# is assigned to one of them when labels are compared by group.
GROUP_PRECEDENCE: tuple[str, ...] = ("dynamic", "opaque", "ground", "transparent")


def group_partition(class_names: tuple[str, ...] | list[str], groups: dict) -> np.ndarray:
    """A 256-entry lookup: label id -> the id that stands for its class group.

    Classes of one group play one role for every validator (an ADE20K facade is ``wall`` up
    close and ``building`` or ``house`` from afar: not a contradiction), so labels are
    compared through this table. A class in no group stands for itself; ``UNLABELLED_ID``
    stays unlabelled. Each group is represented by its lowest class id.
    """
    index = {name: i for i, name in enumerate(class_names)}
    table = np.arange(256, dtype=np.uint8)
    assigned = np.zeros(256, dtype=bool)
    for group in GROUP_PRECEDENCE:
        ids = sorted(index[name] for name in groups.get(group, ()) if name in index)
        ids = [i for i in ids if not assigned[i]]
        if ids:
            table[ids] = ids[0]
            assigned[ids] = True
    return table
