"""Per-run statistics rows, equal to COLMAP's model_analyzer summary of a Reconstruction."""
from __future__ import annotations

import pandas as pd
import pycolmap

from semval.stages import STAGE_NAMES

# Column order of every statistics table (a public contract: users' scripts read these).
COLUMNS: tuple[str, ...] = (
    "scene", "run", "mapper", "seed", "stage", "status", "cameras", "images",
    "registered_images", "points", "observations", "mean_track_length",
    "mean_observations_per_image", "mean_reprojection_error", "points_removed",
    "observations_removed",
)


def model_statistics(rec: pycolmap.Reconstruction) -> dict[str, float | int]:
    """The model_analyzer figures of ``rec`` (zeros for an empty model)."""
    return {
        "cameras": int(rec.num_cameras()),
        "images": int(rec.num_images()),
        "registered_images": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()) if rec.num_points3D() else 0.0,
        "mean_observations_per_image": (
            float(rec.compute_mean_observations_per_reg_image()) if rec.num_reg_images() else 0.0
        ),
        "mean_reprojection_error": (
            float(rec.compute_mean_reprojection_error()) if rec.num_points3D() else 0.0
        ),
    }


def statistics_row(
    rec: pycolmap.Reconstruction | None,
    *,
    scene: str,
    run: str,
    mapper: str,
    seed: int,
    stage: str,
    status: str = "ok",
    reference: pycolmap.Reconstruction | None = None,
    **extra,
) -> dict:
    """One statistics row; ``reference`` (the raw model) gives points/observations removed."""
    figures = model_statistics(rec) if rec is not None else model_statistics(pycolmap.Reconstruction())
    removed_points = removed_obs = 0
    if reference is not None and rec is not None:
        removed_points = int(reference.num_points3D()) - figures["points"]
        removed_obs = int(reference.compute_num_observations()) - figures["observations"]
    row = {
        "scene": scene, "run": run, "mapper": mapper, "seed": int(seed), "stage": stage,
        "status": status, **figures,
        "points_removed": removed_points, "observations_removed": removed_obs,
    }
    row.update(extra)
    return row


def stage_categories(stages) -> pd.Categorical:
    """``stages`` as an ordered Categorical in report order (semval.stages, then any other stage by
    name), so sorting and Parquet readers keep the report's order, not the alphabet's."""
    values = pd.Series(stages, dtype=object)
    others = sorted(set(values.dropna()) - set(STAGE_NAMES))
    return pd.Categorical(values, categories=[*STAGE_NAMES, *others], ordered=True)


def rows_to_frame(rows: list[dict]) -> pd.DataFrame:
    """A statistics DataFrame with the contract columns first, extra columns after; ``stage``
    ordered by :func:`stage_categories`, ``reason`` a string on every row ("" when there is
    nothing to say)."""
    frame = pd.DataFrame(rows)
    extra = [c for c in frame.columns if c not in COLUMNS]
    frame = frame.reindex(columns=[*COLUMNS, *extra])
    frame["stage"] = stage_categories(frame["stage"])
    if "reason" in frame:
        frame["reason"] = frame["reason"].fillna("").astype(str)
    return frame
