"""GT-erroneous tracks (triangulation with the GT cameras) and the validators' precision/recall."""

import numpy as np
import pandas as pd
import pycolmap
import pytest

from semval.evaluation.files import ScoreFiles
from semval.evaluation.options import EvaluationOptions
from semval.evaluation.scoring import (
    CAMERA_ERROR_COLUMNS,
    GT_POINT_COLUMNS,
    SCORING_COLUMNS,
    camera_error_columns,
    gt_point_errors,
    precision_recall,
    score_observations,
    score_run,
    statistics_extra,
)
from semval.validation.observations import build_observations

W, H = 200, 150


def _look_at(centre, target):
    forward = np.asarray(target, float) - centre
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])  # cam_from_world rotation


def _gt_and_points(n_images=5, n_points=30, seed=0):
    rng = np.random.default_rng(seed)
    gt = pycolmap.Reconstruction()
    gt.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                   params=[150, 150, W / 2, H / 2], camera_id=1))
    angles = np.linspace(-0.5, 0.5, n_images)
    for i, a in enumerate(angles, start=1):
        c = np.array([10 * np.sin(a), -10 * np.cos(a), 0.0])
        R = _look_at(c, [0, 0, 0])
        gt.add_image_with_trivial_frame(pycolmap.Image(name=f"im{i}.jpg", camera_id=1, image_id=i),
                                        pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c))
    points = rng.uniform(-1.5, 1.5, size=(n_points, 3))
    return gt, points


def _run(gt, points, swap=None, scale=1.0, poses=None):
    """A run with the GT images' names, another camera (``scale`` x the resolution, other
    focal length), keypoints = the GT projections; ``swap=(image, p, q)`` exchanges the
    keypoints of points p and q in one image (one wrong observation in each track).
    ``poses``: image id -> cam_from_world (default: no rotation, centres along x)."""
    run = pycolmap.Reconstruction()
    run.add_camera_with_trivial_rig(pycolmap.Camera(model="SIMPLE_PINHOLE", width=int(W * scale),
                                                    height=int(H * scale), params=[80, 50, 40],
                                                    camera_id=1))
    cam = gt.cameras[1]
    keypoints = {}
    for image_id in sorted(gt.images):
        image = gt.images[image_id]
        xy = cam.img_from_cam(points @ image.cam_from_world().rotation.matrix().T
                              + image.cam_from_world().translation, check_cheirality=False)
        keypoints[image_id] = xy * scale
    if swap is not None:
        image, p, q = swap
        keypoints[image][[p, q]] = keypoints[image][[q, p]]
    for image_id, xy in keypoints.items():
        run.add_image_with_trivial_frame(
            pycolmap.Image(name=gt.images[image_id].name, keypoints=xy, camera_id=1, image_id=image_id),
            poses[image_id] if poses else pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([float(image_id), 0, 0])))
    for k, xyz in enumerate(points):
        track = pycolmap.Track()
        for image_id in keypoints:
            track.add_element(image_id, k)
        run.add_point3D(xyz * 3.0, track, np.zeros(3, np.uint8))  # run points: not GT's frame
    return run


def _obs(run):
    labels = {im.name: np.zeros((run.cameras[1].height, run.cameras[1].width), np.uint8)
              for im in run.images.values()}
    return build_observations(run, labels, ("building",)).frame


def _sizes(run):
    return {im.name: (run.cameras[1].width, run.cameras[1].height) for im in run.images.values()}



def _files(tmp_path, model, observations, gt=None, points=False):
    """Run ``r`` of scene ``s`` scored into tmp_path (GT model tmp_path/gt unless given)."""
    return ScoreFiles(scene="s", run="r", model=model, observations=observations,
                      ground_truth=tmp_path / "gt" if gt is None else gt, output=tmp_path / "scoring.parquet",
                      points=tmp_path / "gt_points.parquet" if points else None)

def test_a_swapped_observation_makes_both_tracks_erroneous():
    gt, points = _gt_and_points()
    run = _run(gt, points, swap=(3, 4, 17))
    obs = _obs(run)
    verdict = gt_point_errors(obs, gt, 4.0, _sizes(run))
    wrong = set(verdict.index[verdict.gt_erroneous])
    ids = sorted(verdict.index)
    assert wrong == {ids[4], ids[17]}
    assert verdict.gt_evaluable.all()
    assert verdict.drop([ids[4], ids[17]]).gt_max_error.max() < 1e-6


def test_keypoints_at_another_resolution_are_rescaled_to_the_gt_camera():
    gt, points = _gt_and_points()
    run = _run(gt, points, scale=0.5)
    verdict = gt_point_errors(_obs(run), gt, 4.0, _sizes(run))
    assert not verdict.gt_erroneous.any() and verdict.gt_max_error.max() < 1e-6


def test_threshold_is_configurable_and_images_not_in_gt_are_not_judged():
    gt, points = _gt_and_points()
    run = _run(gt, points)
    obs = _obs(run)
    obs.loc[obs.image_name == "im2.jpg", "x"] += 8.0  # 8 px off in one image
    assert gt_point_errors(obs, gt, 4.0).gt_erroneous.all()
    assert not gt_point_errors(obs, gt, max_error=20.0).gt_erroneous.any()
    only_one = obs[obs.image_name.isin(["im1.jpg"])]
    verdict = gt_point_errors(only_one, gt, 4.0)
    assert not verdict.gt_evaluable.any() and not verdict.gt_erroneous.any()


def test_a_point_behind_the_gt_cameras_fails():
    gt, points = _gt_and_points(n_points=3)
    points[0] = [0.0, -30.0, 0.0]  # behind every camera: its projections fit exactly
    run = _run(gt, points)
    obs = _obs(run)
    verdict = gt_point_errors(obs, gt, 4.0)
    assert verdict.gt_erroneous.tolist() == [True, False, False]
    assert np.isinf(verdict.gt_max_error.iloc[0])


def test_precision_recall_on_a_toy_example():
    flagged = np.array([1, 1, 1, 0, 0, 0, 1, 0], bool)
    wrong = np.array([1, 1, 0, 1, 0, 0, 0, 0], bool)
    pr = precision_recall(flagged, wrong)
    assert pr["true_positives"] == 2 and pr["flagged_points"] == 4
    assert pr["precision"] == pytest.approx(0.5) and pr["recall"] == pytest.approx(2 / 3)
    assert pr["f1"] == pytest.approx(2 * 0.5 * (2 / 3) / (0.5 + 2 / 3))
    none = precision_recall(np.zeros(3, bool), np.array([1, 0, 0], bool))
    assert np.isnan(none["precision"]) and none["recall"] == 0.0


def test_stage_fractions_and_validators(tmp_path):
    gt, points = _gt_and_points()
    run = _run(gt, points, swap=(3, 4, 17))
    obs = _obs(run)
    ids = sorted(obs.point3D_id.unique())
    # "consistent" drops exactly the two swapped observations; "static" removes points 4 and 9.
    swapped = (obs.image_id == 3) & obs.point3D_id.isin([ids[4], ids[17]])
    obs["drop_consistent"] = swapped.to_numpy()
    obs["drop_static"] = obs.point3D_id.isin([ids[4], ids[9]]).to_numpy()
    obs["drop_validated"] = obs.drop_consistent | obs.drop_static
    table = score_observations(obs, gt, 4.0, _sizes(run)).set_index("stage")
    assert table.loc["raw", "gt_erroneous_points"] == 2
    assert table.loc["raw", "gt_erroneous_fraction"] == pytest.approx(2 / 30)
    assert table.loc["consistent", "gt_erroneous_points"] == 0  # the wrong observations are gone
    assert table.loc["consistent", ["precision", "recall"]].tolist() == [1.0, 1.0]
    assert table.loc["static", "points"] == 28
    assert table.loc["static", "gt_erroneous_points"] == 1
    assert table.loc["static", "precision"] == 0.5 and table.loc["static", "recall"] == 0.5
    assert table.loc["validated", "validator"] == "combined"
    assert table.loc["validated", "precision"] == pytest.approx(2 / 3)
    # Through the stage's files: a model directory, the observation table, a GT model.
    (tmp_path / "sparse").mkdir()
    (tmp_path / "gt").mkdir()
    run.write_binary(str(tmp_path / "sparse"))
    gt.write_binary(str(tmp_path / "gt"))
    obs.to_parquet(tmp_path / "observations.parquet")
    frame = score_run(_files(tmp_path, tmp_path / "sparse", tmp_path / "observations.parquet"),
                      EvaluationOptions.from_config())
    assert pd.read_parquet(tmp_path / "scoring.parquet").stage.tolist() == \
        ["raw", "consistent", "static", "validated"]
    assert frame.gt_fraction_within.notna().all()
    assert statistics_extra(tmp_path / "scoring.parquet")["raw"]["gt_erroneous_points"] == 2


def test_a_stage_reuses_the_raw_rows_of_the_points_it_keeps_whole_exactly():
    """Only the points that lost some observations are triangulated again: every row equals a
    full re-triangulation of the kept observations, to the last bit, in the same order."""
    from semval.evaluation.scoring import _kept_verdict
    from semval.validation.points import effective_drop, point_codes

    gt, points = _gt_and_points(n_images=5, n_points=60, seed=3)
    run = _run(gt, points, swap=(2, 5, 40))
    obs = _obs(run)
    codes, ids = point_codes(obs)
    raw = gt_point_errors(obs, gt, 4.0, _sizes(run))
    rng = np.random.default_rng(0)
    for share in (0.0, 0.1, 0.5, 1.0):
        kept = ~effective_drop(obs, rng.random(len(obs)) < share)
        fast = _kept_verdict(obs, kept, codes, np.bincount(codes, minlength=len(ids)), raw, gt, 4.0, _sizes(run))
        if kept.any():
            full = gt_point_errors(obs[kept], gt, 4.0, _sizes(run))
            pd.testing.assert_frame_equal(fast, full, check_exact=True)
            assert 0 < share < 1 or fast.equals(raw)
        else:
            assert fast.empty


def test_score_run_rejects_ground_truth_without_common_image_names(tmp_path):
    from semval.io import InputError

    def model(name, folder):
        rec = pycolmap.Reconstruction()
        rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=10, height=10,
                                                        params=[10, 10, 5, 5], camera_id=1))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=1),
                                         pycolmap.Rigid3d())
        folder.mkdir()
        rec.write_binary(str(folder))
        return folder

    run, gt = model("a.jpg", tmp_path / "run"), model("other.jpg", tmp_path / "gt")
    pd.DataFrame({"point3D_id": []}).to_parquet(tmp_path / "obs.parquet")
    with pytest.raises(InputError, match="no image names in common"):
        score_run(_files(tmp_path, run, tmp_path / "obs.parquet", gt), EvaluationOptions.from_config())
    assert not (tmp_path / "scoring.parquet").exists()


def test_score_run_writes_the_camera_summary_and_the_raw_points_verdict(tmp_path):
    """The run's cameras are GT's under a similarity, but image 5 is 2 m off and turned 90
    degrees: 4 of 5 images within the threshold, and the summary says by how much."""
    gt, points = _gt_and_points()
    run_from_gt = pycolmap.Sim3d(2.0, pycolmap.Rotation3d(np.array([0, 0, 0.7])), np.array([1.0, -2.0, 0.5]))
    poses = {i: image.cam_from_world() for i, image in gt.images.items()}
    R = _look_at(gt.images[5].projection_center(), [0, 0, 0])
    turned = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]) @ R  # 90 degrees about the optical axis
    poses[5] = pycolmap.Rigid3d(pycolmap.Rotation3d(turned), -turned @ (gt.images[5].projection_center() + [2, 0, 0]))
    run = _run(gt, points, swap=(3, 4, 17), poses={i: run_from_gt.transform_camera_world(p) for i, p in poses.items()})
    for name, model in (("sparse", run), ("gt", gt)):
        (tmp_path / name).mkdir()
        model.write_binary(str(tmp_path / name))
    obs = _obs(run)
    obs.to_parquet(tmp_path / "observations.parquet")
    score_run(_files(tmp_path, tmp_path / "sparse", tmp_path / "observations.parquet", points=True),
              EvaluationOptions.from_config())
    table = pd.read_parquet(tmp_path / "scoring.parquet")
    assert tuple(table.columns) == SCORING_COLUMNS and set(CAMERA_ERROR_COLUMNS) < set(table.columns)
    raw = table[table.stage == "raw"].iloc[0]
    centres = np.stack([image.projection_center() for image in gt.images.values()])
    assert raw.gt_threshold == pytest.approx(0.05 * np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))
    assert (raw.gt_images, raw.gt_images_within, raw.gt_fraction_within) == (5, 4, pytest.approx(0.8))
    assert raw.gt_max_centre_error == pytest.approx(2.0, abs=1e-6)
    assert raw.gt_p90_centre_error == pytest.approx(np.percentile([0, 0, 0, 0, 2.0], 90), abs=1e-6)
    assert raw.gt_max_rotation_error_deg == pytest.approx(90, abs=1e-4)
    assert raw.gt_p90_rotation_error_deg == pytest.approx(np.percentile([0, 0, 0, 0, 90.0], 90), abs=1e-4)
    run_level = camera_error_columns(tmp_path / "scoring.parquet")  # what the statistics rows get
    assert set(run_level) == set(CAMERA_ERROR_COLUMNS) and type(run_level["gt_images_within"]) is int
    points_table = pd.read_parquet(tmp_path / "gt_points.parquet")
    assert tuple(points_table.columns) == GT_POINT_COLUMNS
    expected = gt_point_errors(obs, gt, 4.0, _sizes(run)).sort_index().reset_index()
    pd.testing.assert_frame_equal(points_table, expected[list(GT_POINT_COLUMNS)])
    assert points_table.gt_erroneous.sum() == 2 == raw.gt_erroneous_points


def test_a_failed_run_writes_an_empty_points_verdict(tmp_path):
    gt, _ = _gt_and_points()
    (tmp_path / "sparse").mkdir()
    (tmp_path / "gt").mkdir()
    gt.write_binary(str(tmp_path / "gt"))
    pd.DataFrame({"point3D_id": []}).to_parquet(tmp_path / "obs.parquet")
    score_run(_files(tmp_path, tmp_path / "sparse", tmp_path / "obs.parquet", points=True),
              EvaluationOptions.from_config())
    points_table = pd.read_parquet(tmp_path / "gt_points.parquet")
    assert points_table.empty and tuple(points_table.columns) == GT_POINT_COLUMNS
