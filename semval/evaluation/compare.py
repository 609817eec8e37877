"""Comparing the runs of a scene with each other, and ranking them without ground truth.

**Pairwise comparison.** For runs A and B, the camera centres of the images both registered
(matched by name) are aligned A -> B (A is the row, B the reference column) with the RANSAC
similarity of :func:`semval.evaluation.align_to`. Runs have arbitrary scales, so errors are in
units of B's robust diameter (twice the median distance of its shared centres from their
median: one camera thrown km away must not set the unit); the inlier threshold is ``threshold_fraction``
(5%) of it. ``median_relative_error`` 0.01 = 1% of the scene. Every ordered pair is computed;
a pair whose alignment keeps fewer than half of the shared images as inliers does not agree
on a common geometry (``agree`` false), whatever its error.

**Run score (no ground truth).** From each run's statistics rows, using only the evidence
that says a run is wrong (measured in bench/bench_precision.py: on correct real models these
validators flag about 1% of the points, on the folded square's global runs the occlusion
check flags 21-25% at precision 0.9)::

    score = registered_fraction * (1 - violation_fraction) * (1 - occluded_fraction)

* ``registered_fraction``: registered images / images of the scene (the manifest),
* ``violation_fraction``: semantic-consistency violation points (``violation_points`` of
  the ``consistent`` row) / raw points,
* ``occluded_fraction``: points the occlusion check flags (``violation_points`` of the
  ``unoccluded`` row) / raw points.

Motion removal is not evidence against a run (it removes correct points on parked cars),
nor is the reprojection check's point flag (precision 0.1-0.3 on the folded square);
``flagged_fraction`` (any validator) is reported beside the score.

A failed run scores 0. A run whose registration verdict suspects mis-registered images (a
fold: more than one image group) always ranks below every run without. Within each class,
runs whose scores are within ``evaluation.score_tie_tolerance`` of the best of their tie
share its rank (ranks 1, 1, 3): the score cannot tell them apart, and the report says so;
they are listed by score, then more raw points. Where GT exists, the **GT-best** run has the
highest ``gt_fraction_within``, then the lowest ``gt_median_centre_error``;
``top_is_gt_best`` says whether every run of rank 1 is that run or places as many cameras
within the threshold (to ``evaluation.gt_best_tolerance``), and ``gt_images_off`` how many of
the top run's cameras are outside the threshold.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.cameras import ModelCameras
from semval.evaluation.cameras import align_to
from semval.evaluation.files import CompareFiles
from semval.evaluation.options import EvaluationOptions
from semval.io import read_manifest, write_table
from semval.scale import median_radius

PAIR_COLUMNS = ("scene", "run_a", "run_b", "shared_images", "inliers", "median_relative_error",
                "max_relative_error", "fraction_within", "agree")
# A pair agrees when its alignment keeps at least this share of the shared images as inliers.
MIN_AGREEING_FRACTION = 0.5
RANKING_COLUMNS = ("scene", "run", "status", "registered_images", "scene_images",
                   "registered_fraction", "raw_points", "flagged_fraction", "violation_fraction",
                   "occluded_fraction", "suspected_misregistered_images", "score", "rank", "gt_fraction_within",
                   "gt_median_centre_error", "gt_images_off", "gt_best", "top_is_gt_best")


def registered_centres(rec: pycolmap.Reconstruction | None) -> pd.DataFrame | None:
    """A run's registered cameras' centres (x, y, z) by image name; None for a failed run."""
    if rec is None:
        return None
    cameras = ModelCameras.of(rec)
    return pd.DataFrame(cameras.centres, index=pd.Index(cameras.names, name="image_name"), columns=["x", "y", "z"])


def compare_pair(a: pycolmap.Reconstruction | None, b: pycolmap.Reconstruction | None,
                 threshold_fraction: float) -> dict:
    """Shared registered images of two runs and A's centre error after alignment to B."""
    return compare_centres(registered_centres(a), registered_centres(b), threshold_fraction)


def compare_centres(pa: pd.DataFrame | None, pb: pd.DataFrame | None, threshold_fraction: float) -> dict:
    """:func:`compare_pair` of two runs' :func:`registered_centres`."""
    empty = {"shared_images": 0, "inliers": 0, "median_relative_error": np.nan,
             "max_relative_error": np.nan, "fraction_within": np.nan, "agree": False}
    if pa is None or pb is None:
        return empty
    shared = pa.index.intersection(pb.index)
    out = {**empty, "shared_images": len(shared)}
    if len(shared) < 3:
        return out
    src = pa.loc[shared].to_numpy(dtype=np.float64)
    tgt = pb.loc[shared].to_numpy(dtype=np.float64)
    extent = 2.0 * median_radius(tgt)
    if extent <= 0:
        return out
    alignment = align_to(src, tgt, threshold_fraction * extent)
    if alignment is None:
        return out
    error = np.linalg.norm(alignment.apply(src) - tgt, axis=1) / extent
    out.update(inliers=alignment.inliers, median_relative_error=float(np.median(error)),
               max_relative_error=float(error.max()),
               fraction_within=float((error < threshold_fraction).mean()),
               agree=bool(alignment.inliers >= MIN_AGREEING_FRACTION * len(shared)))
    return out


def pairwise(scene: str, models: dict[str, pycolmap.Reconstruction | None],
             threshold_fraction: float) -> pd.DataFrame:
    """Every ordered pair of distinct runs (``run_a`` aligned to ``run_b``)."""
    centres = {run: registered_centres(model) for run, model in models.items()}
    rows = [{"scene": scene, "run_a": a, "run_b": b, **compare_centres(centres[a], centres[b], threshold_fraction)}
            for a in sorted(models) for b in sorted(models) if a != b]
    return pd.DataFrame(rows, columns=list(PAIR_COLUMNS))


def variability_matrix(pairs: pd.DataFrame, value: str = "median_relative_error") -> pd.DataFrame:
    """Runs x runs matrix of ``value`` (row aligned to column; 0 on the diagonal)."""
    runs = sorted(set(pairs.run_a) | set(pairs.run_b))
    matrix = pairs.pivot(index="run_a", columns="run_b", values=value).reindex(index=runs, columns=runs)
    for run in runs:
        matrix.loc[run, run] = 0.0 if value != "shared_images" else np.nan
    matrix.index.name, matrix.columns.name = "run", None
    return matrix


def variability_matrices(pairs: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame, pd.DataFrame]:
    """The heatmap's three runs x runs matrices (row aligned to column): median relative error,
    "inliers / shared images" as text, and whether the pair disagrees."""
    errors = variability_matrix(pairs)
    text = pairs.assign(cell=[f"{int(i)}/{int(n)}" for i, n in zip(pairs.inliers, pairs.shared_images)])
    inliers = text.pivot(index="run_a", columns="run_b", values="cell").reindex(index=errors.index,
                                                                                columns=errors.columns)
    disagree = (~pairs.pivot(index="run_a", columns="run_b", values="agree").astype(bool)).reindex(
        index=errors.index, columns=errors.columns)
    for run in errors.index:
        inliers.loc[run, run], disagree.loc[run, run] = "", False
    return errors, inliers.fillna(""), disagree.fillna(True).astype(bool)


def _stage_value(frame: pd.DataFrame, run: str, stage: str, column: str) -> float:
    rows = frame[(frame.run == run) & (frame.stage == stage)]
    if rows.empty or column not in rows.columns:
        return np.nan
    value = rows.iloc[0][column]
    return float(value) if value is not None and not pd.isna(value) else np.nan


def rank_runs(statistics: pd.DataFrame, scene_images: int | None, gt_best_tolerance: float,
              score_tie_tolerance: float) -> pd.DataFrame:
    """The GT-free score and rank of every run of one scene (formula in the module doc)."""
    stats = statistics.copy()
    runs = sorted(stats.run.unique())
    if scene_images is None or scene_images <= 0:
        scene_images = int(stats[stats.stage == "raw"].registered_images.max() or 0)
    scene = stats.scene.iloc[0] if len(stats) else ""
    rows = []
    for run in runs:
        raw = stats[(stats.run == run) & (stats.stage == "raw")]
        status = raw.status.iloc[0] if len(raw) else "failed"
        registered = _stage_value(stats, run, "raw", "registered_images")
        points = _stage_value(stats, run, "raw", "points")
        ok = status in ("ok", "partial") and points > 0 and scene_images > 0
        registered_fraction = registered / scene_images if ok else 0.0
        flagged = _stage_value(stats, run, "validated", "violation_points") / points if ok else np.nan
        violation = _stage_value(stats, run, "consistent", "violation_points") / points if ok else np.nan
        occluded = _stage_value(stats, run, "unoccluded", "violation_points") / points if ok else np.nan
        score = (registered_fraction * (1 - np.nan_to_num(violation)) * (1 - np.nan_to_num(occluded))
                 if ok else 0.0)
        suspected = _stage_value(stats, run, "raw", "suspected_misregistered_images")
        within = _stage_value(stats, run, "raw", "gt_fraction_within")
        rows.append({"scene": scene, "run": run, "status": status,
                     "registered_images": registered, "scene_images": scene_images,
                     "registered_fraction": registered_fraction, "raw_points": points,
                     "flagged_fraction": flagged, "violation_fraction": violation,
                     "occluded_fraction": occluded, "suspected_misregistered_images": suspected, "score": score,
                     "gt_images_off": round((1 - within) * scene_images) if pd.notna(within) else np.nan,
                     "gt_fraction_within": _stage_value(stats, run, "raw", "gt_fraction_within"),
                     "gt_median_centre_error": _stage_value(stats, run, "raw", "gt_median_centre_error")})
    table = pd.DataFrame(rows)
    if table.empty:
        return pd.DataFrame(columns=list(RANKING_COLUMNS))
    table["folded"] = table.suspected_misregistered_images.fillna(0) > 0
    table = table.sort_values(["folded", "score", "raw_points", "run"], ascending=[True, False, False, True],
                              na_position="last", kind="stable", ignore_index=True)
    table["rank"] = tied_ranks(table.folded.to_numpy(), table.score.to_numpy(), score_tie_tolerance)
    has_gt = table.gt_fraction_within.notna()
    table["gt_best"] = False
    table["top_is_gt_best"] = pd.NA
    if has_gt.any():
        best = table[has_gt].assign(err=table.gt_median_centre_error.fillna(np.inf)).sort_values(
            ["gt_fraction_within", "err", "run"], ascending=[False, True, True], kind="stable").index[0]
        table.loc[best, "gt_best"] = True
        # ties are ties: a top run counts as GT-best when it places as many cameras, to within
        # gt_best_tolerance of the scene's images; every run sharing rank 1 must
        top_within = table.loc[table["rank"] == 1, "gt_fraction_within"]
        table["top_is_gt_best"] = bool(top_within.notna().all()
                                       and (top_within >= table.loc[best, "gt_fraction_within"] - gt_best_tolerance).all())
    return table.reindex(columns=list(RANKING_COLUMNS))


def tied_ranks(folded: np.ndarray, score: np.ndarray, tolerance: float) -> np.ndarray:
    """Competition ranks of runs listed in rank order: a run within ``tolerance`` of the score
    of the first run of its tie (and of the same fold class) shares that run's rank."""
    ranks = np.arange(1, len(score) + 1)
    for k in range(1, len(score)):
        lead = ranks[k - 1] - 1
        if folded[k] == folded[lead] and score[lead] - score[k] <= tolerance:
            ranks[k] = ranks[lead]
    return ranks


def compare_scene(files: CompareFiles, options: EvaluationOptions) -> tuple[pd.DataFrame, pd.DataFrame]:
    """The compare_runs stage: the pairwise table and the ranking of one scene's runs."""
    from semval.sfm.mapping import load_model

    loaded = {run: load_model(path) for run, path in files.models().items()}
    pairs = pairwise(files.scene, loaded, options.threshold_fraction)
    stats = pd.concat([pd.read_parquet(p) for p in files.statistics], ignore_index=True) if files.statistics \
        else pd.DataFrame(columns=["scene", "run", "stage", "status", "registered_images", "points"])
    images = len(read_manifest(files.manifest))
    ranking = rank_runs(stats, images, options.gt_best_tolerance, options.score_tie_tolerance)
    write_table(pairs, files.pairs)
    write_table(ranking, files.ranking)
    logger.info("ranking\n%s", ranking_text(ranking))
    return pairs, ranking


def ranking_text(ranking: pd.DataFrame) -> str:
    """A few lines: rank, run, score (and GT-best) of one or more scenes' rankings."""
    lines = []
    for scene, table in ranking.groupby("scene", sort=True):
        lines.append(f"run ranking of scene '{scene}' (runs with suspected mis-registered images last; "
                     "score = registered x (1 - consistency violations) x (1 - occluded); a shared rank is a tie):")
        shared = table["rank"].value_counts()
        for r in table.sort_values("rank", kind="stable").itertuples():
            gt = (f"  GT within {r.gt_fraction_within:.2f}" if pd.notna(r.gt_fraction_within) else "")
            best = "  <- GT-best" if r.gt_best else ""
            fold = (f"  {int(r.suspected_misregistered_images)} of {int(r.registered_images)} images suspected "
                    "mis-registered" if r.suspected_misregistered_images > 0 else "")
            tie = " (tie)" if shared[r.rank] > 1 else ""
            lines.append(f"  {int(r.rank)}. {r.run:<32} score {r.score:.3f}{tie}{fold}{gt}{best}")
        verdict = top_run_verdict(table)
        if verdict is not None:
            lines.append(f"  top-ranked run is the GT-best: {verdict}")
    return "\n".join(lines)


def top_run_verdict(ranking: pd.DataFrame) -> str | None:
    """Whether one scene's top-ranked run (every run tied at rank 1) is the GT-best, in words
    ("yes, but N of M of its cameras are off"); None without ground truth."""
    top = ranking[ranking["rank"] == ranking["rank"].min()]
    first = top.iloc[0]
    if pd.isna(first.top_is_gt_best):
        return None
    verdict = "yes" if first.top_is_gt_best else "no"
    off = top.gt_images_off.max()
    if first.top_is_gt_best and off > 0:
        whose = "its" if len(top) == 1 else "their"
        verdict += f", but up to {int(off)}" if len(top) > 1 else f", but {int(off)}"
        verdict += f" of {int(first.scene_images)} of {whose} cameras are off"
    if len(top) > 1:
        verdict += f" ({len(top)} runs tie at rank 1)"
    return verdict
