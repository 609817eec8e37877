"""Statistics rows equal pycolmap's Reconstruction summary (COLMAP's model_analyzer)."""

import numpy as np
import pandas as pd
import pycolmap

from semval.stages import STAGE_NAMES
from semval.statistics import COLUMNS, model_statistics, rows_to_frame, statistics_row


def _model():
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=100, height=100,
                                                    params=[100, 100, 50, 50], camera_id=1))
    rng = np.random.default_rng(0)
    points = rng.uniform(-1, 1, (6, 3)) + [0, 0, 5]
    for i in range(1, 4):
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), np.array([0.1 * i, 0, 0]))
        cam = rec.camera(1)
        xy = np.array([cam.img_from_cam((p + pose.translation)[None])[0] for p in points])
        image = pycolmap.Image(name=f"{i}.jpg", keypoints=xy + 0.3, camera_id=1, image_id=i)
        rec.add_image_with_trivial_frame(image, pose)
    for k, p in enumerate(points):
        track = pycolmap.Track()
        for i in range(1, 4 if k % 2 else 3):
            track.add_element(i, k)
        rec.add_point3D(p, track)
    rec.update_point_3d_errors()
    return rec


def test_model_statistics_equal_pycolmap_summary():
    rec = _model()
    stats = model_statistics(rec)
    assert stats["registered_images"] == rec.num_reg_images() == 3
    assert stats["points"] == 6 and stats["observations"] == 3 * 3 + 3 * 2
    assert np.isclose(stats["mean_track_length"], 2.5)
    assert np.isclose(stats["mean_observations_per_image"], 15 / 3)
    # every keypoint is 0.3 px off its exact projection in x and in y
    assert np.isclose(stats["mean_reprojection_error"], 0.3 * np.sqrt(2), atol=1e-6)
    assert f"{stats['points']}" in rec.summary()


def test_removed_counts_are_relative_to_the_reference():
    raw = _model()
    smaller = pycolmap.Reconstruction(raw)
    smaller.delete_point3D(next(iter(smaller.point3D_ids())))
    row = statistics_row(smaller, scene="s", run="r", mapper="incremental", seed=0, stage="consistent",
                         reference=raw, violation_points=1)
    assert row["points_removed"] == 1 and row["observations_removed"] in (2, 3)
    frame = rows_to_frame([row])
    assert tuple(frame.columns[: len(COLUMNS)]) == COLUMNS and frame.columns[-1] == "violation_points"


def test_empty_model_row_is_all_zeros():
    row = statistics_row(None, scene="s", run="r", mapper="global", seed=1, stage="raw", status="failed")
    assert row["status"] == "failed" and row["points"] == 0 and row["mean_track_length"] == 0.0


def test_stage_is_an_ordered_categorical_in_report_order_through_parquet_and_concat(tmp_path):
    rows = [statistics_row(None, scene="s", run="r", mapper="global", seed=0, stage=stage)
            for stage in ("validated", "raw", "reprojection", "static", "mystery", "consistent", "unoccluded")]
    frame = rows_to_frame(rows)
    assert frame.stage.cat.ordered
    assert frame.sort_values("stage").stage.tolist() == [*STAGE_NAMES, "mystery"]
    assert (frame.stage == "raw").sum() == 1 and frame.query("stage == 'raw'").run.tolist() == ["r"]
    frame.to_parquet(tmp_path / "s.parquet")
    reread = pd.read_parquet(tmp_path / "s.parquet")
    assert reread.stage.cat.ordered and list(reread.stage.cat.categories) == [*STAGE_NAMES, "mystery"]
    both = pd.concat([reread, reread], ignore_index=True)
    assert isinstance(both.stage.dtype, pd.CategoricalDtype) and both.stage.max() == "mystery"


def test_reason_is_a_string_on_every_row():
    base = dict(scene="s", mapper="global", seed=0, stage="raw")
    frame = rows_to_frame([statistics_row(None, run="a", reason=None, **base),
                           statistics_row(None, run="b", **base),
                           statistics_row(None, run="c", reason="no initial pair", **base)])
    assert frame.reason.tolist() == ["", "", "no initial pair"]


def test_run_level_values_are_on_every_stage_row(tmp_path):
    from semval.evaluation.scoring import CAMERA_ERROR_COLUMNS
    from semval.io import write_model
    from semval.report.files import StatisticsFiles
    from semval.report.run_statistics import run_statistics
    from semval.sfm.mapping import RunResult, write_run_result

    rec = _model()
    write_model(rec, tmp_path / "sparse")
    write_run_result(RunResult(mapper="incremental", seed=0, status="ok", other_models=2, seconds=3.5,
                               repair="copied"), tmp_path / "reconstruction.json")
    stage_rows = [statistics_row(rec, scene="s", run="r", mapper="incremental", seed=0, stage=stage, reference=rec,
                                 violation_points=0, outside_image=4, unknown_label=1)
                  for stage in ("consistent", "static", "unoccluded", "validated")]
    stage_rows.append(statistics_row(rec, scene="s", run="r", mapper="incremental", seed=0, stage="reprojection",
                                     reference=rec, flagged_points=2, outside_image=4, unknown_label=1))
    rows_to_frame(stage_rows).to_parquet(tmp_path / "validation.parquet")
    pd.DataFrame({"registered": [True, True, True], "misregistered": [False, True, False],
                  "group": [0, 1, 0], "verdict": ["ok", "misregistered", "ok"]}).to_parquet(tmp_path / "reg.parquet")
    scoring = pd.DataFrame({"stage": ["raw", "consistent", "static", "unoccluded", "reprojection", "validated"],
                            "gt_erroneous_points": [3, 3, 2, 3, 3, 2], "flagged_points": [np.nan, 0, 1, 0, 2, 1],
                            "true_positives": [np.nan, 0, 1, 0, 1, 1], "precision": [np.nan, np.nan, 1, np.nan, .5, 1]})
    for i, column in enumerate(CAMERA_ERROR_COLUMNS):
        scoring[column] = float(i + 1)
    scoring.to_parquet(tmp_path / "scoring.parquet")

    frame = run_statistics(StatisticsFiles(scene="s", run="r", model=tmp_path / "sparse",
                                           result=tmp_path / "reconstruction.json", output=tmp_path / "out.parquet",
                                           stage_tables=[tmp_path / "validation.parquet"], gating="none",
                                           registration=tmp_path / "reg.parquet", scoring=tmp_path / "scoring.parquet"))
    assert frame.stage.tolist()[0] == "raw" and len(frame) == 6
    run_level = ["other_models", "mapping_seconds", "repair", "repair_path", "gating", "suspected_misregistered_images",
                 "registration_groups", "ambiguous_images", "outside_image", "unknown_label", *CAMERA_ERROR_COLUMNS]
    assert frame[run_level].notna().all().all(), frame[run_level].isna().sum()
    assert (frame[run_level].nunique() == 1).all()
    assert frame.other_models.iloc[-1] == 2 and frame.suspected_misregistered_images.iloc[-1] == 1
    assert frame.reason.tolist() == [""] * 6
    by_stage = frame.set_index("stage")
    assert by_stage.loc["static", "gt_flagged_points"] == 1 and by_stage.loc["reprojection", "gt_true_positives"] == 1
    assert by_stage.loc["reprojection", "flagged_points"] == 2, "the check's own count stays"
    assert isinstance(pd.read_parquet(tmp_path / "out.parquet").stage.dtype, pd.CategoricalDtype)
