"""Ground truth from COLMAP models and Strecha camera files."""

import numpy as np
import pycolmap
import pytest
from conftest import SHARED

from semval.evaluation.ground_truth import check_common_images, load_ground_truth, read_strecha_cameras
from semval.io import InputError

STRECHA = SHARED / "data" / "strecha-herzjesu-p8" / "gt_dense_cameras"


def _write_camera(folder, name, K, R, C, size=(640, 480)):
    rows = [" ".join(map(str, r)) for r in K] + ["0 0 0"] + [" ".join(map(str, r)) for r in R]
    rows += [" ".join(map(str, C)), f"{size[0]} {size[1]}"]
    (folder / f"{name}.camera").write_text("\n".join(rows) + "\n")


def test_strecha_convention_projects_like_k_rt_i_minus_c(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    angle = np.radians(30)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    C = np.array([1.0, -2.0, 0.5])
    _write_camera(tmp_path, "0000.jpg", K, R, C)
    rec = read_strecha_cameras(tmp_path)
    image = rec.find_image_with_name("0000.jpg")
    X = np.array([2.0, 1.0, 6.0])
    expected = K @ R.T @ (X - C)
    expected = expected[:2] / expected[2]
    got = image.project_point(X)
    np.testing.assert_allclose(got, expected, atol=1e-6)
    np.testing.assert_allclose(image.projection_center(), C, atol=1e-9)


def test_colmap_model_and_errors(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=10, height=10,
                                                    params=[10, 10, 5, 5], camera_id=1))
    rec.add_image_with_trivial_frame(pycolmap.Image(name="a.jpg", camera_id=1, image_id=1), pycolmap.Rigid3d())
    rec.write_text(str(tmp_path))
    gt = load_ground_truth(tmp_path)
    assert check_common_images(gt, ["a.jpg", "b.jpg"], tmp_path) == 1
    with pytest.raises(InputError, match="no image names in common"):
        check_common_images(gt, ["other.jpg"], tmp_path)
    with pytest.raises(InputError, match="ground truth not found"):
        load_ground_truth(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="neither a COLMAP model"):
        load_ground_truth(tmp_path / "empty")


def test_a_strecha_rotation_that_is_not_a_rotation_is_one_line_naming_the_file(tmp_path):
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    _write_camera(tmp_path, "0000.jpg", K, np.eye(3), np.zeros(3))
    _write_camera(tmp_path, "0001.jpg", K, np.diag([1.0, 1.0, 1.2]), np.zeros(3))  # scaled: not a rotation
    with pytest.raises(InputError, match=r"0001\.jpg\.camera: its R \(numbers 13-21\) is not a rotation"):
        read_strecha_cameras(tmp_path)
    _write_camera(tmp_path, "0001.jpg", K, np.diag([1.0, 1.0, -1.0]), np.zeros(3))  # a mirror
    with pytest.raises(InputError, match="not a rotation"):
        read_strecha_cameras(tmp_path)


@pytest.mark.parametrize("cut", ["an image without its points line", "images missing", "points missing"])
def test_a_text_model_cut_at_a_line_break_is_one_line_naming_the_file(tmp_path, cut):
    """pycolmap reads a text model cut at a line break as a smaller model, without a word."""
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=10, height=10,
                                                    params=[10, 10, 5, 5], camera_id=1))
    for image_id in (1, 2, 3):
        rec.add_image_with_trivial_frame(pycolmap.Image(name=f"{image_id}.jpg", camera_id=1, image_id=image_id),
                                         pycolmap.Rigid3d())
    rec.add_point3D(np.zeros(3), pycolmap.Track())
    rec.add_point3D(np.ones(3), pycolmap.Track())
    rec.write_text(str(tmp_path))
    assert load_ground_truth(tmp_path).num_images() == 3  # whole, it loads
    name = "points3D.txt" if cut == "points missing" else "images.txt"
    lines = (tmp_path / name).read_text().splitlines(keepends=True)
    keep = {"an image without its points line": len(lines) - 1, "images missing": len(lines) - 2,
            "points missing": len(lines) - 1}[cut]
    (tmp_path / name).write_text("".join(lines[:keep]))
    with pytest.raises(InputError, match=f"{name}: truncated COLMAP text model file"):
        load_ground_truth(tmp_path)


@pytest.mark.shared
@pytest.mark.skipif(not STRECHA.is_dir(), reason="../shared (Strecha herzjesu-p8) is absent")
def test_real_strecha_cameras_load():
    gt = load_ground_truth(STRECHA)
    assert gt.num_reg_images() == 8
    assert gt.find_image_with_name("0000.jpg").camera.width == 3072
