"""The mesh stage on hand-built scenes whose surfaces are known: a room seen from inside."""

from __future__ import annotations

import cv2  # noqa: F401  (before pycolmap: see test_import_order)
import numpy as np
import open3d as o3d
import pandas as pd
import pytest

from semval.meshing.delaunay import carved_surface
from semval.meshing.poisson import median_spacing, oriented_cloud, poisson_surface
from semval.meshing.scoring import free_space_share, gt_scores, sample_surface, triangle_areas
from semval.meshing.stage import MESH_COLUMNS, MeshingOptions, StageCloud, write_mesh
from semval.report.run_statistics import mesh_statistics

ROOM = 10.0  # a closed room [0, 10]^3 ... without its ceiling


def room_points(rng: np.random.Generator, per_wall: int = 1500) -> np.ndarray:
    """Points on the floor and the four walls of the room (what cameras inside it see)."""
    parts = []
    for axis in range(3):
        for side in ((0.0, ROOM) if axis < 2 else (0.0,)):
            p = rng.uniform(0, ROOM, (per_wall, 3))
            p[:, axis] = side
            parts.append(p)
    return np.concatenate(parts)


def room_cameras(count: int = 12) -> np.ndarray:
    angle = np.linspace(0, 2 * np.pi, count, endpoint=False)
    return np.stack([5 + 2 * np.cos(angle), 5 + 2 * np.sin(angle), np.full(count, 1.6)], axis=1)


def room_rays(points: np.ndarray, cameras: np.ndarray, per_point: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Each point observed from ``per_point`` random cameras."""
    which = rng.integers(0, len(cameras), (len(points), per_point))
    return cameras[which.reshape(-1)], np.repeat(np.arange(len(points)), per_point)


def distance_to_room(xyz: np.ndarray) -> np.ndarray:
    """Distance of each point to the nearest of the floor and four walls."""
    return np.min(np.stack([xyz[:, 0], ROOM - xyz[:, 0], xyz[:, 1], ROOM - xyz[:, 1], xyz[:, 2]]), axis=0)


@pytest.fixture(scope="module")
def room():
    rng = np.random.default_rng(0)
    points = room_points(rng)
    starts, ray_points = room_rays(points, room_cameras(), 3, rng)
    return points, starts, ray_points


def test_the_carved_delaunay_surface_lies_on_the_walls_and_floor(room):
    points, starts, ray_points = room
    mesh = carved_surface(points, starts, ray_points, max_edge=25 * 0.15)
    assert len(mesh.triangles) > 1000
    centroids = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)].mean(axis=1)
    assert np.percentile(distance_to_room(centroids), 99) < 0.05
    # the floor and all four walls are covered (nothing across the open top)
    area = triangle_areas(mesh)
    assert 0.9 * 5 * ROOM**2 < area.sum() < 1.3 * 5 * ROOM**2
    # faces look into the room, towards the cameras that saw them
    mesh.compute_triangle_normals()
    towards_centre = np.array([5.0, 5.0, 1.6]) - centroids
    assert (np.einsum("ij,ij->i", np.asarray(mesh.triangle_normals), towards_centre) > 0).mean() > 0.95


def test_a_point_floating_in_seen_space_makes_no_delaunay_surface(room):
    points, starts, ray_points = room
    rng = np.random.default_rng(1)
    outliers = rng.uniform(3, 7, (30, 3))  # in the middle of the room, where the rays pass
    cameras = room_cameras()
    every = np.concatenate([points, outliers])
    out_starts = cameras[rng.integers(0, len(cameras), 60)]
    out_points = np.repeat(np.arange(len(points), len(every)), 2)
    mesh = carved_surface(every, np.concatenate([starts, out_starts]), np.concatenate([ray_points, out_points]),
                          max_edge=25 * 0.15)
    centroids = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)].mean(axis=1)
    floating = distance_to_room(centroids) > 0.5
    assert floating.mean() < 0.002, f"{floating.sum()} faces away from the walls"


def test_poisson_follows_the_walls_cut_back_to_the_points(room):
    points, starts, ray_points = room
    cloud = StageCloud(points, starts, ray_points)
    oriented = oriented_cloud(points, cloud.toward_cameras, 20)
    normals = np.asarray(oriented.normals)
    assert (np.einsum("ij,ij->i", normals, np.array([5.0, 5.0, 1.6]) - points) > 0).mean() > 0.99
    spacing = median_spacing(oriented)
    mesh = poisson_surface(oriented, 2 * spacing, 4 * spacing)
    samples = sample_surface(mesh, 20000)
    assert np.percentile(distance_to_room(samples), 95) < 0.1
    assert samples[:, 2].max() < ROOM + 4 * spacing  # no lid closed over the open top


def test_gt_scores_are_one_for_the_truth_and_zero_for_a_shifted_copy():
    truth = o3d.geometry.TriangleMesh.create_box(10, 10, 3)
    seen = sample_surface(truth, 5000, seed=3)
    perfect = gt_scores(truth, truth, seen, threshold=0.05, count=5000)
    assert perfect["precision"] == pytest.approx(1.0) and perfect["recall"] == pytest.approx(1.0)
    assert perfect["fscore"] == pytest.approx(1.0) and perfect["accuracy"] < 0.01
    shifted = o3d.geometry.TriangleMesh(truth).translate((0, 0, 20))
    far = gt_scores(shifted, truth, seen, threshold=0.05, count=5000)
    assert far["fscore"] == 0.0 and far["completeness"] > 15
    half = gt_scores(truth, truth, np.concatenate([seen, seen + [0, 0, 50]]), threshold=0.05, count=5000)
    assert half["recall"] == pytest.approx(0.5, abs=0.01) and half["precision"] == pytest.approx(1.0)


def test_samples_are_uniform_over_area_and_seeded():
    mesh = o3d.geometry.TriangleMesh.create_box(4, 1, 1)
    a, b = sample_surface(mesh, 40000), sample_surface(mesh, 40000)
    assert np.array_equal(a, b)
    on_big_faces = (np.isclose(a[:, 1], 0) | np.isclose(a[:, 1], 1) | np.isclose(a[:, 2], 0) | np.isclose(a[:, 2], 1))
    assert on_big_faces.mean() == pytest.approx(16 / 18, abs=0.01)  # 4 faces of 4 m^2 against 2 of 1 m^2


def test_free_space_share_counts_the_area_a_ray_passes_through():
    wall = o3d.geometry.TriangleMesh.create_box(10, 0.01, 10).translate((-5, 5, -5))  # y = 5 .. 5.01
    starts = np.zeros((400, 3))
    rng = np.random.default_rng(0)
    behind = np.column_stack([rng.uniform(-4, 4, 400), np.full(400, 9.0), rng.uniform(-4, 4, 400)])
    assert free_space_share(wall, starts, behind) > 0.2  # both big faces crossed
    in_front = behind * [1, 0.3, 1]
    assert free_space_share(wall, starts, in_front) == 0.0


def test_mesh_files_round_trip_and_the_empty_mesh_is_a_valid_file(tmp_path):
    box = o3d.geometry.TriangleMesh.create_box()
    box.compute_vertex_normals()
    write_mesh(box, tmp_path / "box.ply", "a box")
    back = o3d.io.read_triangle_mesh(str(tmp_path / "box.ply"))
    assert len(back.triangles) == 12 and back.get_surface_area() == pytest.approx(6.0)
    write_mesh(o3d.geometry.TriangleMesh(), tmp_path / "empty.ply", "nothing")
    assert b"element vertex 0" in (tmp_path / "empty.ply").read_bytes()


def test_mesh_statistics_put_each_mesher_beside_the_other():
    table = pd.DataFrame([{"stage": s, "mesher": m, "fscore": f, "area": 1.0, "free_space_share": 0.1}
                          for s, m, f in [("raw", "poisson", 0.4), ("raw", "delaunay", 0.5),
                                          ("validated", "poisson", 0.6), ("validated", "delaunay", 0.7)]])
    columns = mesh_statistics(table)
    assert columns["raw"]["poisson_fscore"] == 0.4 and columns["validated"]["delaunay_fscore"] == 0.7
    assert set(columns["raw"]) == {f"{m}_{c}" for m in ("poisson", "delaunay")
                                   for c in ("fscore", "area", "free_space_share")}


def test_the_options_come_from_the_schema_and_the_columns_are_the_contract():
    options = MeshingOptions.from_config({})
    assert options.poisson_cell_spacings > 0 and options.delaunay_max_edge_spacings > options.poisson_trim_spacings
    assert MESH_COLUMNS[:4] == ("scene", "run", "stage", "mesher") and "fscore" in MESH_COLUMNS
