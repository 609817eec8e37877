"""Ray casting shared by the Delaunay mesher and the mesh scores (Open3D casts in float32, so
callers pass coordinates shifted near the origin)."""

from __future__ import annotations

import numpy as np
import open3d as o3d

END_MARGIN = 1e-3  # share of a ray's length before its point where crossings stop counting


def triangle_scene(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.asarray(vertices).astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.asarray(triangles).astype(np.int32))
    scene.add_triangles(mesh)
    return scene


def crossed_before_end(scene: o3d.t.geometry.RaycastingScene, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """The triangles each segment ``starts`` -> ``ends`` crosses before its end, one entry per
    crossing (on one thread: the rules declare one)."""
    rays = np.concatenate([starts, ends - starts], axis=1).astype(np.float32)
    crossings = scene.list_intersections(o3d.core.Tensor(rays), nthreads=1)
    before = crossings["t_hit"].numpy() < 1 - END_MARGIN
    return crossings["primitive_ids"].numpy().astype(np.int64)[before]
