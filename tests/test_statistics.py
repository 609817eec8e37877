"""Statistics rows equal pycolmap's Reconstruction summary (COLMAP's model_analyzer)."""

import numpy as np
import pycolmap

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
