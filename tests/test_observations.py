"""The observation table: columns, pixel convention, unlabelled keypoints, Parquet and CSV."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest
from hand_models import (
    BUILDING,
    CAR,
    CLASS_NAMES,
    HEIGHT,
    ROAD,
    SKY,
    WIDTH,
    column_label_maps,
    hand_model,
    image_name,
)

from semval.classes import UNLABELLED_ID, group_partition
from semval.io import InputError
from semval.semantics.outputs import label_loader
from semval.validation.observations import (
    OBSERVATION_COLUMNS,
    OBSERVATIONS_FILE_DTYPES,
    VALIDATION_DTYPES,
    build_observations,
    empty_observations,
    group_boundary_distance,
    read_observations,
    write_labelled_points_csv,
    write_observations,
)

# Column c of every label map has label COLUMN_LABELS[c]; 200 is no class of the table.
COLUMN_LABELS = [ROAD, BUILDING, CAR, SKY, ROAD, BUILDING, 200, SKY]

# (x, expected pixel column or None when outside); y = 2.5 throughout.
EDGE_CASES = [
    (0.0, 0), (0.5, 0), (0.999999, 0), (1.0, 1), (3.5, 3),
    (WIDTH - 1e-9, WIDTH - 1), (WIDTH, None), (-1e-9, None), (WIDTH + 3.0, None),
]


def edge_model() -> pycolmap.Reconstruction:
    """Point k is seen at x = EDGE_CASES[k] in image 0 and inside images 1 and 2."""
    tracks = [[(0, x, 2.5), (1, 4.5, 2.5), (2, 4.5, 2.5)] for x, _ in EDGE_CASES]
    tracks.append([(0, 2.5, HEIGHT), (1, 2.5, HEIGHT - 1e-9)])  # y edge: outside, then inside
    tracks.append([(0, 6.5, 0.5), (1, 0.5, 0.5)])  # column 6 holds a value that is no class
    return hand_model(tracks)


def test_columns_dtypes_and_values_match_pycolmap():
    rec = edge_model()
    table = build_observations(rec, column_label_maps(COLUMN_LABELS), CLASS_NAMES)
    frame = table.frame
    assert tuple(frame.columns) == tuple(c for c in OBSERVATION_COLUMNS if c not in ("confidence", "boundary_distance"))
    assert len(frame) == rec.compute_num_observations()
    assert frame["label"].dtype == "category" and frame["image_name"].dtype == "category"
    assert list(frame["label"].cat.categories) == [*CLASS_NAMES, "unlabelled"]
    assert frame["label_id"].dtype == np.uint8 and frame["point2D_idx"].dtype == np.uint32
    for row in frame.itertuples(index=False):
        image = rec.image(row.image_id)
        point2D = image.points2D[row.point2D_idx]
        assert image.name == row.image_name
        assert point2D.point3D_id == row.point3D_id
        assert (point2D.xy == [row.x, row.y]).all()
        assert (rec.point3D(row.point3D_id).xyz == [row.X, row.Y, row.Z]).all()


def test_pixel_convention_and_image_edges():
    table = build_observations(edge_model(), column_label_maps(COLUMN_LABELS), CLASS_NAMES)
    in_first_image = table.frame[table.frame["image_id"] == 1].set_index("point3D_id")
    for point_index, (x, column) in enumerate(EDGE_CASES):
        row = in_first_image.loc[point_index + 1]
        assert row["x"] == x
        expected = UNLABELLED_ID if column is None else COLUMN_LABELS[column]
        assert row["label_id"] == expected, f"x={x!r}"
        assert row["label"] == (CLASS_NAMES[expected] if column is not None else "unlabelled")
    y_edge = table.frame[table.frame["point3D_id"] == len(EDGE_CASES) + 1]
    assert y_edge["label_id"].tolist() == [UNLABELLED_ID, COLUMN_LABELS[2]]
    outside = sum(column is None for _, column in EDGE_CASES) + 1
    assert table.outside_image == outside
    assert table.unknown_label == 1


def test_model_directory_gives_the_same_table(tmp_path):
    rec = edge_model()
    rec.write_binary(tmp_path)
    labels = column_label_maps(COLUMN_LABELS)
    from_memory = build_observations(rec, labels, CLASS_NAMES).frame
    from_disk = build_observations(tmp_path, labels, CLASS_NAMES).frame
    pd.testing.assert_frame_equal(from_memory, from_disk)


def test_label_loader_reads_pngs_by_image_stem(tmp_path):
    rec = edge_model()
    for name, label_map in column_label_maps(COLUMN_LABELS).items():
        assert cv2.imwrite(str(tmp_path / name.replace(".jpg", ".png")), label_map)
    from_files = build_observations(rec, label_loader(tmp_path), CLASS_NAMES).frame
    from_arrays = build_observations(rec, column_label_maps(COLUMN_LABELS), CLASS_NAMES).frame
    pd.testing.assert_frame_equal(from_files, from_arrays)
    (tmp_path / "frame_01.png").unlink()
    with pytest.raises(InputError, match="frame_01.png"):
        build_observations(rec, label_loader(tmp_path), CLASS_NAMES)


def test_confidence_is_sampled_at_the_same_pixel():
    rec = edge_model()
    confidences = {
        image_name(i): np.tile(np.arange(WIDTH, dtype=np.float32) / 10, (HEIGHT, 1)) for i in range(3)
    }
    frame = build_observations(rec, column_label_maps(COLUMN_LABELS), CLASS_NAMES, confidences).frame
    assert frame["confidence"].dtype == np.float32
    inside = frame["label_id"] != UNLABELLED_ID
    np.testing.assert_allclose(frame.loc[inside, "confidence"], np.floor(frame.loc[inside, "x"]) / 10, rtol=1e-6)
    outside = (frame["x"] < 0) | (frame["x"] >= WIDTH) | (frame["y"] >= HEIGHT)
    assert frame.loc[outside, "confidence"].isna().all() and outside.sum() == 4


def test_wrong_sized_or_missing_label_maps_are_refused():
    rec = edge_model()
    labels = column_label_maps(COLUMN_LABELS)
    labels[image_name(1)] = np.zeros((HEIGHT, WIDTH + 1), dtype=np.uint8)
    with pytest.raises(InputError, match="resolution"):
        build_observations(rec, labels, CLASS_NAMES)
    del labels[image_name(1)]
    with pytest.raises(InputError, match=image_name(1)):
        build_observations(rec, labels, CLASS_NAMES)


def test_observations_file_has_every_column_or_is_not_written(tmp_path):
    """observations.parquet carries every column in every run, a failed one's too: readers
    need not ask which columns a file has."""
    empty = empty_observations()
    assert tuple(empty.columns) == tuple(OBSERVATIONS_FILE_DTYPES) and len(empty) == 0
    assert {"occluded", "drop_validated", "drop_reprojection", "boundary_distance"} <= set(empty.columns)
    write_observations(empty, tmp_path / "empty.parquet")
    back = pd.read_parquet(tmp_path / "empty.parquet")
    assert back["drop_validated"].dtype == bool and back["point3D_id"].dtype == np.int64
    frame = build_observations(edge_model(), column_label_maps(COLUMN_LABELS), CLASS_NAMES).frame
    with pytest.raises(ValueError, match="lacks boundary_distance, occluded, drop_consistent"):
        write_observations(frame, tmp_path / "observations.parquet")
    assert not (tmp_path / "observations.parquet").exists()


def test_csv_matches_parquet(tmp_path):
    frame = build_observations(edge_model(), column_label_maps(COLUMN_LABELS), CLASS_NAMES,
                               partition=np.arange(256, dtype=np.uint8)).frame
    frame = frame.assign(**{column: np.zeros(len(frame), bool) for column in VALIDATION_DTYPES})
    write_observations(frame, tmp_path / "observations.parquet")
    write_labelled_points_csv(frame, tmp_path / "labelled_points.csv")
    parquet = read_observations(tmp_path / "observations.parquet")
    pd.testing.assert_frame_equal(parquet, frame)
    csv = pd.read_csv(tmp_path / "labelled_points.csv")
    assert list(csv.columns) == ["imageid", "X2D", "Y2D", "X3D", "Y3D", "Z3D", "INTENSITY", "SEMANTIC_LABEL"]
    assert len(csv) == len(parquet)
    for csv_column, column in [("imageid", "image_id"), ("X2D", "x"), ("Y2D", "y"), ("X3D", "X"),
                               ("Y3D", "Y"), ("Z3D", "Z"), ("INTENSITY", "label_id")]:
        assert (csv[csv_column].to_numpy() == parquet[column].to_numpy()).all(), csv_column
    assert (csv["SEMANTIC_LABEL"] == parquet["label"].astype(str)).all()
    assert not list(tmp_path.glob(".*tmp*"))


def test_model_without_points_gives_an_empty_table():
    frame = build_observations(hand_model([]), column_label_maps(COLUMN_LABELS), CLASS_NAMES).frame
    assert len(frame) == 0 and tuple(frame.columns)[:3] == ("point3D_id", "image_id", "image_name")


def test_rows_follow_image_then_keypoint_order_whatever_the_point_ids(tmp_path):
    """Points added by descending id still give rows in image order, then keypoint order."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(
        pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 10.0, WIDTH, HEIGHT))
    for image_id in (1, 2):
        keypoints = np.array([[0.5 + k, 2.5] for k in range(4)])
        rec.add_image_with_trivial_frame(
            pycolmap.Image(name=image_name(image_id - 1), keypoints=keypoints, camera_id=1, image_id=image_id),
            pycolmap.Rigid3d())
    for point3D_id, point2D_idx in [(50, 0), (30, 1), (7, 3)]:  # keypoint 2 stays untriangulated
        point = pycolmap.Point3D()
        point.xyz = np.array([float(point3D_id), 0.0, 0.0])
        point.track = pycolmap.Track()
        for image_id in (1, 2):
            point.track.add_element(image_id, point2D_idx)
        rec.add_point3D_with_id(point3D_id, point)
    labels = column_label_maps(COLUMN_LABELS, num_images=2)
    frame = build_observations(rec, labels, CLASS_NAMES).frame
    assert frame["image_id"].tolist() == [1, 1, 1, 2, 2, 2]
    assert frame["point2D_idx"].tolist() == [0, 1, 3] * 2
    assert frame["point3D_id"].tolist() == [50, 30, 7] * 2
    assert (frame["X"] == frame["point3D_id"]).all()
    rec.write_binary(tmp_path)
    pd.testing.assert_frame_equal(build_observations(tmp_path, labels, CLASS_NAMES).frame, frame)


def test_sparse_point_ids_are_looked_up(tmp_path):
    rec = edge_model()
    far = pycolmap.Point3D()
    far.xyz = np.array([1.0, 2.0, 3.0])
    far.track = pycolmap.Track()
    for image_id in (1, 2):
        image = rec.image(image_id)
        image.points2D.append(pycolmap.Point2D(np.array([0.5, 0.5])))
        far.track.add_element(image_id, len(image.points2D) - 1)
    rec.add_point3D_with_id(10**12, far)
    frame = build_observations(rec, column_label_maps(COLUMN_LABELS), CLASS_NAMES).frame
    far_rows = frame[frame["point3D_id"] == 10**12]
    assert len(far_rows) == 2 and (far_rows[["X", "Y", "Z"]].to_numpy() == [1.0, 2.0, 3.0]).all()


def test_boundary_distance_is_to_the_nearest_other_class_group():
    # Columns: road road | building building building building building | car; building and
    # "wall" (the same group) would not make an edge. Image 0 is 8 wide: distances / 8.
    names = ("road", "building", "wall", "car")
    groups = {"ground": ("road",), "opaque": ("building", "wall"), "dynamic": ("car",)}
    partition = group_partition(names, groups)
    label_map = np.array([[0, 0, 1, 2, 1, 2, 1, 3]] * HEIGHT, np.uint8)
    distance = group_boundary_distance(label_map, partition)
    assert distance[0].tolist() == [1, 0, 0, 1, 2, 1, 0, 0]
    assert np.isinf(group_boundary_distance(np.full((4, 4), 2, np.uint8), partition)).all()
    rec = hand_model([[(0, 0.5, 2.5), (1, 3.5, 2.5), (2, WIDTH + 1.0, 2.5)]])
    table = build_observations(rec, {image_name(i): label_map for i in range(3)}, names, partition=partition)
    frame = table.frame.sort_values("image_id")
    assert frame.boundary_distance.tolist()[:2] == pytest.approx([1 / WIDTH, 1 / WIDTH])
    assert np.isnan(frame.boundary_distance.iloc[2])  # outside its image
