"""points_all.ply: every raw point with its label, stage bitmasks, GT verdict, track length and colour."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pandas as pd
import pytest
from hand_models import BUILDING, CAR, CLASS_NAMES, ROAD, SKY, WIDTH, hand_model, image_name

from semval.report.point_cloud import points_all_stage
from semval.stages import CHECKED_STAGES
from semval.validation.observations import build_observations, empty_observations

LABEL_OF_COLUMN = [ROAD, BUILDING, CAR, SKY, ROAD, BUILDING, CAR, SKY]
X_OF_LABEL = {ROAD: 0.5, BUILDING: 1.5, CAR: 2.5, SKY: 3.5}
POINT_LABELS = [  # point k + 1 is observed in images 0.. with these labels
    [BUILDING, BUILDING, ROAD],
    [BUILDING, ROAD],  # a tie: unlabelled
    [CAR, CAR, BUILDING],
    [ROAD, ROAD, ROAD, ROAD],
    [CAR, CAR, BUILDING, BUILDING, BUILDING],
]


def _read_ply(path):
    """Header comments, and the vertices as a structured array parsed from the header alone."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    lines = data[:end].decode("ascii").splitlines()
    assert lines[:2] == ["ply", "format binary_little_endian 1.0"]
    types = {"double": "<f8", "uchar": "u1", "int": "<i4"}
    fields = [(line.split()[2], types[line.split()[1]]) for line in lines if line.startswith("property")]
    count = int(next(line.split()[2] for line in lines if line.startswith("element vertex")))
    comments = [line[len("comment "):] for line in lines if line.startswith("comment ")]
    return comments, np.frombuffer(data[end:], dtype=np.dtype(fields), count=count)


@pytest.fixture()
def run_files(tmp_path):
    tracks = [[(i, X_OF_LABEL[label], 2.5) for i, label in enumerate(labels)] for labels in POINT_LABELS]
    rec = hand_model(tracks, num_images=5)
    (tmp_path / "sparse").mkdir()
    rec.write_binary(str(tmp_path / "sparse"))
    labels = {image_name(i): np.tile(np.array(LABEL_OF_COLUMN, np.uint8), (6, 1)) for i in range(5)}
    assert len(LABEL_OF_COLUMN) == WIDTH
    obs = build_observations(rec, labels, CLASS_NAMES).frame
    point, image = obs["point3D_id"].to_numpy(), obs["image_name"].astype(str).to_numpy()
    # consistency drops point 1's road observation (2 stay) and one of point 2's (1 stays: gone);
    # motion removes point 3; reprojection drops one observation of point 4; nothing is occluded.
    obs["occluded"] = obs["drop_unoccluded"] = np.zeros(len(obs), bool)
    obs["drop_consistent"] = ((point == 1) & (image == image_name(2))) | ((point == 2) & (image == image_name(1)))
    obs["drop_static"] = point == 3
    obs["drop_reprojection"] = (point == 4) & (image == image_name(0))
    obs["drop_validated"] = obs["drop_consistent"] | obs["drop_static"]
    obs.to_parquet(tmp_path / "observations.parquet")
    # point 1 erroneous, 2 correct, 3 not evaluable, 4 missing from the table, 5 erroneous
    pd.DataFrame({"point3D_id": [1, 2, 3, 5], "gt_observations": [3, 2, 1, 5],
                  "gt_evaluable": [True, True, False, True], "gt_max_error": [9.0, 0.1, np.inf, np.inf],
                  "gt_erroneous": [True, False, False, True]}).to_parquet(tmp_path / "gt_points.parquet")
    return tmp_path


def test_every_raw_point_with_its_fields_reads_back(run_files):
    output = run_files / "points_all.ply"
    assert points_all_stage(run_files / "sparse", run_files / "observations.parquet",
                            run_files / "gt_points.parquet", output) == 5
    comments, vertices = _read_ply(output)
    assert vertices.dtype.names == ("x", "y", "z", "red", "green", "blue", "label", "drop_mask", "flag_mask",
                                    "track_length", "point3D_id", "gt_erroneous")
    k = np.arange(5)
    assert vertices["point3D_id"].tolist() == [1, 2, 3, 4, 5]
    np.testing.assert_array_equal(np.c_[vertices["x"], vertices["y"], vertices["z"]], np.c_[k, 10 * k, 100 * k])
    np.testing.assert_array_equal(np.c_[vertices["red"], vertices["green"], vertices["blue"]], np.c_[k, 2 * k, 3 * k])
    assert vertices["label"].tolist() == [BUILDING, 255, CAR, ROAD, BUILDING]
    assert CHECKED_STAGES == ("consistent", "static", "unoccluded", "reprojection", "validated")  # the PLY's bits
    consistent, static, reprojection, validated = 1, 2, 8, 16
    assert vertices["drop_mask"].tolist() == [0, consistent | validated, static | validated, 0, 0]
    assert vertices["flag_mask"].tolist() == [consistent | validated, consistent | validated,
                                              static | validated, reprojection, 0]
    assert vertices["track_length"].tolist() == [3, 2, 3, 4, 5]
    assert vertices["gt_erroneous"].tolist() == [1, 0, -1, -1, 1]
    assert any("bits 1 consistent, 2 static, 4 unoccluded, 8 reprojection, 16 validated" in c for c in comments)
    assert any(c.startswith("gt_erroneous: 1 GT-erroneous, 0 GT-correct, -1 not evaluable") for c in comments)
    # Open3D's tensor reader keeps every scalar field as an attribute
    cloud = o3d.t.io.read_point_cloud(str(output))
    np.testing.assert_array_equal(cloud.point.positions.numpy(), np.c_[k, 10 * k, 100 * k])
    np.testing.assert_array_equal(cloud.point.colors.numpy(), np.c_[k, 2 * k, 3 * k])
    for name in ("label", "drop_mask", "flag_mask", "track_length", "point3D_id", "gt_erroneous"):
        np.testing.assert_array_equal(cloud.point[name].numpy().ravel(), vertices[name], err_msg=name)


def test_without_ground_truth_there_is_no_gt_field(run_files):
    output = run_files / "points_all.ply"
    points_all_stage(run_files / "sparse", run_files / "observations.parquet", None, output)
    comments, vertices = _read_ply(output)
    assert "gt_erroneous" not in vertices.dtype.names and len(vertices) == 5
    assert "no ground truth: no gt_erroneous field" in comments


def test_a_failed_run_gives_an_empty_cloud(tmp_path):
    (tmp_path / "sparse").mkdir()
    empty_observations().to_parquet(tmp_path / "observations.parquet")
    assert points_all_stage(tmp_path / "sparse", tmp_path / "observations.parquet", None,
                            tmp_path / "points_all.ply") == 0
    assert len(_read_ply(tmp_path / "points_all.ply")[1]) == 0
