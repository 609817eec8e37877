"""Aggregated tables in the report's layout: statistics as rows, runs as columns."""

import json

import pandas as pd
import pytest

from semval.report.tables import aggregate, format_number, stage_table
from semval.stages import STAGE_NAMES
from semval.statistics import rows_to_frame, statistics_row


def _rows():
    ok = statistics_row(None, scene="sq", run="incremental-seed0", mapper="incremental", seed=0,
                        stage="raw")
    ok.update(cameras=1, images=36, registered_images=36, points=12345, observations=67890,
              mean_track_length=5.5, mean_observations_per_image=1885.8, mean_reprojection_error=0.61)
    failed = statistics_row(None, scene="sq", run="global-seed0", mapper="global", seed=0, stage="raw",
                            status="failed", reason="no initial pair")
    return [ok, failed]


def _scored_run():
    """One run's rows in every stage, with the GT and scoring columns a scene with GT has."""
    run = dict(scene="sq", run="incremental-seed0", mapper="incremental", seed=0, gt_fraction_within=1.0,
               gt_images=36, gt_images_within=36, gt_threshold=0.5656, gt_median_centre_error=0.0123456,
               gt_max_centre_error=8.00321, gt_median_rotation_error_deg=0.61712, other_models=0)
    rows = [statistics_row(None, stage="raw", gt_erroneous_points=2, **run),
            statistics_row(None, stage="consistent", violation_points=7, points_removed=5, observations_removed=20,
                           gt_erroneous_points=2, **run),
            statistics_row(None, stage="static", violation_points=3, points_removed=3, observations_removed=9,
                           precision=1.0, recall=0.5, gt_true_positives=1, gt_flagged_points=1,
                           gt_erroneous_points=1, **run),
            statistics_row(None, stage="reprojection", flagged_points=4, observations_removed=630,
                           outlier_images=1, median_image_score=9.06372e-05, gt_erroneous_points=2, **run),
            statistics_row(None, stage="validated", violation_points=9, points_removed=8, observations_removed=29,
                           **run)]
    for row in rows:
        row.update(points=1620, mean_reprojection_error=4.52556)
    return rows_to_frame(rows)


def test_stage_table_layout():
    table = stage_table(rows_to_frame(_rows()), "sq", "raw")
    assert list(table.columns) == ["global-seed0", "incremental-seed0"]
    assert table.loc["Points", "incremental-seed0"] == "12,345"
    assert table.loc["Mean Track Length", "incremental-seed0"] == "5.50"
    assert table.loc["Mean Observations per Image", "incremental-seed0"] == "1,886"
    assert table.loc["Status", "global-seed0"] == "failed"
    assert table.loc["Failure Reason", "global-seed0"] == "no initial pair"
    assert table.loc["Failure Reason", "incremental-seed0"] == ""
    assert table.index[:4].tolist() == ["Status", "Cameras", "Images", "Registered Images"]


@pytest.mark.parametrize("value, text", [
    (9.06372e-05, "9.06e-05"), (4.52556, "4.53"), (1620.78, "1,621"), (999.7, "1,000"), (163.2, "163"),
    (0.613023, "0.613"), (1.0, "1.00"), (36.0, "36.0"), (0, "0"), (-2.345, "-2.35"), (123456.7, "123,457")])
def test_numbers_have_three_significant_figures_and_keep_their_integer_digits(value, text):
    assert format_number(value) == text


def test_row_labels_are_the_seed_reports_with_units():
    frame = _scored_run()
    raw, static = stage_table(frame, "sq", "raw"), stage_table(frame, "sq", "static")
    assert raw.loc["Mean Re-projection Error (px)"].item() == "4.53"
    assert raw.loc["GT Median Camera Centre Error (m)"].item() == "0.0123"
    assert raw.loc["GT Median Camera Rotation Error (deg)"].item() == "0.617"
    assert static.loc["Motion Points Removed"].item() == "3" and "Points Removed" not in static.index
    consistent = stage_table(frame, "sq", "consistent")
    assert consistent.loc["Semantic Consistency Constraint Violation Points"].item() == "7"
    assert consistent.loc["Points Removed"].item() == "5"


def test_run_level_rows_only_in_the_raw_table():
    frame = _scored_run()
    assert "GT Images Within Threshold" in stage_table(frame, "sq", "raw").index
    for stage in STAGE_NAMES[1:]:
        index = stage_table(frame, "sq", stage).index
        assert not any(label.startswith(("GT Median", "GT Max", "GT Images")) for label in index), stage
        assert "Other Models" not in index


def test_precision_and_recall_show_their_n():
    static = stage_table(_scored_run(), "sq", "static")
    assert static.loc["Validator Precision (vs GT-erroneous points)"].item() == "1.00 (1 of 1)"
    # recall is measured against the raw model's GT-erroneous points (2), not the stage's (1)
    assert static.loc["Validator Recall"].item() == "0.500 (1 of 2)"


def test_images_within_threshold_is_a_count_with_the_threshold_in_metres():
    frame = _scored_run()
    assert stage_table(frame, "sq", "raw").loc["GT Images Within Threshold"].item() == "36 of 36 (< 0.566 m)"
    older = frame.drop(columns=["gt_images_within"]).assign(gt_fraction_within=0.5)
    assert stage_table(older, "sq", "raw").loc["GT Images Within Threshold"].item() == "18 of 36 (< 0.566 m)"
    oldest = older.drop(columns=["gt_images", "gt_threshold"])
    assert stage_table(oldest, "sq", "raw").loc["GT Images Within Threshold"].item() == "0.500 of the GT images"


def test_reprojection_table_says_it_flags_and_removes_nothing():
    table = stage_table(_scored_run(), "sq", "reprojection")
    assert table.loc["Points Flagged (not removed)"].item() == "4"
    assert table.loc["Observations of Flagged Points (not removed)"].item() == "630"
    assert table.loc["Median Image Conflict Score"].item() == "9.06e-05"
    assert "Points Removed" not in table.index and "Observations Removed" not in table.index
    assert "GT Erroneous Points, Were the Flagged Removed" in table.index


def test_validated_table_labels_violations_of_every_validator_as_such():
    table = stage_table(_scored_run(), "sq", "validated")
    assert "Semantic Consistency Constraint Violation Points" not in table.index
    assert table.loc["Points with an Observation Removed (consistency, motion or occlusion)"].item() == "9"


def test_aggregate_writes_all_rows_and_both_documents(tmp_path):
    paths = []
    for i, row in enumerate(_rows()):
        paths.append(tmp_path / f"{i}.parquet")
        rows_to_frame([row]).to_parquet(paths[-1])
    frame = _scored_run()
    paths.append(tmp_path / "scored.parquet")
    frame.assign(run="incremental-seed1").iloc[::-1].to_parquet(paths[-1])
    provenance = tmp_path / "provenance.json"
    provenance.write_text(json.dumps({"project": {"commit": "abc123", "dirty": False},
                                      "software": {"pycolmap": "4.2.1"}, "models": {}, "config": {"runs": {"seeds": [0]}}}))
    frame = aggregate(paths, tmp_path / "all.parquet", tmp_path / "r" / "s.md", tmp_path / "r" / "s.html", provenance)
    table = pd.read_parquet(tmp_path / "all.parquet")
    assert len(table) == 7 == len(frame)
    assert table[table.run == "incremental-seed1"].stage.tolist() == list(STAGE_NAMES[:2]) + ["static", "reprojection",
                                                                                         "validated"]
    assert table.stage.cat.ordered
    md = (tmp_path / "r" / "s.md").read_text()
    assert "## Scene `sq`" in md and "| Statistic | global-seed0 | incremental-seed0 | incremental-seed1 |" in md
    assert "| pycolmap | 4.2.1 |" in md and "Project commit: abc123" in md
    page = (tmp_path / "r" / "s.html").read_text()
    assert "<caption>" in page and "<pre>" not in page
    assert "<td>pycolmap</td><td>4.2.1</td>" in page and "<td>runs.seeds</td><td>[0]</td>" in page


def test_the_summary_shows_what_each_repair_moved_and_a_dash_for_mapped_runs(tmp_path):
    from semval.report.summary import summarise

    rows = [{"scene": "s", "run": run, "stage": "raw", "status": "ok", "registered_images": 36, "images": 36,
             "suspected_misregistered_images": suspected, "repair_moved_images": moved}
            for run, suspected, moved in (("global-seed0", 20, None), ("global-seed0-repaired", 0, 28))]
    pd.DataFrame(rows).to_parquet(tmp_path / "statistics.parquet")
    lines = summarise(tmp_path).splitlines()
    assert "repair_moved_images" in lines[3]
    assert lines[4].split()[-1] == "-" and lines[5].split()[-1] == "28"


def test_the_raw_table_counts_what_each_repair_moved_and_hides_the_row_without_repairs():
    raw = statistics_row(None, scene="sq", run="global-seed0", mapper="global", seed=0, stage="raw",
                         suspected_misregistered_images=20)
    repaired = statistics_row(None, scene="sq", run="global-seed0-repaired", mapper="global", seed=0, stage="raw",
                              suspected_misregistered_images=0, repair_moved_images=28)
    table = stage_table(rows_to_frame([raw, repaired]), "sq", "raw")
    assert table.loc["Images Moved by the Repair (repaired runs)"].tolist() == ["", "28"]
    assert "Images Moved by the Repair (repaired runs)" not in stage_table(rows_to_frame([raw]), "sq", "raw").index
