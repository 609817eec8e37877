"""Occlusion check: an observation seen through an opaque surface is impossible (issue 5).

Seed report, Methodology steps 9-12: trace a ray from the camera centre to the observed 3D
point; when an opaque surface ("wall", "building") lies between them the observation cannot
have been made, so the point is erroneous. Here:

* One ray per observation, from the image's projection centre (pycolmap pose) to the point,
  all rays in one ``RaycastingScene.cast_rays`` call against the opaque surfaces
  (:mod:`semval.validation.surfaces`). Transparent-group surfaces (vegetation, sky, window...) are never
  put into the scene, so they cannot occlude.
* The observation is **occluded** when the first hit lies before the point by more than
  ``tolerance`` (a sparse point cloud gives surfaces a thickness), not counting the surface
  the point lies on: a hit whose triangle plane passes within ``tolerance`` of the point is
  skipped and the ray continues behind it (``max_skips`` times). Without this rule a point
  on a wall seen at a grazing angle would be "occluded" by its own wall.
* **Carving** (``min_support``, ``validation.occlusion_min_support``): a plane fitted to a
  facade also spans the recesses and doorways its cameras saw through, so the fitted cells
  are first carved by the observation rays (:func:`carve`); only what is left occludes.
* A **point** is flagged when at least ``min_fraction`` of its active observations are
  occluded (``validation.occlusion_min_fraction``), or with ``min_fraction=None`` (the
  report's rule) when any one is; the drop mask holds all active observations of flagged
  points, like the other validators.

The tolerance is ``tolerance_fraction`` (``validation.occlusion_tolerance_fraction``) of the
median camera-to-point distance of the table, so it scales with the model (COLMAP models
have no metric scale). Open3D casts
in float32, so rays are shifted to the median camera centre first (keeps precision for
georeferenced coordinates).
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass

import numpy as np
import open3d as o3d
import pandas as pd
import pycolmap

from semval.cameras import CameraCentres, as_centres, median_distance
from semval.validation.points import first_rows, point_codes
from semval.validation.surfaces import Surfaces


@dataclass(frozen=True)
class OcclusionOptions:
    """When an observation is occluded and when a point is flagged (the config's two keys)."""

    tolerance_fraction: float  # of the median camera-to-point distance
    min_fraction: float | None  # share of occluded observations that flags a point; None: any one
    min_support: float | None  # a cell occludes when seen as surface this often per crossing ray; None: never carve
    tolerance: float | None = None  # model units, overriding tolerance_fraction (hand-built scenes)
    max_skips: int = 2  # own-surface hits skipped per ray: a fixed part of the rule, not a setting


class OccluderScene:
    """The occluding triangles of ``surfaces`` in an Open3D RaycastingScene (float32, shifted)."""

    def __init__(self, surfaces: Surfaces, occluder_ids: Collection[int] | None = None,
                 origin: np.ndarray | None = None):
        chosen = surfaces.select(occluder_ids) if occluder_ids is not None else surfaces
        self.surfaces = chosen
        self.origin = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.num_triangles = len(chosen.triangles)
        if self.num_triangles:
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor((chosen.vertices - self.origin).astype(np.float32))
            mesh.triangle.indices = o3d.core.Tensor(chosen.triangles.astype(np.int32))
            self.scene.add_triangles(mesh)

    def occluded(self, starts: np.ndarray, ends: np.ndarray, tolerance: float | np.ndarray,
                 max_skips: int = 2) -> np.ndarray:
        """Per segment start -> end: an occluder lies before ``end`` by more than ``tolerance``."""
        return self.first_occluder(starts, ends, tolerance, max_skips) >= 0

    def first_occluder(self, starts: np.ndarray, ends: np.ndarray, tolerance: float | np.ndarray,
                       max_skips: int = 2) -> np.ndarray:
        """Per segment start -> end: the row in ``surfaces.triangles`` of the first occluding
        triangle (-1: none), i.e. one lying before ``end`` by more than ``tolerance``.

        Hits whose triangle plane passes within ``tolerance`` of ``end`` are the end point's
        own surface; the ray is continued just behind them, at most ``max_skips`` times.
        """
        n = len(starts)
        result = np.full(n, -1, dtype=np.int64)
        if n == 0 or self.num_triangles == 0:
            return result
        o = (np.asarray(starts, np.float64) - self.origin).astype(np.float32)
        e = (np.asarray(ends, np.float64) - self.origin).astype(np.float32)
        d = e - o
        length = np.linalg.norm(d.astype(np.float64), axis=1)
        tol = np.broadcast_to(np.asarray(tolerance, dtype=np.float64), (n,))
        with np.errstate(divide="ignore", invalid="ignore"):
            t_limit = np.where(length > 0, 1.0 - tol / length, -np.inf)  # hits before this occlude
            t_step = np.where(length > 0, 0.01 * tol / length, 0.0)
        todo = np.flatnonzero(t_limit > 0)
        # Cheap first pass: any hit at all before the limit (Embree occlusion rays, directions
        # scaled so the limit is t = 1). Only those rays are cast for their hit surface.
        limited = np.concatenate([o[todo], d[todo] * t_limit[todo, None].astype(np.float32)], axis=1)
        any_hit = self.scene.test_occlusions(o3d.core.Tensor(np.ascontiguousarray(limited, np.float32)),
                                             tnear=0.0, tfar=1.0).numpy().astype(bool)
        todo = todo[any_hit]
        t_start = np.zeros(n, dtype=np.float64)
        for _ in range(max_skips + 1):
            if len(todo) == 0:
                break
            origins = o[todo] + (t_start[todo, None] * d[todo]).astype(np.float32)
            rays = np.concatenate([origins, d[todo]], axis=1)
            answer = self.scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays, np.float32)))
            t_hit = t_start[todo] + answer["t_hit"].numpy().astype(np.float64)
            before = np.isfinite(t_hit) & (t_hit < t_limit[todo])
            if not before.any():
                break
            hit_rows = todo[before]
            normals = answer["primitive_normals"].numpy()[before].astype(np.float64)
            hit_point = o[hit_rows] + t_hit[before, None] * d[hit_rows]
            own = np.abs(np.einsum("ij,ij->i", normals, e[hit_rows] - hit_point)) <= tol[hit_rows]
            result[hit_rows[~own]] = answer["primitive_ids"].numpy()[before][~own]
            todo = hit_rows[own]  # continue behind the point's own surface
            t_start[todo] = t_hit[before][own] + t_step[todo]
        return result

    def nearest_triangle(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point: the row of the closest triangle and the distance to it."""
        if self.num_triangles == 0 or len(points) == 0:
            return np.full(len(points), -1, np.int64), np.full(len(points), np.inf)
        shifted = (np.asarray(points, np.float64) - self.origin).astype(np.float32)
        answer = self.scene.compute_closest_points(o3d.core.Tensor(shifted))
        distance = np.linalg.norm(answer["points"].numpy().astype(np.float64) - shifted, axis=1)
        return answer["primitive_ids"].numpy().astype(np.int64), distance


def occluded_observations(obs: pd.DataFrame, centres: CameraCentres | pycolmap.Reconstruction,
                          scene: OccluderScene, options: OcclusionOptions
                          ) -> tuple[np.ndarray, float]:
    """The ``occluded`` column (one bool per row) and the tolerance used; all rays in one cast."""
    centres = as_centres(centres)
    tolerance = _tolerance(obs, centres, options)
    return scene.occluded(*_segments(obs, centres), tolerance, options.max_skips), tolerance


def carve(obs: pd.DataFrame, centres: CameraCentres, scene: OccluderScene, tolerance: float,
          min_support: float, max_skips: int, max_rounds: int = 8) -> tuple[OccluderScene, np.ndarray, int]:
    """``scene`` without the cells the observation rays show to be free space, the
    ``occluded`` column against what is left, and how many cells were carved.

    A plane fitted to a facade also spans the recesses, doorways and gaps its cameras saw
    through. Every observation ray that meets a cell before reaching its point is evidence
    that the cell is open; every observation of a point lying on the cell (within
    ``tolerance``) is evidence that it is surface. A cell seen as surface fewer than
    ``min_support`` times per crossing ray is carved. A ray stops at the first cell it
    meets, so carving repeats on what is left until no cell changes (``max_rounds``); the
    last cast, on the carved scene, is the occlusion answer.
    """
    cell_of = scene.surfaces.triangle_cell
    num_cells = int(cell_of.max()) + 1 if len(cell_of) else 0
    codes, ids = point_codes(obs)
    xyz = obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)[first_rows(codes)]
    triangle, distance = scene.nearest_triangle(xyz)
    on_cell = (triangle >= 0) & (distance <= tolerance)
    support = np.bincount(cell_of[triangle[on_cell]], weights=np.bincount(codes, minlength=len(ids))[on_cell],
                          minlength=num_cells)
    segments = _segments(obs, centres)
    carved = np.zeros(num_cells, dtype=bool)
    current = scene
    first = current.first_occluder(*segments, tolerance, max_skips)
    for _ in range(max_rounds):
        crossed = current.surfaces.triangle_cell[first[first >= 0]]
        newly = ~carved & (support < min_support * np.bincount(crossed, minlength=num_cells))
        if not newly.any():
            break
        carved |= newly
        current = OccluderScene(scene.surfaces.without_cells(np.flatnonzero(carved)), None, scene.origin)
        first = current.first_occluder(*segments, tolerance, max_skips)
    return current, first >= 0, int(carved.sum())


def _tolerance(obs: pd.DataFrame, centres: CameraCentres, options: OcclusionOptions) -> float:
    if options.tolerance is not None:
        return float(options.tolerance)
    return float(options.tolerance_fraction * median_distance(obs, centres))


def _segments(obs: pd.DataFrame, centres: CameraCentres) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre and point of every observation."""
    return centres.lookup(obs["image_id"].to_numpy()), obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)


def flag_points(obs: pd.DataFrame, occluded: np.ndarray, options: OcclusionOptions,
                active: np.ndarray | None = None) -> np.ndarray:
    """Drop mask: every active observation of points with enough occluded active observations."""
    active = np.ones(len(obs), dtype=bool) if active is None else np.asarray(active, dtype=bool)
    codes, ids = point_codes(obs)
    num_points = len(ids)
    hits = np.bincount(codes[active & occluded], minlength=num_points)
    seen = np.bincount(codes[active], minlength=num_points)
    flagged = hits > 0
    if options.min_fraction is not None:
        flagged &= hits >= options.min_fraction * seen
    return active & flagged[codes]


@dataclass(frozen=True)
class OcclusionCast:
    """The occlusion check's rays cast once over one observation table, and what every later
    step reads of it: the surfaces left after carving (``scene``: as fitted without carving;
    the reprojection check's visibility and ``surfaces.ply``), each observation's
    ``occluded`` flag and the tolerance used. Called as ``cast(obs, active=None) -> drop
    mask`` it is the occlusion validator (semval.validation.validators form) on that table,
    so the check as its own stage and inside the ``validated`` sequence costs one cast."""

    scene: OccluderScene
    occluded: np.ndarray
    tolerance: float
    carved_cells: int
    options: OcclusionOptions

    def __call__(self, obs: pd.DataFrame, active: np.ndarray | None = None) -> np.ndarray:
        if len(obs) != len(self.occluded):
            raise ValueError(f"the occlusion rays were cast over {len(self.occluded)} observations, not {len(obs)}")
        return flag_points(obs, self.occluded, self.options, active)


def cast_occlusion(obs: pd.DataFrame, centres: CameraCentres | pycolmap.Reconstruction, surfaces: Surfaces,
                   occluder_ids: Collection[int] | None, options: OcclusionOptions) -> OcclusionCast:
    """Every observation ray of ``obs`` against the opaque ``surfaces``, first carved by those
    rays when ``options.min_support`` is set (:func:`carve`)."""
    centres = as_centres(centres)
    origin = np.median(centres.centres, axis=0) if len(centres.centres) else None
    fitted = OccluderScene(surfaces, occluder_ids, origin)
    if options.min_support is not None and fitted.num_triangles:
        tolerance = _tolerance(obs, centres, options)
        scene, occluded, carved = carve(obs, centres, fitted, tolerance, options.min_support, options.max_skips)
        return OcclusionCast(scene, occluded, tolerance, carved, options)
    occluded, tolerance = occluded_observations(obs, centres, fitted, options)
    return OcclusionCast(fitted, occluded, tolerance, 0, options)


def occlusion(obs: pd.DataFrame, centres: CameraCentres | pycolmap.Reconstruction, surfaces: Surfaces,
              occluder_ids: Collection[int] | None, options: OcclusionOptions,
              active: np.ndarray | None = None) -> np.ndarray:
    """One-shot validator: drop mask of the observations of occlusion-flagged points."""
    return cast_occlusion(obs, centres, surfaces, occluder_ids, options)(obs, active)
