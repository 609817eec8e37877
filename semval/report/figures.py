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
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pycolmap  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402

from semval.cameras import ModelCameras  # noqa: E402
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_PALETTE, UNLABELLED_ID, palette_for  # noqa: E402
from semval.evaluation.cameras import Alignment  # noqa: E402
from semval.runs import run_sort_key  # noqa: E402
from semval.validation.points import effective_drop, first_rows, flagged_points, label_votes, point_codes  # noqa: E402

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


def world_up(cameras: ModelCameras | None) -> np.ndarray | None:
    """For mostly upright photos the world's up is the mean of the cameras' up directions
    (``ModelCameras.ups``); None without cameras or where they cancel out."""
    if cameras is None or not len(cameras.names):
        return None
    up = cameras.ups.mean(axis=0)
    return up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else None


def ground_frame(up: np.ndarray | None, spread: np.ndarray, points: np.ndarray,
                 world_axes: bool = False) -> np.ndarray:
    """3x3 rows (plot x, plot y, up) of a top-down view: ``up`` (or, without cameras, the
    points' direction of least spread), and as plot x the main direction of ``spread`` (camera
    centres) in the ground plane, or with ``world_axes`` the world axis most level with the
    ground (so that every run drawn in the GT frame is drawn the same way round)."""
    if up is None:
        centred = points - points.mean(axis=0) if len(points) > 2 else np.eye(3)
        up = np.linalg.svd(centred, full_matrices=False)[2][-1]
    spread = spread if len(spread) >= 2 else points
    flat = spread - spread.mean(axis=0) if len(spread) >= 2 else np.eye(3)
    flat = flat - np.outer(flat @ up, up)
    if world_axes:
        axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    else:
        axis = np.linalg.svd(flat, full_matrices=False)[2][0] if np.abs(flat).sum() > 0 else None
    if axis is None or np.linalg.norm(axis - (axis @ up) * up) < 1e-6:
        axis = np.cross(up, [1.0, 0, 0]) if abs(up[0]) < 0.9 else np.cross(up, [0, 1.0, 0])
    axis = axis - (axis @ up) * up
    axis /= np.linalg.norm(axis)
    return np.stack([axis, np.cross(up, axis), up])


@dataclass
class TopDownScene:
    """What a top-down view draws, in one 3D frame (GT's where the run aligns to GT)."""

    points: pd.DataFrame  # point_table rows, X/Y/Z in this frame (+ gt_erroneous where known)
    centres: np.ndarray  # (n, 3) the run's registered cameras
    views: np.ndarray  # (n, 3) their optical axes
    off: np.ndarray  # (n,) bool: GT says the camera is off (all False without GT)
    suspected: np.ndarray  # (n,) bool: the verdict suspects the image
    gt_centres: np.ndarray  # (n, 3) each camera's GT centre (NaN without GT)
    gt_only: np.ndarray  # (m, 3) GT cameras the run did not register
    up: np.ndarray | None
    in_gt_frame: bool
    threshold: float | None  # the GT threshold in metres


def _xyz(frame: pd.DataFrame, prefix: str) -> np.ndarray:
    return frame[[f"{prefix}x", f"{prefix}y", f"{prefix}z"]].to_numpy(dtype=float)


def top_down_scene(obs: pd.DataFrame, rec: pycolmap.Reconstruction | None,
                   registration: pd.DataFrame | None = None, alignment: dict | None = None,
                   gt_points: pd.DataFrame | None = None, drop_column: str = "drop_validated") -> TopDownScene:
    """The points and cameras of one run, mapped into the GT frame by the verdict's similarity
    alignment when there is one (``registration.json``'s ``gt_alignment``), else the run's own."""
    points = point_table(obs, drop_column) if len(obs) else pd.DataFrame(
        columns=["point3D_id", "X", "Y", "Z", "label_id", "removed"])
    if gt_points is not None and len(points):
        truth = gt_points.set_index("point3D_id").reindex(points.point3D_id)
        points["gt_erroneous"] = np.where(truth["gt_evaluable"].fillna(False).to_numpy(dtype=bool),
                                          truth["gt_erroneous"].fillna(False).to_numpy(dtype=float), np.nan)
    cameras = ModelCameras.of(rec) if rec is not None else None
    names = list(cameras.names) if cameras is not None else []
    centres = cameras.centres if cameras is not None else np.zeros((0, 3))
    views = cameras.rotations[:, 2] if cameras is not None else np.zeros((0, 3))
    up = world_up(cameras)
    by_name = registration.set_index("image_name") if registration is not None and len(registration) else None
    suspected = (by_name["misregistered"].reindex(names).fillna(False).to_numpy(dtype=bool)
                 if by_name is not None and "misregistered" in by_name else np.zeros(len(names), bool))
    off = np.zeros(len(names), bool)
    gt_centres = np.full((len(names), 3), np.nan)
    gt_only = np.zeros((0, 3))
    in_gt = bool(alignment) and by_name is not None and "gt_centre_x" in by_name
    threshold = None
    if in_gt:
        gt_from_run = Alignment.from_json(alignment)
        threshold = gt_from_run.threshold
        points[["X", "Y", "Z"]] = gt_from_run.apply(points[["X", "Y", "Z"]].to_numpy(dtype=float))
        centres = gt_from_run.apply(centres)
        views = views @ gt_from_run.rotation.T
        rows = by_name.reindex(names)
        gt_centres = _xyz(rows, "gt_centre_")
        off = rows["gt_misregistered"].fillna(False).to_numpy(dtype=bool) if "gt_misregistered" in rows else off
        # up is the GT cameras' (an alignment fitted to a few centres on an arc can tilt the run)
        gt_up = np.nanmean(_xyz(by_name, "gt_up_"), axis=0) if "gt_up_x" in by_name else None
        if gt_up is not None and np.isfinite(gt_up).all() and np.linalg.norm(gt_up) > 1e-6:
            up = gt_up / np.linalg.norm(gt_up)
        else:
            up = gt_from_run.rotation @ up if up is not None else None
        unregistered = by_name[~by_name.index.isin(names)]
        gt_only = _xyz(unregistered, "gt_centre_")
        gt_only = gt_only[np.isfinite(gt_only).all(axis=1)]
    return TopDownScene(points, centres, views, off, suspected, gt_centres, gt_only, up, in_gt, threshold)


def _limits(cameras: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A box that holds the bulk of the cameras and points: the cameras inside Tukey's fences
    (1.5 interquartile ranges beyond the quartiles, per axis) and the points' 1-99 percentiles,
    with a margin; a camera beyond it is clipped to its border."""
    parts = []
    if len(cameras):
        q1, q3 = np.percentile(cameras, [25, 75], axis=0)
        fence = 1.5 * (q3 - q1)
        bulk = cameras[((cameras >= q1 - fence) & (cameras <= q3 + fence)).all(axis=1)]
        parts.append(np.stack([bulk.min(axis=0), bulk.max(axis=0)]) if len(bulk) else np.stack([q1, q3]))
    if len(points) >= 2:
        parts.append(np.percentile(points, [1, 99], axis=0))
    if not parts:
        return np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    lo = np.min([p[0] for p in parts], axis=0)
    hi = np.max([p[1] for p in parts], axis=0)
    pad = 0.08 * max(float((hi - lo).max()), 1e-6)
    return lo - pad, hi + pad


def _clip(xy: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions clipped to the box, and which of them were outside it."""
    outside = ((xy < lo) | (xy > hi)).any(axis=1) if len(xy) else np.zeros(0, bool)
    return np.clip(xy, lo, hi) if len(xy) else xy, outside


def _label_handles(points: pd.DataFrame, names: dict[int, str], palette: np.ndarray) -> list:
    from matplotlib.patches import Patch

    present = pd.Series(points.label_id).value_counts()
    return [Patch(color=palette[int(i)], label=names.get(int(i), "no majority" if int(i) == UNLABELLED_ID else str(i)))
            for i in sorted(present.index)]


@dataclass
class _Plan:
    """A top-down scene in plot coordinates: the points and cameras in the ground frame, the
    box they are drawn in, and each camera's colour."""

    xy: np.ndarray  # the (sampled) points
    cams: np.ndarray  # camera centres, clipped to the box
    cams_out: np.ndarray  # which were beyond it
    heads: np.ndarray  # heading arrows, 5% of the box
    gt: np.ndarray  # each camera's GT centre (NaN without)
    gt_only: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    camera_colour: np.ndarray
    unit: str

    @classmethod
    def of(cls, scene: TopDownScene, xyz: np.ndarray) -> _Plan:
        spread = np.vstack([scene.centres, scene.gt_only,
                            scene.gt_centres[np.isfinite(scene.gt_centres).all(axis=1)]])
        frame = ground_frame(scene.up, spread if scene.in_gt_frame else scene.centres, xyz, scene.in_gt_frame)
        xy = xyz @ frame[:2].T
        cams = scene.centres @ frame[:2].T
        heads = scene.views @ frame[:2].T
        gt = scene.gt_centres @ frame[:2].T
        gt_only = scene.gt_only @ frame[:2].T
        lo, hi = _limits(np.vstack([cams, gt[np.isfinite(gt).all(axis=1)], gt_only]), xy)
        cams_shown, cams_out = _clip(cams, lo, hi)
        norms = np.linalg.norm(heads, axis=1, keepdims=True)
        heads = np.divide(heads, norms, out=np.zeros_like(heads), where=norms > 1e-9) * 0.05 * float((hi - lo).max())
        if scene.in_gt_frame:
            colour = np.where(scene.off[:, None], np.array([[0.85, 0.1, 0.1]]), np.array([[0.0, 0.55, 0.2]]))
        else:
            colour = np.where(scene.suspected[:, None], np.array([[0.95, 0.45, 0.0]]), np.array([[0.0, 0.0, 0.0]]))
        return cls(xy, cams_shown, cams_out, heads, gt, gt_only, lo, hi, colour,
                   "m, GT frame" if scene.in_gt_frame else "model units")


def _draw_cameras(ax, plan: _Plan, in_gt_frame: bool) -> None:
    """The cameras with their headings, GT positions and error lines, on the box's limits."""
    from matplotlib.collections import LineCollection

    finite_gt = np.isfinite(plan.gt).all(axis=1)
    if in_gt_frame and finite_gt.any():
        gt_shown, _ = _clip(plan.gt[finite_gt], plan.lo, plan.hi)
        ends = np.stack([plan.cams[finite_gt], gt_shown], axis=1)
        ax.add_collection(LineCollection(ends, colors="0.35", linewidths=0.6, zorder=3))
        ring = ax.scatter(gt_shown[:, 0], gt_shown[:, 1], s=30, facecolors="none", edgecolors="k",
                          linewidths=0.8, zorder=4)
        ring.set_gid("cameras")
    if len(plan.gt_only):
        shown, _ = _clip(plan.gt_only, plan.lo, plan.hi)
        missing = ax.scatter(shown[:, 0], shown[:, 1], s=30, facecolors="none", edgecolors="0.5",
                             linestyle="--", linewidths=0.8, zorder=4)
        missing.set_gid("cameras")
    inside, colour = ~plan.cams_out, plan.camera_colour
    quiver = ax.quiver(plan.cams[inside, 0], plan.cams[inside, 1], plan.heads[inside, 0], plan.heads[inside, 1],
                       color=colour[inside], angles="xy", scale_units="xy", scale=1, width=0.004, zorder=5)
    quiver.set_gid("headings")
    dots = ax.scatter(plan.cams[inside, 0], plan.cams[inside, 1], s=14, c=colour[inside], zorder=6)
    dots.set_gid("cameras")
    if plan.cams_out.any():
        border = ax.scatter(plan.cams[plan.cams_out, 0], plan.cams[plan.cams_out, 1], s=60, marker="X",
                            c=colour[plan.cams_out], edgecolors="k", linewidths=0.6, zorder=7)
        border.set_gid("cameras")
    ax.set_xlim(plan.lo[0], plan.hi[0])
    ax.set_ylim(plan.lo[1], plan.hi[1])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel(f"x ({plan.unit})")
    ax.set_ylabel(f"y ({plan.unit})")


def _draw_verdict(ax, points: pd.DataFrame, xy: np.ndarray, labels: np.ndarray, palette: np.ndarray,
                  with_gt: bool) -> list:
    """The right panel's points: by GT verdict (with GT) or by what validation removed; its
    legend handles."""
    from matplotlib.lines import Line2D

    if with_gt:
        verdict = points["gt_erroneous"].to_numpy(dtype=float)
        colours = np.where(np.isnan(verdict)[:, None], np.array([[0.75, 0.85, 1.0]]),
                           np.where((verdict == 1)[:, None], np.array([[0.85, 0.1, 0.1]]), np.array([[0.6, 0.6, 0.6]])))
        order = np.argsort(np.nan_to_num(verdict, nan=-1))
        ax.scatter(xy[order, 0], xy[order, 1], c=colours[order], s=1.5, linewidths=0)
        wrong = int(np.nansum(verdict))
        ax.set_title(f"GT-erroneous points: {wrong:,} of {int(np.isfinite(verdict).sum()):,} evaluable")
        return [Line2D([], [], ls="", marker="o", color=(0.85, 0.1, 0.1), label="GT-erroneous point"),
                Line2D([], [], ls="", marker="o", color="0.6", label="GT-correct point"),
                Line2D([], [], ls="", marker="o", color=(0.75, 0.85, 1.0), label="not evaluable")]
    removed = points.removed.to_numpy(dtype=bool) if len(points) else np.zeros(0, bool)
    colours = np.where(removed[:, None], np.array([REMOVED_COLOUR]), palette[labels] if len(labels) else
                       np.zeros((0, 3)))
    order = np.argsort(removed)
    ax.scatter(xy[order, 0], xy[order, 1], c=colours[order], s=1.5, linewidths=0)
    ax.set_title(f"validated: {int(removed.sum()):,} points removed (red)")
    return [Line2D([], [], ls="", marker="o", color=REMOVED_COLOUR, label="removed by validation")]


def _camera_handles(scene: TopDownScene, plan: _Plan) -> list:
    from matplotlib.lines import Line2D

    if scene.in_gt_frame:
        within = f" (< {scene.threshold:.3g} m)" if scene.threshold else ""
        handles = [
            Line2D([], [], ls="", marker="o", color=(0.0, 0.55, 0.2), label=f"camera within GT threshold{within}"),
            Line2D([], [], ls="", marker="o", color=(0.85, 0.1, 0.1), label="camera off (beyond threshold)"),
            Line2D([], [], ls="", marker="o", mfc="none", color="k", label="GT camera"),
            Line2D([], [], color="0.35", lw=0.8, label="error: camera to its GT position")]
        if len(plan.gt_only):
            handles.append(Line2D([], [], ls="", marker="o", mfc="none", color="0.5",
                                  label="GT camera not registered"))
    else:
        handles = [Line2D([], [], ls="", marker="o", color="k", label="camera (arrow: heading)"),
                   Line2D([], [], ls="", marker="o", color=(0.95, 0.45, 0.0), label="camera the verdict suspects")]
    if plan.cams_out.any():
        handles.append(Line2D([], [], ls="", marker="X", color="0.3",
                              label=f"{int(plan.cams_out.sum())} camera(s) beyond the border, clipped"))
    return handles


def top_down_figure(scene: TopDownScene, title: str = "", label_names: dict[int, str] | None = None,
                    palette: np.ndarray | None = None) -> plt.Figure:
    """Two panels of one run seen from above: points by majority label with the cameras, their
    headings and (with GT) the GT cameras and error lines; and the points coloured by GT verdict
    (with GT) or by what validation removed. Every camera is inside the axes: cameras beyond the
    bulk are drawn on the border with their own marker."""
    points = scene.points
    if len(points) > MAX_PLOTTED_POINTS:
        points = points.sample(MAX_PLOTTED_POINTS, random_state=0)
    plan = _Plan.of(scene, points[["X", "Y", "Z"]].to_numpy(dtype=float))
    palette = palette if palette is not None else label_palette(pd.DataFrame(columns=["label_id", "label"]))
    labels = points.label_id.to_numpy(dtype=int) if len(points) else np.zeros(0, int)
    width, height = plan.hi - plan.lo
    aspect = float(np.clip(height / max(width, 1e-9), 0.45, 1.6))
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 1.0 + 4.4 * aspect), sharex=True, sharey=True,
                                      layout="constrained")
    left.scatter(plan.xy[:, 0], plan.xy[:, 1], c=palette[labels] if len(labels) else "k", s=1.5, linewidths=0)
    left.set_title(f"points by majority label, cameras with headings ({len(scene.points):,} points)")
    _draw_cameras(left, plan, scene.in_gt_frame)
    point_handles = _draw_verdict(right, points, plan.xy, labels, palette,
                                  scene.in_gt_frame and "gt_erroneous" in points)
    _draw_cameras(right, plan, scene.in_gt_frame)
    fig.legend(handles=_camera_handles(scene, plan) + point_handles + _label_handles(points, label_names or {}, palette),
               loc="outside right upper", fontsize=7, frameon=False)
    fig.suptitle(title)
    return fig


def match_matrix_figure(names: list[str], matrix: np.ndarray, title: str = "") -> plt.Figure:
    fig, ax = plt.subplots(figsize=(6.5, 5.5), layout="constrained")
    shown = np.where(matrix > 0, matrix, np.nan).astype(float)
    vmax = max(float(np.nanmax(shown)) if np.isfinite(shown).any() else 1.0, 1.0)
    image = ax.imshow(shown, cmap="viridis", norm=LogNorm(vmin=1, vmax=max(vmax, 2)),
                      interpolation="nearest")
    fig.colorbar(image, ax=ax, label="inlier matches (log scale; blank: no verified pair)")
    step = max(1, len(names) // 12)
    ax.set_xticks(range(0, len(names), step), [names[i] for i in range(0, len(names), step)],
                  rotation=90, fontsize=6)
    ax.set_yticks(range(0, len(names), step), [names[i] for i in range(0, len(names), step)], fontsize=6)
    ax.set_xlabel("image (by name)")
    ax.set_ylabel("image (by name)")
    ax.set_title(title or "verified matches")
    return fig


def _class_colours(ids: np.ndarray, names: list[str]) -> np.ndarray:
    frame = pd.DataFrame({"label_id": ids, "label": names})
    return label_palette(frame)[np.asarray(ids, dtype=int)]


def class_histogram_figure(fractions: pd.DataFrame, title: str = "", source: str = "") -> plt.Figure:
    """Mean pixel fraction per class over images (columns image_name, class_id, class_name, fraction)."""
    from matplotlib.patches import Patch

    fig, ax = plt.subplots(figsize=(7, 3.6), layout="constrained")
    handles = []
    if len(fractions):
        images = fractions.image_name.nunique()
        mean = (fractions.groupby(["class_id", "class_name"]).fraction.sum() / images).reset_index()
        mean = mean[mean.fraction > 0].sort_values("class_id")
        colours = _class_colours(mean.class_id.to_numpy(), mean.class_name.tolist())
        ax.bar(mean.class_name, mean.fraction, color=colours, edgecolor="k", linewidth=0.5)
        ax.tick_params(axis="x", rotation=45)
        handles = [Patch(color=c, label=n) for c, n in zip(colours, mean.class_name)]
    ax.set_xlabel("class")
    ax.set_ylabel("mean pixel fraction per image")
    if handles:
        ax.legend(handles=handles, fontsize=7, ncols=2, title=source or None, title_fontsize=7)
    ax.set_title(title or "classes of the label maps")
    return fig


def point_label_counts(obs: pd.DataFrame, stages: tuple[str, ...]) -> pd.DataFrame:
    """Per majority label: raw points, and the points each stage removes (a point is removed by
    a stage when it keeps fewer than two observations there)."""
    table = point_table(obs, "drop_validated")
    labels = dict(zip(obs.label_id, obs.label))
    codes, ids = point_codes(obs)
    out = pd.DataFrame({"label_id": table.label_id})
    for stage in stages:
        column = f"drop_{stage}"
        if column in obs:
            dropped = effective_drop(obs, obs[column].to_numpy(dtype=bool))
            out[stage] = ~flagged_points(codes, ~dropped, len(ids))
    counts = out.groupby("label_id").agg(points=("label_id", "size"), **{
        s: (s, "sum") for s in stages if s in out}).reset_index()
    counts["label"] = [labels.get(i, "no majority" if i == UNLABELLED_ID else str(i)) for i in counts.label_id]
    return counts


def funnel_figure(counts: dict[str, pd.DataFrame], stages: dict[str, str], title: str = "") -> plt.Figure:
    """One panel per stage: the points each run loses there, stacked by majority label
    (``counts``: run -> :func:`point_label_counts`; ``stages``: stage -> panel title)."""
    from matplotlib.patches import Patch

    runs = sorted(counts, key=run_sort_key)
    merged = pd.concat([c.assign(run=run) for run, c in counts.items()], ignore_index=True) if counts else \
        pd.DataFrame(columns=["run", "label_id", "label", "points"])
    labels = merged[["label_id", "label"]].drop_duplicates().sort_values("label_id")
    colours = dict(zip(labels.label_id, _class_colours(labels.label_id.to_numpy(), labels.label.tolist())))
    fig, axes = plt.subplots(1, len(stages), figsize=(3.3 * len(stages) + 2, 0.35 * len(runs) + 1.6),
                             sharey=True, layout="constrained", squeeze=False)
    for ax, (stage, name) in zip(axes[0], stages.items()):
        left = np.zeros(len(runs))
        for label_id in labels.label_id:
            rows = merged[merged.label_id == label_id].set_index("run")
            values = (rows[stage].reindex(runs).fillna(0).to_numpy(dtype=float)
                      if stage in rows else np.zeros(len(runs)))
            ax.barh(np.arange(len(runs)), values, left=left, color=colours[label_id], height=0.7)
            left += values
        for y, total in enumerate(left):
            ax.text(total, y, f" {int(total):,}", va="center", fontsize=7)
        ax.set_xlim(0, max(float(left.max()) if len(left) else 0.0, 1.0) * 1.3)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("points removed")
    axes[0][0].set_yticks(np.arange(len(runs)), runs, fontsize=7)
    axes[0][0].set_ylabel("run")
    axes[0][0].invert_yaxis()
    fig.legend(handles=[Patch(color=colours[i], label=n) for i, n in zip(labels.label_id, labels.label)],
               loc="outside right upper", fontsize=7, frameon=False, title="majority label", title_fontsize=7)
    fig.suptitle(title)
    return fig


def point_label_figure(counts: dict[str, pd.DataFrame], title: str = "") -> plt.Figure:
    """The histogram of 3D point labels: raw points per majority label, one bar per run, the
    part validation removes hatched."""
    from matplotlib.patches import Patch

    runs = sorted(counts, key=run_sort_key)
    merged = pd.concat([c.assign(run=run) for run, c in counts.items()], ignore_index=True) if counts else \
        pd.DataFrame(columns=["run", "label_id", "label", "points", "validated"])
    labels = merged[["label_id", "label"]].drop_duplicates().sort_values("label_id")
    fig, ax = plt.subplots(figsize=(8, 3.6), layout="constrained")
    width = 0.8 / max(len(runs), 1)
    cmap = plt.get_cmap("tab20")
    for k, run in enumerate(runs):
        rows = merged[merged.run == run].set_index("label_id").reindex(labels.label_id)
        raw = rows.points.fillna(0).to_numpy(dtype=float)
        removed = rows["validated"].fillna(0).to_numpy(dtype=float) if "validated" in rows else np.zeros(len(raw))
        x = np.arange(len(labels)) + k * width
        ax.bar(x, raw - removed, width, color=cmap(k % 20))
        ax.bar(x, removed, width, bottom=raw - removed, color=cmap(k % 20), hatch="////", edgecolor="w",
               linewidth=0)
    ax.set_xticks(np.arange(len(labels)) + 0.4 - width / 2, labels.label, rotation=45)
    ax.set_yscale("log")
    ax.set_xlabel("majority label of the 3D point")
    ax.set_ylabel("points (log scale)")
    handles = [Patch(color=cmap(k % 20), label=run) for k, run in enumerate(runs)]
    handles.append(Patch(facecolor="0.6", hatch="////", edgecolor="w", label="removed by validation"))
    ax.legend(handles=handles, fontsize=6, ncols=2)
    ax.set_title(title or "3D points by label")
    return fig


def segmentation_samples_figure(samples: list[tuple[str, np.ndarray, np.ndarray]], class_names: dict[int, str],
                                title: str = "", source: str = "") -> plt.Figure:
    """A few images above their label maps (class colours, label boundaries black), with a
    legend of the classes shown (``samples``: name, RGB image, label map of the same size)."""
    from matplotlib.patches import Patch

    fig, axes = plt.subplots(2, max(len(samples), 1), figsize=(3.2 * max(len(samples), 1) + 1.8, 5.2),
                             layout="constrained", squeeze=False)
    present: set[int] = set()
    ids = np.array(sorted(class_names), dtype=int)
    palette = _class_colours(ids, [class_names[i] for i in ids]) if len(ids) else np.zeros((0, 3))
    lookup = np.full((256, 3), 0.5)
    lookup[ids] = palette
    for column, (name, image, labels) in enumerate(samples):
        present |= set(np.unique(labels).tolist())
        coloured = lookup[labels]
        edges = np.zeros(labels.shape, bool)
        edges[:, 1:] |= labels[:, 1:] != labels[:, :-1]
        edges[1:, :] |= labels[1:, :] != labels[:-1, :]
        coloured[edges] = 0.0
        for row, picture in enumerate((image, coloured)):
            ax = axes[row][column]
            ax.imshow(picture, interpolation="nearest")
            ax.set_xlabel("x (px)", fontsize=7)
            ax.set_ylabel("y (px)", fontsize=7)
            ax.tick_params(labelsize=6)
        axes[0][column].set_title(name, fontsize=8)
    fig.legend(handles=[Patch(color=lookup[i], label=class_names.get(i, str(i))) for i in sorted(present)],
               loc="outside right upper", fontsize=7, frameon=False, title=source or "classes",
               title_fontsize=7)
    fig.suptitle(title)
    return fig


def precision_recall_figure(scoring: pd.DataFrame, title: str = "") -> plt.Figure:
    """Grouped bars: precision and recall of each validator, one group per validator, per run."""
    rows = scoring[scoring.validator.notna()] if "validator" in scoring.columns else scoring.iloc[:0]
    validators = list(dict.fromkeys(rows.validator))
    runs = sorted(rows.run.unique()) if len(rows) else []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True, layout="constrained")
    width = 0.8 / max(len(runs), 1)
    for ax, metric in zip(axes, ("precision", "recall")):
        for k, run in enumerate(runs):
            values = rows[rows.run == run].set_index("validator").reindex(validators)[metric]
            ax.bar(np.arange(len(validators)) + k * width, values.fillna(0).to_numpy(), width, label=run)
        ax.set_xticks(np.arange(len(validators)) + 0.4 - width / 2, validators)
        ax.set_title(f"{metric} vs GT-erroneous points")
        ax.set_xlabel("validator")
        ax.set_ylabel(metric)
        ax.set_ylim(0, 1)
    if runs:
        fig.legend(*axes[0].get_legend_handles_labels(), loc="outside right upper", fontsize=7, frameon=False)
    fig.suptitle(title)
    return fig


def variability_heatmap(matrix: pd.DataFrame, inliers: pd.DataFrame, disagree: pd.DataFrame,
                        title: str = "") -> plt.Figure:
    """Median centre error of each run (row) aligned to each reference run (column), in units
    of the reference's robust diameter; each cell also shows its RANSAC inliers of the
    shared images, and pairs that do not align on most of them say "disagree"."""
    from matplotlib.patches import Patch

    fig, ax = plt.subplots(figsize=(0.95 * len(matrix) + 4.5, 0.8 * len(matrix) + 2.6), layout="constrained")
    values = matrix.to_numpy(dtype=float)
    shown = np.where(disagree.to_numpy(dtype=bool), np.nan, values)
    top = max(np.nanmax(shown) if np.isfinite(shown).any() else 0.0, 0.05)
    cmap = plt.get_cmap("magma_r").with_extremes(bad="0.8")
    image = ax.imshow(shown, cmap=cmap, vmin=0, vmax=top)
    counts = inliers.to_numpy(dtype=object)
    for (i, j), v in np.ndenumerate(values):
        if i == j:
            text = "-"
        elif disagree.iat[i, j]:
            text = f"disagree\n{counts[i, j]}"
        else:
            text = f"{v:.3f}\n{counts[i, j]}" if np.isfinite(v) else "n/a"
        dark = np.isfinite(shown[i, j]) and shown[i, j] > 0.5 * top
        ax.text(j, i, text, ha="center", va="center", fontsize=7, color="w" if dark else "k")
    ax.set_xticks(range(len(matrix)), matrix.columns, rotation=45, ha="right", fontsize=7)
    ax.set_yticks(range(len(matrix)), matrix.index, fontsize=7)
    ax.set_xlabel("reference run (column)")
    ax.set_ylabel("run aligned to the reference (row)")
    fig.colorbar(image, ax=ax, label="median centre error / reference's robust diameter")
    ax.legend(handles=[Patch(color="0.8", label="disagree: < half the shared images align")],
              loc="upper left", bbox_to_anchor=(0, -0.25), fontsize=7, frameon=False)
    ax.set_title(title or "run variability (cell: error, inliers / shared images)")
    return fig


def figure_problems(fig: plt.Figure) -> list[str]:
    """What a reader would miss in ``fig``: a plot without axis labels, a figure without a
    legend or colour bar, a camera drawn outside its axes."""
    problems = []
    plots = [ax for ax in fig.axes if not hasattr(ax, "_colorbar") and ax.get_visible()]
    has_key = bool(fig.legends) or any(ax.get_legend() is not None for ax in plots) or \
        any(hasattr(ax, "_colorbar") for ax in fig.axes)
    if not has_key:
        problems.append("no legend or colour bar")
    for ax in plots:
        name = ax.get_title() or "panel"
        # a panel sharing an axis with a labelled neighbour is labelled by it
        xlabel = any(a.get_xlabel() for a in ax.get_shared_x_axes().get_siblings(ax))
        ylabel = any(a.get_ylabel() for a in ax.get_shared_y_axes().get_siblings(ax))
        if not xlabel or not ylabel:
            problems.append(f"{name}: an axis has no label")
        (x0, x1), (y0, y1) = sorted(ax.get_xlim()), sorted(ax.get_ylim())
        for artist in ax.collections:
            if artist.get_gid() == "cameras":
                xy = np.asarray(artist.get_offsets(), dtype=float).reshape(-1, 2)
                if ((xy[:, 0] < x0) | (xy[:, 0] > x1) | (xy[:, 1] < y0) | (xy[:, 1] > y1)).any():
                    problems.append(f"{name}: a camera lies outside the axes")
    return problems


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
