"""The mesh stage: a Poisson and a Delaunay surface of a run's raw and validated points, each
scored against the rays and, where the scene has one, the GT mesh (mesh.parquet).

The points of a stage are the observation table's points that the stage keeps (its
``drop_validated`` flag plus COLMAP's minimum track length); the rays are their observations,
from the image's projection centre to the point. Meshing settings are in units of the stage
cloud's median point spacing, so they carry over between scenes of any scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import open3d as o3d
import pandas as pd
import pycolmap

from semval import logger
from semval.cameras import CameraCentres, ModelCameras
from semval.config import options_from_config
from semval.evaluation.options import EvaluationOptions
from semval.io import write_table
from semval.meshing import FUSED_STAGE, MESH_STAGES, mesh_file_names
from semval.meshing.delaunay import carved_surface
from semval.meshing.files import MeshFiles
from semval.meshing.poisson import median_spacing, oriented_cloud, poisson_surface
from semval.meshing.scoring import free_space_share, gt_scores, seen_surface, triangle_areas
from semval.validation.ply import write_ply
from semval.validation.points import effective_drop, point_codes
from semval.validation.surfaces import single_threaded_open3d

# mesh.parquet, one row per stage and mesher. GT columns are NaN without a GT mesh.
MESH_COLUMNS: tuple[str, ...] = (
    "scene", "run", "stage", "mesher", "points", "vertices", "triangles", "area", "free_space_share",
    "threshold", "precision", "recall", "fscore", "accuracy", "completeness",
)
# What each mesher is, for provenance and the report.
MESHER_METHODS: dict[str, str] = {
    "poisson": "screened Poisson (Open3D), normals towards the observing cameras, cut back to the points",
    "delaunay": "Delaunay tetrahedra carved by the observation rays (Open3D Qhull and ray casting; "
                "pycolmap has no CGAL for COLMAP's graph-cut mesher)",
}


@dataclass(frozen=True)
class MeshingOptions:
    """Defaults and their meaning: workflow/schemas/config.schema.yaml, ``meshing``."""

    normal_neighbours: int  # points a normal is fitted to
    poisson_cell_spacings: float  # finest octree cell, in median point spacings
    poisson_trim_spacings: float  # Poisson vertices farther than this from every point are cut
    delaunay_max_edge_spacings: float  # Delaunay faces with a longer edge are cut
    samples: int  # surface samples per mesh for the GT scores

    @classmethod
    def from_config(cls, block: dict | None = None) -> MeshingOptions:
        return options_from_config(cls, "meshing", block)


@dataclass
class StageCloud:
    """A stage's points and its rays (camera centre -> point, one per kept observation)."""

    points: np.ndarray  # (P, 3)
    ray_starts: np.ndarray  # (R, 3)
    ray_points: np.ndarray  # (R,) row in points

    @property
    def toward_cameras(self) -> np.ndarray:
        """Per point, the summed unit directions to its observing images."""
        towards = self.ray_starts - self.points[self.ray_points]
        towards /= np.maximum(np.linalg.norm(towards, axis=1, keepdims=True), 1e-12)
        out = np.zeros_like(self.points)
        np.add.at(out, self.ray_points, towards)
        return out


def stage_cloud(obs: pd.DataFrame, centres: CameraCentres, stage: str) -> StageCloud:
    """The points and rays ``stage`` keeps of the observation table."""
    keep = np.ones(len(obs), dtype=bool)
    if stage != "raw" and len(obs):
        keep = ~effective_drop(obs, obs[f"drop_{stage}"].to_numpy(dtype=bool))
    kept = obs[keep]
    codes, _ = point_codes(kept)
    xyz = kept[["X", "Y", "Z"]].to_numpy(dtype=np.float64)
    first = np.unique(codes, return_index=True)[1]
    return StageCloud(xyz[first], centres.lookup(kept["image_id"].to_numpy()), codes)


def model_cloud(rec: pycolmap.Reconstruction) -> StageCloud:
    """The points of a model and their rays (each track element: image centre -> point)."""
    ids = list(rec.points3D)
    points = np.array([rec.points3D[i].xyz for i in ids]).reshape(-1, 3)
    cameras = ModelCameras.of(rec)
    centre = dict(zip(cameras.image_ids.tolist(), cameras.centres))
    starts, rows = [], []
    for row, point_id in enumerate(ids):
        for element in rec.points3D[point_id].track.elements:
            if element.image_id in centre:
                starts.append(centre[element.image_id])
                rows.append(row)
    return StageCloud(points, np.array(starts).reshape(-1, 3), np.array(rows, dtype=np.int64))


def stage_meshes(cloud: StageCloud, options: MeshingOptions) -> dict[str, o3d.geometry.TriangleMesh]:
    """The stage's surface by each mesher."""
    oriented = oriented_cloud(cloud.points, cloud.toward_cameras, options.normal_neighbours)
    spacing = median_spacing(oriented)
    return {
        "poisson": poisson_surface(oriented, options.poisson_cell_spacings * spacing,
                                   options.poisson_trim_spacings * spacing),
        "delaunay": carved_surface(cloud.points, cloud.ray_starts, cloud.ray_points,
                                   options.delaunay_max_edge_spacings * spacing),
    }


@dataclass
class GroundTruthSurface:
    """The GT mesh, the samples of it the GT cameras see, the run's alignment to it."""

    mesh: o3d.geometry.TriangleMesh
    seen: np.ndarray
    alignment: object | None  # semval.evaluation.cameras.Alignment (gt_from_run)
    threshold: float


def ground_truth_surface(rec: pycolmap.Reconstruction, files: MeshFiles, threshold_fraction: float,
                         samples: int) -> GroundTruthSurface | None:
    from semval.evaluation.cameras import camera_errors
    from semval.evaluation.ground_truth import load_ground_truth

    if files.ground_truth is None or files.ground_truth_mesh is None:
        return None
    cameras = load_ground_truth(files.ground_truth)
    mesh = o3d.io.read_triangle_mesh(str(files.ground_truth_mesh))
    if not len(mesh.triangles):
        raise ValueError(f"{files.ground_truth_mesh}: no triangles in the GT mesh; render the scene again")
    summary = camera_errors(rec, cameras, threshold_fraction)[1]
    return GroundTruthSurface(mesh, seen_surface(mesh, cameras, samples), summary["alignment"], summary["threshold"])


def score_mesh(mesh: o3d.geometry.TriangleMesh, cloud: StageCloud, reference: StageCloud,
               truth: GroundTruthSurface | None, samples: int) -> dict:
    """One mesh.parquet row's figures (``reference``: the rays free space is judged by)."""
    row = {"points": len(cloud.points), "vertices": len(mesh.vertices), "triangles": len(mesh.triangles),
           "area": float(triangle_areas(mesh).sum()),
           "free_space_share": free_space_share(mesh, reference.ray_starts, reference.points[reference.ray_points])}
    if truth is not None:
        aligned = o3d.geometry.TriangleMesh(mesh)
        if truth.alignment is not None:
            aligned.vertices = o3d.utility.Vector3dVector(truth.alignment.apply(np.asarray(mesh.vertices)))
            row.update(gt_scores(aligned, truth.mesh, truth.seen, truth.threshold, samples))
        else:  # a run the cameras cannot be aligned for has no surface in the GT frame
            row.update(precision=0.0, recall=0.0, fscore=0.0)
        row["threshold"] = truth.threshold
    return row


def write_mesh(mesh: o3d.geometry.TriangleMesh, path: Path, comment: str) -> None:
    """Binary PLY of the mesh's vertices (with normals) and triangles, atomically; an empty
    mesh is a valid PLY with no elements (Open3D refuses to write one)."""
    vertices = np.asarray(mesh.vertices)
    normals = np.asarray(mesh.vertex_normals) if mesh.has_vertex_normals() else np.zeros_like(vertices)
    vertex = np.empty(len(vertices), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                            ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")])
    for k, axis in enumerate("xyz"):
        vertex[axis], vertex[f"n{axis}"] = vertices[:, k], normals[:, k]
    face = np.empty(len(mesh.triangles), dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,))])
    face["n"] = 3
    face["vertex_indices"] = np.asarray(mesh.triangles, dtype=np.int32).reshape(-1, 3)
    write_ply(path, comment, vertex, face)


def _meshes_and_scores(scene: str, run: str, clouds: dict[str, StageCloud], truth: GroundTruthSurface | None,
                       files: MeshFiles, options: MeshingOptions) -> list[dict]:
    rows = []
    for stage, cloud in clouds.items():
        for mesher, mesh in stage_meshes(cloud, options).items():
            mesh.compute_vertex_normals()
            write_mesh(mesh, files.output_dir / f"{stage}-{mesher}.ply",
                       f"semval {scene}/{run} {stage} points, {mesher}: {MESHER_METHODS[mesher]}")
            rows.append({"stage": stage, "mesher": mesher,
                         **score_mesh(mesh, cloud, clouds["validated"], truth, options.samples)})
    return rows


def mesh_run(files: MeshFiles, options: MeshingOptions, evaluation: EvaluationOptions) -> pd.DataFrame:
    """The mesh stage: every stage's meshes under ``files.output_dir``, their scores in
    ``files.table`` (``evaluation``: its camera threshold, for the GT mesh's cameras)."""
    from semval.sfm.mapping import load_model

    scene, run = files.scene, files.run
    rec = load_model(files.model)
    obs = pd.read_parquet(files.observations)
    rows = []
    if rec is None or obs.empty:
        for name in mesh_file_names(files.fused is not None).values():
            write_mesh(o3d.geometry.TriangleMesh(), files.output_dir / name, f"semval {name}: the run has no model")
    else:
        centres = ModelCameras.of(rec).by_id()
        clouds = {stage: stage_cloud(obs, centres, stage) for stage in MESH_STAGES}
        if files.fused is not None:
            clouds[FUSED_STAGE] = model_cloud(pycolmap.Reconstruction(str(files.fused)))
        truth = ground_truth_surface(rec, files, evaluation.threshold_fraction, options.samples)
        with single_threaded_open3d():  # the rule's one thread; jobs run side by side
            rows = _meshes_and_scores(scene, run, clouds, truth, files, options)
    frame = pd.DataFrame(rows)
    frame = frame.reindex(columns=[c for c in MESH_COLUMNS if c not in ("scene", "run")])
    frame.insert(0, "scene", scene)
    frame.insert(1, "run", run)
    write_table(frame, files.table)
    for row in frame.itertuples():
        logger.info(f"{scene}/{run} {row.stage} {row.mesher}: {row.triangles} triangles, area {row.area:.1f}, "
                    f"free space {row.free_space_share:.3f}, F {row.fscore:.2f}")
    return frame
