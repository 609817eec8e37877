"""Robust similarity alignment to GT and per-image camera errors."""

import json

import numpy as np
import pycolmap
import pytest

from semval.evaluation.cameras import Alignment, align_to, camera_errors


def _rot(axis, degrees):
    return pycolmap.Rotation3d(np.asarray(axis, float) * np.radians(degrees)).matrix()


def _ring(n=12, radius=4.0):
    theta = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([radius * np.cos(theta), radius * np.sin(theta), 1.6 + 0.1 * np.sin(3 * theta)], axis=1)


def _model(centres, rotations):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=10, height=10,
                                                    params=[10, 10, 5, 5], camera_id=1))
    for i, (c, r) in enumerate(zip(centres, rotations), start=1):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{i:03d}.jpg", camera_id=1, image_id=i),
                                         pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c))
    return rec


def test_alignment_recovers_a_known_similarity():
    src = _ring()
    rot = _rot([0, 0, 1], 35) @ _rot([0, 1, 0], -20) @ _rot([1, 0, 0], 10)
    tgt = 2.5 * src @ rot.T + [1.0, -2.0, 0.5]
    alignment = align_to(src, tgt, threshold=0.05)
    assert np.isclose(alignment.scale, 2.5)
    np.testing.assert_allclose(alignment.rotation, rot, atol=1e-6)
    np.testing.assert_allclose(alignment.apply(src), tgt, atol=1e-6)
    assert alignment.inliers == len(src)


def test_a_misregistered_image_is_flagged_and_does_not_spoil_the_rest():
    gt_centres = _ring()
    rotations = [_rot([0, 0, 1], a) for a in range(0, 360, 30)]
    gt = _model(gt_centres, rotations)
    rot = _rot([0, 0, 1], 40)
    run_centres = 0.5 * gt_centres @ rot.T + 3.0
    run_centres[4] = run_centres[10]  # image 5 folded onto the opposite side of the ring
    run_rotations = [r @ rot.T for r in rotations]
    per_image, summary = camera_errors(_model(run_centres, run_rotations), gt, 0.05)
    errors = per_image.set_index("image_name").centre_error
    assert errors["005.jpg"] > 5.0
    assert errors.drop("005.jpg").max() < 1e-6
    assert np.isclose(summary["fraction_within"], 11 / 12)
    assert per_image.rotation_error_deg.max() < 1e-4


def test_missing_images_count_as_not_within():
    gt_centres = _ring()
    rotations = [np.eye(3)] * 12
    gt = _model(gt_centres, rotations)
    partial = _model(gt_centres[:6], rotations[:6])
    _, summary = camera_errors(partial, gt, 0.05)
    assert summary["common_images"] == 6 and np.isclose(summary["fraction_within"], 0.5)


def test_aligned_and_gt_cameras_per_image_and_the_summary_figures():
    """The run is GT under a known similarity with image 5 moved 3 m and turned 90 degrees, and
    image 12 missing: the aligned cameras coincide with GT's, the errors and their summary are
    those of the one moved image, and the alignment is the inverse similarity."""
    gt_centres = _ring()
    rotations = [_rot([0, 0, 1], a) @ _rot([1, 0, 0], -90) for a in range(0, 360, 30)]
    gt = _model(gt_centres, rotations)
    turn = _rot([0, 0, 1], 40)
    run_centres = gt_centres.copy()
    run_centres[4] += [3.0, 0.0, 0.0]
    run_rotations = [r.copy() for r in rotations]
    run_rotations[4] = run_rotations[4] @ _rot([0, 0, 1], 90)
    run = _model(0.5 * run_centres[:11] @ turn.T + 3.0, [r @ turn.T for r in run_rotations[:11]])
    per_image, summary = camera_errors(run, gt, 0.05)
    table = per_image.set_index("image_name")
    assert len(table) == 12 and np.isnan(table.loc["012.jpg", ["centre_error", "aligned_x", "aligned_view_x"]]).all()
    xyz = ["x", "y", "z"]
    gt_views = np.stack([r[2] for r in rotations])  # the optical axis: cam_from_world's third row
    np.testing.assert_allclose(table[[f"gt_centre_{a}" for a in xyz]], gt_centres, atol=1e-9)
    np.testing.assert_allclose(table[[f"gt_view_{a}" for a in xyz]], gt_views, atol=1e-9)
    # the image's up: minus COLMAP's camera y axis (it points down the image), in world coordinates
    np.testing.assert_allclose(table[[f"gt_up_{a}" for a in xyz]], -np.stack([r[1] for r in rotations]), atol=1e-9)
    aligned = table[[f"aligned_{a}" for a in xyz]].to_numpy()
    np.testing.assert_allclose(aligned[:11], run_centres[:11], atol=1e-6)
    views = table[[f"aligned_view_{a}" for a in xyz]].to_numpy()
    np.testing.assert_allclose(np.delete(views[:11], 4, axis=0), np.delete(gt_views[:11], 4, axis=0), atol=1e-6)
    assert np.degrees(np.arccos(views[4] @ gt_views[4])) == pytest.approx(90, abs=1e-4)
    assert table.loc["005.jpg", "centre_error"] == pytest.approx(3.0)
    assert table.loc["005.jpg", "rotation_error_deg"] == pytest.approx(90, abs=1e-4)
    threshold = 0.05 * np.linalg.norm(gt_centres.max(axis=0) - gt_centres.min(axis=0))
    centre_errors, rotation_errors = np.r_[np.zeros(10), 3.0], np.r_[np.zeros(10), 90.0]
    assert summary["threshold"] == pytest.approx(threshold)
    assert summary["images"] == 12 and summary["images_within"] == 10
    assert summary["fraction_within"] == pytest.approx(10 / 12)
    assert summary["p90_centre_error"] == pytest.approx(np.percentile(centre_errors, 90), abs=1e-6)
    assert summary["p90_rotation_error_deg"] == pytest.approx(np.percentile(rotation_errors, 90), abs=1e-4)
    assert summary["max_rotation_error_deg"] == pytest.approx(90, abs=1e-4)
    alignment = summary["alignment"]
    assert alignment.scale == pytest.approx(2.0) and alignment.inliers == 10
    np.testing.assert_allclose(alignment.rotation, turn.T, atol=1e-9)
    again = Alignment.from_json(json.loads(json.dumps(alignment.to_json())))
    np.testing.assert_allclose(again.apply(run_centres), alignment.apply(run_centres))
    assert (again.threshold, again.inliers) == (alignment.threshold, alignment.inliers)


def test_too_few_common_images_keep_the_gt_cameras_and_no_alignment():
    gt_centres = _ring()
    rotations = [np.eye(3)] * 12
    per_image, summary = camera_errors(_model(gt_centres[:2], rotations[:2]), _model(gt_centres, rotations), 0.05)
    assert summary["alignment"] is None and summary["images_within"] == 0 and np.isnan(summary["p90_centre_error"])
    assert per_image["gt_centre_x"].notna().all() and per_image["centre_error"].isna().all()


def test_a_straight_street_walk_is_aligned_to_its_ground_truth():
    """Camera centres on a line leave a centres-only similarity's rotation about that line free
    (the estimate fails); the viewing directions fix it."""
    from semval.synthetic.render import camera_intrinsics, camera_path, ground_truth_model, image_names
    from semval.synthetic.scene import SyntheticOptions

    opts = SyntheticOptions.from_config({"layout": "street", "size": 40.0, "num_images": 20})
    gt = ground_truth_model(camera_intrinsics(opts), camera_path(opts), image_names(opts))
    run = ground_truth_model(camera_intrinsics(opts), camera_path(opts), image_names(opts))
    quaternion = np.array([0.3, 0.5, 0.2, 0.8]) / np.linalg.norm([0.3, 0.5, 0.2, 0.8])
    run.transform(pycolmap.Sim3d(2.5, pycolmap.Rotation3d(quaternion), np.array([3.0, -1.0, 2.0])))
    per_image, summary = camera_errors(run, gt, 0.05)
    assert summary["fraction_within"] == 1.0
    assert summary["max_centre_error"] < 1e-6 and summary["max_rotation_error_deg"] < 1e-6
