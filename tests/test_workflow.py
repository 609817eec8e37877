"""The Snakemake workflow end to end on a tiny synthetic scene, its DAG, and a failed scene."""

import json
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest
from conftest import ROOT, TINY_SYNTHETIC, run_snakemake, write_config

from semval.statistics import COLUMNS, model_statistics


def test_dry_run_lists_one_job_per_stage_and_run(tmp_path):
    config = write_config(tmp_path, {"sq": {"synthetic": TINY_SYNTHETIC}},
                          {"seeds": [0, 1, 2], "mappers": ["incremental", "global"]})
    out = run_snakemake(tmp_path, config, "-n", "--quiet", "rules")
    assert out.returncode == 0, out.stderr[-3000:]
    counts = dict(line.split()[:2] for line in out.stdout.splitlines()
                  if len(line.split()) == 2 and line.split()[1].isdigit())
    # 6 mapped runs, each with its repaired variant (runs.repair, default true)
    assert counts["reconstruct"] == "6" and counts["repair"] == "6" and counts["statistics"] == "12"
    assert counts["registration"] == "12" and counts["validate"] == "12"
    assert counts["features"] == "1" and counts["ingest"] == "1" and counts["aggregate"] == "1"
    assert counts["score_run"] == "12" and counts["compare_runs"] == "1" and counts["report"] == "1"
    no_repair = write_config(tmp_path, {"sq": {"synthetic": TINY_SYNTHETIC}},
                             {"seeds": [0], "mappers": ["incremental"], "repair": False})
    planned = run_snakemake(tmp_path, no_repair, "-n", "--quiet", "rules").stdout.splitlines()
    counts = dict(line.split()[:2] for line in planned if len(line.split()) == 2 and line.split()[1].isdigit())
    assert "repair" not in counts and counts["registration"] == "1" and counts["statistics"] == "1"


def _job_counts(stdout):
    return {line.split()[0]: int(line.split()[1]) for line in stdout.splitlines()
            if len(line.split()) == 2 and line.split()[1].isdigit()}


def test_until_segment_plans_only_ingest_and_segment_jobs(tmp_path):
    images = tmp_path / "imgs"
    images.mkdir()
    for i in range(7):
        cv2.imwrite(str(images / f"i{i}.jpg"), np.zeros((8, 8, 3), np.uint8))
    config = write_config(tmp_path, {"s": {"images": str(images), "segmentation": {"chunk_size": 3}}},
                          {"seeds": [0], "mappers": ["incremental"]})
    out = run_snakemake(tmp_path, config, "-n", "--quiet", "rules", "--until", "segment")
    assert out.returncode == 0, out.stdout[-3000:]
    counts = _job_counts(out.stdout)
    assert counts.get("segment") == 3 and counts.get("ingest") == 1
    assert not {"features", "reconstruct", "validate"} & set(counts)


def test_a_configfile_replaces_the_default_config(tmp_path):
    (tmp_path / "config").mkdir()
    (tmp_path / "config" / "config.yaml").write_text((ROOT / "config" / "config.yaml").read_text())
    config = write_config(tmp_path, {"other": {"synthetic": TINY_SYNTHETIC}}, {"seeds": [0], "mappers": ["global"]})
    out = run_snakemake(tmp_path, config, "-n")
    assert out.returncode == 0
    assert "scene=other" in out.stdout and "scene=square" not in out.stdout


def test_config_typo_stops_the_run_naming_the_key(tmp_path):
    config = write_config(tmp_path, {"sq": {"synthetic": {**TINY_SYNTHETIC, "num_imagse": 3}}},
                          {"seeds": [0], "mappers": ["incremental"]})
    out = run_snakemake(tmp_path, config, "-n")
    assert out.returncode != 0
    assert "config error at 'scenes.sq.synthetic'" in out.stdout + out.stderr
    assert "num_imagse" in out.stdout + out.stderr


@pytest.mark.slow
def test_end_to_end_tiny_scene_and_a_failed_scene(tiny_workflow, tmp_path):
    out, config = tiny_workflow.process, tiny_workflow.config
    assert out.returncode == 0, out.stderr[-4000:]
    res = tiny_workflow.workdir / "results"
    manifest = pd.read_csv(res / "tiny" / "manifest.csv")
    assert len(manifest) == 12 and list(manifest.columns) == ["name", "width", "height", "sha1"]
    assert len([p for p in (res / "tiny" / "images").iterdir() if not p.name.startswith(".")]) == 12
    assert json.loads((res / "tiny" / "features.json").read_text())["verified_pairs"] > 0
    for run in ("incremental-seed0", "global-seed0"):
        run_dir = res / "tiny" / "runs" / run
        table = pd.read_parquet(run_dir / "statistics.parquet")
        assert tuple(table.columns[: len(COLUMNS)]) == COLUMNS
        row = table[table.stage == "raw"].iloc[0]
        assert row.status == "ok" and row.run == run and row.scene == "tiny"
        rec = pycolmap.Reconstruction(str(run_dir / "sparse"))
        for key, value in model_statistics(rec).items():
            assert row[key] == pytest.approx(value), key
        assert row.gt_fraction_within > 0.5
        assert table.stage.tolist() == ["raw", "consistent", "static", "unoccluded", "validated",
                                        "reprojection"]
        for stage in ("consistent", "static", "unoccluded", "validated"):
            corrected = pycolmap.Reconstruction(str(run_dir / stage))
            stage_row = table[table.stage == stage].iloc[0]
            for key, value in model_statistics(corrected).items():
                assert stage_row[key] == pytest.approx(value), (stage, key)
            assert stage_row.points_removed == row.points - stage_row.points
        obs = pd.read_parquet(run_dir / "observations.parquet")
        assert len(obs) == row.observations
        assert {"point3D_id", "image_id", "image_name", "point2D_idx", "x", "y", "X", "Y", "Z",
                "label_id", "label", "drop_consistent", "drop_static", "drop_unoccluded", "drop_validated",
                "drop_reprojection", "occluded"} <= set(obs.columns)
        images = pd.read_parquet(run_dir / "reprojection_images.parquet")
        assert len(images) == row.registered_images and "outlier" in images.columns
        csv = pd.read_csv(run_dir / "labelled_points.csv")
        assert list(csv.columns) == ["imageid", "X2D", "Y2D", "X3D", "Y3D", "Z3D", "INTENSITY",
                                     "SEMANTIC_LABEL"] and len(csv) == len(obs)
        assert (run_dir / "points_validated.ply").stat().st_size > 0
        failed = pd.read_parquet(res / "noise" / "runs" / run / "statistics.parquet")
        assert (failed.status == "failed").all() and failed.reason.iloc[0]
        assert (failed.registered_images == 0).all()
        # the tiny scene's runs are right: the verdict finds one image group and nothing to repair
        verdict = pd.read_parquet(run_dir / "registration.parquet")
        assert len(verdict) == 12 and not verdict.misregistered.any() and (verdict.group[verdict.registered] == 0).all()
        assert {"image_name", "registered", "group", "misregistered", "verdict", "geometric_score", "sequence_score",
                "semantic_score", "occlusion_score", "gt_centre_error", "gt_rotation_error_deg",
                "gt_misregistered"} <= set(verdict.columns)
        # the meshes of the raw and validated points, scored against the GT mesh and the rays
        meshes = pd.read_parquet(run_dir / "mesh.parquet")
        assert meshes[["stage", "mesher"]].values.tolist() == [
            ["raw", "poisson"], ["raw", "delaunay"], ["validated", "poisson"], ["validated", "delaunay"]]
        assert (meshes.fscore > 0.5).all() and (meshes.threshold == row.gt_threshold).all()
        for stage in ("raw", "validated"):
            for mesher in ("poisson", "delaunay"):
                assert f"element face {int(meshes.set_index(['stage', 'mesher']).triangles[stage, mesher])}".encode() \
                    in (run_dir / "mesh" / f"{stage}-{mesher}.ply").read_bytes()[:400]
        assert row.delaunay_fscore == meshes.fscore.iloc[1]
        assert table[table.stage == "validated"].poisson_fscore.iloc[0] == meshes.fscore.iloc[2]
        assert pd.read_parquet(res / "noise" / "runs" / run / "mesh.parquet").empty
        repaired = res / "tiny" / "runs" / f"{run}-repaired"
        assert pd.read_parquet(repaired / "repair.parquet").empty
        assert json.loads((repaired / "reconstruction.json").read_text())["repair"].startswith("nothing to repair")
        assert (repaired / "sparse" / "images.bin").read_bytes() == (run_dir / "sparse" / "images.bin").read_bytes()
        assert row.suspected_misregistered_images == 0 and row.gt_misregistered_images == 0
        # the repaired run's table says how far the repair moved each image: a copy moves none
        moves = pd.read_parquet(repaired / "registration.parquet")
        assert (moves.repair_shift[moves.registered] < 1e-9).all() and not moves.moved_by_repair.any()
        assert "repair_shift" not in verdict
        repaired_raw = pd.read_parquet(repaired / "statistics.parquet").iloc[0]
        assert repaired_raw.repair_moved_images == 0
        assert repaired_raw.points == row.points and repaired_raw.gt_fraction_within == row.gt_fraction_within
        assert pd.read_parquet(res / "noise" / "runs" / f"{run}-repaired" / "statistics.parquet").status.iloc[0] \
            == "failed"
    everything = pd.read_parquet(res / "statistics.parquet")
    assert len(everything[everything.stage == "raw"]) == 16 and len(everything) == 96
    assert set(everything.gating) == {"none", "semantic"}
    gated = everything[(everything.scene == "tiny") & (everything.run == "incremental-seed0-semantic")
                       & (everything.stage == "raw")]
    assert gated.status.iloc[0] == "ok" and gated.registered_images.iloc[0] >= 10
    gating = pd.read_parquet(res / "tiny" / "gating.parquet").iloc[0]
    assert gating.matches_after <= gating.matches_before and gating.pairs_before > 0
    # GT scoring, comparison and ranking, and the self-contained HTML report.
    scored = everything[(everything.scene == "tiny") & (everything.stage == "raw")]
    assert scored.gt_erroneous_fraction.notna().all()
    index = (res / "report" / "index.html").read_text()
    assert "data:image/png;base64," in index
    from semval.report.html import SECTIONS

    assert all(f"id='tiny-{section.key}'" in index for section in SECTIONS)
    assert "Gated vs ungated runs" in index and "inliers after gating" not in index  # titles are in PNGs
    assert "<th>moved by the repair</th>" in index
    assert (res / "report" / "figures" / "tiny" / "matches-after-gating.png").exists()
    # Snakemake's own report collects the same figures.
    smk = run_snakemake(tiny_workflow.workdir, config, "--report", str(tmp_path / "smk-report.html"))
    assert smk.returncode == 0, smk.stdout[-2000:]
    assert (tmp_path / "smk-report.html").stat().st_size > 10000
    assert list((res / "report" / "figures").rglob("*.png"))
    # Segmentation of the synthetic scene imports its GT labels, in chunks of 5 images.
    assert len(list((res / "tiny" / "segmentation").glob("chunk-*.parquet"))) == 3
    labels = sorted((res / "tiny" / "labels").glob("*.png"))
    assert len(labels) == 12 and len(list((res / "tiny" / "labels_vis").glob("*.jpg"))) == 12
    fractions = pd.read_parquet(res / "tiny" / "class_fractions.parquet")
    assert fractions.groupby("image_name").fraction.sum().between(0.99, 1.01).all()
    markdown = (res / "report" / "statistics.md").read_text()
    assert "Raw Sparse Models" in markdown and "| Registered Images |" in markdown
    assert "incremental-seed0" in markdown and "global-seed0" in markdown
    assert "Semantic Consistency Validated" in markdown and "Motion Removed" in markdown
    assert "<table>" in (res / "report" / "statistics.html").read_text()
    # Nothing to do on a rerun: finished jobs are not recomputed.
    again = run_snakemake(tiny_workflow.workdir, config, "-n")
    assert "Nothing to be done" in again.stdout + again.stderr


def _timing(name: str) -> bool:
    """Durations and rates (``seconds``, ``*_seconds``, ``*_per_second``): the one thing a rerun may change."""
    return name.endswith("seconds") or name.endswith("_per_second")
# What a rerun may not change, under results/{scene}/ (the report, logs and benchmarks hold
# times, paths and versions; the databases are compared through what was mapped from them).
COMPARED = ("*.parquet", "*.ply", "*.csv", "*.json", "*.bin")


def _outputs(results: Path) -> dict[str, object]:
    """Every compared file of a finished results folder, timings left out."""
    out = {}
    for pattern in COMPARED:
        for path in sorted(results.rglob(pattern)):
            relative = path.relative_to(results)
            if relative.parts[0] in ("report", "benchmarks") or "logs" in relative.parts \
                    or any(part.startswith(".") for part in relative.parts):
                continue
            if path.suffix == ".parquet":
                frame = pd.read_parquet(path)
                out[str(relative)] = frame.drop(columns=[c for c in frame.columns if _timing(c)])
            elif path.suffix == ".json":
                record = json.loads(path.read_text())
                out[str(relative)] = {k: v for k, v in record.items() if not _timing(k)} \
                    if isinstance(record, dict) else record
            else:
                out[str(relative)] = path.read_bytes()
    return out


@pytest.mark.slow
def test_a_rerun_in_another_folder_gives_identical_tables_models_and_plys(tiny_workflow, tmp_path):
    """The project's stated use is rerunning experiments: the same config in a fresh folder
    gives the same tables (all columns but timings), models, point clouds and meshes, for
    both mappers, gated and not, repaired, validated and meshed."""
    assert tiny_workflow.process.returncode == 0, tiny_workflow.process.stderr[-3000:]
    again = run_snakemake(tmp_path, tiny_workflow.config)
    assert again.returncode == 0, again.stderr[-3000:]
    first, second = _outputs(tiny_workflow.workdir / "results"), _outputs(tmp_path / "results")
    assert first.keys() == second.keys()
    assert any(name.endswith("global-seed0/sparse/points3D.bin") for name in first)
    assert any(name.endswith("mesh/validated-delaunay.ply") for name in first)
    differing = []
    for name, value in first.items():
        if isinstance(value, pd.DataFrame):
            if not value.equals(second[name]):
                differing.append(name)
        elif value != second[name]:
            differing.append(name)
    assert not differing, differing


@pytest.mark.slow
def test_a_finished_project_moved_to_another_folder_plans_nothing(tiny_workflow, tmp_path):
    """Copying a finished project (to scratch space, to another disk) keeps every result: no
    job's parameters may hold the folder it ran in, or the move reruns segmentation and all
    that follows (a synthetic scene's label folder once did)."""
    import shutil

    assert tiny_workflow.process.returncode == 0, tiny_workflow.process.stderr[-3000:]
    moved = tmp_path / "moved"
    shutil.copytree(tiny_workflow.workdir, moved, symlinks=True)
    plan = run_snakemake(moved, moved / tiny_workflow.config.relative_to(tiny_workflow.workdir), "-n")
    assert plan.returncode == 0, plan.stderr[-3000:]
    assert "Nothing to be done" in plan.stdout + plan.stderr, (plan.stdout + plan.stderr)[-3000:]
