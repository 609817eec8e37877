"""Screened Poisson meshing of a sparse cloud, normals oriented towards the observing cameras.

Open3D's Poisson (Kazhdan's PoissonRecon) is used rather than pycolmap's, because its octree
can be sized by a cell width: with a depth the cell size follows the cloud's bounding box, so
removing one far outlier changes every density and any density trim with it. Here the finest
cell is a multiple of the cloud's median point spacing, and the watertight surface Poisson
closes over unseen space is cut back to what lies near a point.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d


def oriented_cloud(points: np.ndarray, toward_cameras: np.ndarray, neighbours: int) -> o3d.geometry.PointCloud:
    """``points`` with normals from their ``neighbours`` nearest points, each flipped to face
    ``toward_cameras`` (per point, the summed unit directions to the images that observe it)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    normals = np.asarray(cloud.normals)
    normals[np.einsum("ij,ij->i", normals, toward_cameras) < 0] *= -1
    cloud.normals = o3d.utility.Vector3dVector(normals)
    return cloud


def median_spacing(cloud: o3d.geometry.PointCloud) -> float:
    """Median distance of a point to its nearest neighbour (the unit of the meshing settings)."""
    if len(cloud.points) < 2:
        return 0.0
    return float(np.median(np.asarray(cloud.compute_nearest_neighbor_distance())))


def poisson_surface(cloud: o3d.geometry.PointCloud, cell: float, trim: float) -> o3d.geometry.TriangleMesh:
    """Poisson surface of the oriented ``cloud`` with finest octree cells ``cell`` wide, without
    the vertices farther than ``trim`` from every point."""
    if len(cloud.points) < 4 or cell <= 0:
        return o3d.geometry.TriangleMesh()
    mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=0, width=cell, n_threads=1)
    vertices = o3d.geometry.PointCloud(mesh.vertices)
    distance = np.asarray(vertices.compute_point_cloud_distance(cloud))
    mesh.remove_vertices_by_mask(distance > trim)
    mesh.remove_unreferenced_vertices()
    return mesh
