"""Feature extraction in chunks (the workflow's extract_features jobs) gives the database one
extraction of all images gives, for any chunking and thread count, before and after matching."""

from __future__ import annotations

import io
import json
import shutil
import sqlite3
import subprocess
import sys

import pandas as pd
import pycolmap
import pytest
from conftest import SHARED, TINY_SYNTHETIC
from PIL import Image
from test_model_writes import disk  # noqa: F401  (the 32 MiB tmpfs fixture)

from semval.sfm.features import (
    CHUNK_TABLE,
    FeatureOptions,
    build_database,
    chunk_count,
    chunk_names,
    extract_chunk,
    extraction_options,
    match_chunks,
    merge_chunks,
)
from semval.synthetic.render import camera_prior, image_names
from semval.synthetic.scene import SyntheticOptions

pytestmark = pytest.mark.slow
SEMVAL = [sys.executable, "-m", "semval"]


def _tables(database) -> dict[str, list[tuple]]:
    """Every row of every table, in storage order: cameras, rigs, frames, images, pose priors,
    keypoints, descriptors, matches, two-view geometries (blobs compared byte for byte)."""
    connection = sqlite3.connect(database)
    names = [row[0] for row in connection.execute("SELECT name FROM sqlite_master WHERE type = 'table'")]
    tables = {name: connection.execute(f"SELECT * FROM {name} ORDER BY rowid").fetchall()
              for name in sorted(set(names) - {CHUNK_TABLE})}
    connection.close()
    return tables


def _chunked(image_dir, names, database, opts, chunks, threads):
    paths = [database.with_name(f"{database.stem}-chunk-{i:04d}.db") for i in range(chunks)]
    for i, path in enumerate(paths):
        extract_chunk(image_dir, chunk_names(names, i, chunks), path, opts)
    return match_chunks(paths, database, opts, threads)


def _colmap_extraction(image_dir, names, database, opts):
    """COLMAP's own single-threaded extraction of all images, as the stage did before chunks."""
    pycolmap.extract_features(database, image_dir, image_names=names, **extraction_options(opts))


def test_chunk_plan_deals_every_image_once_and_evenly():
    names = [f"{i:03d}.jpg" for i in range(41)]
    assert chunk_count(41, 20) == 3 and chunk_count(40, 20) == 2 and chunk_count(0, 20) == 1
    parts = [chunk_names(names, i, 3) for i in range(3)]
    assert sorted(sum(parts, [])) == names and [len(p) for p in parts] == [14, 14, 13]
    assert parts[1][:3] == ["001.jpg", "004.jpg", "007.jpg"]  # each chunk spans the whole set
    assert [chunk_names(names[:2], i, 3) for i in range(3)] == [[names[0]], [names[1]], []]


def test_database_is_identical_for_any_chunking_and_thread_count(tiny_scene, tmp_path):
    synthetic = SyntheticOptions.from_config(TINY_SYNTHETIC)
    names = image_names(synthetic)
    opts = FeatureOptions.from_scene({"max_image_size": 320, "camera_params": camera_prior(synthetic, "SIMPLE_RADIAL")})
    images = tiny_scene / "images"

    shuffled = names[5:] + names[:5][::-1]  # chunks of a manifest in any order

    one = _chunked(images, names, tmp_path / "one.db", opts, chunks=1, threads=1)
    five = _chunked(images, shuffled, tmp_path / "five.db", opts, chunks=5, threads=1)
    workers = build_database(images, shuffled, tmp_path / "workers.db", opts, threads=2)
    reference = _tables(tmp_path / "one.db")
    assert reference["two_view_geometries"] and len(reference["images"]) == len(names)
    assert [row[1] for row in reference["images"]] == sorted(names), "image ids by name, as COLMAP numbers them"
    assert len(reference["cameras"]) == 1
    assert _tables(tmp_path / "five.db") == reference
    counts = {key: value for key, value in one.items() if not key.endswith(("seconds", "chunks", "processes"))}
    assert counts == {key: five[key] for key in counts}
    # 2 extraction workers and 2 matching processes: the same database, match for match
    assert _tables(tmp_path / "workers.db") == reference
    assert {key: workers[key] for key in counts} == counts and workers["matching_processes"] == 2
    assert (one["extraction_chunks"], five["extraction_chunks"], workers["extraction_chunks"]) == (1, 5, 2)

    # and before matching, the merge is COLMAP's own extraction of all images, table for table
    _colmap_extraction(images, names, tmp_path / "colmap.db", opts)
    chunk_paths = sorted(tmp_path.glob("five-chunk-*.db"))
    merge_chunks(chunk_paths, tmp_path / "merged.db", opts.single_camera)
    assert _tables(tmp_path / "merged.db") == _tables(tmp_path / "colmap.db")


def _with_exif(jpeg: bytes, make: str, model: str, focal_35mm: int, gps: tuple[float, float] | None) -> bytes:
    image = Image.open(io.BytesIO(jpeg))
    exif = Image.Exif()
    exif[0x010F], exif[0x0110] = make, model
    exif.get_ifd(0x8769)[0xA405] = focal_35mm  # FocalLengthIn35mmFilm
    if gps:
        exif.get_ifd(0x8825).update({1: "N", 2: (gps[0], 0.0, 0.0), 3: "E", 4: (gps[1], 0.0, 0.0), 5: b"\x00",
                                     6: 100.0})
    out = io.BytesIO()
    image.save(out, "JPEG", quality=95, exif=exif.tobytes())
    return out.getvalue()


def test_automatic_cameras_are_merged_as_colmap_makes_them(tiny_scene, tmp_path):
    """single_camera: false: COLMAP's automatic mode gives a camera per EXIF make, model, focal
    length and size, and each image without those its own; the merge rebuilds that across
    chunk boundaries (GPS pose priors included)."""
    images = tmp_path / "images"
    images.mkdir()
    names = sorted(p.name for p in (tiny_scene / "images").iterdir())
    for k, name in enumerate(names):
        data = (tiny_scene / "images" / name).read_bytes()
        if k % 4 == 1:  # one camera, present in every chunk
            data = _with_exif(data, "Acme", "One", 28, (51.5 + k * 1e-4, 0.1) if k < 6 else None)
        elif k % 4 == 2:  # another, at a larger size
            larger = Image.open(io.BytesIO(data)).resize((400, 300))
            buffer = io.BytesIO()
            larger.save(buffer, "JPEG", quality=95)
            data = _with_exif(buffer.getvalue(), "Acme", "Two", 35, None)
        (images / name).write_bytes(data)  # the rest have no EXIF: a camera each
    opts = FeatureOptions.from_scene({"single_camera": False, "max_image_size": 400})

    _colmap_extraction(images, names, tmp_path / "colmap.db", opts)
    colmap = _tables(tmp_path / "colmap.db")
    assert len(colmap["cameras"]) == 2 + len([k for k in range(len(names)) if k % 4 in (0, 3)])
    assert len(colmap["pose_priors"]) == 2
    for chunks, order in ((1, names), (4, names[::-1])):
        paths = [tmp_path / f"{chunks}-{i}.db" for i in range(chunks)]
        for i, path in enumerate(paths):
            extract_chunk(images, chunk_names(order, i, chunks), path, opts)
        merge_chunks(paths, tmp_path / f"merged-{chunks}.db", opts.single_camera)
        assert _tables(tmp_path / f"merged-{chunks}.db") == colmap, chunks


def test_a_killed_chunk_job_leaves_nothing_and_its_rerun_replaces_the_leftovers(tiny_scene, tmp_path):
    names = image_names(SyntheticOptions.from_config(TINY_SYNTHETIC))[:2]
    output = tmp_path / "features" / "chunk-0000.db"
    output.parent.mkdir()
    for leftover in (".chunk-0000.db.tmp-99", ".chunk-0000.db.tmp-99-wal"):
        (output.parent / leftover).write_bytes(b"half")
    opts = FeatureOptions.from_scene({"max_image_size": 160})
    extract_chunk(tiny_scene / "images", names, output, opts)
    assert sorted(p.name for p in output.parent.iterdir()) == ["chunk-0000.db"]
    with pycolmap.Database.open(str(output)) as db:
        assert db.num_images() == 2


def test_a_full_disk_in_a_chunk_job_or_the_merge_is_one_line_and_leaves_nothing(tiny_scene, disk, tmp_path):  # noqa: F811
    """Both halves of the stage write through COLMAP in a child process (COLMAP aborts the
    process on a full disk): one line naming the output, nothing left, a rerun is valid."""
    names = image_names(SyntheticOptions.from_config(TINY_SYNTHETIC))
    pd.DataFrame({"name": names, "width": 320, "height": 240, "sha1": "x"}).to_csv(tmp_path / "m.csv", index=False)
    scene = json.dumps({"max_image_size": 320})
    log = ["--log", str(tmp_path / "stage.log")]
    chunk = [*SEMVAL, *log, "extract-features", "--scene-config", scene, "--images", str(tiny_scene / "images"),
             "--manifest", str(tmp_path / "m.csv"), "--chunk", "0", "--chunks", "1"]
    assert subprocess.run([*chunk, "--output", str(tmp_path / "chunk.db")], capture_output=True).returncode == 0
    merge = [*SEMVAL, *log, "features", "--scene", "s", "--scene-config", scene, "--chunks", str(tmp_path / "chunk.db"),
             "--database", str(disk / "database.db"), "--summary", str(disk / "features.json"), "--threads", "2"]
    free = shutil.disk_usage(disk).free
    (disk / "filler").write_bytes(b"\0" * (free - 300 * 1024))
    for command, output in ((merge, disk / "database.db"), ([*chunk, "--output", str(disk / "chunk.db")],
                                                            disk / "chunk.db")):
        out = subprocess.run(command, capture_output=True, text=True, timeout=600)
        assert out.returncode == 2, out.stderr[-3000:]
        native = tmp_path / "stage.colmap.log"
        note = f" (COLMAP's output: {native})" if native.stat().st_size else ""  # named where COLMAP wrote
        assert out.stderr.strip().splitlines() == [
            f"error: {output}: No space left on device (COLMAP aborted writing the database); "
            f"free space there or point the results elsewhere{note}"]
        assert sorted(p.name for p in disk.iterdir()) == ["filler"]
        # the log Snakemake shows for the failed job holds the project's lines, no abort trace
        assert "stack trace" not in (tmp_path / "stage.log").read_text()
    (disk / "filler").unlink()
    assert subprocess.run(merge, capture_output=True, text=True, timeout=600).returncode == 0
    assert _tables(disk / "database.db")["images"] == _tables(tmp_path / "chunk.db")["images"]


def test_listed_pairs_are_matched_and_verified_into_the_database_in_place(tiny_scene, tmp_path):
    """The repair's loop pairs go through match_listed_pairs: a pair sequential matching with
    overlap 1 never tried is matched and verified into the database, the rest left as it was."""
    from semval.sfm.features import match_listed_pairs

    synthetic = SyntheticOptions.from_config(TINY_SYNTHETIC)
    names = image_names(synthetic)
    opts = FeatureOptions.from_scene({"max_image_size": 320, "matching": "sequential", "overlap": 1,
                                      "camera_params": camera_prior(synthetic, "SIMPLE_RADIAL")})
    database = tmp_path / "database.db"
    build_database(tiny_scene / "images", names, database, opts, threads=1)
    before = _tables(database)
    with pycolmap.Database.open(str(database)) as db:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        assert not db.exists_matches(ids[names[0]], ids[names[2]])
    match_listed_pairs(database, [(names[0], names[2])], threads=1, output=database)
    with pycolmap.Database.open(str(database)) as db:
        assert db.exists_matches(ids[names[0]], ids[names[2]])
        assert len(db.read_two_view_geometry(ids[names[0]], ids[names[2]]).inlier_matches) > 30
    after = _tables(database)
    assert {k: v for k, v in after.items() if k not in ("matches", "two_view_geometries")} == \
        {k: v for k, v in before.items() if k not in ("matches", "two_view_geometries")}
    assert set(before["matches"]) < set(after["matches"]) and len(after["matches"]) == len(before["matches"]) + 1


@pytest.mark.parametrize("matching", ["exhaustive", "sequential"])
def test_matching_on_more_threads_gives_the_same_database_match_for_match(tiny_scene, tmp_path, matching):
    synthetic = SyntheticOptions.from_config(TINY_SYNTHETIC)
    names = image_names(synthetic)
    opts = FeatureOptions.from_scene({"max_image_size": 320, "matching": matching, "overlap": 3,
                                      "camera_params": camera_prior(synthetic, "SIMPLE_RADIAL")})
    summaries = [build_database(tiny_scene / "images", names, tmp_path / f"{t}.db", opts, threads=t) for t in (1, 3)]
    assert [s["matching_processes"] for s in summaries] == [1, 3]
    assert _tables(tmp_path / "1.db") == _tables(tmp_path / "3.db")


REAL_SETS = ("strecha-fountain-p11", "strecha-herzjesu-p8", "sceaux-castle")


def test_thirty_real_photos_match_the_same_on_one_and_two_threads(tmp_path):
    """The real photos where COLMAP's own two matcher threads now and then lost matches
    (bench/bench_features.py: sequential, overlap 10)."""
    if not all((SHARED / "data" / name / "images").is_dir() for name in REAL_SETS):
        pytest.skip(f"the real photo sets are not in {SHARED / 'data'} (../shared beside the project)")
    images = tmp_path / "images"
    images.mkdir()
    for name in REAL_SETS:
        for photo in sorted((SHARED / "data" / name / "images").iterdir()):
            (images / f"{name}-{photo.name}").symlink_to(photo)
    names = sorted(p.name for p in images.iterdir())
    opts = FeatureOptions.from_scene({"max_image_size": 640, "matching": "sequential", "overlap": 10,
                                      "single_camera": False})  # three cameras, photos of several sizes
    extract_chunk(images, names, tmp_path / "chunk.db", opts)  # once: extraction is tested above
    one = match_chunks([tmp_path / "chunk.db"], tmp_path / "1.db", opts, threads=1)
    two = match_chunks([tmp_path / "chunk.db"], tmp_path / "2.db", opts, threads=2)
    assert len(names) >= 30 and one["verified_pairs"] > 50 and two["matching_processes"] == 2
    assert _tables(tmp_path / "1.db") == _tables(tmp_path / "2.db")
