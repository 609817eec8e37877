"""Occlusion check on analytic scenes: answers known by construction."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pandas as pd
import pytest

from semval.cameras import CameraCentres, ModelCameras
from semval.classes import CITYSCAPES_ID
from semval.validation.occlusion import (
    OccluderScene,
    OcclusionOptions,
    cast_occlusion,
    flag_points,
    occluded_observations,
    occlusion,
)
from semval.validation.ply import write_flagged_ply
from semval.validation.surfaces import Surfaces, rectangle
from tests.hand_models import hand_model

BUILDING, VEGETATION = CITYSCAPES_ID["building"], CITYSCAPES_ID["vegetation"]
OPAQUE = [BUILDING, CITYSCAPES_ID["wall"], CITYSCAPES_ID["fence"]]

# Cameras on the x axis at y = 0; a building wall in y = 5 spanning x in [-5, 5], z in [-5, 5].
CENTRES = CameraCentres(np.array([1, 2, 3]), np.array([[0.0, 0, 0], [20.0, 0, 0], [-20.0, 0, 0]]))
WALL = rectangle([-5, 5, -5], [10, 0, 0], [0, 0, 10], BUILDING)
OPTIONS = OcclusionOptions(tolerance_fraction=0.02, min_fraction=None, min_support=None, tolerance=0.1)  # the seed's rule


def table(tracks: list[tuple[tuple[float, float, float], list[int]]]) -> pd.DataFrame:
    """Point k at ``tracks[k][0]`` observed by the image ids ``tracks[k][1]``."""
    rows = [(k + 1, image, *xyz) for k, (xyz, images) in enumerate(tracks) for image in images]
    frame = pd.DataFrame(rows, columns=["point3D_id", "image_id", "X", "Y", "Z"])
    frame["label_id"] = np.uint8(BUILDING)
    return frame


def test_a_wall_between_camera_and_point_flags_the_point():
    obs = table([((0, 10, 0), [1, 2]),  # behind the wall for camera 1; camera 2 sees it past the end
                 ((0, 3, 0), [1, 2])])  # in front of the wall
    occluded, _ = occluded_observations(obs, CENTRES, OccluderScene(WALL, OPAQUE), OPTIONS)
    assert occluded.tolist() == [True, False, False, False]
    assert occlusion(obs, CENTRES, WALL, OPAQUE, OPTIONS).tolist() == [True, True, False, False]
    # With a fraction rule instead, one of two occluded observations is not enough for 0.75.
    by_fraction = OcclusionOptions(tolerance_fraction=0.02, min_fraction=0.75, min_support=None, tolerance=0.1)
    assert not occlusion(obs, CENTRES, WALL, OPAQUE, by_fraction).any()
    assert occlusion(obs, CENTRES, WALL, OPAQUE, OcclusionOptions(0.02, 0.5, None, tolerance=0.1)).sum() == 2


def test_transparent_surfaces_never_occlude():
    tree = rectangle([-5, 5, -5], [10, 0, 0], [0, 0, 10], VEGETATION)
    window_like = Surfaces.concatenate([tree], "planes")
    obs = table([((0, 10, 0), [1, 2])])
    assert not occlusion(obs, CENTRES, window_like, OPAQUE, OPTIONS).any()
    # The same plane with an opaque class does occlude: the label, not the geometry, decides.
    assert occlusion(obs, CENTRES, WALL, OPAQUE, OPTIONS).all()


def test_a_point_on_the_wall_itself_is_not_flagged():
    # Seen head-on, obliquely, and at a grazing angle (camera 4), slightly behind the wall
    # face (SfM noise, within tolerance).
    centres = CameraCentres(np.array([1, 2, 4]), np.array([[0.0, 0, 0], [20.0, 0, 0], [-30.0, 4.0, 0]]))
    scene = OccluderScene(WALL, OPAQUE)
    obs = table([((0, 5.0, 0), [1, 2, 4]), ((2, 5.05, 1), [1, 2, 4])])
    occluded, _ = occluded_observations(obs, centres, scene, OPTIONS)
    assert not occluded.any()
    # The grazing ray does cross the wall well before the point: only the own-surface rule saves it.
    ray = np.r_[centres.centres[2], np.array([2, 5.05, 1]) - centres.centres[2]].astype(np.float32)
    t_hit = float(scene.scene.cast_rays(o3d.core.Tensor(ray[None]))["t_hit"].numpy()[0])
    assert (1 - t_hit) * np.linalg.norm(ray[3:]) > 1.0
    # Far behind the wall (beyond tolerance): occluded.
    behind = table([((2, 5.5, 1), [1])])
    assert occluded_observations(behind, centres, scene, OPTIONS)[0].all()


def test_the_ray_continues_behind_the_points_own_surface():
    """Grazing ray: own wall hit first, then a second wall between that hit and the point."""
    centres = CameraCentres(np.array([4]), np.array([[-30.0, 4.0, 0]]))
    crossing = rectangle([1.0, 4.5, -5], [0, 1.5, 0], [0, 0, 10], BUILDING)  # plane x = 1
    both = Surfaces.concatenate([WALL, crossing], "planes")
    obs = table([((2, 5.05, 1), [4])])
    assert occluded_observations(obs, centres, OccluderScene(both, OPAQUE), OPTIONS)[0].all()
    no_skip = OcclusionOptions(0.02, None, None, tolerance=0.1, max_skips=0)
    assert not occluded_observations(obs, centres, OccluderScene(both, OPAQUE), no_skip)[0].any()


def test_rays_parallel_to_the_plane():
    centres = CameraCentres(np.array([1, 2]), np.array([[-20.0, 4.0, 0], [-20.0, 5.0, 0]]))
    # In front of the wall, parallel to it; and running inside the wall's plane to a point on it.
    obs = table([((3, 4.0, 0), [1]), ((3, 5.0, 0), [2])])
    occluded, _ = occluded_observations(obs, centres, OccluderScene(WALL, OPAQUE), OPTIONS)
    assert not occluded.any()


def test_a_bounded_plane_does_not_occlude_rays_passing_beside_it():
    # The same line of sight that the wall blocks, moved 1 past the wall's end (x = 6).
    centres = CameraCentres(np.array([1, 2]), np.array([[6.0, 0, 0], [4.0, 0, 0]]))
    obs = table([((6.0, 10, 0), [1]), ((4.0, 10, 0), [2])])
    occluded, _ = occluded_observations(obs, centres, OccluderScene(WALL, OPAQUE), OPTIONS)
    assert occluded.tolist() == [False, True]


def test_inactive_observations_neither_vote_nor_get_dropped():
    obs = table([((0, 10, 0), [1, 2, 3])])
    active = np.array([False, True, True])
    check = cast_occlusion(obs, CENTRES, WALL, OPAQUE, OPTIONS)
    assert check(obs).tolist() == [True, True, True]
    assert check(obs, active=active).tolist() == [False, False, False]
    assert flag_points(obs, check.occluded, OPTIONS, active=np.array([True, False, True])).tolist() \
        == [True, False, True]
    with pytest.raises(ValueError, match="cast over 3 observations, not 2"):
        check(obs.iloc[:2])


def test_default_tolerance_scales_with_the_model():
    # A point 0.15 behind the wall face: occluded at tolerance 0.1, not at the default 2 % of
    # the median camera distance (10 here, so 0.2); the same at 100x the size.
    obs = table([((0, 5.15, 0), [1]), ((0, 10, 0), [1]), ((0, 15, 0), [1])])
    for factor in (1.0, 100.0):
        scaled = obs.assign(X=obs.X * factor, Y=obs.Y * factor, Z=obs.Z * factor)
        centres = CameraCentres(CENTRES.image_ids, CENTRES.centres * factor)
        wall = rectangle([-5 * factor, 5 * factor, -5 * factor], [10 * factor, 0, 0], [0, 0, 10 * factor], BUILDING)
        occluded, tolerance = occluded_observations(scaled, centres, OccluderScene(wall, OPAQUE),
                                                    OcclusionOptions(0.02, min_fraction=None, min_support=None))
        assert np.isclose(tolerance, 0.02 * 10.0 * factor)
        assert occluded.tolist() == [False, True, True]
    tight = occluded_observations(obs, CENTRES, OccluderScene(WALL, OPAQUE), OPTIONS)[0]
    assert tight.tolist() == [True, True, True]


def test_camera_centres_come_from_the_pycolmap_pose():
    rec = hand_model([[(0, 1.0, 1.0), (1, 2.0, 2.0)]], num_images=3)  # image i: cam_from_world t = (i, 0, 0)
    centres = ModelCameras.of(rec).by_id()
    assert np.allclose(centres.lookup(np.array([3, 1])), [[-2.0, 0, 0], [0.0, 0, 0]])


def test_flagged_points_ply(tmp_path):
    obs = table([((0, 10, 0), [1, 2]), ((0, 3, 0), [1, 2])])
    drop = occlusion(obs, CENTRES, WALL, OPAQUE, OPTIONS)
    path = tmp_path / "occlusion.ply"
    assert write_flagged_ply(obs, drop, path) == 2
    data = path.read_bytes()
    body = np.frombuffer(data[data.index(b"end_header\n") + 11:], dtype=[
        ("xyz", "<f8", (3,)), ("rgb", "u1", (3,))])
    assert body["rgb"].tolist() == [[255, 0, 0], [160, 160, 160]]


def test_rays_carve_a_doorway_the_plane_spans_but_not_a_wall():
    """A plane across a facade: its left cell is wall (points on it), its right cell a doorway
    the cameras saw through to points behind it. Only the wall occludes."""
    wall = rectangle([-5, 5, -5], [5, 0, 0], [0, 0, 10], BUILDING)
    doorway = rectangle([0, 5, -5], [5, 0, 0], [0, 0, 10], BUILDING)
    facade = Surfaces.concatenate([wall, doorway], "planes")
    assert facade.triangle_cell.tolist() == [0, 0, 1, 1]
    centres = CameraCentres(np.array([1, 2, 3]), np.array([[0.0, 0, 0], [2.0, 0, 0], [-2.0, 0, 0]]))
    on_wall = [((x, 5, z), [1, 2, 3]) for x, z in ((-1, 0), (-2, 1), (-3, -1), (-4, 0))]
    through_door = [((x, 10, z), [1, 2, 3]) for x, z in ((3, 0), (4, 1), (3.5, -1))]
    behind_wall = [((-3, 10, 0), [1, 3])]
    obs = table(on_wall + through_door + behind_wall)
    point = obs.point3D_id.to_numpy()

    as_fitted = OcclusionOptions(0.02, 0.5, None, tolerance=0.1)
    flagged = np.unique(point[occlusion(obs, centres, facade, OPAQUE, as_fitted)])
    assert flagged.tolist() == [5, 6, 7, 8]  # the doorway's points too: good points lost

    carving = OcclusionOptions(0.02, 0.5, 0.5, tolerance=0.1)
    check = cast_occlusion(obs, centres, facade, OPAQUE, carving)
    assert np.unique(point[check(obs)]).tolist() == [8]
    assert check.carved_cells == 1 and check.scene.num_triangles == 2  # what the reprojection check uses
    # support 12 observations against 2 crossing rays: a wall stays a wall up to a ratio of 6
    up_to_six = OcclusionOptions(0.02, 0.5, 6.0, tolerance=0.1)
    assert np.unique(point[occlusion(obs, centres, facade, OPAQUE, up_to_six)]).tolist() == [8]
    assert not occlusion(obs, centres, facade, OPAQUE, OcclusionOptions(0.02, 0.5, 6.5, tolerance=0.1)).any()
