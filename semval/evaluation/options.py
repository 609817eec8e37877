"""The config's ``evaluation:`` block: the thresholds of every comparison with ground truth."""

from __future__ import annotations

from dataclasses import dataclass

from semval.config import options_from_config


@dataclass(frozen=True)
class EvaluationOptions:
    """Defaults and their meaning: workflow/schemas/config.schema.yaml, ``evaluation``."""

    threshold_fraction: float  # of the GT camera extent: an image within it is correctly placed
    max_reprojection_error: float  # pixels: a point whose GT triangulation exceeds it is erroneous
    gt_best_tolerance: float  # a top run this close to the GT-best's gt_fraction_within is as good
    score_tie_tolerance: float  # runs whose GT-free scores differ by at most this share a rank

    @classmethod
    def from_config(cls, block: dict | None = None) -> EvaluationOptions:
        return options_from_config(cls, "evaluation", block)
