"""Semantic reprojection check on hand-built scenes (a facade, a street, one bad pose) and on a
demo-like run of the synthetic square: which points each image is asked about changes no result."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import open3d as o3d
import pandas as pd
import pycolmap

from semval.cameras import ModelCameras, median_distance
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID, group_partition
from semval.validation import stage
from semval.validation.observations import build_observations
from semval.validation.occlusion import OccluderScene
from semval.validation.reprojection import PointNeighbourhoods, ReprojectionOptions, reprojection_check, robust_z
from semval.validation.surfaces import majority_points, rectangle
from semval.validation.validators import LabelEvidence

BUILDING, SKY, PERSON = CITYSCAPES_ID["building"], CITYSCAPES_ID["sky"], CITYSCAPES_ID["person"]
W, H, F = 200, 150, 100.0
# Facade in z = 10, x in [-3, 3], y in [-2, 2]; cameras at z = 0 looking down +z.
FACADE = rectangle([-3, -2, 10], [6, 0, 0], [0, 4, 0], BUILDING)
NUM_IMAGES = 8
BAD = 5  # image index whose model pose is wrong
OPTIONS = ReprojectionOptions(point_threshold=0.5, image_z=3.5, neighbourhood_fraction=1.0, min_image_points=5)
TOLERANCE = 0.05


def true_centre(i: int) -> np.ndarray:
    return np.array([-1.4 + 0.4 * i, 0.0, 0.0])


def label_map(centre: np.ndarray) -> np.ndarray:
    """Building where the pixel's ray hits the facade, sky elsewhere (rendered analytically)."""
    u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    x = centre[0] + (u - W / 2) / F * 10
    y = centre[1] + (v - H / 2) / F * 10
    return np.where((np.abs(x) <= 3) & (np.abs(y) <= 2), BUILDING, SKY).astype(np.uint8)


def scene(points: np.ndarray, bad_offset=(2.5, 0.0, 0.0)):
    """Reconstruction (image BAD registered at a shifted pose), label maps from the true poses.

    Keypoints are the points' projections in the true images, where the features really are.
    """
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[F, F, W / 2, H / 2], camera_id=1))
    maps = {}
    keypoints = []
    for i in range(NUM_IMAGES):
        centre = true_centre(i)
        maps[f"im{i}.png"] = label_map(centre)
        kp = (points - centre)[:, :2] / (points - centre)[:, 2:3] * F + [W / 2, H / 2]
        keypoints.append(kp)
        model_centre = centre + (bad_offset if i == BAD else 0)
        image = pycolmap.Image(name=f"im{i}.png", keypoints=kp, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), -model_centre))
    for k, xyz in enumerate(points):
        track = pycolmap.Track()
        for i in range(NUM_IMAGES):
            if 0 <= keypoints[i][k, 0] < W and 0 <= keypoints[i][k, 1] < H:
                track.add_element(i + 1, k)
        rec.add_point3D(xyz, track, np.zeros(3, np.uint8))
    return rec, maps


def facade_points() -> np.ndarray:
    gx, gy = np.meshgrid(np.linspace(-2.8, 2.8, 12), np.linspace(-1.8, 1.8, 8))
    return np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 10.0)])


def test_a_misregistered_image_is_an_outlier():
    rec, maps = scene(facade_points())
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    result = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=len(CITYSCAPES_CLASSES))
    images = result.images.set_index("image_name")
    assert images["outlier"].tolist() == [i == BAD for i in range(NUM_IMAGES)]
    assert images.loc[f"im{BAD}.png", "conflict_score"] > 0.3
    assert images.drop(index=f"im{BAD}.png")["conflict_score"].max() == 0.0
    # With the pose right, no image stands out.
    rec_ok, _ = scene(facade_points(), bad_offset=np.zeros(3))
    obs_ok = build_observations(rec_ok, maps, CITYSCAPES_CLASSES).frame
    assert not reprojection_check(obs_ok, rec_ok, maps, None, TOLERANCE, OPTIONS, num_classes=19).images["outlier"].any()


def test_a_point_whose_label_conflicts_elsewhere_gets_a_high_ratio():
    points = np.vstack([facade_points(), [[4.0, 0.0, 10.0]]])  # beside the facade: sky everywhere
    rec, maps = scene(points, bad_offset=np.zeros(3))
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    odd = obs["point3D_id"].to_numpy() == obs["point3D_id"].max()
    first = np.flatnonzero(odd)[:2]
    obs.loc[first, "label_id"] = BUILDING  # two images mislabel it building: majority building
    obs.loc[np.flatnonzero(odd)[2:], "label_id"] = 255
    result = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=19)
    points_table = result.points.set_index("point3D_id")
    odd_id = int(obs["point3D_id"].max())
    assert points_table.loc[odd_id, "conflict_ratio"] == 1.0
    assert points_table.loc[odd_id, "expected"] >= 4  # seen by images that never observed it too
    assert points_table["flagged"].sum() == 1 and points_table.loc[odd_id, "flagged"]
    assert result.drop.sum() == odd.sum() and result.drop[odd].all()
    assert points_table.drop(index=odd_id)["conflict_ratio"].max() == 0.0


def test_a_point_behind_what_the_images_observed_is_not_evidence():
    # A sky-labelled point behind the facade, observed by two images, projects into the six
    # others onto building pixels where each of them observed only facade points, all nearer:
    # hidden by what they saw, with no surface known. The two that observed it still count it.
    points = np.vstack([facade_points(), [[0.1, 0.1, 14.0]]])
    rec, maps = scene(points, bad_offset=np.zeros(3))
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    hidden_id = int(obs["point3D_id"].max())
    hidden = obs["point3D_id"].to_numpy() == hidden_id
    obs = obs[~hidden | obs["image_name"].isin(["im0.png", "im1.png"]).to_numpy()].reset_index(drop=True)
    obs.loc[obs["point3D_id"] == hidden_id, "label_id"] = SKY
    result = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=19).points.set_index("point3D_id")
    assert result.loc[hidden_id, "expected"] == 2
    assert result.drop(index=hidden_id)["expected"].min() > 2  # facade points stay visible


def test_occluded_and_ignored_pixels_are_not_evidence():
    # The same point behind a texture-less stretch of the facade (no observed point in front of
    # it): a conflict only when the facade is known to hide it.
    centre = facade_points()
    centre = centre[(np.abs(centre[:, 0]) > 2.0) | (np.abs(centre[:, 1]) > 1.5)]
    points = np.vstack([centre, [[0.1, 0.1, 14.0]]])
    rec, maps = scene(points, bad_offset=np.zeros(3))
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    hidden = obs["point3D_id"].to_numpy() == obs["point3D_id"].max()
    obs.loc[hidden, "label_id"] = SKY
    hidden_id = int(obs["point3D_id"].max())
    fine = dataclasses.replace(OPTIONS, seen_cell_fraction=0.02)
    blind = reprojection_check(obs, rec, maps, None, TOLERANCE, fine, num_classes=19).points.set_index("point3D_id")
    assert blind.loc[hidden_id, "conflict_ratio"] == 1.0
    with_surfaces = reprojection_check(obs, rec, maps, OccluderScene(FACADE, [BUILDING]), TOLERANCE, fine,
                                       num_classes=19).points.set_index("point3D_id")
    assert with_surfaces.loc[hidden_id, "expected"] == 0 and not with_surfaces.loc[hidden_id, "flagged"]
    assert with_surfaces.drop(index=hidden_id)["expected"].min() > 0  # facade points stay visible
    # Pixels of ignored classes (a person in front) count neither way.
    people = {name: np.full_like(m, PERSON) for name, m in maps.items()}
    ignored = reprojection_check(obs, rec, people, None, TOLERANCE, fine, num_classes=19, ignore_ids=[PERSON])
    assert ignored.points["expected"].max() == 0 and not ignored.images["outlier"].any()


def test_robust_z_floors_the_spread():
    z = robust_z(np.array([0.0, 0.0, 0.0, 0.01, 0.5, np.nan]), min_spread=0.05)
    assert np.isclose(z[3], 0.2) and np.isclose(z[4], 10.0) and np.isnan(z[5])


def test_labels_compare_by_group_and_class_edges_are_no_evidence():
    """The facade is 'wall' in the good images' maps and 'building' in the model's majority:
    one group, no conflict. The bad image sees the facade's points on sky: a conflict, except
    within the boundary distance of the facade's edge."""
    wall = CITYSCAPES_ID["wall"]
    rec, maps = scene(facade_points())
    partition = group_partition(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS)
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES, partition=partition).frame
    relabelled = {name: np.where(m == BUILDING, wall, m).astype(np.uint8) if name != "im0.png" else m
                  for name, m in maps.items()}
    by_class = reprojection_check(obs, rec, relabelled, None, TOLERANCE, OPTIONS, num_classes=19)
    assert by_class.points["conflicts"].sum() > by_class.images.loc[BAD, "conflicts"]
    by_group = reprojection_check(obs, rec, relabelled, None, TOLERANCE, OPTIONS, num_classes=19,
                                  evidence=LabelEvidence(partition, 0.0))
    images = by_group.images.set_index("image_name")
    assert images.drop(index=f"im{BAD}.png")["conflicts"].max() == 0 and images.loc[f"im{BAD}.png", "outlier"]
    near_edges = reprojection_check(obs, rec, relabelled, None, TOLERANCE, OPTIONS, num_classes=19,
                                    evidence=LabelEvidence(partition, 0.05))
    assert 0 < near_edges.images.loc[BAD, "conflicts"] < by_group.images.loc[BAD, "conflicts"]


# --------------------------------------------------------------------------- which points an image is asked about


def street(num_images: int = 40, spacing: float = 2.0, bad: int = 20, landmark=None):
    """A 90 m facade filmed by cameras walking along it; each image observes a third of the
    facade points it sees (the rest it is asked about), image ``bad`` is registered 2.5 m too high.
    A ``landmark`` point is last, observed by images 19 and 20 only."""
    x = np.arange(-4.75, 5 + spacing * num_images, 0.5)
    gx, gy = np.meshgrid(x, np.linspace(-1.8, 1.8, 8))
    points = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 10.0)])
    if landmark is not None:
        points = np.vstack([points, landmark])
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=W, height=H,
                                                    params=[F, F, W / 2, H / 2], camera_id=1))
    maps, tracks = {}, [pycolmap.Track() for _ in points]
    for i in range(num_images):
        centre = np.array([spacing * i, 0.0, 0.0])
        u, v = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
        on_facade = (np.abs(centre[1] + (v - H / 2) / F * 10) <= 2) & (centre[0] + (u - W / 2) / F * 10 >= x[0] - 0.25)
        maps[f"im{i}.png"] = np.where(on_facade & (centre[0] + (u - W / 2) / F * 10 <= x[-1] + 0.25),
                                      BUILDING, SKY).astype(np.uint8)
        kp = (points - centre)[:, :2] / (points - centre)[:, 2:] * F + [W / 2, H / 2]
        observes = (kp[:, 0] >= 0) & (kp[:, 0] < W) & (np.arange(len(points)) % 3 == i % 3)
        if landmark is not None:
            observes[-1] = i in (19, 20)
        for k in np.flatnonzero(observes):
            tracks[k].add_element(i + 1, int(k))
        model_centre = centre + ([0.0, -2.5, 0.0] if i == bad else 0.0)
        image = pycolmap.Image(name=f"im{i}.png", keypoints=kp, camera_id=1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), -model_centre))
    for xyz, track in zip(points, tracks):
        if track.length() >= 2:
            rec.add_point3D(xyz, track, np.zeros(3, np.uint8))
    return rec, maps


def every_point(options: ReprojectionOptions) -> ReprojectionOptions:
    """The check as it was before it chose points per image: every point into every image."""
    return dataclasses.replace(options, neighbourhood_fraction=np.inf)


def test_along_a_street_each_image_is_asked_about_its_surroundings_with_the_same_answer():
    rec, maps = street()
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    near = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=19)
    everywhere = reprojection_check(obs, rec, maps, None, TOLERANCE, every_point(OPTIONS), num_classes=19)
    pd.testing.assert_frame_equal(near.points, everywhere.points)
    pd.testing.assert_frame_equal(near.images, everywhere.images)
    assert near.images.set_index("image_name")["outlier"].idxmax() == "im20.png"
    assert near.images["outlier"].sum() == 1
    assert (near.points["expected"] > near.points["observations"]).mean() > 0.5  # asked beyond their tracks
    # ...while each image was asked about its part of the street only
    points = majority_points(obs)
    cell = OPTIONS.neighbourhood_fraction * median_distance(obs, ModelCameras.of(rec).by_id())
    neighbourhoods = PointNeighbourhoods(obs, list(rec.reg_image_ids()), points.xyz, cell)
    asked = sum(len(neighbourhoods(k)) for k in range(rec.num_reg_images()))
    assert asked < 0.6 * rec.num_reg_images() * len(points.xyz)


def test_a_point_far_from_all_an_image_observes_is_not_asked_about():
    """What the neighbourhood rule gives up: a distant landmark in every frame, observed by two."""
    rec, maps = street(bad=-1, landmark=[40.0, -20.0, 60.0])  # high above the facade's middle, 50 m behind
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    landmark_id = int(obs["point3D_id"].max())
    near = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=19).points.set_index("point3D_id")
    everywhere = reprojection_check(obs, rec, maps, None, TOLERANCE, every_point(OPTIONS),
                                    num_classes=19).points.set_index("point3D_id")
    assert near.loc[landmark_id, "label_id"] == SKY
    assert near.loc[landmark_id, "expected"] == 2  # only the images that observe it
    assert everywhere.loc[landmark_id, "expected"] == 40  # in frame, on sky, in every image
    pd.testing.assert_frame_equal(near.drop(index=landmark_id), everywhere.drop(index=landmark_id))


def test_on_a_demo_like_run_the_stage_check_equals_every_point_into_every_image(tiny_scene, tmp_path, monkeypatch):
    """The synthetic square's GT cameras and mesh, points cast from random pixels, each observed
    by a random share of the images that see it, one image registered tilted by 20 degrees; the
    validate stage as the workflow runs it, with the check also run on every point."""
    rng = np.random.default_rng(0)
    gt = pycolmap.Reconstruction(str(tiny_scene / "gt_sparse"))
    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(tiny_scene / "mesh.ply"))))
    images = [gt.image(i) for i in sorted(gt.reg_image_ids())]
    camera = gt.camera(images[0].camera_id)

    def first_hit(origins: np.ndarray, targets: np.ndarray) -> np.ndarray:
        rays = np.hstack([np.broadcast_to(origins, targets.shape), targets - origins]).astype(np.float32)
        return mesh.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()  # in units of the segment

    xyz = []
    for image in images:
        pixels = rng.random((400, 2)) * [camera.width, camera.height]
        far = image.cam_from_world().inverse() * np.column_stack([camera.cam_from_img(pixels) * 100, np.full(400, 100)])
        t = first_hit(image.projection_center(), far)
        xyz.append((image.projection_center() + t[:, None] * (far - image.projection_center()))[np.isfinite(t)])
    xyz = np.vstack(xyz)
    keypoints, observed = [], []
    for image in images:
        uv = camera.img_from_cam(image.cam_from_world() * xyz)
        visible = ((uv >= 0) & (uv < [camera.width, camera.height])).all(axis=1)
        visible &= first_hit(image.projection_center(), xyz) > 0.999
        keypoints.append(uv)
        observed.append(visible & (rng.random(len(xyz)) < 0.3))
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    tilt = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([np.sin(np.radians(10)), 0.0, 0.0, np.cos(np.radians(10))])),
                            np.zeros(3))
    for k, image in enumerate(images):
        pose = tilt * image.cam_from_world() if k == 6 else image.cam_from_world()
        rec.add_image_with_trivial_frame(pycolmap.Image(name=image.name, keypoints=keypoints[k], camera_id=camera.camera_id,
                                                        image_id=image.image_id), pose)
    observed = np.array(observed)
    for p in np.flatnonzero(observed.sum(axis=0) >= 2):
        track = pycolmap.Track()
        for k in np.flatnonzero(observed[:, p]):
            track.add_element(images[k].image_id, int(p))
        rec.add_point3D(xyz[p], track, np.zeros(3, np.uint8))
    model = tmp_path / "run" / "sparse"
    model.mkdir(parents=True)
    rec.write_binary(str(model))
    (tmp_path / "run" / "reconstruction.json").write_text(json.dumps({"mapper": "incremental", "seed": 0,
                                                                       "status": "ok", "reason": ""}))
    checks = []

    def both(*args, **kwargs):
        checks.append((reprojection_check(*args, **kwargs),
                       reprojection_check(*args[:5], every_point(args[5]), **kwargs)))
        return checks[-1][0]

    monkeypatch.setattr(stage, "reprojection_check", both)
    files = stage.ValidateFiles(scene="square", run="incremental-seed0", model=model,
                                result=tmp_path / "run" / "reconstruction.json", labels=tiny_scene / "labels")
    stage.validate_run(files, stage.ValidationOutputs.in_folder(tmp_path / "run"),
                       {"masks": str(tiny_scene / "labels"), "classes": "cityscapes"}, stage.ValidationOptions.from_config())
    (near, everywhere), = checks
    pd.testing.assert_frame_equal(near.points, everywhere.points)
    pd.testing.assert_frame_equal(near.images, everywhere.images)
    assert near.points["expected"].sum() > 1.5 * near.points["observations"].sum()  # asked beyond their tracks
    assert near.images["outlier"].tolist() == [k == 6 for k in range(len(images))]
