"""Surfaces from labelled points: bounded RANSAC planes, meshes, precision, PLY export."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pandas as pd
import pytest

from semval.classes import CITYSCAPES_ID, CITYSCAPES_PALETTE
from semval.validation.surfaces import (
    MeshOptions,
    PlaneOptions,
    build_surfaces,
    extract_planes,
    majority_points,
    mesh_surface,
    rectangle,
    surface_precision,
    write_surfaces_ply,
)

BUILDING, WALL, VEGETATION = CITYSCAPES_ID["building"], CITYSCAPES_ID["wall"], CITYSCAPES_ID["vegetation"]
PLANES = PlaneOptions(cell_fraction=0.05)


def wall_points(rng, corner, edge_u, edge_v, n, noise=0.01):
    a, b = rng.random((2, n))
    normal = np.cross(edge_u, edge_v)
    normal = normal / np.linalg.norm(normal)
    return (np.asarray(corner) + a[:, None] * edge_u + b[:, None] * edge_v
            + rng.normal(0, noise, (n, 1)) * normal)


def two_walls(rng):
    """A building facade 10 x 6 in y = 5 and a wall 4 x 2 in x = 8 (perpendicular)."""
    facade = wall_points(rng, [-5, 5, 0], np.array([10.0, 0, 0]), np.array([0, 0, 6.0]), 800)
    side = wall_points(rng, [8, -3, 0], np.array([0, 4.0, 0]), np.array([0, 0, 2.0]), 300)
    xyz = np.vstack([facade, side])
    labels = np.r_[np.full(800, BUILDING), np.full(300, WALL)].astype(np.uint8)
    return xyz, labels


def test_planes_are_found_labelled_and_bounded_to_their_inliers():
    xyz, labels = two_walls(np.random.default_rng(0))
    surfaces = extract_planes(xyz, labels, PLANES, scale=10.0)
    assert surfaces.num_surfaces == 2
    assert sorted(surfaces.surface_label.tolist()) == sorted([BUILDING, WALL])
    facade = int(np.flatnonzero(surfaces.surface_label == BUILDING)[0])
    assert abs(abs(surfaces.planes[facade, 1]) - 1) < 1e-3  # normal along y
    verts = surfaces.vertices[surfaces.triangles[surfaces.triangle_surface == facade]].reshape(-1, 3)
    # Bounded: the facade's triangles stay within a cell or two of its 10 x 6 extent.
    assert verts[:, 0].min() > -6.5 and verts[:, 0].max() < 6.5
    assert verts[:, 2].min() > -1.5 and verts[:, 2].max() < 7.5
    assert 0.8 * 60 < surfaces.select([BUILDING]).area() < 1.5 * 60


def test_plane_ransac_runs_on_one_open3d_thread_and_restores_the_setting(monkeypatch):
    """Multi-threaded segment_plane gave 12 or 14 planes for the same run: RANSAC must run on one thread."""
    import semval.validation.surfaces as surfaces_module

    threads_seen = []

    class RecordingCloud(o3d.geometry.PointCloud):
        def segment_plane(self, *args):
            threads_seen.append(o3d.utility.get_max_threads())
            return super().segment_plane(*args)

    monkeypatch.setattr(surfaces_module.o3d.geometry, "PointCloud", RecordingCloud)
    before = o3d.utility.get_max_threads()
    xyz, labels = two_walls(np.random.default_rng(0))
    first = extract_planes(xyz, labels, PLANES, scale=10.0)
    assert threads_seen and set(threads_seen) == {1}
    assert o3d.utility.get_max_threads() == before
    second = extract_planes(xyz, labels, PLANES, scale=10.0)
    np.testing.assert_array_equal(first.planes, second.planes)
    np.testing.assert_array_equal(first.vertices, second.vertices)


def test_a_gap_between_two_inlier_clusters_stays_open():
    """Coplanar clusters 8 units apart: the plane must not span the empty space between them."""
    rng = np.random.default_rng(1)
    left = wall_points(rng, [-10, 5, 0], np.array([3.0, 0, 0]), np.array([0, 0, 3.0]), 300)
    right = wall_points(rng, [1, 5, 0], np.array([3.0, 0, 0]), np.array([0, 0, 3.0]), 300)
    surfaces = extract_planes(np.vstack([left, right]), np.full(600, BUILDING, np.uint8), PLANES, scale=10.0)
    assert surfaces.num_surfaces == 1
    centres = surfaces.vertices[surfaces.triangles].mean(axis=1)
    assert not np.any((centres[:, 0] > -5.5) & (centres[:, 0] < 0.5))


def test_build_surfaces_uses_only_points_with_an_opaque_majority():
    rng = np.random.default_rng(2)
    xyz, labels = two_walls(rng)
    labels[800:] = VEGETATION  # the side wall's points are now vegetation: no surface for them
    rows = np.repeat(np.arange(len(xyz)), 2)
    obs = pd.DataFrame({"point3D_id": rows + 1, "image_id": np.tile([1, 2], len(xyz)),
                        "X": xyz[rows, 0], "Y": xyz[rows, 1], "Z": xyz[rows, 2],
                        "label_id": labels[rows]})
    points = majority_points(obs)
    assert len(points.xyz) == len(xyz) and np.array_equal(points.label_id, labels)
    surfaces = build_surfaces(obs, [BUILDING, WALL], PLANES, scale=10.0)
    assert surfaces.surface_label.tolist() == [BUILDING]


def test_mesh_surface_labels_triangles_by_their_vertices():
    xyz, labels = two_walls(np.random.default_rng(3))
    surfaces = mesh_surface(xyz, labels, scale=10.0, options=MeshOptions(alpha_fraction=0.1))
    assert len(surfaces.triangles) > 100
    centres = surfaces.vertices[surfaces.triangles].mean(axis=1)
    tri_label = surfaces.triangle_label
    assert np.all(tri_label[centres[:, 0] < 4] == BUILDING)
    assert np.all(tri_label[centres[:, 0] > 7.9] == WALL)
    with pytest.raises(ValueError):
        mesh_surface(xyz, labels, options=MeshOptions(method="poisson"))


def test_precision_against_a_reference_mesh():
    reference = rectangle([-5, 5, 0], [10, 0, 0], [0, 0, 6], BUILDING).legacy_mesh()
    on = rectangle([-2, 5, 1], [4, 0, 0], [0, 0, 2], BUILDING)
    off = rectangle([-2, 6, 1], [4, 0, 0], [0, 0, 2], BUILDING)  # 1 unit in front of the wall
    good = surface_precision(on, reference, 0.1, samples=2000)
    assert good["precision"] == 1.0 and 0.05 < good["coverage"] < 0.25
    assert surface_precision(off, reference, 0.1, samples=2000)["precision"] == 0.0


def test_surfaces_ply_is_coloured_by_class(tmp_path):
    xyz, labels = two_walls(np.random.default_rng(4))
    surfaces = extract_planes(xyz, labels, PLANES, scale=10.0)
    path = tmp_path / "surfaces.ply"
    assert write_surfaces_ply(surfaces, path, CITYSCAPES_PALETTE) == len(surfaces.triangles)
    mesh = o3d.io.read_triangle_mesh(str(path))
    assert len(mesh.triangles) == len(surfaces.triangles)
    colours = np.unique((np.asarray(mesh.vertex_colors) * 255).round().astype(int), axis=0)
    expected = np.unique(CITYSCAPES_PALETTE[[BUILDING, WALL]].astype(int), axis=0)
    assert np.array_equal(colours, expected)
