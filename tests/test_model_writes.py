"""Outputs a failed, killed or disk-starved job leaves: nothing partial, and a rerun that works.

pycolmap reports no error when a COLMAP model cannot be written (a full disk leaves empty
files), so every model's files are walked, and their records counted, before it replaces
the previous one.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest

from semval.io import write_model
from semval.semantics.chunks import segment_stage
from semval.semantics.files import SegmentFiles
from semval.sfm.mapping import load_model, reconstruct


class EmptyWriter:
    """Stands in for a Reconstruction whose files land empty (what a full disk gives)."""

    def write_binary(self, folder: str) -> None:
        for name in ("cameras.bin", "images.bin", "points3D.bin"):
            (Path(folder) / name).write_bytes(b"")

    def num_reg_images(self) -> int:
        return 3

    def num_points3D(self) -> int:
        return 10

    def compute_num_observations(self) -> int:
        return 30


def test_a_model_that_does_not_read_back_is_an_error_and_the_old_model_stays(tmp_path):
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(pycolmap.Camera(model="PINHOLE", width=8, height=6,
                                                    params=[5, 5, 4, 3], camera_id=1))
    write_model(rec, tmp_path / "sparse")
    before = {p.name: p.read_bytes() for p in (tmp_path / "sparse").iterdir()}
    with pytest.raises(OSError, match="not whole or lost records") as err:
        write_model(EmptyWriter(), tmp_path / "sparse")
    assert err.value.filename == str(tmp_path / "sparse")
    assert {p.name: p.read_bytes() for p in (tmp_path / "sparse").iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]  # no temporary left


class LosingWriter:
    """Writes whole files that lack one point: records lost, every file's counts consistent."""

    def __init__(self, rec: pycolmap.Reconstruction):
        self.rec = rec

    def write_binary(self, folder: str) -> None:
        fewer = pycolmap.Reconstruction(self.rec)
        fewer.delete_point3D(next(iter(fewer.point3D_ids())))
        fewer.write_binary(folder)

    def num_reg_images(self) -> int:
        return self.rec.num_reg_images()

    def num_points3D(self) -> int:
        return self.rec.num_points3D()

    def compute_num_observations(self) -> int:
        return self.rec.compute_num_observations()


@pytest.mark.slow
def test_the_write_check_and_the_bulk_read_count_what_pycolmap_reads(tiny_scene, tiny_database, tmp_path):
    """The guard counts a written model's registered images, points and observations by
    walking its files (no second read); the counts are pycolmap's own, with a frame
    deregistered too, and a model that lost a point is refused."""
    from semval.model_files import binary_model_counts

    database = tmp_path / "database.db"
    shutil.copy(tiny_database, database)
    reconstruct(database, tiny_scene / "images", tmp_path / "run" / "sparse", "incremental", 0, 1)
    rec = pycolmap.Reconstruction(str(tmp_path / "run" / "sparse"))
    rec.deregister_frame(next(iter(rec.frames)))
    write_model(rec, tmp_path / "model")
    back = pycolmap.Reconstruction(str(tmp_path / "model"))
    assert binary_model_counts(tmp_path / "model") == (back.num_reg_images(), back.num_points3D(),
                                                      back.compute_num_observations())
    assert back.num_reg_images() == rec.num_reg_images() and back.num_points3D() == rec.num_points3D()
    with pytest.raises(OSError, match="lost records"):
        write_model(LosingWriter(back), tmp_path / "other")
    assert not (tmp_path / "other").exists()
    # the observations read in bulk from the files are pycolmap's, array for array
    from semval.validation.observations import read_model_observations

    bulk, objects = read_model_observations(tmp_path / "model"), read_model_observations(back)
    for name in ("image_ids", "image_sizes", "image_index", "point2D_idx", "xy", "point3D_id", "points3D_id",
                 "points_xyz"):
        assert np.array_equal(getattr(bulk, name), getattr(objects, name)), name
    assert bulk.image_names == objects.image_names and bulk.num_observations == back.compute_num_observations()


def _mount_tmpfs(where: Path, size: str) -> str | None:
    if not shutil.which("mount"):
        return "no mount command"
    out = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                         capture_output=True, text=True)
    return None if out.returncode == 0 else (out.stderr.strip() or "mount failed")


@pytest.fixture()
def disk(tmp_path):
    """A 32 MiB tmpfs (unmounted afterwards); skips where mounting is not permitted."""
    where = tmp_path / "disk"
    where.mkdir()
    problem = _mount_tmpfs(where, "32m")
    if problem:
        pytest.skip(f"cannot mount a tmpfs here: {problem}")
    yield where
    subprocess.run(["umount", "-l", str(where)], check=False)


def _reconstruct_cli(database: Path, images: Path, run_dir: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "semval", "reconstruct", "--database", str(database), "--images", str(images),
         "--output", str(run_dir / "sparse"), "--result", str(run_dir / "reconstruction.json"),
         "--mapper", "incremental", "--seed", "0", "--threads", "1"],
        capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_a_full_disk_during_reconstruct_is_one_line_and_a_rerun_after_freeing_space_is_valid(
        tiny_scene, tiny_database, disk):
    run_dir = disk / "run"
    run_dir.mkdir()
    # Leave room for the run's private database copy, not for the model written after it.
    free = shutil.disk_usage(disk).free
    room = tiny_database.stat().st_size + 64 * 1024
    (disk / "filler").write_bytes(b"\0" * (free - room))
    out = _reconstruct_cli(tiny_database, tiny_scene / "images", run_dir)
    assert out.returncode == 2, out.stderr[-3000:]
    errors = [line for line in out.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "sparse" in errors[0] and "No space left" in errors[0], out.stderr[-3000:]
    assert "Traceback" not in out.stderr
    assert sorted(p.name for p in run_dir.iterdir()) == []  # no model, no scratch, no temporaries

    (disk / "filler").unlink()
    again = _reconstruct_cli(tiny_database, tiny_scene / "images", run_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    model = load_model(run_dir / "sparse")
    assert model is not None and model.num_reg_images() >= 10 and model.num_points3D() > 100
    assert sorted(p.name for p in run_dir.iterdir()) == ["reconstruction.json", "sparse"]


@pytest.mark.slow
def test_a_killed_runs_scratch_database_is_removed_by_the_next_run(tiny_scene, tiny_database, tmp_path):
    leftover = tmp_path / ".mapping-killed"
    leftover.mkdir()
    shutil.copyfile(tiny_database, leftover / "database.db")
    result = reconstruct(tiny_database, tiny_scene / "images", tmp_path / "sparse", "incremental", 0, threads=1)
    assert result.status == "ok"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sparse"]


def test_a_failed_segment_job_leaves_no_partial_chunk(tmp_path):
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(images / name), np.zeros((6, 8, 3), np.uint8))
    cv2.imwrite(str(masks / "a.png"), np.full((6, 8), 2, np.uint8))  # b has no mask: the job fails
    pd.DataFrame({"name": ["a.png", "b.png"], "width": 8, "height": 6, "sha1": "x"}).to_csv(
        tmp_path / "manifest.csv", index=False)
    chunk = tmp_path / "segmentation" / "chunk-0000"
    with pytest.raises(Exception, match="b"):
        segment_stage(SegmentFiles(images=images, manifest=tmp_path / "manifest.csv", chunk=0, chunks=1, output_dir=chunk,
                                   output=tmp_path / "segmentation" / "chunk-0000.parquet", threads=1),
                      {"masks": str(masks), "classes": "cityscapes", "chunk_size": 2})
    assert not chunk.exists() and not (tmp_path / "segmentation" / "chunk-0000.parquet").exists()
    assert not list((tmp_path / "segmentation").glob(".chunk-0000*"))


@pytest.mark.slow
def test_a_full_disk_during_feature_extraction_is_one_line_and_leaves_no_database(tiny_scene, disk, tmp_path):
    """COLMAP aborts the process when SQLite reports a full disk; the stage runs it in a
    child, so the user gets one line, and no half-written database or its -wal file stays."""
    names = sorted(p.name for p in (tiny_scene / "images").iterdir())
    pd.DataFrame({"name": names, "width": 320, "height": 240, "sha1": "x"}).to_csv(tmp_path / "m.csv", index=False)
    free = shutil.disk_usage(disk).free
    (disk / "filler").write_bytes(b"\0" * (free - 300 * 1024))
    command = [sys.executable, "-m", "semval", "--log", str(tmp_path / "features.log"), "features", "--scene", "s",
               "--scene-config", '{"max_image_size": 320}', "--images", str(tiny_scene / "images"),
               "--manifest", str(tmp_path / "m.csv"), "--database", str(disk / "database.db"),
               "--summary", str(disk / "features.json"), "--threads", "2"]
    out = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert out.returncode == 2, out.stderr[-3000:]
    native = tmp_path / "features.colmap.log"
    note = f" (COLMAP's output: {native})" if native.stat().st_size else ""  # named where COLMAP wrote
    assert out.stderr.strip().splitlines() == [
        f"error: {disk / 'database.db'}: No space left on device (COLMAP aborted writing the database); "
        f"free space there or point the results elsewhere{note}"]
    assert sorted(p.name for p in disk.iterdir()) == ["filler"]
    # COLMAP's abort trace is in the .colmap.log beside the log, not in the log Snakemake shows
    assert "stack trace" not in (tmp_path / "features.log").read_text()
    (disk / "filler").unlink()
    assert subprocess.run(command, capture_output=True, text=True, timeout=600).returncode == 0
    with pycolmap.Database.open(str(disk / "database.db")) as db:
        assert db.num_images() == len(names)


def test_disk_errors_wrapped_by_libraries_are_still_one_line(tmp_path, capsys):
    """pyarrow and image writers keep only the message of ENOSPC; a library may also raise its
    own error while handling one. Both are the user's full disk, not a traceback."""
    from semval.runner import run_stage

    def arrow_like():
        raise OSError("Failed to write results/s/table.parquet: No space left on device")

    def chained():
        try:
            raise OSError(28, "No space left on device", "results/s/figure.png")
        except OSError as err:
            raise RuntimeError("libpng error: Write Error") from err

    def unrelated():
        raise RuntimeError("a bug")

    assert run_stage(None, arrow_like) == 2
    assert run_stage(None, chained) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0] == ("error: Failed to write results/s/table.parquet: No space left on device; free space "
                        "there or point the results elsewhere")
    assert lines[1] == ("error: results/s/figure.png: No space left on device; free space there or point the "
                        "results elsewhere")
    with pytest.raises(RuntimeError, match="a bug"):
        run_stage(None, unrelated)
