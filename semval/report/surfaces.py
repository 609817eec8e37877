"""The report's surfaces: every run's meshes seen from above, and the mesh table.

A panel draws a mesh's triangles projected onto the ground plane, lowest first so that the
highest surface is on top, coloured by height: walls are bright bands, the ground is dark.
Runs aligned to GT are drawn in the GT frame (the verdict's similarity), so a fold shows as a
wall in the wrong place or a missing one; the GT mesh is the first row where there is one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

from semval.cameras import ModelCameras  # noqa: E402
from semval.meshing import MESH_STAGES, MESHERS  # noqa: E402

MAX_DRAWN_TRIANGLES = 15_000  # a panel is about 190 px wide


@dataclass
class Surface:
    """A mesh's vertices (in the frame it is drawn in) and triangles."""

    vertices: np.ndarray
    triangles: np.ndarray


def read_surface(path: Path, transform=None) -> Surface | None:
    """A PLY mesh, mapped by ``transform`` (points -> points) when given; None when absent."""
    import open3d as o3d

    if not Path(path).exists():
        return None
    if b"element vertex 0\n" in Path(path).read_bytes()[:512]:  # Open3D warns on an empty PLY
        return Surface(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    mesh = o3d.io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices)
    return Surface(transform(vertices) if transform is not None and len(vertices) else vertices,
                   np.asarray(mesh.triangles))


def run_surfaces(path_of: Callable[[str], Path | None], transform=None) -> dict[tuple[str, str], Surface | None]:
    """(stage, mesher) -> the run's mesh: the report's input ``mesh_{stage}_{mesher}`` of the run
    (``path_of``), None where it has none."""
    paths = {(stage, mesher): path_of(f"mesh_{stage}_{mesher}") for stage in MESH_STAGES for mesher in MESHERS}
    return {key: read_surface(path, transform) if path is not None else None for key, path in paths.items()}


def _panel(ax, surface: Surface | None, frame: np.ndarray, title: str, limits: np.ndarray | None = None,
           unit: str = "model units") -> None:
    ax.set_title(title, fontsize=8)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=6)
    ax.set_xlabel(unit, fontsize=6, labelpad=1)
    ax.set_ylabel(unit, fontsize=6, labelpad=1)
    if surface is None or not len(surface.triangles):
        ax.text(0.5, 0.5, "no surface", ha="center", va="center", transform=ax.transAxes, fontsize=8)
        return
    triangles = surface.triangles
    if len(triangles) > MAX_DRAWN_TRIANGLES:
        triangles = triangles[np.random.default_rng(0).choice(len(triangles), MAX_DRAWN_TRIANGLES, replace=False)]
    drawn = surface.vertices @ frame.T  # per vertex: plot x, plot y, height
    corners = drawn[triangles]  # (n, 3, 3)
    height = corners[:, :, 2].mean(axis=1)
    lo, hi = np.percentile(height, [2, 98]) if len(height) > 1 else (height.min(), height.max() + 1)
    # one Gouraud-shaded draw of every triangle, lowest first: Agg fills them in one call,
    # where a polygon collection built a path per triangle (most of the report's time)
    ax.tripcolor(drawn[:, 0], drawn[:, 1], triangles[np.argsort(height, kind="stable")],
                 np.clip((drawn[:, 2] - lo) / max(hi - lo, 1e-9), 0, 1), shading="gouraud",
                 cmap="viridis", vmin=0, vmax=1)
    low, high = limits if limits is not None else np.percentile(corners[:, :, :2].reshape(-1, 2), [1, 99], axis=0)
    margin = 0.05 * float((high - low).max())
    ax.set_xlim(low[0] - margin, high[0] + margin)
    ax.set_ylim(low[1] - margin, high[1] + margin)


def _score(scores: pd.DataFrame | None, run: str, stage: str, mesher: str) -> str:
    if scores is None:
        return ""
    row = scores[(scores.run == run) & (scores.stage == stage) & (scores.mesher == mesher)]
    if not len(row):
        return ""
    value = row.iloc[0]
    return f"  F {value.fscore:.2f}" if pd.notna(value.fscore) else f"  free {value.free_space_share:.2f}"


def surfaces_figure(surfaces: dict[str, dict[tuple[str, str], Surface | None]], frames: dict[str, np.ndarray],
                    scores: pd.DataFrame | None, title: str = "", truth: Surface | None = None,
                    unit: str = "model units") -> plt.Figure:
    """One row per run (the GT mesh first where given), one column per stage and mesher; with
    the GT mesh every panel spans its extent, so a missing wall is an empty side."""
    columns = [(stage, mesher) for mesher in MESHERS for stage in MESH_STAGES]
    rows = ([("GT mesh", None)] if truth is not None else []) + list(surfaces.items())
    width, height = 2.4 * len(columns) + 0.7, 2.3 * len(rows) + 0.4
    fig, axes = plt.subplots(len(rows), len(columns), figsize=(width, height), squeeze=False)
    # fixed margins in inches (two title lines above, ticks and unit below each panel, the
    # colour bar on the right): a constrained layout of dozens of panels cost seconds
    fig.subplots_adjust(left=0.45 / width, right=1 - 0.85 / width, bottom=0.35 / height, top=1 - 0.55 / height,
                        wspace=0.35, hspace=0.5)
    limits = None
    if truth is not None and len(truth.vertices):
        flat = truth.vertices @ next(iter(frames.values()))[:2].T
        limits = np.stack([flat.min(axis=0), flat.max(axis=0)])
    for r, (run, meshes) in enumerate(rows):
        frame = frames.get(run, next(iter(frames.values())))
        for c, (stage, mesher) in enumerate(columns):
            if meshes is None:
                if c == 0:
                    _panel(axes[r, c], truth, frame, "GT mesh", limits, unit)
                else:
                    axes[r, c].axis("off")
                continue
            _panel(axes[r, c], meshes.get((stage, mesher)), frame,
                   f"{run}\n{stage} {mesher}{_score(scores, run, stage, mesher)}", limits, unit)
    bar = fig.colorbar(plt.cm.ScalarMappable(cmap="viridis"),
                       cax=fig.add_axes((1 - 0.6 / width, 0.35, 0.12 / width, 0.3)))
    bar.set_label("height in the panel (2nd to 98th percentile)", fontsize=7)
    bar.ax.tick_params(labelsize=6)
    fig.suptitle(title, fontsize=10)
    return fig


def mesh_table(scores: pd.DataFrame) -> pd.DataFrame:
    """mesh.parquet rows for a reader: one row per run and stage, each mesher's figures side by side."""
    shown = ["fscore", "precision", "recall", "accuracy", "completeness", "free_space_share", "area"]
    present = [c for c in shown if c in scores and scores[c].notna().any()]
    wide = scores.pivot_table(index=["run", "stage"], columns="mesher", values=present, sort=False)
    wide.columns = [f"{mesher} {column.replace('_', ' ')}" for column, mesher in wide.columns]
    ordered = [f"{mesher} {column.replace('_', ' ')}" for mesher in MESHERS for column in present]
    return wide.reindex(columns=[c for c in ordered if c in wide.columns]).reset_index()


def view_frame(rec, alignment: dict | None, verdict: pd.DataFrame | None):
    """(transform into the drawn frame or None, 3x3 ground frame) of a run: the GT frame and the
    GT cameras' up where the run is aligned to GT, else the run's own frame and cameras' up."""
    from semval.evaluation.cameras import Alignment
    from semval.report.figures import ground_frame, world_up

    if alignment and verdict is not None and "gt_up_x" in verdict:
        up = np.nanmean(verdict[["gt_up_x", "gt_up_y", "gt_up_z"]].to_numpy(dtype=float), axis=0)
        spread = verdict[["gt_centre_x", "gt_centre_y", "gt_centre_z"]].to_numpy(dtype=float)
        spread = spread[np.isfinite(spread).all(axis=1)]
        if np.isfinite(up).all() and np.linalg.norm(up) > 1e-6:
            return Alignment.from_json(alignment).apply, ground_frame(up / np.linalg.norm(up), spread,
                                                                      spread, world_axes=True)
    cameras = ModelCameras.of(rec) if rec is not None else None
    up = world_up(cameras)
    centres = cameras.centres if cameras is not None else np.zeros((0, 3))
    return None, ground_frame(up, centres, centres)
