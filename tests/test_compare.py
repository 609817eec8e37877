"""Pairwise run comparison after a similarity alignment, and the GT-free run ranking."""

import numpy as np
import pandas as pd
import pycolmap
import pytest

from semval.evaluation.compare import (
    compare_pair,
    pairwise,
    rank_runs,
    ranking_text,
    variability_matrices,
    variability_matrix,
)


def _model(centres, names=None):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=10, height=10,
                                                    params=[10, 10, 5, 5], camera_id=1))
    names = names or [f"{i:03d}.jpg" for i in range(len(centres))]
    for i, (c, name) in enumerate(zip(centres, names), start=1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(), -np.asarray(c, float)))
    return rec


def _ring(n=12):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([4 * np.cos(t), 4 * np.sin(t), 0.2 * np.sin(3 * t)], axis=1)


def test_a_similar_run_agrees_and_a_folded_image_is_measured():
    centres = _ring()
    rot = pycolmap.Rotation3d(np.array([0.1, -0.2, 0.7])).matrix()
    other = 3.0 * centres @ rot.T + [5, 1, -2]
    same = compare_pair(_model(centres), _model(other), 0.05)
    assert same["shared_images"] == 12 and same["median_relative_error"] < 1e-6
    folded = other.copy()
    folded[2] = folded[8]
    result = compare_pair(_model(centres), _model(folded), 0.05)
    assert result["fraction_within"] == pytest.approx(11 / 12)
    assert result["max_relative_error"] > 0.5 and result["median_relative_error"] < 1e-6
    partial = compare_pair(_model(centres[:5]), _model(other), 0.05)
    assert partial["shared_images"] == 5
    assert compare_pair(None, _model(other), 0.05)["shared_images"] == 0


def test_pairwise_table_and_heatmap_matrix():
    centres = _ring()
    models = {"a": _model(centres), "b": _model(2 * centres), "c": None}
    pairs = pairwise("s", models, 0.05)
    assert len(pairs) == 6
    matrix = variability_matrix(pairs)
    assert list(matrix.index) == ["a", "b", "c"] and matrix.loc["a", "b"] < 1e-6
    assert np.isnan(matrix.loc["a", "c"]) and matrix.loc["a", "a"] == 0
    errors, inliers, disagree = variability_matrices(pairs)
    assert inliers.loc["a", "b"] == "12/12" and not disagree.loc["a", "b"]
    assert disagree.loc["a", "c"] and not disagree.loc["a", "a"]


def test_variability_is_in_units_of_the_reference_runs_robust_extent():
    """One camera thrown km away must not set the unit: two runs 0.2 m apart (one of them with
    such a camera) are as far apart in both directions (before, 0.0001 one way and 0.025 the
    other); and a pair whose cameras do not align says disagree."""
    centres = _ring(18)
    jittered = centres + np.array([0.0, 0.0, 0.2]) * np.where(np.arange(18) % 2, 1, -1)[:, None]
    jittered[0] = [2363.0, 0.0, 0.0]
    pairs = pairwise("s", {"a": _model(centres), "b": _model(jittered)}, 0.05)
    errors, _, disagree = variability_matrices(pairs)
    assert errors.loc["a", "b"] == pytest.approx(errors.loc["b", "a"], rel=0.2)
    assert errors.loc["a", "b"] == pytest.approx(0.2 / 8, rel=0.2)
    assert not disagree.loc["a", "b"] and not disagree.loc["b", "a"]
    centres = _ring()
    shuffled = centres[np.random.default_rng(0).permutation(len(centres))]
    pairs = pairwise("s", {"a": _model(centres), "c": _model(shuffled)}, 0.05)
    assert variability_matrices(pairs)[2].loc["a", "c"]


def _stats(run, registered, points, violations, flagged, within=None, median=None, status="ok"):
    rows = [{"scene": "s", "run": run, "stage": "raw", "status": status, "registered_images": registered,
             "points": points, "gt_fraction_within": within, "gt_median_centre_error": median}]
    rows += [{"scene": "s", "run": run, "stage": "consistent", "status": status, "points": points - violations,
              "violation_points": violations},
             {"scene": "s", "run": run, "stage": "unoccluded", "status": status, "points": points - flagged,
              "violation_points": flagged},
             {"scene": "s", "run": run, "stage": "validated", "status": status, "points": points - flagged,
              "violation_points": flagged + violations}]
    return rows


def test_ranking_of_toy_runs():
    stats = pd.DataFrame(
        _stats("good", 10, 1000, 50, 100, within=1.0, median=0.01)      # 1.0 * 0.9 * 0.95 = 0.855
        + _stats("folded", 10, 1000, 300, 400, within=0.5, median=4.0)  # 1.0 * 0.6 * 0.7 = 0.42
        + _stats("partial", 6, 800, 0, 0, within=0.6, median=0.02)      # 0.6
        + _stats("failed", 0, 0, 0, 0, status="failed"))
    ranking = rank_runs(stats, 10, 0.01, 0.01)
    assert ranking.run.tolist() == ["good", "partial", "folded", "failed"]
    assert ranking["rank"].tolist() == [1, 2, 3, 4]
    assert ranking.score.tolist() == pytest.approx([0.855, 0.6, 0.42, 0.0])
    assert ranking.gt_best.tolist() == [True, False, False, False]
    assert ranking.top_is_gt_best.iloc[0] is True or ranking.top_is_gt_best.iloc[0] == True  # noqa: E712
    text = ranking_text(ranking)
    assert "1. good" in text and "top-ranked run is the GT-best: yes" in text
    stats.loc[(stats.run == "partial") & (stats.stage == "raw"), ["gt_fraction_within", "gt_median_centre_error"]] = [1.0, 0.001]
    # Same within-fraction: the lower median error is GT-best, but the top run places as many
    # cameras right, which is a tie (within gt_best_tolerance), not a miss.
    ranking = rank_runs(stats, 10, 0.01, 0.01)
    assert ranking.set_index("run").gt_best["partial"] and ranking.top_is_gt_best.iloc[0]
    stats.loc[(stats.run == "good") & (stats.stage == "raw"), "gt_fraction_within"] = 0.95
    assert not rank_runs(stats, 10, 0.01, 0.01).top_is_gt_best.iloc[0]
    assert rank_runs(stats, 10, 0.05, 0.01).top_is_gt_best.iloc[0]


def test_ranking_without_ground_truth():
    stats = pd.DataFrame(_stats("a", 10, 100, 10, 10) + _stats("b", 10, 100, 0, 0))
    ranking = rank_runs(stats, None, 0.01, 0.01)
    assert ranking.run.tolist() == ["b", "a"] and not ranking.gt_best.any()
    assert ranking.top_is_gt_best.isna().all()
    assert "GT-best" not in ranking_text(ranking)


def test_a_run_with_a_suspected_fold_never_ranks_above_one_without():
    stats = pd.DataFrame(_stats("folded", 10, 1000, 0, 0, within=0.5, median=4.0)
                         + _stats("repaired", 10, 1000, 300, 400, within=1.0, median=0.01))
    stats.loc[stats.stage == "raw", "suspected_misregistered_images"] = [5, 0]
    ranking = rank_runs(stats, 10, 0.01, 0.01)
    assert ranking.run.tolist() == ["repaired", "folded"]  # although "folded" scores 1.0 against 0.42
    text = ranking_text(ranking)
    assert "5 of 10 images suspected mis-registered" in text and "GT-best: yes" in text
    stats.loc[(stats.run == "repaired") & (stats.stage == "raw"), "gt_fraction_within"] = 0.8
    stats.loc[(stats.run == "folded") & (stats.stage == "raw"), "gt_fraction_within"] = 0.7
    assert "GT-best: yes, but 2 of 10 of its cameras are off" in ranking_text(rank_runs(stats, 10, 0.01, 0.01))


def test_runs_the_score_cannot_tell_apart_share_a_rank():
    stats = pd.DataFrame(_stats("a", 10, 1000, 2, 5, within=1.0, median=0.01)      # 0.993
                         + _stats("b", 10, 1000, 0, 0, within=0.9, median=0.02)    # 1.0
                         + _stats("c", 10, 1000, 0, 30, within=1.0, median=0.01)   # 0.97
                         + _stats("d", 10, 1000, 0, 35, within=1.0, median=0.01))  # 0.965
    ranking = rank_runs(stats, 10, 0.01, 0.01)
    assert ranking.run.tolist() == ["b", "a", "c", "d"]
    assert ranking["rank"].tolist() == [1, 1, 3, 3]
    # b ties with a but places a camera fewer: the tie at the top is not the GT-best
    assert not ranking.top_is_gt_best.iloc[0]
    text = ranking_text(ranking)
    assert "1. b" in text and "(tie)" in text and "GT-best: no (2 runs tie at rank 1)" in text
    assert rank_runs(stats, 10, 0.01, 0.0)["rank"].tolist() == [1, 2, 3, 4]
    # motion removal is no evidence against a run: a run flagged only by it is not ranked lower
    stats.loc[(stats.run == "b") & (stats.stage == "validated"), "violation_points"] = 200
    assert rank_runs(stats, 10, 0.01, 0.01).run.iloc[0] == "b"
