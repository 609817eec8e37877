"""The validate stage on a hand-built run: models, table, CSV, PLYs and rows agree; failed runs."""

import json

import cv2
import numpy as np
import pandas as pd
import pycolmap
from hand_models import HEIGHT, hand_model, image_name

from semval.classes import CITYSCAPES_ID
from semval.statistics import model_statistics
from semval.validation.stage import ValidateFiles, ValidationOptions, ValidationOutputs, validate_run

BUILDING, CAR, ROAD = CITYSCAPES_ID["building"], CITYSCAPES_ID["car"], CITYSCAPES_ID["road"]


def _run(tmp_path, rec, status="ok"):
    model = tmp_path / "run" / "sparse"
    model.mkdir(parents=True)
    if rec is not None:
        rec.write_binary(str(model))
    result = tmp_path / "run" / "reconstruction.json"
    result.write_text(json.dumps({"mapper": "incremental", "seed": 3, "status": status,
                                  "reason": "" if rec else "registered no images"}))
    return model, result


def test_validate_stage_on_a_hand_built_run(tmp_path):
    # Columns 0-3 building, 4-5 car, 6-7 road in every image.
    labels = tmp_path / "labels"
    labels.mkdir()
    row = np.array([BUILDING] * 4 + [CAR] * 2 + [ROAD] * 2, np.uint8)
    for i in range(3):
        cv2.imwrite(str(labels / f"{image_name(i)[:-4]}.png"), np.tile(row, (HEIGHT, 1)))
    tracks = [
        [(0, 1.5, 1.0), (1, 2.5, 2.0), (2, 3.5, 3.0)],  # building everywhere: kept
        [(0, 1.5, 1.0), (1, 2.5, 2.0), (2, 6.5, 3.0)],  # one road observation dropped, point kept
        [(0, 4.5, 1.0), (1, 5.5, 2.0), (2, 1.5, 3.0)],  # car majority: one dropped; moving, removed
        [(0, 6.5, 1.0), (1, 1.5, 2.0)],                 # tie road/building: none shown wrong, kept
    ]
    rec = hand_model(tracks)
    model, result = _run(tmp_path, rec)
    # In an 8-pixel-wide image every keypoint is near a class edge: here every label votes.
    options = ValidationOptions.from_config({"label_boundary_fraction": 0})
    frame = validate_run(ValidateFiles(scene="s", run="incremental-seed3", model=model, result=result, labels=labels),
                         ValidationOutputs.in_folder(tmp_path / "run"), {"masks": str(labels)}, options)
    rows = frame.set_index("stage")
    assert list(rows.index) == ["consistent", "static", "unoccluded", "validated", "reprojection"]
    assert rows.loc["consistent", "points"] == 4 and rows.loc["consistent", "violation_points"] == 2
    assert rows.loc["consistent", "observations"] == 3 + 2 + 2 + 2
    assert rows.loc["static", "points"] == 3
    assert rows.loc["validated", "points"] == 3
    assert rows.loc["unoccluded", "points"] == 4  # no opaque surface can be built from 4 points
    assert rows.loc["reprojection", "points"] == 4
    # the check judges the two points with a majority the validated model keeps, but no image of a 4-point model
    # is expected to see the 20 points it takes to judge an image, so nothing is flagged
    assert rows.loc["reprojection", "flagged_points"] == 0 and rows.loc["reprojection", "outlier_images"] == 0
    reprojected = pd.read_parquet(tmp_path / "run" / "reprojection_points.parquet")
    assert reprojected.point3D_id.tolist() == [1, 2] and (reprojected.expected == 0).all()
    for stage in ("consistent", "static", "unoccluded", "validated"):
        written = pycolmap.Reconstruction(str(tmp_path / "run" / stage))
        for key, value in model_statistics(written).items():
            assert rows.loc[stage, key] == value, (stage, key)
    obs = pd.read_parquet(tmp_path / "run" / "observations.parquet")
    assert len(obs) == 11 and obs.drop_validated.sum() == 11 - rows.loc["validated", "observations"]
    csv = pd.read_csv(tmp_path / "run" / "labelled_points.csv")
    assert len(csv) == 11 and set(csv.SEMANTIC_LABEL) == {"building", "car", "road"}
    assert (tmp_path / "run" / "points_validated.ply").stat().st_size > 0


def test_a_failed_run_still_gets_its_outputs(tmp_path):
    model, result = _run(tmp_path, None, status="failed")
    frame = validate_run(ValidateFiles(scene="s", run="global-seed0", model=model, result=result, labels=tmp_path / "labels"),
                         ValidationOutputs.in_folder(tmp_path / "run"), {}, ValidationOptions.from_config())
    assert (frame.status == "failed").all() and (frame.points == 0).all()
    assert frame.reason.iloc[0] == "registered no images"
    for name in ("observations.parquet", "labelled_points.csv", "points_raw.ply", "validation.parquet"):
        assert (tmp_path / "run" / name).exists()
    assert all((tmp_path / "run" / stage).is_dir()
               for stage in ("consistent", "static", "unoccluded", "validated"))
    assert set(frame.stage) == {"consistent", "static", "unoccluded", "validated", "reprojection"}


def test_reprojection_uses_the_occlusion_tolerance(tmp_path, monkeypatch):
    """One config key, validation.occlusion_tolerance_fraction, sets what both checks count as
    occluded: the reprojection check gets the occlusion check's tolerance in model units."""
    import semval.validation.stage as stage
    from semval.cameras import ModelCameras, median_distance

    labels = tmp_path / "labels"
    labels.mkdir()
    for i in range(3):
        cv2.imwrite(str(labels / f"{image_name(i)[:-4]}.png"), np.full((HEIGHT, 8), BUILDING, np.uint8))
    rec = hand_model([[(0, 1.5, 1.0), (1, 2.5, 2.0), (2, 3.5, 3.0)], [(0, 4.5, 1.0), (1, 5.5, 2.0)]])
    model, result = _run(tmp_path, rec)
    seen = {}
    real = stage.reprojection_check

    def spy(obs, rec, labels, scene, tolerance, options, **kwargs):
        seen["tolerance"], seen["median"] = tolerance, median_distance(obs, ModelCameras.of(rec).by_id())
        return real(obs, rec, labels, scene, tolerance, options, **kwargs)

    monkeypatch.setattr(stage, "reprojection_check", spy)
    for fraction in (0.05, 0.2):
        options = ValidationOptions.from_config({"occlusion_tolerance_fraction": fraction})
        validate_run(ValidateFiles(scene="s", run="incremental-seed3", model=model, result=result, labels=labels),
                     ValidationOutputs.in_folder(tmp_path / f"run-{fraction}"), {"masks": str(labels)}, options)
        assert np.isclose(seen["tolerance"], fraction * seen["median"]) and seen["median"] > 0
