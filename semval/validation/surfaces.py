"""Opaque surfaces reconstructed from a run's own labelled points (issue 5).

The occlusion check needs surfaces the run believes in: walls and buildings that no camera
can see through. They are built from the run's 3D points whose majority label is in the
``opaque`` group, by one of two methods:

* ``planes`` (the default): iterative RANSAC (Open3D ``segment_plane``) removes the best
  plane's inliers and repeats. A RANSAC plane is infinite, and an infinite wall would
  occlude everything beyond its line, so each plane is bounded to where its inliers are:
  inliers are binned on an in-plane occupancy grid, small gaps are closed (sparse SfM
  points leave holes in texture-poor wall), grid islands with too few inliers are dropped
  (stray points of another wall that cross the plane), and every occupied cell becomes two
  triangles. The plane is labelled by the majority class of its inliers.
* ``mesh``: an Open3D alpha shape (or ball pivoting) over the same points; each triangle
  takes the majority label of its three vertices.

The default was chosen by precision against the synthetic square's ground-truth mesh
(``bench/bench_occlusion.py`` measures it): see ``DEFAULT_METHOD``.

Lengths default to fractions of a scene ``scale`` (COLMAP models have no metric scale): the
caller passes the median camera-to-point distance, or the spread of the points is used.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pandas as pd

from semval.classes import UNLABELLED_ID
from semval.scale import median_radius
from semval.validation.ply import label_colours, write_ply
from semval.validation.points import first_rows, label_votes

DEFAULT_METHOD = "planes"


@dataclass(frozen=True)
class PlaneOptions:
    """Iterative RANSAC and bounding parameters; fractions are of the scene scale.

    ``cell_fraction`` is the config's ``validation.surface_cell_fraction``; the rest are the
    fitting's fixed constants, not settings.
    """

    cell_fraction: float  # occupancy grid cell side
    distance_fraction: float = 0.01  # RANSAC inlier distance
    close_cells: int = 1  # morphological closing radius, cells (fills holes in sparse walls)
    min_inliers: int = 30  # stop when the best plane has fewer inliers
    min_component_inliers: int = 8  # drop grid islands with fewer inliers
    max_planes: int = 30  # RANSAC rounds
    ransac_n: int = 3
    num_iterations: int = 1000
    ransac_sample: int = 20_000  # points RANSAC fits on; inliers are then taken from all points
    seed: int = 0


@dataclass(frozen=True)
class MeshOptions:
    """Open3D meshing of the opaque points; ``alpha_fraction`` / ``radius_fraction`` of scale."""

    method: str = "alpha"  # alpha | ball_pivoting
    alpha_fraction: float = 0.05
    radius_fraction: float = 0.03


@dataclass(frozen=True)
class Surfaces:
    """Labelled triangle surfaces: triangles grouped into surfaces (a plane, or one mesh)."""

    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int32
    triangle_surface: np.ndarray  # (T,) int32 surface index
    surface_label: np.ndarray  # (S,) uint8 label id
    planes: np.ndarray  # (S, 4) unit normal and offset (n.x + d = 0); NaN for mesh surfaces
    surface_inliers: np.ndarray  # (S,) int64 points the surface was built from
    kind: str = "planes"

    @property
    def triangle_label(self) -> np.ndarray:
        return self.surface_label[self.triangle_surface] if len(self.triangles) else np.zeros(0, np.uint8)

    @property
    def triangle_cell(self) -> np.ndarray:
        """(T,) the cell of each triangle: a plane's occupancy cell (two triangles over four
        vertices of their own), a mesh triangle on its own."""
        if self.kind == "mesh":
            return np.arange(len(self.triangles), dtype=np.int64)
        return self.triangles[:, 0].astype(np.int64) // 4

    def without_cells(self, cells: np.ndarray) -> Surfaces:
        """The surfaces without the triangles of ``cells`` (carved free space)."""
        keep = ~np.isin(self.triangle_cell, np.asarray(cells, dtype=np.int64))
        return Surfaces(self.vertices, self.triangles[keep], self.triangle_surface[keep],
                        self.surface_label, self.planes, self.surface_inliers, self.kind)

    @property
    def num_surfaces(self) -> int:
        return len(self.surface_label)

    def area(self) -> float:
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        return float(0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum())

    def select(self, label_ids: Collection[int]) -> Surfaces:
        """Only the triangles whose label is in ``label_ids`` (e.g. the occluding classes)."""
        keep = np.isin(self.triangle_label, np.asarray(list(label_ids), dtype=np.int64))
        return Surfaces(self.vertices, self.triangles[keep], self.triangle_surface[keep],
                        self.surface_label, self.planes, self.surface_inliers, self.kind)

    def transformed(self, apply) -> Surfaces:
        """The surfaces with ``apply`` (points -> points, a similarity) applied to the vertices."""
        vertices = np.asarray(apply(self.vertices), dtype=np.float64)
        return Surfaces(vertices, self.triangles, self.triangle_surface, self.surface_label,
                        np.full_like(self.planes, np.nan) if len(self.planes) else self.planes,
                        self.surface_inliers, self.kind)

    def legacy_mesh(self) -> o3d.geometry.TriangleMesh:
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        return mesh

    @staticmethod
    def concatenate(parts: list[Surfaces], kind: str) -> Surfaces:
        vertices, triangles, tri_surface, labels, planes, inliers = [], [], [], [], [], []
        v_offset = s_offset = 0
        for part in parts:
            vertices.append(part.vertices)
            triangles.append(part.triangles + v_offset)
            tri_surface.append(part.triangle_surface + s_offset)
            labels.append(part.surface_label)
            planes.append(part.planes)
            inliers.append(part.surface_inliers)
            v_offset += len(part.vertices)
            s_offset += part.num_surfaces
        if not parts:
            return empty_surfaces(kind)
        return Surfaces(np.vstack(vertices), np.vstack(triangles).astype(np.int32),
                        np.concatenate(tri_surface).astype(np.int32),
                        np.concatenate(labels).astype(np.uint8), np.vstack(planes),
                        np.concatenate(inliers).astype(np.int64), kind)


def empty_surfaces(kind: str = "planes") -> Surfaces:
    return Surfaces(np.zeros((0, 3)), np.zeros((0, 3), np.int32), np.zeros(0, np.int32),
                    np.zeros(0, np.uint8), np.zeros((0, 4)), np.zeros(0, np.int64), kind)


def rectangle(corner: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, label: int) -> Surfaces:
    """One planar rectangle ``corner + a edge_u + b edge_v`` (a, b in [0, 1]) of class ``label``.

    Analytic scenes (tests, hand-made priors) are built from these.
    """
    corner, edge_u, edge_v = (np.asarray(v, dtype=np.float64) for v in (corner, edge_u, edge_v))
    vertices = np.stack([corner, corner + edge_u, corner + edge_u + edge_v, corner + edge_v])
    normal = np.cross(edge_u, edge_v)
    normal /= np.linalg.norm(normal)
    return Surfaces(vertices, np.array([[0, 1, 2], [0, 2, 3]], np.int32), np.zeros(2, np.int32),
                    np.array([label], np.uint8), np.array([[*normal, -normal @ corner]]),
                    np.zeros(1, np.int64), "planes")


# --------------------------------------------------------------------------- points


@dataclass(frozen=True)
class LabelledPoints:
    """One row per point with a majority label: id, position, label."""

    point3D_id: np.ndarray
    xyz: np.ndarray
    label_id: np.ndarray


def majority_points(obs: pd.DataFrame, active: np.ndarray | None = None,
                    voting: np.ndarray | None = None, partition: np.ndarray | None = None) -> LabelledPoints:
    """Every point of ``obs`` (with an active observation) and its majority label (255: none),
    voted by the ``voting`` observations (default: the active ones), by group with ``partition``."""
    votes = label_votes(obs, active if voting is None else voting, partition)
    codes = votes.point_codes
    num_points = len(votes.top)
    first = first_rows(codes)
    if active is not None:
        present = np.bincount(codes[np.asarray(active, bool)], minlength=num_points) > 0
    else:
        present = np.ones(num_points, dtype=bool)
    rows = first[present]
    xyz = np.column_stack([obs[c].to_numpy(dtype=np.float64)[rows] for c in ("X", "Y", "Z")])
    return LabelledPoints(obs["point3D_id"].to_numpy()[rows], xyz.reshape(-1, 3),
                          votes.majority[present].astype(np.uint8))


# --------------------------------------------------------------------------- planes


def _plane_basis(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
    u = np.cross(normal, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(normal, u)


def bounded_plane(xyz: np.ndarray, plane: np.ndarray, label: int, cell: float,
                  close_cells: int = 1, min_component_inliers: int = 1) -> Surfaces:
    """Triangles over the occupancy grid of ``xyz`` (inliers) in ``plane``, closed by ``close_cells``.

    Cells are kept only in grid islands holding at least ``min_component_inliers`` points, so
    the plane covers where its inliers are and nothing else.
    """
    normal = np.asarray(plane[:3], dtype=np.float64)
    norm = np.linalg.norm(normal)
    normal, offset = normal / norm, float(plane[3]) / norm
    u, v = _plane_basis(normal)
    centroid = xyz.mean(axis=0)
    origin = centroid - (normal @ centroid + offset) * normal  # on the plane
    local = (xyz - origin) @ np.stack([u, v]).T
    pad = close_cells + 1
    lo = local.min(axis=0) - pad * cell
    ij = np.floor((local - lo) / cell).astype(np.int64)
    shape = ij.max(axis=0) + pad + 1
    if shape[0] * shape[1] > 4_000_000:  # a sparse, huge plane: cap the grid, coarser cells
        factor = float(np.sqrt(shape[0] * shape[1] / 4_000_000))
        return bounded_plane(xyz, plane, label, cell * factor, close_cells, min_component_inliers)
    counts = np.zeros((int(shape[0]), int(shape[1])), dtype=np.int32)
    np.add.at(counts, (ij[:, 0], ij[:, 1]), 1)
    grid = (counts > 0).astype(np.uint8)
    if close_cells > 0:
        kernel = np.ones((2 * close_cells + 1, 2 * close_cells + 1), np.uint8)
        grid = cv2.morphologyEx(grid, cv2.MORPH_CLOSE, kernel)
    n_comp, comp = cv2.connectedComponents(grid, connectivity=8)
    comp_points = np.bincount(comp[ij[:, 0], ij[:, 1]], minlength=n_comp)
    keep_comp = comp_points >= min_component_inliers
    keep_comp[0] = False  # background
    cells = np.argwhere(keep_comp[comp])
    if len(cells) == 0:
        return empty_surfaces()
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
    uv = (cells[:, None, :] + corners[None]) * cell + lo  # (cells, 4, 2)
    vertices = origin + uv[..., 0:1] * u + uv[..., 1:2] * v
    base = 4 * np.arange(len(cells))[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]]).astype(np.int32)
    return Surfaces(vertices.reshape(-1, 3), triangles, np.zeros(len(triangles), np.int32),
                    np.array([label], np.uint8), np.array([[*normal, offset]]),
                    np.array([len(xyz)], np.int64), "planes")


@contextmanager
def single_threaded_open3d() -> Iterator[None]:
    """Open3D's ``segment_plane`` on several threads is not reproducible even when seeded
    (measured here: 12 or 14 planes for the same run, so the unoccluded counts changed
    between identical runs); on one thread it is. The validate rule asks for one thread."""
    threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(1)
    try:
        yield
    finally:
        o3d.utility.set_max_threads(threads)


def extract_planes(xyz: np.ndarray, labels: np.ndarray, options: PlaneOptions,
                   scale: float | None = None) -> Surfaces:
    """Iterative RANSAC planes of ``xyz``, each bounded by its inliers and labelled by their majority."""
    xyz = np.asarray(xyz, dtype=np.float64)
    labels = np.asarray(labels)
    scale = scale or median_radius(xyz) or 1.0
    threshold = options.distance_fraction * scale
    cell = options.cell_fraction * scale
    o3d.utility.random.seed(options.seed)
    rng = np.random.default_rng(options.seed)
    remaining = np.arange(len(xyz))
    parts = []
    for _ in range(options.max_planes):  # attempts, kept or not: scattered points end the search
        if len(remaining) < max(options.min_inliers, options.ransac_n):
            break
        # RANSAC on a random sample (the best plane of a large sample is the best plane), then
        # the inliers among all remaining points.
        sample = remaining if len(remaining) <= options.ransac_sample else \
            np.sort(rng.choice(remaining, options.ransac_sample, replace=False))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz[sample]))
        with single_threaded_open3d():
            plane, _ = cloud.segment_plane(threshold, options.ransac_n, options.num_iterations)
        plane = np.asarray(plane, dtype=np.float64) / np.linalg.norm(plane[:3])
        inliers = np.flatnonzero(np.abs(xyz[remaining] @ plane[:3] + plane[3]) <= threshold)
        if len(inliers) < options.min_inliers:
            break
        rows = remaining[inliers]
        label = int(np.bincount(labels[rows].astype(np.int64)).argmax())
        part = bounded_plane(xyz[rows], np.asarray(plane), label, cell, options.close_cells,
                             options.min_component_inliers)
        if len(part.triangles):
            parts.append(part)
        remaining = np.delete(remaining, inliers)
    return Surfaces.concatenate(parts, "planes")


# --------------------------------------------------------------------------- mesh


def mesh_surface(xyz: np.ndarray, labels: np.ndarray, scale: float | None = None,
                 options: MeshOptions = MeshOptions()) -> Surfaces:
    """An Open3D mesh over ``xyz``; each triangle takes the majority label of its vertices."""
    xyz = np.asarray(xyz, dtype=np.float64)
    labels = np.asarray(labels).astype(np.int64)
    if len(xyz) < 4:
        return empty_surfaces("mesh")
    scale = scale or median_radius(xyz) or 1.0
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    if options.method == "alpha":
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_alpha_shape(
            cloud, options.alpha_fraction * scale)
    elif options.method == "ball_pivoting":
        radius = options.radius_fraction * scale
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * radius, max_nn=30))
        mesh = o3d.geometry.TriangleMesh.create_from_point_cloud_ball_pivoting(
            cloud, o3d.utility.DoubleVector([radius, 2 * radius, 4 * radius]))
    else:
        raise ValueError(f"unknown mesh method '{options.method}' (alpha, ball_pivoting)")
    vertices = np.asarray(mesh.vertices)
    triangles = np.asarray(mesh.triangles, dtype=np.int32)
    if len(triangles) == 0:
        return empty_surfaces("mesh")
    # Mesh vertices are input points, possibly reordered: find each one's label by nearest point.
    search = o3d.core.nns.NearestNeighborSearch(o3d.core.Tensor(xyz))
    search.knn_index()
    nearest, _ = search.knn_search(o3d.core.Tensor(vertices), 1)
    vertex_label = labels[nearest.numpy().reshape(-1)]
    tri_labels = vertex_label[triangles]  # (T, 3)
    # Majority of three: the label two vertices share, else the first vertex's.
    majority = np.where(tri_labels[:, 1] == tri_labels[:, 2], tri_labels[:, 1], tri_labels[:, 0])
    surface_label, triangle_surface = np.unique(majority, return_inverse=True)
    return Surfaces(vertices, triangles, triangle_surface.astype(np.int32),
                    surface_label.astype(np.uint8), np.full((len(surface_label), 4), np.nan),
                    np.bincount(vertex_label, minlength=256)[surface_label].astype(np.int64), "mesh")


# --------------------------------------------------------------------------- entry point


def build_surfaces(obs: pd.DataFrame, surface_ids: Collection[int], plane_options: PlaneOptions,
                   method: str = DEFAULT_METHOD, scale: float | None = None,
                   active: np.ndarray | None = None, mesh_options: MeshOptions = MeshOptions()) -> Surfaces:
    """Surfaces from the points of ``obs`` whose majority label is in ``surface_ids`` (opaque group).

    ``scale`` (model units; e.g. the median camera-to-point distance) sets the lengths of the
    options; without it, the spread of the selected points is used.
    """
    points = majority_points(obs, active)
    ids = np.asarray(sorted(int(i) for i in surface_ids if i != UNLABELLED_ID), dtype=np.int64)
    chosen = np.isin(points.label_id.astype(np.int64), ids)
    xyz, labels = points.xyz[chosen], points.label_id[chosen]
    if method == "planes":
        return extract_planes(xyz, labels, plane_options, scale)
    if method == "mesh":
        return mesh_surface(xyz, labels, scale, mesh_options)
    raise ValueError(f"unknown surface method '{method}' (planes, mesh)")


# --------------------------------------------------------------------------- quality and export


def surface_precision(surfaces: Surfaces, reference: o3d.geometry.TriangleMesh, distance: float,
                      samples: int = 20_000, seed: int = 0) -> dict[str, float]:
    """Area-weighted precision of ``surfaces`` against ``reference`` and the reverse coverage.

    ``precision``: share of points sampled uniformly on the surfaces within ``distance`` of the
    reference mesh; ``coverage``: share of points sampled on the reference within ``distance``
    of the surfaces. Both in the reference's frame (align the run first).
    """
    if len(surfaces.triangles) == 0:
        return {"precision": float("nan"), "coverage": 0.0, "area": 0.0}
    o3d.utility.random.seed(seed)
    ours = surfaces.legacy_mesh()
    ref_scene = o3d.t.geometry.RaycastingScene()
    ref_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(reference))
    own_scene = o3d.t.geometry.RaycastingScene()
    own_scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(ours))
    on_ours = np.asarray(ours.sample_points_uniformly(samples).points, dtype=np.float32)
    on_ref = np.asarray(reference.sample_points_uniformly(samples).points, dtype=np.float32)
    precision = float(np.mean(ref_scene.compute_distance(o3d.core.Tensor(on_ours)).numpy() <= distance))
    coverage = float(np.mean(own_scene.compute_distance(o3d.core.Tensor(on_ref)).numpy() <= distance))
    return {"precision": precision, "coverage": coverage, "area": surfaces.area()}


def write_surfaces_ply(surfaces: Surfaces, path: Path, palette: np.ndarray) -> int:
    """Write the surfaces as a binary PLY coloured by class, atomically; return the triangle count.

    Every triangle gets its own three vertices so that a vertex carries exactly one class
    colour (shared mesh vertices may border two classes); faces also store the label id.
    """
    tri = surfaces.triangles
    label = surfaces.triangle_label
    colour = label_colours(label, palette)
    vertex = np.empty(3 * len(tri), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                           ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    xyz = surfaces.vertices[tri.reshape(-1)] if len(tri) else np.zeros((0, 3))
    vertex["x"], vertex["y"], vertex["z"] = xyz.T
    rgb = np.repeat(colour, 3, axis=0)
    vertex["red"], vertex["green"], vertex["blue"] = rgb.T if len(rgb) else np.zeros((3, 0))
    face = np.empty(len(tri), dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,)), ("label", "u1")])
    face["n"] = 3
    face["vertex_indices"] = np.arange(3 * len(tri), dtype=np.int32).reshape(-1, 3)
    face["label"] = label
    write_ply(path, f"semval {surfaces.kind} surfaces coloured by class", vertex, face)
    return len(tri)
