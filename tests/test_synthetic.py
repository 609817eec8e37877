"""The synthetic square: deterministic, labelled, duplicated facades really duplicated."""

import hashlib

import cv2
import numpy as np
import pycolmap

from semval.classes import CITYSCAPES_ID
from semval.synthetic.render import camera_prior, image_names, render_scene
from semval.synthetic.scene import SyntheticOptions, build_scene


def _digest(folder):
    return {p.name: hashlib.sha1(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def test_outputs_and_labels(tiny_scene):
    names = sorted(p.name for p in (tiny_scene / "images").iterdir())
    assert names == image_names(SyntheticOptions.from_config({"num_images": 12}))
    labels = cv2.imread(str(tiny_scene / "labels" / "frame_0000.png"), cv2.IMREAD_UNCHANGED)
    image = cv2.imread(str(tiny_scene / "images" / "frame_0000.jpg"))
    assert labels.shape == image.shape[:2] == (240, 320)
    present = set(np.unique(np.concatenate([
        cv2.imread(str(p), cv2.IMREAD_UNCHANGED).ravel() for p in (tiny_scene / "labels").iterdir()])))
    assert {CITYSCAPES_ID["building"], CITYSCAPES_ID["sky"]} <= present
    assert present <= set(CITYSCAPES_ID.values())
    # Sky above, ground below: the top row is mostly sky or building, the bottom row never sky.
    assert (labels[-1] != CITYSCAPES_ID["sky"]).all()
    gt = pycolmap.Reconstruction(str(tiny_scene / "gt_sparse"))
    assert gt.num_reg_images() == 12
    assert sorted(im.name for im in gt.images.values()) == names
    assert (tiny_scene / "mesh.ply").stat().st_size > 1000


def test_gt_cameras_project_like_the_renderer(tiny_scene):
    """A ray cast through a pixel centre hits a 3D point that the GT camera projects back there."""
    import open3d as o3d

    opts = SyntheticOptions.from_config({"num_images": 12, "width": 320, "height": 240,
                                         "path_degrees": 100.0, "duplicate_facades": False,
                                         "distinguishing_objects": 1, "people": 2, "seed": 3})
    scene = build_scene(opts)
    gt = pycolmap.Reconstruction(str(tiny_scene / "gt_sparse"))
    image = gt.find_image_with_name("frame_0005.jpg")
    camera = gt.camera(image.camera_id)
    pixel = np.array([[100.5, 200.5]])  # low in the frame: ground or facade, never sky
    ray_cam = camera.cam_from_img(pixel)[0]
    pose = image.cam_from_world()
    rot = pose.rotation.matrix()
    direction = rot.T @ np.array([ray_cam[0], ray_cam[1], 1.0])
    centre = image.projection_center()
    hit = scene.raycaster.cast_rays(o3d.core.Tensor(np.concatenate([centre, direction])[None].astype(np.float32)))
    point = centre + direction * float(hit["t_hit"].numpy()[0])
    projected = camera.img_from_cam((rot @ point + pose.translation)[None])[0]
    np.testing.assert_allclose(projected, pixel[0], atol=1e-2)


def test_render_is_deterministic(tmp_path):
    opts = SyntheticOptions.from_config({"num_images": 2, "width": 96, "height": 72, "seed": 5, "people": 1})
    render_scene(opts, tmp_path / "a")
    render_scene(opts, tmp_path / "b")
    for sub in ("images", "labels"):
        assert _digest(tmp_path / "a" / sub) == _digest(tmp_path / "b" / sub)
    assert (tmp_path / "a" / "gt_sparse" / "images.txt").read_text() == \
        (tmp_path / "b" / "gt_sparse" / "images.txt").read_text()


def test_duplicated_facades_share_textures_and_distinct_do_not():
    dup = build_scene(SyntheticOptions.from_config(
        {"duplicate_facades": True, "distinguishing_objects": 0, "texture_px_per_m": 32}))
    facades = [m for m in dup.materials if m.kind == "facade"]
    assert facades[0].texture == facades[2].texture and facades[1].texture == facades[3].texture
    distinct = build_scene(SyntheticOptions.from_config({"duplicate_facades": False, "texture_px_per_m": 32}))
    textures = [m.texture for m in distinct.materials if m.kind == "facade"]
    assert len(set(textures)) == 4
    a, b = (distinct.textures[t] for t in textures[:2])
    assert a.shape != b.shape or not np.allclose(a, b)


def test_graffiti_breaks_the_copy_on_one_side_only():
    opts = SyntheticOptions.from_config({"duplicate_facades": True, "distinguishing_objects": 4, "texture_px_per_m": 32})
    scene = build_scene(opts)
    facades = [m for m in scene.materials if m.kind == "facade"]
    assert facades[0].texture != facades[2].texture  # wall 0 carries the graffiti
    assert facades[1].texture == facades[3].texture
    assert not np.allclose(scene.textures[facades[0].texture], scene.textures[facades[2].texture])


def test_camera_prior_matches_model_parameter_order():
    opts = SyntheticOptions.from_config({"width": 640, "height": 480, "fov_degrees": 90.0})
    f, cx, cy, k = (float(v) for v in camera_prior(opts, "SIMPLE_RADIAL").split(","))
    assert (round(f, 3), cx, cy, k) == (320.0, 320.0, 240.0, 0.0)
    assert camera_prior(opts, "PINHOLE").count(",") == 3
