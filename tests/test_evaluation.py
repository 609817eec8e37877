"""Robust similarity alignment to GT and per-image camera errors."""

import numpy as np
import pycolmap

from semval.evaluation.cameras import align_to, camera_errors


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
