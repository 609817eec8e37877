"""Scoring a run against ground truth: GT-erroneous tracks and the validators' precision/recall.

**GT-erroneous points.** Every 3D point's track (its observations' keypoints in the run) is
triangulated with the *GT* cameras (GT poses and GT intrinsics; the run is not aligned to
GT first, its own poses and intrinsics are not used). Keypoints are matched to GT images by
image name and rescaled by GT size / run size when the GT camera has another resolution.
Triangulation is a linear multi-view DLT on undistorted, normalised GT image coordinates,
vectorised over all points at once (each observation adds its two DLT rows' outer products
to its point's 4x4 normal matrix; one batched ``eigh`` solves every point). A point is
**erroneous** when the triangulation fails (point at infinity, or behind a GT camera of
its track) or when its maximum reprojection error in the GT images exceeds
``max_error`` (4 px by default). Points with fewer than two observations in GT images
cannot be judged: ``gt_evaluable`` is False and they are left out of every fraction.

**Per point.** The raw model's verdict, one row per point (``GT_POINT_COLUMNS``), is
``gt_points.parquet``; ``points_all.ply`` carries it as ``gt_erroneous``.

**Per stage.** The fraction of erroneous points among the points of each stage's model
(raw, consistent, static, unoccluded / reprojection when present, validated), re-triangulated
from the observations the stage keeps (its ``drop_{stage}`` flag plus COLMAP's minimum track
length of two, :func:`semval.validation.points.effective_drop`).

**Per validator.** Its flagged points are the points with at least one observation dropped
by its ``drop_{stage}`` mask on the raw model (``combined`` = ``validated``); precision,
recall and F1 are measured against the raw GT-erroneous points (evaluable points only).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.evaluation.files import ScoreFiles
from semval.evaluation.options import EvaluationOptions
from semval.io import write_table
from semval.stages import BY_NAME, in_report_order
from semval.validation.points import effective_drop, flagged_points, point_codes

# The run's camera errors against GT (semval.evaluation.camera_errors), one value per run:
# gt_X is the summary's X. gt_threshold is the centre error (m, GT frame) an image must stay
# below to count as within; gt_fraction_within = gt_images_within / gt_images (GT images).
CAMERA_ERROR_COLUMNS: tuple[str, ...] = (
    "gt_median_centre_error", "gt_max_centre_error", "gt_median_rotation_error_deg",
    "gt_fraction_within", "gt_threshold", "gt_images", "gt_images_within", "gt_p90_centre_error",
    "gt_p90_rotation_error_deg", "gt_max_rotation_error_deg",
)

SCORING_COLUMNS: tuple[str, ...] = (
    "scene", "run", "stage", "validator", "points", "gt_evaluable_points", "gt_erroneous_points",
    "gt_erroneous_fraction", "flagged_points", "true_positives", "precision", "recall", "f1",
    "gt_correct_removed_points", "gt_correct_removed_fraction", *CAMERA_ERROR_COLUMNS,
)

# gt_points.parquet: the raw model's per-point GT verdict (gt_point_errors).
GT_POINT_COLUMNS: tuple[str, ...] = (
    "point3D_id", "gt_observations", "gt_evaluable", "gt_max_error", "gt_erroneous",
)

# Columns of the scoring table that belong in the statistics rows (per run and stage).
STATISTICS_COLUMNS: tuple[str, ...] = (
    "gt_erroneous_points", "gt_erroneous_fraction", "precision", "recall", "f1",
    "gt_correct_removed_points", "gt_correct_removed_fraction",
)


def _gt_cameras(gt: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, pycolmap.Camera]]:
    """GT image name -> (cam_from_world 3x4, camera)."""
    out = {}
    for image in gt.images.values():
        if not image.has_pose:
            continue
        out[image.name] = (np.asarray(image.cam_from_world().matrix()), gt.cameras[image.camera_id])
    return out


def run_image_sizes(rec: pycolmap.Reconstruction | None) -> dict[str, tuple[int, int]]:
    """Run image name -> (width, height) of its camera."""
    if rec is None:
        return {}
    return {im.name: (rec.cameras[im.camera_id].width, rec.cameras[im.camera_id].height)
            for im in rec.images.values()}


@dataclass
class _GTViews:
    """A run's observations in GT images, grouped by image (``rows_of``): the keypoints at
    the GT camera's resolution (``xy``), undistorted by it (``normalised``), and each image's
    GT projection."""

    point_codes: np.ndarray  # (obs,) index into point_ids
    point_ids: np.ndarray
    image_codes: np.ndarray  # (obs,) index into image_names
    image_names: np.ndarray
    xy: np.ndarray
    normalised: np.ndarray
    projections: np.ndarray  # (images, 3, 4) GT cam_from_world
    order: np.ndarray
    bounds: np.ndarray

    def rows_of(self, k: int) -> np.ndarray:
        return self.order[self.bounds[k]:self.bounds[k + 1]]


def _gt_views(obs: pd.DataFrame, cams: dict[str, tuple[np.ndarray, pycolmap.Camera]],
              image_sizes: dict[str, tuple[int, int]] | None) -> _GTViews:
    sub = obs.loc[pd.Index(obs["image_name"].to_numpy()).isin(list(cams)), ["point3D_id", "image_name", "x", "y"]]
    xy = sub[["x", "y"]].to_numpy(dtype=np.float64).copy()
    pts_codes, pts_ids = point_codes(sub)
    img_codes, img_names = pd.factorize(sub["image_name"].to_numpy(), sort=False)
    order = np.argsort(img_codes, kind="stable")
    views = _GTViews(pts_codes, pts_ids, img_codes, img_names, xy, np.zeros((len(sub), 2)),
                     np.zeros((len(img_names), 3, 4)), order,
                     np.searchsorted(img_codes[order], np.arange(len(img_names) + 1)))
    # One Python step per image (not per point): rescale, undistort with the GT camera.
    for k, name in enumerate(img_names):
        rows = views.rows_of(k)
        matrix, camera = cams[name]
        views.projections[k] = matrix
        if image_sizes and name in image_sizes:
            w, h = image_sizes[name]
            if w and h and (w, h) != (camera.width, camera.height):
                xy[rows] *= [camera.width / w, camera.height / h]
        views.normalised[rows] = camera.cam_from_img(xy[rows])
    return views


def _conditioning(cams: dict[str, tuple[np.ndarray, pycolmap.Camera]]) -> np.ndarray:
    """world_from_norm: a frame centred and scaled by every GT camera (the linear
    triangulation's conditioning). It is the same for every subset of a run's observations, so
    a track triangulates to the same point in every stage that keeps all of it."""
    centres = np.stack([-P[:, :3].T @ P[:, 3] for _, (P, _) in sorted(cams.items())]) if cams else np.zeros((1, 3))
    centre = centres.mean(axis=0)
    scale = max(float(np.linalg.norm(centres - centre, axis=1).max()), 1e-9)
    world_from_norm = np.eye(4)
    world_from_norm[:3, :3] *= scale
    world_from_norm[:3, 3] = centre
    return world_from_norm


def _triangulated(views: _GTViews, P: np.ndarray, evaluable: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every evaluable track's linear (DLT) triangulation in the frame of ``P`` (per
    observation), and whether it is finite."""
    n = len(views.point_ids)
    rows1 = views.normalised[:, :1] * P[:, 2] - P[:, 0]
    rows2 = views.normalised[:, 1:] * P[:, 2] - P[:, 1]
    outer = (rows1[:, :, None] * rows1[:, None, :] + rows2[:, :, None] * rows2[:, None, :]).reshape(-1, 16)
    normal = np.stack([np.bincount(views.point_codes, weights=outer[:, k], minlength=n) for k in range(16)],
                      axis=1).reshape(-1, 4, 4)
    _, vectors = np.linalg.eigh(normal[evaluable])
    homog = np.zeros((n, 4))
    homog[evaluable] = vectors[:, :, 0]
    w = homog[:, 3]
    finite = evaluable & (np.abs(w) > 1e-12 * np.linalg.norm(homog, axis=1).clip(1e-300))
    X = np.zeros((n, 3))
    X[finite] = homog[finite, :3] / w[finite, None]
    return X, finite


def _max_errors(views: _GTViews, cams: dict[str, tuple[np.ndarray, pycolmap.Camera]], P: np.ndarray,
                X: np.ndarray, finite: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Per track, the largest GT reprojection error (px) of its points ``X``; inf where the
    triangulation is not finite or a point lies behind a camera."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], axis=1)
    cam_pts = np.einsum("nij,nj->ni", P, Xh[views.point_codes])  # in cam frame (scale-free rows)
    depth_ok = cam_pts[:, 2] > 1e-9
    err = np.full(len(views.point_codes), np.inf)
    for k, name in enumerate(views.image_names):
        rows = views.rows_of(k)
        rows = rows[depth_ok[rows] & finite[views.point_codes[rows]]]
        if len(rows):
            _, camera = cams[name]
            projected = camera.img_from_cam(cam_pts[rows], check_cheirality=False)
            err[rows] = np.linalg.norm(projected - views.xy[rows], axis=1)
    by_point = np.argsort(views.point_codes, kind="stable")
    starts = np.searchsorted(views.point_codes[by_point], np.arange(len(views.point_ids)))
    per_point = np.full(len(views.point_ids), -np.inf)
    present = counts > 0
    per_point[present] = np.maximum.reduceat(err[by_point], starts[present])
    return np.where(finite, per_point, np.inf)


def gt_point_errors(obs: pd.DataFrame, gt: pycolmap.Reconstruction, max_error: float,
                    image_sizes: dict[str, tuple[int, int]] | None = None) -> pd.DataFrame:
    """Per point of ``obs`` (columns point3D_id, image_name, x, y): GT triangulation verdict.

    Returns a frame indexed by point3D_id with ``gt_observations`` (observations in GT
    images), ``gt_evaluable``, ``gt_max_error`` (px, inf when triangulation failed) and
    ``gt_erroneous``. ``image_sizes`` (run image name -> width, height) rescales keypoints
    to the GT camera's resolution when they differ.
    """
    cams = _gt_cameras(gt)
    views = _gt_views(obs, cams, image_sizes)
    P = (views.projections @ _conditioning(cams))[views.image_codes]  # (obs, 3, 4)
    counts = np.bincount(views.point_codes, minlength=len(views.point_ids))
    evaluable = counts >= 2
    max_err = np.full(len(views.point_ids), np.inf)
    if evaluable.any():
        X, finite = _triangulated(views, P, evaluable)
        max_err = _max_errors(views, cams, P, X, finite, counts)
    verdict = pd.DataFrame({"gt_observations": counts, "gt_evaluable": evaluable,
                            "gt_max_error": max_err}, index=pd.Index(views.point_ids, name="point3D_id"))
    verdict = verdict.reindex(pd.Index(pd.unique(obs["point3D_id"].to_numpy()), name="point3D_id"))
    verdict["gt_observations"] = verdict["gt_observations"].fillna(0).astype(int)
    verdict["gt_evaluable"] = verdict["gt_evaluable"].fillna(False).astype(bool)
    verdict["gt_max_error"] = verdict["gt_max_error"].fillna(np.inf)
    verdict["gt_erroneous"] = verdict["gt_evaluable"] & ~(verdict["gt_max_error"] <= max_error)
    return verdict


def precision_recall(flagged: np.ndarray, erroneous: np.ndarray) -> dict[str, float | int]:
    """Precision, recall and F1 of boolean ``flagged`` against boolean ``erroneous``.

    An empty denominator gives NaN (no flagged points: precision undefined; no erroneous
    points: recall undefined).
    """
    flagged = np.asarray(flagged, dtype=bool)
    erroneous = np.asarray(erroneous, dtype=bool)
    tp = int((flagged & erroneous).sum())
    n_flag, n_err = int(flagged.sum()), int(erroneous.sum())
    precision = tp / n_flag if n_flag else np.nan
    recall = tp / n_err if n_err else np.nan
    f1 = (2 * precision * recall / (precision + recall)
          if n_flag and n_err and (precision + recall) > 0 else (0.0 if n_flag and n_err else np.nan))
    return {"flagged_points": n_flag, "true_positives": tp, "precision": precision,
            "recall": recall, "f1": f1}


def drop_stages(obs: pd.DataFrame) -> list[str]:
    """The stages with a ``drop_{stage}`` column, in report order."""
    return in_report_order(c[len("drop_"):] for c in obs.columns if c.startswith("drop_"))


def score_observations(obs: pd.DataFrame, gt: pycolmap.Reconstruction, max_error: float,
                       image_sizes: dict[str, tuple[int, int]] | None = None,
                       raw: pd.DataFrame | None = None) -> pd.DataFrame:
    """One row per stage (raw first): erroneous fraction, and the validator's precision/recall.
    ``raw``: the raw model's :func:`gt_point_errors` when the caller has it already."""
    if raw is None:
        raw = gt_point_errors(obs, gt, max_error, image_sizes)
    rows = [_stage_row("raw", None, raw)]
    codes, ids = point_codes(obs)
    truth = raw.reindex(ids)
    evaluable = truth["gt_evaluable"].to_numpy()
    erroneous = truth["gt_erroneous"].to_numpy()
    observations = np.bincount(codes, minlength=len(ids))
    for stage in drop_stages(obs):
        drop = obs[f"drop_{stage}"].to_numpy(dtype=bool)
        kept = ~effective_drop(obs, drop) if len(obs) else drop
        verdict = _kept_verdict(obs, kept, codes, observations, raw, gt, max_error, image_sizes)
        flagged = flagged_points(codes, drop, len(ids))
        row = _stage_row(stage, BY_NAME[stage].validator if stage in BY_NAME else stage, verdict)
        row.update(precision_recall(flagged[evaluable], erroneous[evaluable]))
        # On a correct model every removed point is a good point lost: the validators' cost.
        removed = np.bincount(codes[kept], minlength=len(ids)) == 0
        correct = evaluable & ~erroneous
        row["gt_correct_removed_points"] = int((removed & correct).sum())
        row["gt_correct_removed_fraction"] = row["gt_correct_removed_points"] / correct.sum() if correct.any() else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def _kept_verdict(obs: pd.DataFrame, kept: np.ndarray, codes: np.ndarray, observations: np.ndarray,
                  raw: pd.DataFrame, gt: pycolmap.Reconstruction, max_error: float,
                  image_sizes: dict[str, tuple[int, int]] | None) -> pd.DataFrame:
    """:func:`gt_point_errors` of the observations ``kept``: a point that keeps all its
    observations keeps its raw row (the same track in the same frame), and only the points
    that lost some are triangulated again."""
    if not kept.any():
        return raw.iloc[:0]
    left = np.bincount(codes[kept], minlength=len(observations))
    changed = (left > 0) & (left < observations)
    again = gt_point_errors(obs[kept & changed[codes]], gt, max_error, image_sizes) if changed.any() else raw.iloc[:0]
    whole = raw.reindex(pd.unique(obs.loc[kept & ~changed[codes], "point3D_id"].to_numpy()))
    order = pd.Index(pd.unique(obs.loc[kept, "point3D_id"].to_numpy()), name="point3D_id")
    return pd.concat([whole, again]).reindex(order)


def _stage_row(stage: str, validator: str | None, verdict: pd.DataFrame) -> dict:
    evaluable = int(verdict["gt_evaluable"].sum())
    wrong = int(verdict["gt_erroneous"].sum())
    return {"stage": stage, "validator": validator, "points": len(verdict),
            "gt_evaluable_points": evaluable, "gt_erroneous_points": wrong,
            "gt_erroneous_fraction": wrong / evaluable if evaluable else np.nan}


def score_run(files: ScoreFiles, options: EvaluationOptions) -> pd.DataFrame:
    """The score_run stage: camera errors (semval.evaluation.cameras) and the per-stage scoring
    table; with ``files.points`` also the raw model's per-point verdict (``GT_POINT_COLUMNS``,
    one row per point, none for a failed run)."""
    from semval.evaluation.cameras import camera_errors
    from semval.evaluation.ground_truth import check_common_images, load_ground_truth
    from semval.sfm.mapping import load_model

    scene, run = files.scene, files.run
    gt = load_ground_truth(files.ground_truth)
    rec = load_model(files.model)
    if rec is not None:
        check_common_images(gt, [image.name for image in rec.images.values()], Path(files.ground_truth))
    obs = pd.read_parquet(files.observations)
    if rec is None or obs.empty:
        frame = pd.DataFrame([{"stage": "raw", "points": 0, "gt_evaluable_points": 0,
                               "gt_erroneous_points": 0, "gt_erroneous_fraction": np.nan}])
        points = pd.DataFrame({"point3D_id": np.zeros(0, np.int64), "gt_observations": np.zeros(0, np.int64),
                               "gt_evaluable": np.zeros(0, bool), "gt_max_error": np.zeros(0),
                               "gt_erroneous": np.zeros(0, bool)})
        summary = {}
    else:
        sizes = run_image_sizes(rec)
        raw_points = gt_point_errors(obs, gt, options.max_reprojection_error, sizes)
        frame = score_observations(obs, gt, options.max_reprojection_error, sizes, raw=raw_points)
        points = raw_points.sort_index().reset_index()
        summary = camera_errors(rec, gt, options.threshold_fraction)[1]
    frame.insert(0, "scene", scene)
    frame.insert(1, "run", run)
    for column in CAMERA_ERROR_COLUMNS:
        frame[column] = summary.get(column.removeprefix("gt_"), np.nan)
    frame = frame.reindex(columns=list(SCORING_COLUMNS))
    write_table(frame, files.output)
    if files.points is not None:
        write_table(points[list(GT_POINT_COLUMNS)], files.points)
    raw = frame.iloc[0]
    logger.info(f"{scene}/{run}: {raw.gt_erroneous_points} of {raw.gt_evaluable_points} points "
                f"GT-erroneous ({raw.gt_erroneous_fraction:.3f}); "
                + ", ".join(f"{r.validator} P={r.precision:.2f} R={r.recall:.2f}"
                            for r in frame.iloc[1:].itertuples()))
    return frame


def camera_error_columns(scoring: pd.DataFrame | Path) -> dict[str, float | int]:
    """The run's GT camera errors (the raw statistics row's gt_* columns), computed once here;
    the image counts stay integers."""
    frame = pd.read_parquet(scoring) if not isinstance(scoring, pd.DataFrame) else scoring
    raw = frame[frame["stage"] == "raw"]
    return {c: raw[c].iloc[0].item() for c in CAMERA_ERROR_COLUMNS} if len(raw) else {}


def statistics_extra(scoring: pd.DataFrame | Path) -> dict[str, dict]:
    """Stage -> the scoring columns to add to that stage's statistics row (for the lead's
    ``run_statistics``: ``row.update(statistics_extra(path).get(row["stage"], {}))``)."""
    frame = pd.read_parquet(scoring) if not isinstance(scoring, pd.DataFrame) else scoring
    cols = [c for c in STATISTICS_COLUMNS if c in frame.columns]
    return {r["stage"]: {c: r[c] for c in cols} for r in frame.to_dict("records")}
