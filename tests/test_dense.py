"""The dense rule's wiring, without a GPU: what is planned, the undistortion step, the one line
without CUDA, and the mesh stage on a fused model."""

from __future__ import annotations

import shutil
import subprocess
import sys

import cv2  # noqa: F401  (before pycolmap: see test_import_order)
import pandas as pd
import pycolmap
import pytest
from conftest import run_snakemake

from semval.evaluation.options import EvaluationOptions
from semval.meshing.dense import DenseOptions, has_cuda, skipped_line, undistort
from semval.meshing.files import MeshFiles
from semval.meshing.stage import MeshingOptions, mesh_run

pytestmark = pytest.mark.skipif(has_cuda(), reason="these tests are about a machine without CUDA")


def _finished(tiny_workflow):
    assert tiny_workflow.process.returncode == 0, tiny_workflow.process.stderr[-3000:]
    return tiny_workflow.workdir / "results" / "tiny"


def test_without_cuda_the_dense_rule_is_skipped_with_one_line(tiny_workflow):
    _finished(tiny_workflow)
    plan = run_snakemake(tiny_workflow.workdir, tiny_workflow.config, "-n")
    output = plan.stdout + plan.stderr
    assert output.count(skipped_line()) == 1 and "rule dense" not in output
    assert "Nothing to be done" in output
    quiet = run_snakemake(tiny_workflow.workdir, tiny_workflow.config, "-n", "--config", "dense={mode: never}")
    assert "dense: skipped" not in quiet.stdout + quiet.stderr


def test_dense_always_plans_it_and_the_mesh_rule_meshes_its_fused_cloud(tiny_workflow):
    _finished(tiny_workflow)
    plan = run_snakemake(tiny_workflow.workdir, tiny_workflow.config, "-n", "-p", "--config",
                         "dense={mode: always}")
    output = plan.stdout + plan.stderr
    assert plan.returncode == 0, output[-3000:]
    assert "rule dense:" in output and "gpu=1" in output
    assert "--fused results/tiny/runs/incremental-seed0/fused" in output
    assert "results/tiny/runs/incremental-seed0/mesh/fused-delaunay.ply" in output
    assert "dense: skipped" not in output


def test_undistortion_writes_the_dense_workspace(tiny_workflow, tmp_path):
    res = _finished(tiny_workflow)
    workspace = tmp_path / "dense"
    undistort(res / "runs" / "incremental-seed0" / "validated", res / "images", workspace,
              DenseOptions(max_image_size=200, geom_consistency=True))
    model = pycolmap.Reconstruction(str(workspace / "sparse"))
    assert model.num_reg_images() >= 10
    assert all(camera.model.name == "PINHOLE" and max(camera.width, camera.height) <= 200
               for camera in model.cameras.values())
    images = sorted((workspace / "images").iterdir())
    assert len(images) == model.num_reg_images()
    assert max(cv2.imread(str(images[0])).shape[:2]) <= 200
    assert (workspace / "stereo" / "patch-match.cfg").exists()


def test_the_dense_stage_without_cuda_stops_with_one_line_naming_the_fix(tiny_workflow, tmp_path):
    res = _finished(tiny_workflow)
    command = [sys.executable, "-m", "semval", "dense", "--model", str(res / "runs" / "incremental-seed0" / "validated"),
               "--images", str(res / "images"), "--workspace", str(tmp_path / "dense"), "--fused", str(tmp_path / "fused")]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    lines = done.stderr.strip().splitlines()
    assert done.returncode != 0 and len(lines) == 1, done.stderr
    assert "needs pycolmap with CUDA" in lines[0] and "envs/requirements-cuda.txt" in lines[0]
    assert not (tmp_path / "fused").exists()


def test_the_mesh_stage_meshes_a_fused_model_as_a_third_stage(tiny_workflow, tmp_path):
    res = _finished(tiny_workflow)
    run = res / "runs" / "incremental-seed0"
    fused = tmp_path / "fused"  # a fused model has the sparse model's layout: points with tracks
    shutil.copytree(run / "validated", fused)
    files = MeshFiles(scene="tiny", run="incremental-seed0", model=run / "sparse", observations=run / "observations.parquet",
                      output_dir=tmp_path / "mesh", table=tmp_path / "mesh.parquet", fused=fused)
    table = mesh_run(files, MeshingOptions.from_config(), EvaluationOptions.from_config({"threshold_fraction": 0.05}))
    assert table.stage.tolist() == ["raw", "raw", "validated", "validated", "fused", "fused"]
    validated, from_fused = (table[table.stage == s].set_index("mesher") for s in ("validated", "fused"))
    assert (from_fused.points == validated.points).all()
    assert (from_fused.triangles > 0).all()
    assert sorted(p.name for p in (tmp_path / "mesh").iterdir()) == [
        f"{s}-{m}.ply" for s in ("fused", "raw", "validated") for m in ("delaunay", "poisson")]
    assert pd.read_parquet(tmp_path / "mesh.parquet").equals(table)
