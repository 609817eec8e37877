"""What the report reads, by name. The report rule declares exactly these files as its
inputs and hands them to the report as one manifest (scene -> its files and each run's), and
the report opens nothing else: a file the rule does not declare is, for the report, absent.
A light module: the rule files build the manifest with it."""

from __future__ import annotations

from collections.abc import Iterable

SCENE_FILES = {"ranking": "comparison/ranking.parquet", "pairs": "comparison/pairs.parquet",
               "classes": "class_fractions.parquet", "images": "images", "labels": "labels",
               "database": "database.db", "capture_order": "capture_order.json"}
GATING_FILES = {"gating": "gating.parquet", "gating_pairs": "gating_pairs.parquet"}  # runs.gating semantic
SYNTHETIC_FILES = {"synthetic": "synthetic"}  # the rendered scene: its masks and GT mesh
RUN_FILES = {"model": "sparse", "observations": "observations.parquet", "registration": "registration.parquet",
             "alignment": "registration.json"}
GT_RUN_FILES = {"scoring": "scoring.parquet", "gt_points": "gt_points.parquet"}  # scenes with ground truth
MESH_TABLE = {"mesh": "mesh.parquet"}  # meshing.enabled, with the meshes themselves (mesh_PLY key -> mesh/PLY)


def scene_inputs(results: str, scene: str, runs: Iterable[str], *, ground_truth: bool, gating: bool,
                 synthetic: bool, meshes: dict[str, str] | None) -> dict:
    """The report's inputs of one scene: ``{"files": {name: path}, "runs": {run: {name: path}}}``;
    ``meshes`` (the mesh rule's file names by ``{stage}_{mesher}``) when meshing is on."""
    folder = f"{results}/{scene}"
    files = {**SCENE_FILES, **(GATING_FILES if gating else {}), **(SYNTHETIC_FILES if synthetic else {})}
    per_run = {**RUN_FILES, **(GT_RUN_FILES if ground_truth else {}),
               **({**MESH_TABLE, **{f"mesh_{key}": f"mesh/{name}" for key, name in meshes.items()}}
                  if meshes is not None else {})}
    return {"files": {name: f"{folder}/{path}" for name, path in files.items()},
            "runs": {run: {name: f"{folder}/runs/{run}/{path}" for name, path in per_run.items()} for run in runs}}


def grouped(manifest: dict[str, dict]) -> dict[str, list[str]]:
    """The manifest's paths grouped by name over scenes and runs (the rule's named inputs)."""
    groups: dict[str, list[str]] = {}
    for scene in manifest.values():
        for name, path in scene["files"].items():
            groups.setdefault(name, []).append(path)
        for files in scene["runs"].values():
            for name, path in files.items():
                groups.setdefault(name, []).append(path)
    return groups
