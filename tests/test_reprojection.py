"""Semantic reprojection check on a hand-built scene: a facade, ring of cameras, one bad pose."""

from __future__ import annotations

import numpy as np
import pycolmap

from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID, group_partition
from semval.validation.observations import build_observations
from semval.validation.occlusion import OccluderScene
from semval.validation.reprojection import ReprojectionOptions, reprojection_check, robust_z
from semval.validation.surfaces import rectangle
from semval.validation.validators import LabelEvidence

BUILDING, SKY, PERSON = CITYSCAPES_ID["building"], CITYSCAPES_ID["sky"], CITYSCAPES_ID["person"]
W, H, F = 200, 150, 100.0
# Facade in z = 10, x in [-3, 3], y in [-2, 2]; cameras at z = 0 looking down +z.
FACADE = rectangle([-3, -2, 10], [6, 0, 0], [0, 4, 0], BUILDING)
NUM_IMAGES = 8
BAD = 5  # image index whose model pose is wrong
OPTIONS = ReprojectionOptions(point_threshold=0.5, image_z=3.5, min_image_points=5)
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


def test_occluded_and_ignored_pixels_are_not_evidence():
    # A sky-labelled point behind the facade projects onto building pixels: a conflict only
    # when the facade is not known to hide it.
    points = np.vstack([facade_points(), [[0.1, 0.1, 14.0]]])
    rec, maps = scene(points, bad_offset=np.zeros(3))
    obs = build_observations(rec, maps, CITYSCAPES_CLASSES).frame
    hidden = obs["point3D_id"].to_numpy() == obs["point3D_id"].max()
    obs.loc[hidden, "label_id"] = SKY
    hidden_id = int(obs["point3D_id"].max())
    blind = reprojection_check(obs, rec, maps, None, TOLERANCE, OPTIONS, num_classes=19).points.set_index("point3D_id")
    assert blind.loc[hidden_id, "conflict_ratio"] == 1.0
    with_surfaces = reprojection_check(obs, rec, maps, OccluderScene(FACADE, [BUILDING]), TOLERANCE, OPTIONS,
                                       num_classes=19).points.set_index("point3D_id")
    assert with_surfaces.loc[hidden_id, "expected"] == 0 and not with_surfaces.loc[hidden_id, "flagged"]
    assert with_surfaces.drop(index=hidden_id)["expected"].min() > 0  # facade points stay visible
    # Pixels of ignored classes (a person in front) count neither way.
    people = {name: np.full_like(m, PERSON) for name, m in maps.items()}
    ignored = reprojection_check(obs, rec, people, None, TOLERANCE, OPTIONS, num_classes=19, ignore_ids=[PERSON])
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
