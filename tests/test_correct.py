"""The writer of corrected models, the stage composition, and the labelled PLY export."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pycolmap
import pytest
from hand_models import BUILDING, CAR, CLASS_NAMES, GROUPS, ROAD, SKY, WIDTH, hand_model, image_name

from semval.classes import CITYSCAPES_PALETTE
from semval.statistics import COLUMNS, model_statistics, rows_to_frame
from semval.validation.observations import build_observations
from semval.validation.ply import labelled_points, write_labelled_ply
from semval.validation.points import effective_drop
from semval.validation.validators import group_label_ids
from semval.validation.writer import (
    apply_drop,
    correct_model,
    stage_masks,
    table_statistics,
    validation_steps,
    write_stage_models,
)

# Pixel column c of every image is labelled LABEL_OF_COLUMN[c]; a keypoint's label is chosen
# by its x. Image i observes at most one keypoint of each point.
LABEL_OF_COLUMN = [ROAD, BUILDING, CAR, SKY, ROAD, BUILDING, CAR, SKY]
X_OF_LABEL = {ROAD: 0.5, BUILDING: 1.5, CAR: 2.5, SKY: 3.5}
POINT_LABELS = [
    [BUILDING, BUILDING, ROAD],  # 1: one inconsistent observation
    [BUILDING, ROAD],  # 2: a tie: no observation is shown wrong, kept
    [CAR, CAR, BUILDING],  # 3: dynamic majority: gone from static and validated
    [ROAD, ROAD, ROAD, ROAD],  # 4: clean
    [CAR, CAR, BUILDING, BUILDING, BUILDING],  # 5: consistency keeps 3 buildings
]
DYNAMIC = group_label_ids(CLASS_NAMES, GROUPS, "dynamic")
ROW_FIELDS = {"scene": "hand", "run": "r0", "mapper": "incremental", "seed": 0}


@pytest.fixture()
def model_and_table():
    tracks = [[(i, X_OF_LABEL[label], 2.5) for i, label in enumerate(labels)] for labels in POINT_LABELS]
    rec = hand_model(tracks, num_images=5)
    label_maps = {image_name(i): np.tile(np.array(LABEL_OF_COLUMN, np.uint8), (6, 1)) for i in range(5)}
    assert len(LABEL_OF_COLUMN) == WIDTH
    return rec, build_observations(rec, label_maps, CLASS_NAMES).frame


def kept_tracks(rec: pycolmap.Reconstruction) -> dict[int, list[int]]:
    """point3D_id -> sorted image ids of its track."""
    return {pid: sorted(e.image_id for e in p.track.elements) for pid, p in rec.points3D.items()}


def test_stage_models_have_the_known_answers(model_and_table, tmp_path):
    rec, obs = model_and_table
    masks = stage_masks(obs, validation_steps(DYNAMIC))
    assert list(masks) == ["consistent", "static", "validated"]
    rows, models = write_stage_models(rec, obs, {s: tmp_path / s for s in masks}, masks, **ROW_FIELDS)
    assert kept_tracks(models["consistent"]) == {1: [1, 2], 2: [1, 2], 3: [1, 2], 4: [1, 2, 3, 4], 5: [3, 4, 5]}
    assert kept_tracks(models["static"]) == {1: [1, 2, 3], 2: [1, 2], 4: [1, 2, 3, 4], 5: [1, 2, 3, 4, 5]}
    assert kept_tracks(models["validated"]) == {1: [1, 2], 2: [1, 2], 4: [1, 2, 3, 4], 5: [3, 4, 5]}
    by_stage = {row["stage"]: row for row in rows}
    assert by_stage["consistent"]["violation_points"] == 3
    assert by_stage["static"]["violation_points"] == 1
    assert by_stage["validated"]["violation_points"] == 3
    assert by_stage["validated"]["points_removed"] == 1
    assert by_stage["validated"]["observations_removed"] == 17 - 11
    frame = rows_to_frame(rows)
    assert tuple(frame.columns) == (*COLUMNS, "violation_points")
    assert rec.num_points3D() == 5 and rec.compute_num_observations() == 17  # raw model untouched


def test_written_models_open_in_pycolmap_and_equal_the_table(model_and_table, tmp_path):
    rec, obs = model_and_table
    masks = stage_masks(obs, validation_steps(DYNAMIC))
    rows, _ = write_stage_models(rec, obs, {s: tmp_path / s for s in masks}, masks, **ROW_FIELDS)
    for row in rows:
        reopened = pycolmap.Reconstruction(tmp_path / row["stage"])
        figures = model_statistics(reopened)
        expected = table_statistics(obs, masks[row["stage"]])
        assert figures["points"] == expected["points"] == row["points"]
        assert figures["observations"] == expected["observations"] == row["observations"]
        assert figures["mean_track_length"] == pytest.approx(expected["mean_track_length"])
        assert figures["registered_images"] == 5
        table_of_written = build_observations(
            reopened, {image_name(i): np.tile(np.array(LABEL_OF_COLUMN, np.uint8), (6, 1)) for i in range(5)},
            CLASS_NAMES).frame
        assert len(table_of_written) == expected["observations"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["consistent", "static", "validated"]


def test_points_left_with_one_observation_are_deleted(model_and_table):
    rec, obs = model_and_table
    drop = np.zeros(len(obs), dtype=bool)
    point_ids = obs["point3D_id"].to_numpy()
    drop[np.flatnonzero(point_ids == 1)[0]] = True  # 3 -> 2 observations: point stays
    drop[np.flatnonzero(point_ids == 2)[0]] = True  # 2 -> 1 observation: point goes
    assert effective_drop(obs, drop).sum() == 3
    corrected = apply_drop(rec, obs, drop)
    assert kept_tracks(corrected)[1] == [2, 3]
    assert not corrected.exists_point3D(2)
    assert corrected.num_points3D() == 4


def test_writer_replaces_its_own_output_only(model_and_table, tmp_path):
    rec, obs = model_and_table
    neighbour = tmp_path / "other_run"
    neighbour.mkdir()
    (neighbour / "keep.txt").write_text("x")
    target = tmp_path / "consistent"
    nothing = np.zeros(len(obs), dtype=bool)
    correct_model(rec, obs, nothing, target)
    static_mask = stage_masks(obs, validation_steps(DYNAMIC))["static"]
    correct_model(rec, obs, static_mask, target)
    assert pycolmap.Reconstruction(target).num_points3D() == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["consistent", "other_run"]
    assert (neighbour / "keep.txt").read_text() == "x"


def test_table_of_another_model_is_refused(model_and_table):
    rec, obs = model_and_table
    with pytest.raises(ValueError, match="observation table"):
        apply_drop(rec, obs.iloc[:-1], np.zeros(len(obs) - 1, dtype=bool))


def test_labelled_ply_of_raw_and_validated_points(model_and_table, tmp_path):
    rec, obs = model_and_table
    validated = stage_masks(obs, validation_steps(DYNAMIC))["validated"]
    raw_points = labelled_points(obs)
    assert raw_points["label_id"].tolist() == [BUILDING, 255, CAR, ROAD, BUILDING]
    assert write_labelled_ply(obs, tmp_path / "raw.ply", CITYSCAPES_PALETTE) == 5
    assert write_labelled_ply(obs, tmp_path / "validated.ply", CITYSCAPES_PALETTE, validated) == 4
    cloud = o3d.io.read_point_cloud(str(tmp_path / "validated.ply"))
    np.testing.assert_allclose(np.asarray(cloud.points), [[0, 0, 0], [1, 10, 100], [3, 30, 300], [4, 40, 400]])
    colours = np.asarray(cloud.colors)
    np.testing.assert_allclose(colours[[0, 2, 3]], CITYSCAPES_PALETTE[[BUILDING, ROAD, BUILDING]] / 255.0, atol=1e-6)
    assert (colours[1] == 0).all()  # the tied point, kept: unlabelled colour
    raw_cloud = o3d.io.read_point_cloud(str(tmp_path / "raw.ply"))
    assert (np.asarray(raw_cloud.colors)[1] == 0).all()  # the tied point: unlabelled colour
