"""Camera error against ground truth after a robust similarity alignment."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
import pycolmap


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


def camera_poses(rec: pycolmap.Reconstruction) -> pd.DataFrame:
    """Name, centre and world-from-camera rotation of every registered image."""
    rows = []
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        pose = image.cam_from_world()
        rows.append((image.name, image.projection_center(), pose.rotation.matrix()))
    frame = pd.DataFrame(rows, columns=["image_name", "centre", "cam_from_world_R"])
    return frame.set_index("image_name")


def scene_extent(centres: np.ndarray) -> float:
    """Diagonal of the camera centres' bounding box (the unit of relative thresholds)."""
    if len(centres) < 2:
        return 0.0
    return float(np.linalg.norm(centres.max(axis=0) - centres.min(axis=0)))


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


def camera_errors(rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction,
                  threshold_fraction: float) -> tuple[pd.DataFrame, dict]:
    """Per-image centre and rotation error of ``rec`` against ``gt``, and their summary.

    The threshold (for RANSAC inliers and the "within" fraction) is ``threshold_fraction`` of
    the GT camera extent. Images of the GT missing from ``rec`` count as not within.
    """
    run = camera_poses(rec)
    truth = camera_poses(gt)
    common = run.index.intersection(truth.index)
    gt_centres = np.stack(truth["centre"].to_numpy()) if len(truth) else np.zeros((0, 3))
    threshold = threshold_fraction * scene_extent(gt_centres)
    summary = {"gt_images": len(truth), "common_images": len(common), "threshold": threshold}
    if len(common) < 3 or threshold <= 0:
        summary.update(median_centre_error=np.nan, max_centre_error=np.nan,
                       median_rotation_error_deg=np.nan, fraction_within=0.0, aligned_inliers=0)
        return pd.DataFrame(columns=["image_name", "centre_error", "rotation_error_deg"]), summary
    src = np.stack(run.loc[common, "centre"].to_numpy())
    tgt = np.stack(truth.loc[common, "centre"].to_numpy())
    alignment = align_to(src, tgt, threshold)
    if alignment is None:
        summary.update(median_centre_error=np.nan, max_centre_error=np.nan,
                       median_rotation_error_deg=np.nan, fraction_within=0.0, aligned_inliers=0)
        return pd.DataFrame(columns=["image_name", "centre_error", "rotation_error_deg"]), summary
    centre_error = np.linalg.norm(alignment.apply(src) - tgt, axis=1)
    r_run = np.stack(run.loc[common, "cam_from_world_R"].to_numpy()) @ alignment.rotation.T
    r_gt = np.stack(truth.loc[common, "cam_from_world_R"].to_numpy())
    rotation_error = [pycolmap.Rotation3d(g).angle_to(pycolmap.Rotation3d(r)) for g, r in zip(r_gt, r_run)]
    per_image = pd.DataFrame({"image_name": common, "centre_error": centre_error,
                              "rotation_error_deg": np.degrees(rotation_error)})
    summary.update(
        median_centre_error=float(np.median(centre_error)),
        max_centre_error=float(centre_error.max()),
        median_rotation_error_deg=float(per_image["rotation_error_deg"].median()),
        fraction_within=float((centre_error < threshold).sum() / len(truth)),
        aligned_inliers=alignment.inliers,
    )
    return per_image, summary
