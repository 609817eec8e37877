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


@pytest.mark.shared
@pytest.mark.skipif(not STRECHA.is_dir(), reason="../shared (Strecha herzjesu-p8) is absent")
def test_real_strecha_cameras_load():
    gt = load_ground_truth(STRECHA)
    assert gt.num_reg_images() == 8
    assert gt.find_image_with_name("0000.jpg").camera.width == 3072
