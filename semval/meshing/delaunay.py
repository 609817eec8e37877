"""Delaunay meshing by visibility: the tetrahedra the observation rays cross are free space, the
cell just behind each observed point is matter, and the surface is where the two meet.

This is the visibility idea of COLMAP's graph-cut Delaunay mesher (Labatut et al. 2009) without
the graph cut, built on Open3D (Qhull's tetrahedralisation, ray casting): pycolmap's wheels have
no CGAL, so COLMAP's own mesher is not there. A point that the rays of other images pass through
gets no surface: its cells are free, which is what makes Delaunay robust to outliers.

Cells are the finite tetrahedra and one infinite cell behind each face of the convex hull.
A ray from camera to point crosses faces; both cells of every crossed face get a *free* vote.
The cell the ray enters just after its point gets a *matter* vote. A cell is matter when its
matter votes outnumber its free votes; cells without votes are free (nothing says otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from semval.meshing.rays import END_MARGIN, crossed_before_end, triangle_scene

# Opposite-vertex order of a tetrahedron's four faces: face k leaves out vertex k.
_FACES = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]])


@dataclass
class Cells:
    """The tetrahedralisation as faces between cells (finite tetrahedra, then infinite cells)."""

    vertices: np.ndarray  # (V, 3) float, shifted to the origin of the rays
    faces: np.ndarray  # (F, 3) vertex indices
    sides: np.ndarray  # (F, 2) the cells on either side; side 1 of a hull face is its infinite cell
    front: np.ndarray  # (F,) +1 when the face normal points from side 0 to side 1, else -1
    num_tetrahedra: int  # cells from here on are infinite
    num_cells: int


def tetrahedralise(points: np.ndarray) -> tuple[Cells, np.ndarray]:
    """Cells of the Delaunay tetrahedralisation of ``points`` and, per input point, its vertex
    index in it (-1 for a duplicate Qhull dropped)."""
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    tetra, kept = o3d.geometry.TetraMesh.create_from_point_cloud(cloud)
    vertices = np.asarray(tetra.vertices)
    tets = np.asarray(tetra.tetras, dtype=np.int64)
    vertex_of = np.full(len(points), -1, dtype=np.int64)
    vertex_of[np.asarray(kept, dtype=np.int64)] = np.arange(len(kept))
    every = tets[:, _FACES].reshape(-1, 3)
    faces, inverse, counts = _unique_faces(np.sort(every, axis=1), len(vertices))
    owner = np.repeat(np.arange(len(tets)), 4)
    opposite = tets.reshape(-1)  # face k of a tetrahedron leaves out its vertex k
    order = np.argsort(inverse, kind="stable")
    first = np.searchsorted(inverse[order], np.arange(len(faces)))
    sides = np.empty((len(faces), 2), dtype=np.int64)
    sides[:, 0] = owner[order[first]]
    hull = counts == 1
    sides[~hull, 1] = owner[order[first[~hull] + 1]]
    sides[hull, 1] = len(tets) + np.arange(int(hull.sum()))
    a, b, c = (vertices[faces[:, k]] for k in range(3))
    normal = np.cross(b - a, c - a)
    side0 = np.einsum("ij,ij->i", normal, vertices[opposite[order[first]]] - a)
    front = np.where(side0 < 0, 1, -1)  # side 0's opposite vertex behind the normal: it points to side 1
    return Cells(vertices, faces, sides, front, len(tets), len(tets) + int(hull.sum())), vertex_of


def _unique_faces(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """np.unique over rows of sorted vertex triples, through one int64 key per row where the
    indices fit in 21 bits (a row-wise unique sorts several times slower)."""
    if num_vertices < 1 << 21:
        key = (faces[:, 0] << 42) | (faces[:, 1] << 21) | faces[:, 2]
        _, first, inverse, counts = np.unique(key, return_index=True, return_inverse=True, return_counts=True)
        return faces[first], inverse, counts
    unique, inverse, counts = np.unique(faces, axis=0, return_inverse=True, return_counts=True)
    return unique, inverse.reshape(-1), counts


def _normals(cells: Cells, faces: np.ndarray) -> np.ndarray:
    a, b, c = (cells.vertices[cells.faces[faces, k]] for k in range(3))
    return np.cross(b - a, c - a) * cells.front[faces, None]


def _cast(scene, starts: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rays = np.concatenate([starts, directions], axis=1).astype(np.float32)
    hit = scene.cast_rays(o3d.core.Tensor(rays), nthreads=1)
    return hit["t_hit"].numpy(), hit["primitive_ids"].numpy().astype(np.int64)


def _cells_behind_hull(cells: Cells, vertex: np.ndarray, unit: np.ndarray) -> np.ndarray:
    """For rays that leave the hull at their point (``vertex``), the infinite cells behind the
    hull faces at that vertex that the ray looks through from inside (outward normal along
    the ray), one entry per ray and cell: where it goes on into (casting back onto a vertex
    hits none of its faces reliably)."""
    hull = np.flatnonzero(cells.sides[:, 1] >= cells.num_tetrahedra)
    outward = _normals(cells, hull)
    outward /= np.maximum(np.linalg.norm(outward, axis=1, keepdims=True), 1e-300)
    pair_vertex = cells.faces[hull].reshape(-1)
    pair_face = np.repeat(np.arange(len(hull)), 3)
    order = np.argsort(pair_vertex, kind="stable")
    pair_vertex, pair_face = pair_vertex[order], pair_face[order]
    first = np.searchsorted(pair_vertex, vertex, side="left")
    count = np.searchsorted(pair_vertex, vertex, side="right") - first
    has = count > 0
    ray = np.repeat(np.flatnonzero(has), count[has])
    candidate = pair_face[np.repeat(first[has], count[has]) + _ranks(count[has])]
    facing = np.einsum("ij,ij->i", outward[candidate], unit[ray]) > 0
    return cells.sides[hull[candidate[facing]], 1]


def _ranks(counts: np.ndarray) -> np.ndarray:
    """0..n-1 for each group of ``counts`` rows, concatenated."""
    ends = np.cumsum(counts)
    return np.arange(ends[-1] if len(ends) else 0) - np.repeat(ends - counts, counts)


def votes(cells: Cells, starts: np.ndarray, end_vertex: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(free, matter) votes per cell from the rays ``starts`` -> vertex ``end_vertex`` (shifted
    coordinates)."""
    scene = triangle_scene(cells.vertices, cells.faces)
    free = np.zeros(cells.num_cells, dtype=np.int64)
    matter = np.zeros(cells.num_cells, dtype=np.int64)
    if not len(starts):
        return free, matter
    ends = cells.vertices[end_vertex]
    crossed = crossed_before_end(scene, starts, ends)
    np.add.at(free, cells.sides[crossed].reshape(-1), 1)
    # The cell just behind the point: the first face beyond it tells which side the ray is on.
    length = np.linalg.norm(ends - starts, axis=1, keepdims=True)
    unit = (ends - starts) / np.maximum(length, 1e-12)
    t_hit, face = _cast(scene, ends + END_MARGIN * length * unit, unit)
    ahead = np.isfinite(t_hit)
    going = np.einsum("ij,ij->i", _normals(cells, face[ahead]), unit[ahead]) > 0
    np.add.at(matter, np.where(going, cells.sides[face[ahead], 0], cells.sides[face[ahead], 1]), 1)
    # Nothing ahead: the ray left the hull at its point, into an infinite cell there.
    np.add.at(matter, _cells_behind_hull(cells, end_vertex[~ahead], unit[~ahead]), 1)
    return free, matter


def carved_surface(points: np.ndarray, cameras: np.ndarray, point_of_ray: np.ndarray,
                   max_edge: float) -> o3d.geometry.TriangleMesh:
    """The surface between free and matter cells of ``points`` seen from ``cameras`` (one ray per
    observation: camera centre ``cameras[i]`` to point ``point_of_ray[i]``), without faces whose
    longest edge exceeds ``max_edge`` (slivers across unseen space), facing the free side."""
    if len(points) < 4:
        return o3d.geometry.TriangleMesh()
    origin = np.median(points, axis=0)
    cells, vertex_of = tetrahedralise(points - origin)
    vertex = vertex_of[point_of_ray]
    seen = vertex >= 0
    free, matter = votes(cells, cameras[seen] - origin, vertex[seen])
    solid = matter > free
    left, right = solid[cells.sides[:, 0]], solid[cells.sides[:, 1]]
    boundary = left != right
    faces = cells.faces[boundary]
    # Orient every face towards its free side (normal from side 0 to side 1 when side 0 is matter).
    flip = (cells.front[boundary] > 0) != left[boundary]
    faces = np.where(flip[:, None], faces[:, ::-1], faces)
    corners = cells.vertices[faces]
    longest = np.linalg.norm(corners - np.roll(corners, 1, axis=1), axis=2).max(axis=1)
    faces = faces[longest <= max_edge]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(cells.vertices + origin),
                                     o3d.utility.Vector3iVector(faces.astype(np.int32)))
    mesh.remove_unreferenced_vertices()
    return mesh
