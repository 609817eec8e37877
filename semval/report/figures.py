"""The report's figures (matplotlib, Agg backend), each returned as a Figure and saved as PNG.

* **Top-down view** of a run, raw vs validated: 3D points projected onto the ground plane.
  The up axis is estimated from the cameras, not from PCA of the points: COLMAP's camera
  y axis points down in the image, so for mostly upright photos ``up = -mean(R_i^T e_y)``
  over the registered images (works for a ring of cameras and for a straight street alike,
  where PCA of the centres would be ambiguous). The plot's x axis is the main direction
  (first principal axis) of the camera centres in the ground plane, its y axis completes a
  right-handed frame. Points are coloured by their majority label (Cityscapes palette when
  the labels are Cityscapes'), points the validators remove are red in the validated panel;
  camera centres are black. Axis limits are the 1st-99th percentiles (a few far points
  would squash the plot).
* **Match matrix**: inlier matches of every verified image pair of the scene's database
  (images ordered by name), log colour scale. The database is read from a temporary copy
  (COLMAP writes to any database it opens).
* **Class histogram**: mean pixel fraction of every class over the scene's images.
* **Precision / recall** bars per validator and run (from the scoring tables).
* **Run variability** heatmap: median relative centre error of each pair of runs.
"""

from __future__ import annotations

import io
import shutil
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pycolmap  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_PALETTE, UNLABELLED_ID, palette_for  # noqa: E402
from semval.validation.points import effective_drop, first_rows, flagged_points, label_votes, point_codes

MAX_PLOTTED_POINTS = 60_000
REMOVED_COLOUR = (1.0, 0.0, 0.0)


def label_palette(obs: pd.DataFrame) -> np.ndarray:
    """RGB (0-1) per label id: Cityscapes' colours when the table's labels are Cityscapes'."""
    pairs = obs[["label_id", "label"]].drop_duplicates() if len(obs) else pd.DataFrame(
        columns=["label_id", "label"])
    pairs = pairs[pairs.label_id != UNLABELLED_ID]
    n = int(pairs.label_id.max()) + 1 if len(pairs) else 1
    cityscapes = all(int(i) < len(CITYSCAPES_CLASSES) and CITYSCAPES_CLASSES[int(i)] == name
                     for i, name in zip(pairs.label_id, pairs.label))
    colours = palette_for(max(n, len(CITYSCAPES_CLASSES)) if cityscapes else n,
                          CITYSCAPES_PALETTE if cityscapes else None)
    return np.vstack([colours, np.full((256 - len(colours), 3), 128, np.uint8)]) / 255.0


def point_table(obs: pd.DataFrame, drop_column: str = "drop_validated") -> pd.DataFrame:
    """One row per point: X, Y, Z, majority label id (the validators' votes: unlabelled
    observations do not vote, a tie is unlabelled, as in the PLYs), and whether the model of
    ``drop_column`` lost it."""
    codes, ids = point_codes(obs)
    xyz = obs[["X", "Y", "Z"]].to_numpy()[first_rows(codes)]
    if drop_column in obs.columns:
        dropped = effective_drop(obs, obs[drop_column].to_numpy(dtype=bool))
        removed = ~flagged_points(codes, ~dropped, len(ids))
    else:
        removed = np.zeros(len(ids), dtype=bool)
    return pd.DataFrame({"point3D_id": ids, "X": xyz[:, 0], "Y": xyz[:, 1], "Z": xyz[:, 2],
                         "label_id": label_votes(obs).majority, "removed": removed})


def ground_frame(rec: pycolmap.Reconstruction | None, points: np.ndarray) -> np.ndarray:
    """3x3 rows (plot x, plot y, up) of the top-down view (see the module doc)."""
    up = None
    centres = np.zeros((0, 3))
    if rec is not None and rec.num_reg_images():
        rotations = [rec.image(i).cam_from_world().rotation.matrix() for i in rec.reg_image_ids()]
        centres = np.stack([rec.image(i).projection_center() for i in rec.reg_image_ids()])
        down = np.mean([R.T[:, 1] for R in rotations], axis=0)
        if np.linalg.norm(down) > 1e-6:
            up = -down / np.linalg.norm(down)
    if up is None:  # no cameras: the points' direction of least spread
        centred = points - points.mean(axis=0) if len(points) > 2 else np.eye(3)
        up = np.linalg.svd(centred, full_matrices=False)[2][-1]
    spread = centres if len(centres) >= 2 else points
    flat = spread - spread.mean(axis=0) if len(spread) >= 2 else np.eye(3)
    flat = flat - np.outer(flat @ up, up)
    axis = np.linalg.svd(flat, full_matrices=False)[2][0] if np.abs(flat).sum() > 0 else None
    if axis is None or np.linalg.norm(axis - (axis @ up) * up) < 1e-6:
        axis = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    axis = axis - (axis @ up) * up
    axis /= np.linalg.norm(axis)
    return np.stack([axis, np.cross(up, axis), up])


def top_down_figure(obs: pd.DataFrame, rec: pycolmap.Reconstruction | None, title: str = "",
                    drop_column: str = "drop_validated") -> plt.Figure:
    """Two panels: raw (points by label) and validated (removed points red)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 5.2), sharex=True, sharey=True)
    points = point_table(obs, drop_column) if len(obs) else pd.DataFrame(
        columns=["X", "Y", "Z", "label_id", "removed"])
    if len(points) > MAX_PLOTTED_POINTS:
        points = points.sample(MAX_PLOTTED_POINTS, random_state=0)
    xyz = points[["X", "Y", "Z"]].to_numpy(dtype=float)
    frame = ground_frame(rec, xyz)
    xy = xyz @ frame[:2].T
    palette = label_palette(obs)
    colours = palette[points.label_id.to_numpy(dtype=int)] if len(points) else np.zeros((0, 3))
    removed = points.removed.to_numpy(dtype=bool)
    cams = (np.stack([rec.image(i).projection_center() for i in rec.reg_image_ids()]) @ frame[:2].T
            if rec is not None and rec.num_reg_images() else np.zeros((0, 2)))
    panels = [("raw", colours, np.ones(len(xy), bool)),
              ("validated (removed red)", np.where(removed[:, None], REMOVED_COLOUR, colours),
               np.ones(len(xy), bool))]
    for ax, (name, colour, show) in zip(axes, panels):
        order = np.argsort(removed) if name != "raw" else np.arange(len(xy))
        ax.scatter(xy[order, 0], xy[order, 1], c=colour[order], s=1.5, linewidths=0)
        ax.scatter(cams[:, 0], cams[:, 1], c="k", s=8, marker="^", label="cameras")
        ax.set_title(f"{name}: {int(show.sum() - (removed.sum() if name != 'raw' else 0))} points kept")
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("ground x (main camera direction)")
    axes[0].set_ylabel("ground y")
    both = np.vstack([xy, cams]) if len(xy) else cams
    if len(both) >= 2:
        lo, hi = np.percentile(both, 1, axis=0), np.percentile(both, 99, axis=0)
        pad = 0.05 * (hi - lo).max() + 1e-9
        axes[0].set_xlim(lo[0] - pad, hi[0] + pad)
        axes[0].set_ylim(lo[1] - pad, hi[1] + pad)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def match_matrix(database: Path) -> tuple[list[str], np.ndarray]:
    """Image names (sorted) and the inlier-match count of every verified pair (symmetric)."""
    with tempfile.TemporaryDirectory() as tmp:
        copy = Path(tmp) / "database.db"
        shutil.copyfile(database, copy)
        db = pycolmap.Database.open(str(copy))
        try:
            images = {im.image_id: im.name for im in db.read_all_images()}
            pair_ids, geometries = db.read_two_view_geometries()
        finally:
            db.close()
    names = sorted(images.values())
    index = {name: i for i, name in enumerate(names)}
    matrix = np.zeros((len(names), len(names)), dtype=np.int64)
    for pair_id, geometry in zip(pair_ids, geometries):
        a, b = pycolmap.pair_id_to_image_pair(pair_id)
        if a not in images or b not in images:
            continue
        i, j = index[images[a]], index[images[b]]
        matrix[i, j] = matrix[j, i] = len(geometry.inlier_matches)
    return names, matrix


def match_matrix_figure(names: list[str], matrix: np.ndarray, title: str = "") -> plt.Figure:
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    shown = np.where(matrix > 0, matrix, np.nan).astype(float)
    vmax = max(float(np.nanmax(shown)) if np.isfinite(shown).any() else 1.0, 1.0)
    image = ax.imshow(shown, cmap="viridis", norm=LogNorm(vmin=1, vmax=max(vmax, 2)),
                      interpolation="nearest")
    fig.colorbar(image, ax=ax, label="inlier matches")
    step = max(1, len(names) // 12)
    ax.set_xticks(range(0, len(names), step), [names[i] for i in range(0, len(names), step)],
                  rotation=90, fontsize=6)
    ax.set_yticks(range(0, len(names), step), [names[i] for i in range(0, len(names), step)], fontsize=6)
    ax.set_title(title or "verified matches (images by name)")
    fig.tight_layout()
    return fig


def class_histogram_figure(fractions: pd.DataFrame, title: str = "") -> plt.Figure:
    """Mean pixel fraction per class over images (columns image_name, class_id, class_name, fraction)."""
    fig, ax = plt.subplots(figsize=(7, 4))
    if len(fractions):
        images = fractions.image_name.nunique()
        mean = (fractions.groupby(["class_id", "class_name"]).fraction.sum() / images).reset_index()
        mean = mean[mean.fraction > 0].sort_values("class_id")
        palette = label_palette(mean.rename(columns={"class_id": "label_id", "class_name": "label"}))
        ax.bar(mean.class_name, mean.fraction, color=palette[mean.class_id.to_numpy(dtype=int)],
               edgecolor="k", linewidth=0.5)
        ax.tick_params(axis="x", rotation=45)
    ax.set_ylabel("mean pixel fraction")
    ax.set_title(title or "classes over the scene's images")
    fig.tight_layout()
    return fig


def precision_recall_figure(scoring: pd.DataFrame, title: str = "") -> plt.Figure:
    """Grouped bars: precision and recall of each validator, one group per validator, per run."""
    rows = scoring[scoring.validator.notna()] if "validator" in scoring.columns else scoring.iloc[:0]
    validators = list(dict.fromkeys(rows.validator))
    runs = sorted(rows.run.unique()) if len(rows) else []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    width = 0.8 / max(len(runs), 1)
    for ax, metric in zip(axes, ("precision", "recall")):
        for k, run in enumerate(runs):
            values = rows[rows.run == run].set_index("validator").reindex(validators)[metric]
            ax.bar(np.arange(len(validators)) + k * width, values.fillna(0).to_numpy(), width, label=run)
        ax.set_xticks(np.arange(len(validators)) + 0.4 - width / 2, validators)
        ax.set_title(f"{metric} vs GT-erroneous points")
        ax.set_ylim(0, 1)
    if runs:
        axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def variability_heatmap(matrix: pd.DataFrame, title: str = "") -> plt.Figure:
    """Median relative centre error of each run (rows) aligned to each other run (columns)."""
    fig, ax = plt.subplots(figsize=(1.2 * len(matrix) + 3, 0.9 * len(matrix) + 2))
    values = matrix.to_numpy(dtype=float)
    image = ax.imshow(values, cmap="magma_r", vmin=0, vmax=max(np.nanmax(values) if np.isfinite(values).any()
                                                              else 0.0, 0.05))
    for (i, j), v in np.ndenumerate(values):
        ax.text(j, i, "n/a" if np.isnan(v) else f"{v:.3f}", ha="center", va="center", fontsize=7,
                color="k" if np.isnan(v) or v < 0.5 * np.nanmax(values + 1e-12) else "w")
    ax.set_xticks(range(len(matrix)), matrix.columns, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(matrix)), matrix.index, fontsize=7)
    fig.colorbar(image, ax=ax, label="median centre error / scene extent")
    ax.set_title(title or "run variability")
    fig.tight_layout()
    return fig


def save_png(fig: plt.Figure, path: Path | None = None, dpi: int = 100) -> bytes:
    """The figure as PNG bytes, also written to ``path``; the figure is closed."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    plt.close(fig)
    data = buffer.getvalue()
    if path is not None:
        from semval.io import write_bytes

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        write_bytes(Path(path), data)
    return data
