"""How big a scene is, in one place. Every relative threshold of the package is a share of one
of these measures; each is robust where its users need it to be:

* :func:`box_diagonal` of the GT cameras (``percentile`` 0, the bounding box) is the unit of
  the GT camera threshold (``evaluation.threshold_fraction``); with ``percentile`` 5 it is
  the registration verdict's unit, which a camera thrown km away must not set.
* :func:`median_radius` of a run's cameras (twice it: the run's diameter) is the unit of
  run-to-run comparisons, and of the points the surfaces' default scale: up to half of the
  positions, however far off, cannot change it.
* :func:`median_depth`, the median camera-to-point distance over a run's observations, is
  the validators' length unit (cells, tolerances, neighbourhoods).
"""

from __future__ import annotations

import numpy as np


def box_diagonal(xyz: np.ndarray, percentile: float = 0.0) -> float:
    """Diagonal of the box from the ``percentile`` to the ``100 - percentile`` percentile of
    the positions per axis (0: their bounding box); 0 for fewer than two positions."""
    if len(xyz) < 2:
        return 0.0
    if percentile == 0:
        return float(np.linalg.norm(xyz.max(axis=0) - xyz.min(axis=0)))
    return float(np.linalg.norm(np.percentile(xyz, 100 - percentile, axis=0) - np.percentile(xyz, percentile, axis=0)))


def median_radius(xyz: np.ndarray) -> float:
    """Median distance of the positions from their median position; 0 for fewer than two."""
    if len(xyz) < 2:
        return 0.0
    return float(np.median(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1)))


def median_depth(points: np.ndarray, centres: np.ndarray) -> float:
    """Median distance between each observation's point and its camera centre (rows paired);
    0 without observations."""
    if len(points) == 0:
        return 0.0
    return float(np.median(np.linalg.norm(points - centres, axis=1)))
