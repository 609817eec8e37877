"""How good a mesh is: against the GT mesh where there is one, against the rays everywhere.

**Against GT** (synthetic scenes): the run's mesh is put into the GT frame with the similarity
the camera errors were measured after (semval.evaluation.cameras); area-weighted samples of
it are compared with the GT mesh (*precision*: share of mesh samples within the threshold of
GT; *accuracy*: their median distance) and samples of the GT surface the GT cameras see with
the mesh (*recall*, *completeness*); the F-score is their harmonic mean. The threshold is the
GT camera threshold (evaluation.threshold_fraction of the GT camera extent): a surface is as
right as the cameras it came from are placed.

**Against the rays** (every scene): a surface that an observation ray crosses before reaching
its point is in space the camera saw through. *free_space_share* is the share of the mesh's
area on triangles crossed by the rays of the run's validated observations.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pycolmap

from semval.meshing.rays import END_MARGIN, crossed_before_end, triangle_scene


def triangle_areas(mesh: o3d.geometry.TriangleMesh) -> np.ndarray:
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    if not len(triangles):
        return np.zeros(0)
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


def sample_surface(mesh: o3d.geometry.TriangleMesh, count: int, seed: int = 0) -> np.ndarray:
    """``count`` points uniform over the mesh's area (seeded: the same mesh gives the same samples)."""
    areas = triangle_areas(mesh)
    if not len(areas) or areas.sum() <= 0:
        return np.zeros((0, 3))
    rng = np.random.default_rng(seed)
    chosen = rng.choice(len(areas), count, p=areas / areas.sum())
    u, v = rng.random(count), rng.random(count)
    outside = u + v > 1
    u[outside], v[outside] = 1 - u[outside], 1 - v[outside]
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)[chosen]
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return a + u[:, None] * (b - a) + v[:, None] * (c - a)


def raycasting_scene(mesh: o3d.geometry.TriangleMesh, origin: np.ndarray) -> o3d.t.geometry.RaycastingScene:
    """The mesh shifted by ``-origin`` (Open3D casts in float32)."""
    return triangle_scene(np.asarray(mesh.vertices) - origin, np.asarray(mesh.triangles))


def _distance(scene: o3d.t.geometry.RaycastingScene, points: np.ndarray, origin: np.ndarray) -> np.ndarray:
    if not len(points):
        return np.zeros(0)
    return scene.compute_distance(o3d.core.Tensor((points - origin).astype(np.float32)), nthreads=1).numpy().astype(float)


def seen_surface(mesh: o3d.geometry.TriangleMesh, cameras: pycolmap.Reconstruction, count: int) -> np.ndarray:
    """Samples of ``mesh`` that at least one registered image of ``cameras`` sees (in its frame,
    in front, and the first surface along its ray)."""
    samples = sample_surface(mesh, count, seed=1)
    if not len(samples):
        return samples
    origin = samples.mean(axis=0)
    scene = raycasting_scene(mesh, origin)
    seen = np.zeros(len(samples), dtype=bool)
    homogeneous = np.concatenate([samples, np.ones((len(samples), 1))], axis=1)
    for image_id in cameras.reg_image_ids():
        image = cameras.image(image_id)
        camera = cameras.cameras[image.camera_id]
        in_camera = homogeneous @ np.asarray(image.cam_from_world().matrix()).T
        candidate = np.flatnonzero(in_camera[:, 2] > 0)
        pixels = camera.img_from_cam(in_camera[candidate])
        inside = (pixels[:, 0] >= 0) & (pixels[:, 0] < camera.width) & (pixels[:, 1] >= 0) & (pixels[:, 1] < camera.height)
        candidate = candidate[inside]
        centre = image.projection_center() - origin
        towards = samples[candidate] - origin - centre
        distance = np.linalg.norm(towards, axis=1)
        rays = np.concatenate([np.broadcast_to(centre, towards.shape), towards / distance[:, None]], axis=1)
        first = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)), nthreads=1)["t_hit"].numpy()
        seen[candidate[first >= distance * (1 - END_MARGIN) - 1e-4]] = True
    return samples[seen]


def gt_scores(mesh: o3d.geometry.TriangleMesh, truth: o3d.geometry.TriangleMesh, truth_seen: np.ndarray,
              threshold: float, count: int) -> dict[str, float]:
    """Precision, recall, F-score at ``threshold`` and median accuracy and completeness of
    ``mesh`` (in the GT frame) against ``truth`` and its seen samples ``truth_seen``."""
    samples = sample_surface(mesh, count)
    if not len(samples) or not len(truth_seen):
        return {"precision": 0.0 if len(truth_seen) else np.nan, "recall": 0.0 if len(truth_seen) else np.nan,
                "fscore": 0.0 if len(truth_seen) else np.nan, "accuracy": np.nan, "completeness": np.nan}
    origin = truth_seen.mean(axis=0)
    to_truth = _distance(raycasting_scene(truth, origin), samples, origin)
    to_mesh = _distance(raycasting_scene(mesh, origin), truth_seen, origin)
    precision = float((to_truth <= threshold).mean())
    recall = float((to_mesh <= threshold).mean())
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {"precision": precision, "recall": recall, "fscore": fscore,
            "accuracy": float(np.median(to_truth)), "completeness": float(np.median(to_mesh))}


def free_space_share(mesh: o3d.geometry.TriangleMesh, starts: np.ndarray, ends: np.ndarray) -> float:
    """Share of the mesh's area on triangles that a ray ``starts`` -> ``ends`` crosses before its end."""
    areas = triangle_areas(mesh)
    if not len(areas) or areas.sum() <= 0:
        return np.nan
    origin = np.median(ends, axis=0) if len(ends) else np.zeros(3)
    crossed = np.unique(crossed_before_end(raycasting_scene(mesh, origin), starts - origin, ends - origin))
    return float(areas[crossed].sum() / areas.sum())
