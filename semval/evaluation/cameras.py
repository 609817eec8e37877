"""Camera error against ground truth after a robust similarity alignment."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pycolmap

from semval.cameras import ModelCameras
from semval.scale import box_diagonal

XYZ = ("x", "y", "z")


@dataclass
class Alignment:
    """gt_from_run similarity, its inliers, and the distance threshold used."""

    scale: float
    rotation: np.ndarray  # 3x3
    translation: np.ndarray  # 3
    threshold: float
    inliers: int

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * points @ self.rotation.T + self.translation

    def to_json(self) -> dict:
        """Plain lists and numbers (registration.json's ``gt_alignment``)."""
        return {"scale": self.scale, "rotation": np.asarray(self.rotation).tolist(),
                "translation": np.asarray(self.translation).tolist(), "inliers": int(self.inliers),
                "threshold": float(self.threshold)}

    @classmethod
    def from_json(cls, record: dict) -> Alignment:
        return cls(float(record["scale"]), np.asarray(record["rotation"], dtype=float),
                   np.asarray(record["translation"], dtype=float), float(record["threshold"]),
                   int(record["inliers"]))


def align_to(src: np.ndarray, tgt: np.ndarray, threshold: float, seed: int = 0) -> Alignment | None:
    """LO-RANSAC similarity tgt_from_src over corresponding centres (robust to bad images)."""
    if len(src) < 3:
        return None
    options = pycolmap.RANSACOptions()
    options.max_error = threshold
    options.random_seed = seed
    sim = pycolmap.estimate_sim3d_robust(src, tgt, options)
    if sim is None:
        return None
    if isinstance(sim, dict):  # some pycolmap builds return {"tgt_from_src": Sim3d, ...}
        sim = sim["tgt_from_src"]
    matrix = np.asarray(sim.matrix())
    scale = float(sim.scale)
    alignment = Alignment(scale, matrix[:, :3] / scale, matrix[:, 3], threshold, 0)
    alignment.inliers = int((np.linalg.norm(alignment.apply(src) - tgt, axis=1) < threshold).sum())
    return alignment


def _collinear(centres: np.ndarray, ratio: float = 0.05) -> bool:
    """Centres spread along one line (a street walked sideways): the second principal extent
    under ``ratio`` of the first."""
    spread = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    return len(spread) > 1 and spread[1] < ratio * spread[0]


def gt_alignment(run: pd.DataFrame, truth: pd.DataFrame, threshold: float) -> Alignment | None:
    """gt_from_run over the images' centres (``ModelCameras.table`` rows of the same images). Centres
    on a line leave the rotation about it free (the similarity cannot be estimated), so there
    the points four thresholds ahead of each camera along its optical axis are added, at the
    run's scale (the median ratio of each camera's distance to its nearest GT neighbour, in
    the run and in GT: a fold moves whole stretches, not neighbours): the viewing directions
    fix that rotation."""
    src, tgt = np.stack(run["centre"].to_numpy()), np.stack(truth["centre"].to_numpy())
    if not _collinear(tgt):
        return align_to(src, tgt, threshold)
    gt_distance = np.linalg.norm(tgt[:, None] - tgt[None], axis=2)
    np.fill_diagonal(gt_distance, np.inf)
    nearest = np.argmin(gt_distance, axis=1)
    ratio = np.linalg.norm(src - src[nearest], axis=1) / np.maximum(gt_distance[np.arange(len(tgt)), nearest], 1e-12)
    ahead = 4 * threshold
    src_views = src + ahead * float(np.median(ratio)) * np.stack(run["view"].to_numpy())
    tgt_views = tgt + ahead * np.stack(truth["view"].to_numpy())
    alignment = align_to(np.concatenate([src, src_views]), np.concatenate([tgt, tgt_views]), threshold)
    if alignment is not None:
        alignment.inliers = int((np.linalg.norm(alignment.apply(src) - tgt, axis=1) < threshold).sum())
    return alignment


def _stacked(poses: pd.DataFrame, column: str, names: pd.Index) -> np.ndarray:
    """(len(names), 3) of ``column``, NaN rows for names ``poses`` lacks."""
    out = np.full((len(names), 3), np.nan)
    present = names.isin(poses.index)
    if present.any():
        out[present] = np.stack(poses.loc[names[present], column].to_numpy())
    return out


def _columns(prefix: str, values: np.ndarray) -> dict[str, np.ndarray]:
    return {f"{prefix}{axis}": values[:, k] for k, axis in enumerate(XYZ)}


def camera_errors(rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction,
                  threshold_fraction: float, anchor: list[str] | None = None) -> tuple[pd.DataFrame, dict]:
    """Per-image centre and rotation error of ``rec`` against ``gt``, and their summary.

    One row per image of the GT or the run: ``centre_error`` and ``rotation_error_deg``
    (images in both, after the alignment), the run's centre and viewing direction in the GT
    frame (``aligned_x..z``, ``aligned_view_x..z``: every registered image of the run) and the
    GT camera's (``gt_centre_x..z``, ``gt_view_x..z``: every GT image), NaN where unknown.
    The threshold (for RANSAC inliers and the "within" count) is ``threshold_fraction`` of
    the GT camera extent; GT images missing from ``rec`` count as not within. The summary
    holds the ``alignment`` (gt_from_run, None when it failed) so that the run's 3D points can
    be mapped into the GT frame with the very similarity the errors were measured after.
    ``anchor``: the images the alignment is estimated from (default: every image in both), for
    a reference model whose other images are expected to differ (a repair's moved groups).
    """
    run = ModelCameras.of(rec).table()
    truth = ModelCameras.of(gt).table()
    common = run.index.intersection(truth.index)
    names = truth.index.union(run.index)
    gt_centres = _stacked(truth, "centre", names)
    threshold = threshold_fraction * box_diagonal(gt_centres[names.isin(truth.index)])
    per_image = pd.DataFrame({"image_name": names, "centre_error": np.nan, "rotation_error_deg": np.nan,
                              **_columns("aligned_", np.full((len(names), 3), np.nan)),
                              **_columns("aligned_view_", np.full((len(names), 3), np.nan)),
                              **_columns("gt_centre_", gt_centres),
                              **_columns("gt_view_", _stacked(truth, "view", names)),
                              **_columns("gt_up_", _stacked(truth, "up", names))})
    summary = {"images": len(truth), "common_images": len(common), "threshold": threshold,
               "images_within": 0, "fraction_within": 0.0, "aligned_inliers": 0, "alignment": None,
               **dict.fromkeys(("median_centre_error", "p90_centre_error", "max_centre_error",
                                "median_rotation_error_deg", "p90_rotation_error_deg",
                                "max_rotation_error_deg"), np.nan)}
    alignment = None
    fixed = common if anchor is None else common.intersection(pd.Index(anchor))
    if len(fixed) >= 3 and threshold > 0:
        alignment = gt_alignment(run.loc[fixed], truth.loc[fixed], threshold)
    if alignment is None:
        return per_image, summary
    in_run = names.isin(run.index)
    aligned = alignment.apply(_stacked(run, "centre", names[in_run]))
    per_image.loc[in_run, [f"aligned_{a}" for a in XYZ]] = aligned
    per_image.loc[in_run, [f"aligned_view_{a}" for a in XYZ]] = \
        _stacked(run, "view", names[in_run]) @ alignment.rotation.T
    both = names.isin(common)
    centre_error = np.linalg.norm(aligned[both[in_run]] - gt_centres[both], axis=1)
    # cam_from_gt_world of the run's camera: cam_from_run_world composed with run_from_gt's rotation
    r_run = np.stack(run.loc[names[both], "cam_from_world_R"].to_numpy()) @ alignment.rotation.T
    r_gt = np.stack(truth.loc[names[both], "cam_from_world_R"].to_numpy())
    rotation_error = np.degrees([pycolmap.Rotation3d(g).angle_to(pycolmap.Rotation3d(r))
                                 for g, r in zip(r_gt, r_run)])
    per_image.loc[both, "centre_error"] = centre_error
    per_image.loc[both, "rotation_error_deg"] = rotation_error
    within = int((centre_error < threshold).sum())
    summary.update(
        median_centre_error=float(np.median(centre_error)),
        p90_centre_error=float(np.percentile(centre_error, 90)),
        max_centre_error=float(centre_error.max()),
        median_rotation_error_deg=float(np.median(rotation_error)),
        p90_rotation_error_deg=float(np.percentile(rotation_error, 90)),
        max_rotation_error_deg=float(rotation_error.max()),
        images_within=within,
        fraction_within=within / len(truth),
        aligned_inliers=alignment.inliers,
        alignment=alignment,
    )
    return per_image, summary
