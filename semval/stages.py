"""The validation stages, in one place: their names (the statistics tables' ``stage`` values,
the ``drop_{stage}`` columns, the corrected models' folders), their order (the tables', and
bit k of the PLYs' ``drop_mask`` is the k-th stage after ``raw``), the validator behind each
and what a reader is told of it. Every table, figure and page takes them from here; a light
module, so the command line and the rule files can read it too."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Stage:
    name: str
    validator: str | None  # the scoring table's name for the check (None: the raw model)
    model: bool  # a corrected model is written (the reprojection check only flags)
    title: str  # the statistics table's heading
    note: str  # the sentence under it: what its model is
    label: str | None = None  # the removal funnel's short name of a single check
    # The report's sentence on the check (HTML), its thresholds as {validation key} fields of the
    # resolved config, {dynamic} the scene's dynamic classes, {occluded} how many observations
    method: str | None = None


STAGES: tuple[Stage, ...] = (
    Stage("raw", None, True, "Reconstruction Statistics for Raw Sparse Models",
          "The model COLMAP's mapper made (the largest, when it made several); camera errors are "
          "against ground truth after a similarity alignment."),
    Stage("consistent", "consistency", True,
          "Reconstruction Statistics for Semantic Consistency Validated Sparse Models",
          "Observations whose class group disagrees with their point's majority removed, then "
          "points left with fewer than validation.min_track_length observations; removals "
          "are counted against the raw model.", "semantic consistency",
          "<b>Semantic consistency</b> (<code>consistent</code>): labels are compared by class group, and a label "
          "votes only when its keypoint is at least {label_boundary_fraction} of the image's longer side from "
          "another group; observations of a group other than the point's majority and unlabelled ones are "
          "dropped (a tie keeps them all), then points with fewer than {min_track_length} observations."),
    Stage("static", "motion", True, "Reconstruction Statistics for Motion Removed Sparse Models",
          "Points whose majority label is in the dynamic class group (by default sky, people and "
          "vehicles) removed; removals are counted against the raw model.", "motion removal",
          "<b>Motion removal</b> (<code>static</code>): points whose majority group is <i>dynamic</i> "
          "({dynamic}) are removed; a point with no reliable label loses only its dynamic-labelled "
          "observations."),
    Stage("unoccluded", "occlusion", True, "Reconstruction Statistics for Occlusion Validated Sparse Models",
          "Points that enough of their observations (validation.occlusion_min_fraction) see "
          "through an opaque surface removed; removals are counted against the raw model.", "occlusion",
          "<b>Occlusion</b> (<code>unoccluded</code>): planes are fitted to opaque points (cells of "
          "{surface_cell_fraction} of the median camera-to-point distance, carved where seen fewer than "
          "{occlusion_min_support} times per ray crossing them); a point is removed when {occluded} are "
          "occluded by a surface more than {occlusion_tolerance_fraction} of the median distance before it."),
    Stage("reprojection", "reprojection", False, "Reconstruction Statistics for the Semantic Reprojection Check",
          "A check, not a removal: it flags points whose projection into the images that "
          "should see them lands on another class, among the points the validated model "
          "keeps. Points and observations are the raw model's; nothing is removed, and the "
          "validated model does not include this check.", "reprojection check (flags only)",
          "<b>Reprojection check</b> (<code>reprojection</code>): each point is projected into the images that "
          "see it; it is flagged when more than {reprojection_point_threshold} of its projections land on "
          "another class group, and an image is an outlier at robust z above {outlier_z}. It flags, and is not "
          "part of <code>validated</code>."),
    Stage("validated", "combined", True, "Reconstruction Statistics for Fully Validated Sparse Models",
          "Semantic consistency, motion removal and occlusion applied in sequence to the raw "
          "model (not the reprojection check).", None,
          "<b>Validated</b> (<code>validated</code>) = consistency, motion removal and occlusion applied in sequence; "
          "the funnel's other columns are each validator applied alone to the raw model."),
)

BY_NAME: dict[str, Stage] = {stage.name: stage for stage in STAGES}
STAGE_NAMES: tuple[str, ...] = tuple(stage.name for stage in STAGES)
# The stages after raw: the drop_{stage} columns, and bit k of drop_mask/flag_mask is the k-th.
CHECKED_STAGES: tuple[str, ...] = STAGE_NAMES[1:]
# The corrected models the validate stage writes, and with raw the stages that are a model.
CORRECTED_STAGES: tuple[str, ...] = tuple(s.name for s in STAGES[1:] if s.model)
MODEL_STAGES: tuple[str, ...] = ("raw", *CORRECTED_STAGES)
# Validator name -> the stage whose mask it is (the scoring table's rows).
VALIDATORS: dict[str, str] = {s.validator: s.name for s in STAGES if s.validator is not None}
# The single checks the removal funnel shows, with their short names.
FUNNEL_LABELS: dict[str, str] = {s.name: s.label for s in STAGES if s.label is not None}


def in_report_order(stages) -> list[str]:
    """``stages`` in the tables' order, any unknown stage after them by name."""
    present = set(stages)
    return [s for s in STAGE_NAMES if s in present] + sorted(present - set(STAGE_NAMES))
