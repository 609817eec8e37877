"""Semantic reprojection check: does every image that should see a point agree with its label?

Semantic consistency only compares the images that observed a point. A doppelganger fold
(two look-alike facades merged) or a mis-registered image is consistent within its own
tracks, but the point, projected into the images whose poses say they look at it, lands
on the wrong class there (a facade point on sky, on the other side's road...). So:

* A 3D point with a majority label is projected into every registered image it lies near
  what that image observes (below), with pycolmap's camera model (``Camera.img_from_cam``:
  distortion included), not only into the images that observed it. It counts for an
  image when it is in front of the camera, inside the frame, not occluded by the opaque
  surfaces (:class:`semval.validation.occlusion.OccluderScene`, the same rule as the occlusion check)
  and the pixel's label is usable (a known class, not in ``ignore_ids``: e.g. people and
  cars, which hide a facade without contradicting it).
* It does not count either when it lies behind what the image itself observed of its
  pixel's class group there: the image's own observed point of that group nearest to the
  pixel (within ``seen_radius_fraction`` of the image size) is nearer than the point, by
  ``seen_depth_margin`` of its depth and the occlusion tolerance (:class:`SeenDepths`). The
  fitted surfaces do not reach everything that hides a point (the bottom of a wall past a
  street corner, walls beyond the planes surface fitting allows), but an image that
  observed the wall there saw it. A pixel of a group the image observed nothing of around
  it (sky) hides nothing, and the points an image observed are seen by it.
* A **conflict** is a usable pixel whose class group differs from the point's majority
  group (labels compared and voted as the validators do, :class:`LabelEvidence`); a pixel
  within the evidence's boundary distance of another group is not usable.
* Per point: ``expected`` images, ``conflicts``, ``conflict_ratio``; flagged when the ratio
  is above ``point_threshold`` over at least ``min_views`` images.
* Per image: ``conflict_score`` = conflicts / points it should see; an image is an
  **outlier** (suspected mis-registration) when its score's robust z-score (median and
  MAD over the run's images, MAD floored at ``min_spread``) exceeds ``image_z``.

**Which points an image is asked about.** Projecting every point into every image costs
images x points, quadratic in the length of a walk. What an image sees lies near the
surfaces it observes, so a point is projected into an image only when it lies in the grid
cells next to those of the image's observed points, cells of ``neighbourhood_fraction``
median camera-to-point distances: every point within that distance of an observed point
(per axis) is projected, some up to twice as far (on the demo's runs every point an image
could see lay within 0.8 of one it observes). The cost then grows with what each image
sees, not with the length of the walk. What the rule can miss: a point in view and unoccluded but farther than that from
everything the image observes (a distant landmark it has no feature on); an image that
observes no point is asked about none. ``neighbourhood_fraction=inf`` projects every point
into every image.

Work is chunked over images (projection per image, then one ray cast per chunk of images);
there is no loop over points or observations.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import pandas as pd
import pycolmap

from semval.cameras import ModelCameras, median_distance
from semval.classes import UNLABELLED_ID
from semval.validation.observations import group_boundary_distance
from semval.validation.occlusion import OccluderScene
from semval.validation.points import point_codes, reliable_votes
from semval.validation.surfaces import majority_points
from semval.validation.validators import LabelEvidence

PixelMaps = Mapping[str, np.ndarray] | Callable[[str], np.ndarray]


@dataclass(frozen=True)
class ReprojectionOptions:
    """The config's thresholds, then the check's fixed constants (not settings)."""

    point_threshold: float  # flag points whose conflict ratio exceeds this
    image_z: float  # robust z-score of an outlier image
    neighbourhood_fraction: float  # cell edge, in median camera-to-point distances, of what an image is asked about
    min_views: int = 2  # points expected in fewer images are not judged
    min_spread: float = 0.05  # floor of the scaled MAD of image scores (clean runs have MAD ~ 0)
    min_image_points: int = 20  # images expected to see fewer points are not judged
    max_skips: int = 2  # own-surface hits skipped per ray, as in the occlusion check
    seen_cell_fraction: float = 0.01  # frame cells, as a share of the image's larger side, of how deep an image saw each group
    seen_radius_fraction: float = 0.05  # how far, as a share of the larger side, an observed point stands for its surface
    seen_depth_margin: float = 0.2  # a point hidden by what an image saw is this share deeper than it (and the tolerance)
    chunk_rays: int = 2_000_000  # rays per cast


@dataclass
class ReprojectionResult:
    points: pd.DataFrame  # point3D_id, label_id, observations, expected, conflicts, conflict_ratio, flagged
    images: pd.DataFrame  # image_id, image_name, expected, conflicts, conflict_score, robust_z, outlier
    drop: np.ndarray  # (observations,) active observations of flagged points
    tolerance: float

    def summary(self) -> dict[str, int | float]:
        """The figures of a ``stage: reprojection`` statistics row."""
        return {
            "flagged_points": int(self.points["flagged"].sum()),
            "observations_removed": int(self.drop.sum()),
            "outlier_images": int(self.images["outlier"].sum()),
            "median_image_score": float(self.images["conflict_score"].median()) if len(self.images) else 0.0,
        }


def _label_map(labels: PixelMaps, name: str) -> np.ndarray:
    return labels[name] if isinstance(labels, Mapping) else labels(name)


CELL_BITS = 21  # bits per axis of a packed cell key (three fit an int64)
NEIGHBOUR_OFFSETS = np.array([(dx << (2 * CELL_BITS)) + (dy << CELL_BITS) + dz
                              for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)], dtype=np.int64)


def _cell_keys(xyz: np.ndarray, origin: np.ndarray, cell: float) -> np.ndarray:
    """One int64 per position: its grid cell, packed, with room for the -1/+1 neighbours.

    Far outliers are clipped into the border cells, which only adds them to more neighbourhoods."""
    coords = np.clip(np.floor((xyz - origin) / cell), 0, 2 ** CELL_BITS - 3).astype(np.int64) + 1
    return (coords[:, 0] << (2 * CELL_BITS)) | (coords[:, 1] << CELL_BITS) | coords[:, 2]


def _image_rows(obs: pd.DataFrame, image_ids: Sequence[int]) -> np.ndarray:
    """Each observation's row in ``image_ids`` (-1: an image not asked about)."""
    return pd.Index(np.asarray(image_ids, dtype=np.int64)).get_indexer(obs["image_id"].to_numpy().astype(np.int64))


def _row_bounds(sorted_rows: np.ndarray, num_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each row's entries start and end in ``sorted_rows`` (ascending row numbers)."""
    rows = np.arange(num_rows)
    return np.searchsorted(sorted_rows, rows, side="left"), np.searchsorted(sorted_rows, rows, side="right")


class PointNeighbourhoods:
    """Per image row: the indices into ``xyz`` of the points in the grid cells next to (or in)
    the cells of the points the image observes (``obs``, every row), so an image is asked only
    about what lies near its view. Built with sorts and searches, no loop over images."""

    def __init__(self, obs: pd.DataFrame, image_ids: Sequence[int], xyz: np.ndarray, cell: float):
        observed = obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)
        origin = observed.min(axis=0) if len(observed) else np.zeros(3)
        point_key = _cell_keys(xyz, origin, cell)
        self.order = np.argsort(point_key, kind="stable")  # points grouped by cell
        cell_key, self.cell_start, self.cell_size = np.unique(point_key[self.order], return_index=True,
                                                              return_counts=True)
        image_row = _image_rows(obs, image_ids)
        known = image_row >= 0
        seen = pd.DataFrame({"row": image_row[known],
                             "key": _cell_keys(observed[known], origin, cell)}).drop_duplicates()
        near = seen["key"].to_numpy()[:, None] + NEIGHBOUR_OFFSETS
        cells = np.searchsorted(cell_key, near)
        occupied = cells < len(cell_key)
        occupied[occupied] = cell_key[cells[occupied]] == near[occupied]
        rows = np.broadcast_to(seen["row"].to_numpy()[:, None], near.shape)
        pairs = pd.DataFrame({"row": rows[occupied], "cell": cells[occupied]}).drop_duplicates()
        pairs = pairs.sort_values("row", kind="stable")
        self.cells = pairs["cell"].to_numpy()
        self.row_start, self.row_end = _row_bounds(pairs["row"].to_numpy(), len(image_ids))

    def __call__(self, row: int) -> np.ndarray:
        cells = self.cells[self.row_start[row]:self.row_end[row]]
        sizes = self.cell_size[cells]
        within = np.arange(sizes.sum()) - np.repeat(np.cumsum(sizes) - sizes, sizes)
        return self.order[np.repeat(self.cell_start[cells], sizes) + within]


class SeenDepths:
    """Per image and class group: how deep the image saw that group in each part of its frame.

    The frame is cut into square cells of ``cell_fraction`` of its larger side. For each
    group, a cell holds the depth of the nearest of the image's observed points (``obs``,
    the active rows) of that group (by their own pixel's label) in it; a cell without one
    takes the depth of the nearest cell with one, up to ``radius_fraction`` of the larger
    side away, and is infinite beyond. A point deeper than that, on a pixel of that group,
    lies behind the surface the image saw there. A pixel of a group the image observed
    nothing of near it (sky) hides nothing, and the points the image observed are seen by it.
    """

    def __init__(self, obs: pd.DataFrame, image_ids: Sequence[int], active: np.ndarray, group_of: np.ndarray,
                 point_ids: np.ndarray, cell_fraction: float, radius_fraction: float):
        image_row = _image_rows(obs, image_ids)
        rows = np.flatnonzero(np.asarray(active, bool) & (image_row >= 0))
        rows = rows[np.argsort(image_row[rows], kind="stable")]
        self.xyz = obs[["X", "Y", "Z"]].to_numpy(dtype=np.float64)[rows]
        self.uv = obs[["x", "y"]].to_numpy(dtype=np.float64)[rows]
        self.group = np.asarray(group_of, dtype=np.int64)[obs["label_id"].to_numpy()[rows]]
        self.point = pd.Index(point_ids).get_indexer(obs["point3D_id"].to_numpy()[rows])  # into point_ids
        self.start, self.end = _row_bounds(image_row[rows], len(image_ids))
        self.cell_fraction, self.radius_fraction = cell_fraction, radius_fraction

    def of_image(self, row: int, image: pycolmap.Image, camera: pycolmap.Camera) -> ImageDepths:
        side = max(camera.width, camera.height)
        cell = max(1.0, self.cell_fraction * side)
        shape = (int(np.ceil(camera.height / cell)), int(np.ceil(camera.width / cell)))
        part = slice(self.start[row], self.end[row])
        groups, layer = np.unique(self.group[part], return_inverse=True)
        grid = np.full((len(groups), *shape), np.inf, dtype=np.float32)
        if len(groups):
            depth = (image.cam_from_world() * self.xyz[part])[:, 2].astype(np.float32)
            ij = ImageDepths.cells(self.uv[part], cell, shape)
            front = depth > 0  # a point behind the camera hides nothing
            np.minimum.at(grid, (layer[front], ij[front, 0], ij[front, 1]), depth[front])
        radius = self.radius_fraction * side / cell
        filled = np.stack([_fill_from_nearest(g, radius) for g in grid]) if len(groups) else grid
        layer_of = np.full(256, -1, dtype=np.int64)
        layer_of[groups] = np.arange(len(groups))
        observed = self.point[part]
        return ImageDepths(filled, layer_of, cell, np.unique(observed[observed >= 0]))


def _fill_from_nearest(grid: np.ndarray, radius: float) -> np.ndarray:
    """Each infinite cell of ``grid`` takes the value of the nearest finite cell within
    ``radius`` cells (Euclidean distance transform with labels), and stays infinite beyond."""
    occupied = np.isfinite(grid)
    if not occupied.any():
        return grid
    distance, nearest = cv2.distanceTransformWithLabels((~occupied).astype(np.uint8), cv2.DIST_L2, 5,
                                                        labelType=cv2.DIST_LABEL_PIXEL)
    value = np.full(int(nearest.max()) + 1, np.inf, dtype=np.float32)
    value[nearest[occupied]] = grid[occupied]
    filled = value[nearest]
    filled[distance > radius] = np.inf
    return filled


@dataclass(frozen=True)
class ImageDepths:
    """One image's nearest observed depth per class group (layer) and frame cell, filled from
    the nearest cell within the radius (:class:`SeenDepths`)."""

    grid: np.ndarray  # (groups, rows, cols) float32
    layer_of: np.ndarray  # (256,) layer of a group id, -1 where the image observed none of it
    cell: float  # cell side, pixels
    observed: np.ndarray  # sorted indices of the points the image observed

    @staticmethod
    def cells(uv: np.ndarray, cell: float, shape: tuple[int, ...]) -> np.ndarray:
        ij = np.floor(uv[:, ::-1] / cell).astype(np.intp)
        return np.clip(ij, 0, np.array(shape[-2:]) - 1)

    def hidden(self, points: np.ndarray, uv: np.ndarray, depth: np.ndarray, group: np.ndarray,
               tolerance: float, margin: float) -> np.ndarray:
        """Which projections of ``points`` (pixels ``uv`` of class group ``group``, at
        ``depth``) lie deeper than ``1 + margin`` times what the image saw of that group
        there, and ``tolerance`` more."""
        layer = self.layer_of[group]
        hidden = np.zeros(len(uv), dtype=bool)
        known = (layer >= 0) & ~np.isin(points, self.observed, kind="table")
        ij = self.cells(uv[known], self.cell, self.grid.shape)
        hidden[known] = depth[known] > self.grid[layer[known], ij[:, 0], ij[:, 1]] * (1 + margin) + tolerance
        return hidden


def robust_z(scores: np.ndarray, min_spread: float) -> np.ndarray:
    """(score - median) / max(1.4826 MAD, min_spread), NaN scores stay NaN."""
    finite = np.isfinite(scores)
    if not finite.any():
        return np.full(len(scores), np.nan)
    median = np.median(scores[finite])
    spread = max(1.4826 * float(np.median(np.abs(scores[finite] - median))), min_spread)
    return (scores - median) / spread


class _ConflictCounts:
    """Expected and conflicting views per point and per image. The rays of several images are
    cast at once against the occluders (chunks of ``options.chunk_rays``), not image by image."""

    def __init__(self, xyz: np.ndarray, num_images: int, scene: OccluderScene | None, tolerance: float,
                 options: ReprojectionOptions):
        self.xyz, self.scene, self.tolerance, self.options = xyz, scene, tolerance, options
        self.point_expected = np.zeros(len(xyz), np.int64)
        self.point_conflicts = np.zeros(len(xyz), np.int64)
        self.image_expected = np.zeros(num_images, np.int64)
        self.image_conflicts = np.zeros(num_images, np.int64)
        self.pending: list[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = []  # image row, points, centre, conflict
        self.pending_rays = 0

    def add(self, row: int, idx: np.ndarray, centre: np.ndarray, conflict: np.ndarray) -> None:
        self.pending.append((row, idx, centre, conflict))
        self.pending_rays += len(idx)
        if self.pending_rays >= self.options.chunk_rays:
            self.flush()

    def flush(self) -> None:
        if not self.pending:
            return
        rows = np.concatenate([np.full(len(p), k, np.int64) for k, p, _, _ in self.pending])
        idx = np.concatenate([p for _, p, _, _ in self.pending])
        conflict = np.concatenate([c for _, _, _, c in self.pending])
        starts = np.concatenate([np.broadcast_to(c, (len(p), 3)) for _, p, c, _ in self.pending])
        visible = np.ones(len(idx), dtype=bool)
        if self.scene is not None:
            visible = ~self.scene.occluded(starts, self.xyz[idx], self.tolerance, self.options.max_skips)
        self.point_expected += np.bincount(idx[visible], minlength=len(self.xyz))
        self.point_conflicts += np.bincount(idx[visible & conflict], minlength=len(self.xyz))
        self.image_expected += np.bincount(rows[visible], minlength=len(self.image_expected))
        self.image_conflicts += np.bincount(rows[visible & conflict], minlength=len(self.image_expected))
        self.pending, self.pending_rays = [], 0


@dataclass(frozen=True)
class _PixelEvidence:
    """Which pixel labels count as evidence: known classes not ignored, compared by class
    group, away from another group's edge (``min_boundary``, a share of the image size)."""

    labels: PixelMaps
    usable: np.ndarray  # (256,) bool per label id
    group_of: np.ndarray  # (256,) class group per label id
    min_boundary: float

    @classmethod
    def of(cls, labels: PixelMaps, num_classes: int, ignore_ids: Collection[int],
           evidence: LabelEvidence | None) -> _PixelEvidence:
        usable = np.ones(256, dtype=bool)
        usable[num_classes:] = False
        usable[[i for i in ignore_ids if 0 <= i < 256]] = False
        partition = evidence.partition if evidence is not None else None
        return cls(labels, usable, partition if partition is not None else np.arange(256, dtype=np.uint8),
                   evidence.min_boundary_distance if evidence is not None else 0.0)

    def in_view(self, image: pycolmap.Image, camera: pycolmap.Camera, xyz: np.ndarray,
                candidates: np.ndarray, seen: ImageDepths, tolerance: float, margin: float
                ) -> tuple[np.ndarray, np.ndarray]:
        """The candidates (indices into ``xyz``) in front of the image and inside its frame on
        a pixel that is evidence, not behind what the image saw of that pixel's group there
        (``seen``, :meth:`ImageDepths.hidden`), and the class group of each one's pixel."""
        cam_xyz = image.cam_from_world() * xyz[candidates]
        front = np.flatnonzero(cam_xyz[:, 2] > 1e-9)
        if len(front) == 0:
            return candidates[:0], np.zeros(0, np.int64)
        uv = np.asarray(camera.img_from_cam(cam_xyz[front], check_cheirality=False)).reshape(-1, 2)
        inside = np.isfinite(uv).all(axis=1)
        inside[inside] = ((uv[inside, 0] >= 0) & (uv[inside, 0] < camera.width)
                          & (uv[inside, 1] >= 0) & (uv[inside, 1] < camera.height))
        idx, uv, depth = candidates[front[inside]], uv[inside], cam_xyz[front[inside], 2]
        if len(idx) == 0:
            return idx, np.zeros(0, np.int64)
        label_map = _label_map(self.labels, image.name)
        if label_map.shape != (camera.height, camera.width):
            raise ValueError(f"label map of {image.name} has shape {label_map.shape}, "
                             f"the image is {camera.width}x{camera.height}")
        row, col = np.floor(uv[:, 1]).astype(np.intp), np.floor(uv[:, 0]).astype(np.intp)
        pixel = label_map[row, col]
        usable = self.usable[pixel]
        if self.min_boundary > 0:
            distance = group_boundary_distance(label_map, self.group_of)[row, col]
            usable &= distance >= self.min_boundary * max(camera.width, camera.height)
        group = self.group_of[pixel].astype(np.int64)
        usable &= ~seen.hidden(idx, uv, depth, group, tolerance, margin)
        return idx[usable], group[usable]


def reprojection_check(
    obs: pd.DataFrame,
    rec: pycolmap.Reconstruction,
    labels: PixelMaps,
    scene: OccluderScene | None,
    tolerance: float,
    options: ReprojectionOptions,
    num_classes: int = UNLABELLED_ID,
    ignore_ids: Collection[int] = (),
    active: np.ndarray | None = None,
    images: Sequence[int] | None = None,
    evidence: LabelEvidence | None = None,
) -> ReprojectionResult:
    """Per-point and per-image conflict tables and the drop mask of flagged points.

    ``labels`` gives the label map of an image name (as for the observation table);
    ``scene`` holds the opaque occluders (None: no occlusion test) and ``tolerance`` (model
    units) is the occlusion check's, so both agree on what an image can see; pixel labels >=
    ``num_classes`` or in ``ignore_ids`` are not evidence either way. ``images`` restricts the
    images projected into (default: all registered). Each image is asked only about the
    points near what it observes (:class:`PointNeighbourhoods`, ``options.neighbourhood_fraction``).
    """
    pixels = _PixelEvidence.of(labels, num_classes, ignore_ids, evidence)
    active_rows = np.ones(len(obs), bool) if active is None else np.asarray(active, bool)
    points = majority_points(obs, active, active_rows & reliable_votes(obs, pixels.min_boundary),
                             evidence.partition if evidence is not None else None)
    judged = points.label_id != UNLABELLED_ID
    xyz, point_label = points.xyz[judged], points.label_id[judged].astype(np.int64)
    image_ids = list(rec.reg_image_ids()) if images is None else list(images)
    scale = median_distance(obs, ModelCameras.of(rec).by_id())
    cell = options.neighbourhood_fraction * scale if scale > 0 else np.inf
    neighbourhood = PointNeighbourhoods(obs, image_ids, xyz, cell)
    seen_depths = SeenDepths(obs, image_ids, active_rows, pixels.group_of, points.point3D_id[judged],
                             options.seen_cell_fraction, options.seen_radius_fraction)

    counts = _ConflictCounts(xyz, len(image_ids), scene, tolerance, options)
    for k, image_id in enumerate(image_ids):
        image = rec.image(image_id)
        camera = rec.camera(image.camera_id)
        idx, group = pixels.in_view(image, camera, xyz, neighbourhood(k), seen_depths.of_image(k, image, camera),
                                    tolerance, options.seen_depth_margin)
        if len(idx):
            counts.add(k, idx, image.projection_center(), group != point_label[idx])
    counts.flush()
    return _result(obs, rec, points.point3D_id[judged], point_label, image_ids, counts, options, active,
                   float(tolerance))


def _result(obs: pd.DataFrame, rec: pycolmap.Reconstruction, point_ids: np.ndarray, point_label: np.ndarray,
            image_ids: list[int], counts: _ConflictCounts, options: ReprojectionOptions, active: np.ndarray | None,
            tolerance: float) -> ReprojectionResult:
    """The point and image tables of the counts, with their flags, and the drop mask."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(counts.point_expected > 0, counts.point_conflicts / counts.point_expected, np.nan)
        score = np.where(counts.image_expected > 0, counts.image_conflicts / counts.image_expected, np.nan)
    point_flag = (counts.point_expected >= options.min_views) & (ratio > options.point_threshold)
    judged_image = counts.image_expected >= options.min_image_points
    z = robust_z(np.where(judged_image, score, np.nan), options.min_spread)
    outlier = judged_image & (np.nan_to_num(z, nan=-np.inf) > options.image_z)

    observations = np.bincount(point_codes(obs)[0],
                               weights=None if active is None else np.asarray(active, float))
    obs_count = pd.Series(observations, index=pd.unique(obs["point3D_id"].to_numpy()))
    point_table = pd.DataFrame({
        "point3D_id": point_ids,
        "label_id": point_label.astype(np.uint8),
        "observations": obs_count.reindex(point_ids).to_numpy().astype(np.int64),
        "expected": counts.point_expected, "conflicts": counts.point_conflicts,
        "conflict_ratio": ratio, "flagged": point_flag,
    })
    image_table = pd.DataFrame({
        "image_id": np.asarray(image_ids, dtype=np.int64),
        "image_name": [rec.image(i).name for i in image_ids],
        "expected": counts.image_expected, "conflicts": counts.image_conflicts,
        "conflict_score": score, "robust_z": z, "outlier": outlier,
    })
    drop = np.isin(obs["point3D_id"].to_numpy(), point_ids[point_flag])
    if active is not None:
        drop &= np.asarray(active, dtype=bool)
    return ReprojectionResult(point_table, image_table, drop, tolerance)
