"""The synthetic square: deterministic, labelled, duplicated facades really duplicated."""

import hashlib

import cv2
import numpy as np
import pycolmap

from semval.classes import CITYSCAPES_ID
from semval.synthetic.render import (
    camera_intrinsics,
    camera_path,
    camera_prior,
    image_names,
    people_positions,
    render_frame,
    render_scene,
)
from semval.synthetic.scene import SyntheticOptions, build_scene

# sha1 of the default scene's rendered RGB and label arrays, and of its 36 poses, before the
# walk generator: the demo's images must not change (the poses to 10 decimals, taken on an AMD EPYC
# whose last float bits differ from the machine of the first digest; its images are identical).
DEFAULT_FRAME_DIGESTS = {
    0: ("f18f93f72a0b157e33ed37e44b2cf324f645b13f", "03486d4153223040400a9ad4ba28d6ebf77adae6"),
    35: ("5cf420f35be2c0796cb66ab175b95095b5a23043", "78901b1f0b72a6ad8b18a872020a3b9d8b1783d3"),
}
DEFAULT_POSES_DIGEST = "eaa9c2686367a1c1cff695e08850cdee55fd88d5"
WALK = {"num_images": 300, "path_degrees": 3.6 * 300, "people_turn_back": True}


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


def _poses_digest(poses) -> str:
    """sha1 of the poses to 10 decimals: the last bits of a float differ between CPUs (the
    vector kernels numpy picks), the images rendered from the poses do not."""
    values = np.array([np.concatenate([rot.ravel(), centre]) for rot, centre in poses])
    return hashlib.sha1(np.round(values, 10).tobytes()).hexdigest()


def test_default_scene_renders_as_before_the_walk_generator():
    opts = SyntheticOptions.from_config({})
    poses = camera_path(opts)
    assert _poses_digest(poses) == DEFAULT_POSES_DIGEST
    scene, cam = build_scene(opts), camera_intrinsics(opts)
    for frame, (image_digest, label_digest) in DEFAULT_FRAME_DIGESTS.items():
        image, label = render_frame(scene, *poses[frame], frame, cam)
        assert hashlib.sha1(image.tobytes()).hexdigest() == image_digest
        assert hashlib.sha1(label.tobytes()).hexdigest() == label_digest


def test_walk_frames_names_and_later_loops():
    opts = SyntheticOptions.from_config(WALK)
    poses = camera_path(opts)
    assert len(poses) == 300 and image_names(opts)[-1] == "frame_0299.jpg"
    centres = np.array([centre for _, centre in poses])
    radius = opts.ring_radius * opts.size
    np.testing.assert_allclose(np.linalg.norm(centres[:, :2], axis=1), radius)
    step = np.linalg.norm(np.diff(centres[:, :2], axis=0), axis=1)
    np.testing.assert_allclose(step, 2 * radius * np.sin(np.radians(3.6) / 2), rtol=1e-9)
    # Frames 100 frames apart stand at the same place of the ring, one loop later, with other views.
    np.testing.assert_allclose(centres[100:200, :2], centres[:100, :2], atol=1e-9)
    np.testing.assert_allclose(centres[200:, :2], centres[:100, :2], atol=1e-9)
    heights = centres[:, 2].reshape(3, 100)
    assert np.abs(heights[1] - heights[0]).min() > 0 and np.abs(heights[2] - heights[0]).mean() > 0.03
    forward = np.array([rot[2] for rot, _ in poses]).reshape(3, 100, 3)
    angle = np.degrees(np.arccos(np.clip((forward[1] * forward[0]).sum(axis=1), -1, 1)))
    assert angle.min() > 0 and np.median(angle) > 3  # heading and pitch jitter of a few degrees
    assert _poses_digest(camera_path(opts)) == _poses_digest(poses)
    assert image_names(SyntheticOptions.from_config({"num_images": 10001}))[-1] == "frame_10000.jpg"


def test_walkers_turn_back_and_stay_in_the_square():
    walk = build_scene(SyntheticOptions.from_config({**WALK, "texture_px_per_m": 32, "people": 6}))
    inside = walk.options.size / 2 - 0.5
    tracks = np.array([people_positions(walk, frame) for frame in range(300)])
    assert np.abs(tracks[..., :2]).max() <= inside + 1e-9
    assert (np.linalg.norm(np.diff(tracks, axis=0), axis=2) <= np.sqrt(0.5) + 1e-9).all()  # speed kept
    straight = build_scene(SyntheticOptions.from_config({"texture_px_per_m": 32, "people": 6}))
    assert np.abs(people_positions(straight, 299)[:, :2]).max() > inside


def test_walk_renders_every_frame_deterministically(tmp_path):
    opts = SyntheticOptions.from_config({"num_images": 6, "path_degrees": 720.0, "width": 64, "height": 48,
                                         "supersample": 1, "texture_px_per_m": 32, "people_turn_back": True})
    render_scene(opts, tmp_path / "a")
    render_scene(opts, tmp_path / "b")
    assert sorted(p.name for p in (tmp_path / "a" / "images").iterdir()) == image_names(opts)
    for sub in ("images", "labels"):
        assert _digest(tmp_path / "a" / sub) == _digest(tmp_path / "b" / sub)
    gt = pycolmap.Reconstruction(str(tmp_path / "a" / "gt_sparse"))
    first, third = (gt.find_image_with_name(name).projection_center() for name in ("frame_0000.jpg", "frame_0003.jpg"))
    np.testing.assert_allclose(third[:2], first[:2], atol=1e-6)  # 3 frames a loop: frame 3 starts loop 2
