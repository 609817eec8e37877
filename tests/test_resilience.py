"""Resilience (issue 9) at the workflow level: bad input reaches the terminal as one line and
leaves other scenes alone, a killed run resumes to the same results, two runs of one config
give identical tables, nothing is written outside results/ and .snakemake/, full and
read-only disks, a run whose validated model has no points, and the provenance record."""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import yaml
from conftest import ROOT, TINY_SYNTHETIC

SNAKEMAKE = [sys.executable, "-m", "snakemake", "-s", str(ROOT / "Snakefile")]
SCENE = {"synthetic": TINY_SYNTHETIC, "max_image_size": 320, "segmentation": {"chunk_size": 6}}
RUNS = {"seeds": [0], "mappers": ["incremental"]}
TIMING = ("seconds", "mapping_seconds", "extraction_seconds", "matching_seconds")
RUN = "incremental-seed0"


def _write_config(workdir: Path, scenes: dict, runs: dict = RUNS, name="config.yaml") -> Path:
    path = workdir / name
    path.write_text(yaml.safe_dump({"scenes": scenes, "runs": runs}))
    return path


def _command(workdir: Path, config: Path, *extra) -> list[str]:
    return [*SNAKEMAKE, "--directory", str(workdir), "--configfile", str(config), "--cores", "2", *extra]


def _snakemake(workdir, config, *extra, timeout=900):
    return subprocess.run(_command(workdir, config, *extra), capture_output=True, text=True, timeout=timeout)


def _jobs_run(stdout: str) -> dict[str, int]:
    """Jobs Snakemake started, by rule (from its `localrule NAME:` lines)."""
    counts: dict[str, int] = {}
    for line in stdout.splitlines():
        if line.startswith(("localrule ", "rule ")) and line.rstrip().endswith(":"):
            rule = line.split()[1].rstrip(":")
            counts[rule] = counts.get(rule, 0) + 1
    return counts


def _finished_jobs(stdout: str) -> set[tuple[str, str]]:
    """(rule, log file) of every job Snakemake reported finished: one job each, so a rule with
    several jobs (segment chunks, runs) counts per job."""
    logs, finished = {}, set()
    rule = None
    for line in stdout.splitlines():
        if line.startswith(("localrule ", "rule ")) and line.rstrip().endswith(":"):
            rule, log = line.split()[1].rstrip(":"), ""
        elif line.strip().startswith("log:") and rule:
            log = line.split(":", 1)[1].strip()
        elif line.strip().startswith("jobid:") and rule:
            logs[line.split(":", 1)[1].strip()] = (rule, log)
        elif line.startswith("Finished jobid"):
            jobid = line.split(":", 1)[1].split("(")[0].strip()
            if jobid in logs:
                finished.add(logs[jobid])
    return finished


def _tree_digest(folder: Path) -> dict[str, tuple[str, int]]:
    """Every file under ``folder``: content hash and mtime (to prove nothing was rewritten)."""
    return {str(p.relative_to(folder)): (hashlib.sha1(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _parquet_tables(results: Path) -> dict[str, pd.DataFrame]:
    tables = {}
    for path in sorted(results.rglob("*.parquet")):
        frame = pd.read_parquet(path)
        tables[str(path.relative_to(results))] = frame.drop(columns=[c for c in TIMING if c in frame.columns])
    return tables


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """One uninterrupted run of the tiny scene (every stage, one mapping run)."""
    workdir = tmp_path_factory.mktemp("finished")
    config = _write_config(workdir, {"tiny": SCENE})
    started = time.perf_counter()
    out = _snakemake(workdir, config)
    assert out.returncode == 0, out.stderr[-4000:]
    print(f"tiny workflow: {time.perf_counter() - started:.0f} s")
    return workdir, config, out


def test_nothing_is_written_outside_results_and_snakemake(finished):
    workdir, config, _ = finished
    top = {p.name for p in workdir.iterdir()}
    assert top <= {"results", ".snakemake", config.name}, top
    assert not list(workdir.parent.glob("results*")), "nothing beside the working directory"


def test_provenance_records_versions_models_and_config(finished):
    workdir, _, _ = finished
    record = json.loads((workdir / "results" / "report" / "provenance.json").read_text())
    software = record["software"]
    for key in ("pycolmap", "COLMAP_version", "COLMAP_build", "onnxruntime", "open3d", "snakemake",
                "numpy", "pandas"):
        assert software.get(key), key
    assert record["config"]["scenes"]["tiny"]["max_image_size"] == 320
    assert record["config"]["threads"]["mapping"] == 1, "the resolved config (defaults filled)"
    assert "masks" in record["models"]["tiny"]
    markdown = (workdir / "results" / "report" / "statistics.md").read_text()
    assert "## Provenance" in markdown and software["COLMAP_build"] in markdown
    assert "Provenance" in (workdir / "results" / "report" / "statistics.html").read_text()


def test_provenance_names_model_checksums(tmp_path):
    from semval.report.provenance import model_checksums

    model = tmp_path / "m.onnx"
    model.write_bytes(b"not a network")
    cfg = {"scenes": {"a": {"images": "x", "segmentation": {"model": {"preset": "cityscapes", "path": str(model)}}},
                      "b": {"images": "x", "segmentation": {"model": {"preset": "ade20k", "path": str(tmp_path / "no.onnx")}}}}}
    models = model_checksums(cfg)
    assert models["a"]["sha256"] == hashlib.sha256(b"not a network").hexdigest()
    assert models["a"]["verified"] is False and "not found" in models["b"]["error"]


def _good_images(folder: Path, n=3, size=(64, 48)) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(n):
        cv2.imwrite(str(folder / f"img_{i}.jpg"), rng.integers(0, 255, (size[1], size[0], 3), np.uint8))
    return folder


def test_bad_scenes_fail_with_one_line_each_and_leave_other_scenes_alone(finished, tmp_path):
    """Several bad scenes beside the finished one, in one `snakemake -k` call."""
    workdir, _, _ = finished
    before = _tree_digest(workdir / "results" / "tiny")
    empty = tmp_path / "empty"
    empty.mkdir()
    corrupt = _good_images(tmp_path / "corrupt")
    (corrupt / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    mixed = _good_images(tmp_path / "mixed")
    cv2.imwrite(str(mixed / "z_big.jpg"), np.zeros((100, 120, 3), np.uint8))
    video = tmp_path / "bad.mp4"
    video.write_bytes(b"not a video")
    bad = {
        "missing": ({"images": str(tmp_path / "no_such_folder")}, "no_such_folder: image folder not found"),
        "empty": ({"images": str(empty)}, "empty: no images"),
        "corrupt": ({"images": str(corrupt)}, "broken.jpg: cannot decode image"),
        "mixed": ({"images": str(mixed)}, "z_big.jpg: image size 120x100 differs"),
        "video": ({"video": str(video)}, "bad.mp4: OpenCV cannot open the video"),
    }
    config = _write_config(workdir, {"tiny": SCENE, **{k: v for k, (v, _) in bad.items()}}, name="bad.yaml")
    try:
        out = _snakemake(workdir, config, "-k", "--until", "ingest")
    finally:
        config.unlink()
    assert out.returncode != 0
    terminal = out.stdout + out.stderr
    for scene, (_, message) in bad.items():
        lines = [line for line in terminal.splitlines() if line.startswith("error: ") and message in line]
        assert lines, f"{scene}: no one-line error containing {message!r}"
        log = (workdir / "results" / scene / "logs" / "ingest.log").read_text()
        assert message in log and "Traceback" not in log, scene
        assert not (workdir / "results" / scene / "manifest.csv").exists(), scene
    assert _tree_digest(workdir / "results" / "tiny") == before, "the finished scene was touched"
    # A corrupt image is skipped with a warning naming it, when configured so.
    skip = _write_config(workdir, {"corrupt": {"images": str(corrupt), "on_corrupt": "skip"}}, name="skip.yaml")
    try:
        out = _snakemake(workdir, skip, "--until", "ingest")
    finally:
        skip.unlink()
    assert out.returncode == 0, out.stderr[-3000:]
    assert "broken.jpg" in (workdir / "results" / "corrupt" / "logs" / "ingest.log").read_text()
    assert len(pd.read_csv(workdir / "results" / "corrupt" / "manifest.csv")) == 3
    assert _tree_digest(workdir / "results" / "tiny") == before


@pytest.mark.parametrize("name", ["../escape", "a/b", "..", "x..y"])
def test_scene_names_that_leave_results_stop_the_run_before_any_write(tmp_path, name):
    config = _write_config(tmp_path, {name: {"images": str(tmp_path)}})
    out = _snakemake(tmp_path, config, "-n")
    assert out.returncode != 0
    assert "config error at 'scenes'" in out.stdout + out.stderr
    assert {p.name for p in tmp_path.iterdir()} <= {"config.yaml", ".snakemake"}
    assert not (tmp_path.parent / "escape").exists()


def test_config_typo_and_wrong_type_are_one_line(tmp_path):
    config = _write_config(tmp_path, {"s": {"images": str(tmp_path), "max_image_size": "big"}})
    out = _snakemake(tmp_path, config, "-n")
    lines = [l for l in (out.stdout + out.stderr).splitlines() if "config error at 'scenes.s.max_image_size'" in l]
    assert out.returncode != 0 and len(lines) == 1


def _kill_during(workdir: Path, config: Path, marker: Path, grace: float) -> str:
    """Start the workflow, SIGKILL its whole process group ``grace`` s after ``marker`` appears."""
    log = workdir / "killed-run.txt"
    with open(log, "w") as stream:
        proc = subprocess.Popen(_command(workdir, config), stdout=stream, stderr=subprocess.STDOUT,
                                start_new_session=True)
        deadline = time.monotonic() + 600
        while not marker.exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(grace)
        assert proc.poll() is None, "the workflow finished before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    return log.read_text()


@pytest.mark.slow
def test_killed_run_resumes_to_identical_results_without_recomputing(finished, tmp_path):
    """SIGKILL in the middle of feature extraction, rerun: the same tables as the uninterrupted
    run (which also proves two runs of one config are identical) and no finished job redone."""
    reference, _, _ = finished
    workdir = tmp_path / "killed"
    workdir.mkdir()
    config = _write_config(workdir, {"tiny": SCENE})
    logs = workdir / "results" / "tiny" / "logs"
    first = _kill_during(workdir, config, logs / "extract_features-0000-of-0001.log", 1.0)
    finished_before = {line.split("(Rule: ")[1].rstrip(")") for line in first.splitlines()
                       if line.startswith("Finished jobid") and "(Rule: " in line}
    assert not {"extract_features", "features"} & finished_before and "ingest" in finished_before
    # A killed job leaves no valid-looking output: the databases are written under a temp name.
    assert not list((workdir / "results" / "tiny" / "features").glob("chunk-*.db"))
    assert not (workdir / "results" / "tiny" / "database.db").exists()
    assert not (workdir / "results" / "tiny" / "features.json").exists()
    # Snakemake's lock outlives a SIGKILL; `--unlock` is the documented way to clear it.
    locked = _snakemake(workdir, config)
    if locked.returncode != 0:
        assert "LockException" in locked.stdout + locked.stderr or "cannot be locked" in locked.stdout + locked.stderr
        assert _snakemake(workdir, config, "--unlock").returncode == 0
        rerun = _snakemake(workdir, config)
    else:
        rerun = locked
    assert rerun.returncode == 0, rerun.stderr[-4000:]
    again = _jobs_run(rerun.stdout + rerun.stderr)
    assert again.get("features") == 1 and again.get("reconstruct") == 1
    # jobs are told apart by their log file (a segment chunk still running at the kill is redone)
    started_again = _finished_jobs(rerun.stdout + rerun.stderr)
    redone = {job for job in _finished_jobs(first) & started_again if job[0] != "all"}
    assert not redone, f"finished jobs were recomputed: {redone}"
    ours, theirs = _parquet_tables(workdir / "results"), _parquet_tables(reference / "results")
    assert ours.keys() == theirs.keys()
    for name in ours:
        pd.testing.assert_frame_equal(ours[name], theirs[name], obj=name)
    for name in ("manifest.csv", "runs/incremental-seed0/labelled_points.csv"):
        assert (workdir / "results" / "tiny" / name).read_bytes() == \
            (reference / "results" / "tiny" / name).read_bytes(), name
    leftovers = [p for p in (workdir / "results").rglob(".*") if ".tmp" in p.name]
    assert not leftovers, leftovers


def test_a_run_with_no_points_left_after_validation(finished, tmp_path):
    """Every pixel labelled car (dynamic; sky would not do: its points at a finite depth are
    kept): motion removal empties the model; the stage and the statistics still finish and
    say 0 points."""
    workdir, _, _ = finished
    src = workdir / "results" / "tiny"
    labels = tmp_path / "labels"
    labels.mkdir()
    for label in (src / "labels").glob("*.png"):
        shape = cv2.imread(str(label), cv2.IMREAD_UNCHANGED).shape
        cv2.imwrite(str(labels / label.name), np.full(shape, 13, np.uint8))  # 13 = car
    run_dir = tmp_path / "run"
    seg = json.dumps({"masks": str(labels), "classes": "cityscapes"})
    from semval.validation.stage import ValidationOutputs

    outputs = ValidationOutputs.in_folder(run_dir)
    base = [sys.executable, "-m", "semval", "--log", str(tmp_path / "validate.log")]
    out = subprocess.run([*base, "validate", "--scene", "tiny", "--run", RUN,
                          "--model", str(src / "runs" / RUN / "sparse"),
                          "--result", str(src / "runs" / RUN / "reconstruction.json"), "--labels", str(labels),
                          "--segmentation", seg,
                          *[arg for name in outputs.names()
                            for arg in (f"--{name.replace('_', '-')}", str(getattr(outputs, name)))]],
                         capture_output=True, text=True)
    assert out.returncode == 0, (tmp_path / "validate.log").read_text()[-3000:]
    rows = pd.read_parquet(run_dir / "validation.parquet").set_index("stage")
    assert rows.loc["static", "points"] == 0 and rows.loc["validated", "points"] == 0
    stats = run_dir / "statistics.parquet"
    out = subprocess.run([sys.executable, "-m", "semval", "statistics", "--scene", "tiny", "--run", RUN,
                          "--model", str(src / "runs" / RUN / "sparse"),
                          "--result", str(src / "runs" / RUN / "reconstruction.json"),
                          "--output", str(stats), "--gating", "none",
                          "--registration", str(src / "runs" / RUN / "registration.parquet"),
                          str(run_dir / "validation.parquet")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr[-3000:]
    table = pd.read_parquet(stats).set_index("stage")
    assert table.loc["validated", "points"] == 0 and table.loc["raw", "points"] > 0


def _mount(*args) -> str | None:
    out = subprocess.run(["mount", *args], capture_output=True, text=True)
    return None if out.returncode == 0 else (out.stderr.strip() or "mount failed")


@pytest.fixture()
def small_disk(tmp_path):
    """A 256 KiB tmpfs (unmounted afterwards); skips where mounting is not permitted."""
    where = tmp_path / "disk"
    where.mkdir()
    problem = _mount("-t", "tmpfs", "-o", "size=256k", "tmpfs", str(where)) if shutil.which("mount") else "no mount"
    if problem:
        pytest.skip(f"cannot mount a tmpfs here: {problem}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def test_full_disk_is_one_line_and_leaves_no_partial_output(tmp_path, small_disk):
    images = tmp_path / "big"
    images.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):  # ~4 x 200 KB of noise: more than the disk holds
        cv2.imwrite(str(images / f"n{i}.png"), rng.integers(0, 255, (260, 260, 3), np.uint8))
    workdir = small_disk
    config = tmp_path / "config.yaml"
    config.write_text(yaml.safe_dump({"scenes": {"s": {"images": str(images)}}, "runs": RUNS}))
    out = _snakemake(workdir, config, "--until", "ingest")
    assert out.returncode != 0
    terminal = out.stdout + out.stderr
    errors = [line for line in terminal.splitlines() if line.startswith("error: ")]
    assert errors and "No space left" in errors[0], terminal[-3000:]
    assert not (workdir / "results" / "s" / "manifest.csv").exists()
    assert not (workdir / "results" / "s" / "images").exists()


def test_read_only_results_folder_fails_without_writing(finished, tmp_path):
    workdir, config, _ = finished
    target = tmp_path / "ro"
    shutil.copytree(workdir / "results", target / "results", symlinks=True)
    before = _tree_digest(target / "results")
    (target / "results").chmod(0o755)
    problem = _mount("--bind", str(target / "results"), str(target / "results"))
    if problem:
        pytest.skip(f"cannot bind-mount here: {problem}")
    try:
        problem = _mount("-o", "remount,ro,bind", str(target / "results"))
        if problem:
            pytest.skip(f"cannot remount read-only here: {problem}")
        # Forcing the scene's statistics job to run again must fail up front (Snakemake sees
        # write-protected outputs), naming the file, and change nothing.
        out = _snakemake(target, config, "--forcerun", "statistics")
        terminal = out.stdout + out.stderr
        assert out.returncode != 0
        assert "Write-protected output files" in terminal or "Read-only file system" in terminal, terminal[-1500:]
        # the first job Snakemake finds with a write-protected output is named with its files
        assert re.search(r"affected files:\n\s+results/", terminal), terminal[-1500:]
    finally:
        subprocess.run(["umount", str(target / "results")], check=False)
    assert _tree_digest(target / "results") == before


def test_a_killed_writers_temporary_files_are_removed_by_the_next_write(tmp_path):
    """SIGKILL leaves temporaries that no `finally` removed; the next write of the same output
    removes them (files, SQLite's -wal/-shm, and folders)."""
    from semval.io import atomic_directory, write_bytes

    target = tmp_path / "database.db"
    for name in (".database.db.tmp-1", ".database.db.tmp-1-wal", ".database.db.tmp-1-shm"):
        (tmp_path / name).write_bytes(b"partial")
    (tmp_path / ".other.db.tmp-1").write_bytes(b"not ours")
    write_bytes(target, b"complete")
    assert target.read_bytes() == b"complete"
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.db.tmp-1", "database.db"]
    (tmp_path / ".sparse.tmp-7").mkdir()
    (tmp_path / ".sparse.tmp-7" / "images.bin").write_bytes(b"partial")
    (tmp_path / ".sparse.old-7").mkdir()
    with atomic_directory(tmp_path / "sparse") as folder:
        (folder / "images.bin").write_bytes(b"complete")
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.db.tmp-1", "database.db", "sparse"]
