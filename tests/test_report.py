"""Aggregated tables in the report's layout: statistics as rows, runs as columns."""

import pandas as pd

from semval.report.tables import aggregate, stage_table
from semval.statistics import rows_to_frame, statistics_row


def _rows():
    ok = statistics_row(None, scene="sq", run="incremental-seed0", mapper="incremental", seed=0,
                        stage="raw")
    ok.update(cameras=1, images=36, registered_images=36, points=12345, observations=67890,
              mean_track_length=5.5, mean_observations_per_image=1885.8, mean_reprojection_error=0.61)
    failed = statistics_row(None, scene="sq", run="global-seed0", mapper="global", seed=0, stage="raw",
                            status="failed", reason="no initial pair")
    return [ok, failed]


def test_stage_table_layout():
    table = stage_table(rows_to_frame(_rows()), "sq", "raw")
    assert list(table.columns) == ["global-seed0", "incremental-seed0"]
    assert table.loc["Points", "incremental-seed0"] == "12,345"
    assert table.loc["Mean Track Length", "incremental-seed0"] == "5.5"
    assert table.loc["Status", "global-seed0"] == "failed"
    assert table.loc["Failure Reason", "global-seed0"] == "no initial pair"
    assert table.index[:4].tolist() == ["Status", "Cameras", "Images", "Registered Images"]


def test_aggregate_writes_all_rows_and_both_documents(tmp_path):
    paths = []
    for i, row in enumerate(_rows()):
        paths.append(tmp_path / f"{i}.parquet")
        rows_to_frame([row]).to_parquet(paths[-1])
    provenance = tmp_path / "provenance.json"
    provenance.write_text('{"software": {"pycolmap": "4.2.1"}, "models": {}, "config": {}}')
    frame = aggregate(paths, tmp_path / "all.parquet", tmp_path / "r" / "s.md", tmp_path / "r" / "s.html", provenance)
    assert len(pd.read_parquet(tmp_path / "all.parquet")) == 2 == len(frame)
    md = (tmp_path / "r" / "s.md").read_text()
    assert "## Scene `sq`" in md and "| Statistic | global-seed0 | incremental-seed0 |" in md
    assert "<caption>" in (tmp_path / "r" / "s.html").read_text()
    assert "| pycolmap | 4.2.1 |" in md
