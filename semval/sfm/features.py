"""The features stage: SIFT features of a scene's images, extracted in chunks, merged into
the scene's COLMAP database in image order, and matched."""
from __future__ import annotations

import contextlib
import json
import multiprocessing
import shutil
import sqlite3
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, replace
from pathlib import Path

import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.io import InputError, atomic_file, failed_write, read_manifest, write_text
from semval.sfm.files import FeaturesFiles

# single_camera -> COLMAP's camera mode (AUTO: a camera per EXIF make, model, focal length
# and image size; an image without them gets its own)
CAMERA_MODE = {True: pycolmap.CameraMode.SINGLE, False: pycolmap.CameraMode.AUTO}
# What a chunk database adds to COLMAP's tables for the merge: its extraction time and the
# EXIF camera key of each of its cameras (COLMAP keeps that key only while extracting).
CHUNK_TABLE = "semval_extraction"
_FORK = multiprocessing.get_context("fork")


# The keys of a scene's block each stage reads (its rule passes only these): extraction's
# camera and SIFT settings (a synthetic scene's camera comes from its render settings), and
# the merge's and matching's.
EXTRACTION_KEYS = ("camera_model", "camera_params", "max_image_size", "max_num_features", "single_camera",
                   "synthetic")
MATCHING_KEYS = ("matching", "overlap", "single_camera")


def features_keys(scene_cfg: dict) -> tuple[str, ...]:
    """The keys of ``scene_cfg`` the features job's rule passes: the matching settings
    (``overlap`` only where matching is sequential) and the extraction settings too, because
    the chunk databases are temporary: only the features job's own params still say what the
    chunks were extracted with."""
    sequential = scene_cfg.get("matching") == "sequential"
    matching = tuple(key for key in MATCHING_KEYS if key != "overlap" or sequential)
    return tuple(dict.fromkeys(EXTRACTION_KEYS + matching))


@dataclass(frozen=True)
class FeatureOptions:
    """Per-scene feature and matching settings (config keys of a scene; defaults in the schema)."""

    camera_model: str
    max_image_size: int
    max_num_features: int
    matching: str  # exhaustive | sequential
    overlap: int  # sequential matching: neighbours per image
    camera_params: str  # known intrinsics in the camera model's order ("" = from EXIF/guess)
    single_camera: bool  # one camera for all images; false: COLMAP's automatic camera mode

    @classmethod
    def from_scene(cls, scene_cfg: dict | None = None) -> FeatureOptions:
        """From a scene's block; keys it does not set take the schema's defaults."""
        return options_from_config(cls, "scene", scene_cfg)


def chunk_count(image_count: int, chunk_size: int) -> int:
    """How many extraction chunks (``extract_features`` jobs) a scene of ``image_count`` has."""
    return max(1, -(-image_count // chunk_size))


def chunk_names(names: list[str], chunk: int, chunks: int) -> list[str]:
    """Chunk ``chunk`` of ``chunks``: every ``chunks``-th name from the ``chunk``-th on.

    Dealt round-robin rather than cut into consecutive runs, so that every chunk gets a like
    share of each part of the scene: the parts of a photo set (or of a walk) differ in
    features per image, and the slowest chunk sets the stage's wall time. The chunks are
    planned from the image count known before ingest, and any count fits them.
    """
    return names[chunk::chunks]


def extract_chunk(image_dir: Path, image_names: list[str], database: Path, opts: FeatureOptions) -> None:
    """SIFT features of ``image_names`` into a chunk database of their own, written atomically.

    One thread: COLMAP's multi-threaded extraction numbers the images in the order its
    threads finish them (measured here: frame_0004 got id 4, frame_0003 id 5), so image ids,
    and the pairs and models keyed by them, change from run to run. On one thread an image's
    features do not depend on the other images of its chunk, so chunks extracted in parallel
    and merged (``match_chunks``) give the database one extraction of all would.
    """
    with atomic_file(Path(database)) as tmp:
        _in_child(Path(database), _extract, tmp, Path(image_dir), image_names, opts)


def match_chunks(chunks: list[Path], database: Path, opts: FeatureOptions, threads: int) -> dict:
    """The scene's database from its chunk databases, matched; written atomically."""
    with atomic_file(Path(database)) as tmp:
        return _merge_and_match([Path(c) for c in chunks], tmp, Path(database), opts, threads)


def build_database(image_dir: Path, image_names: list[str], database: Path,
                   opts: FeatureOptions, threads: int) -> dict:
    """Extract SIFT features and match them; write ``database`` atomically.

    The images are split into ``threads`` chunks, extracted by as many worker processes at
    once (each on one thread) beside ``database``, then merged and matched: the same
    database as the workflow's chunk jobs give, for any chunking and thread count.
    """
    database = Path(database)
    with atomic_file(database) as tmp:  # the chunks are its temporary siblings, removed with it
        chunks = [tmp.with_name(f"{tmp.name}-chunk-{i:04d}.db") for i in range(threads)]
        parts = [chunk_names(list(image_names), i, threads) for i in range(threads)]
        with ProcessPoolExecutor(max_workers=threads, mp_context=_FORK) as pool, _write_failures(database):
            list(pool.map(_extract, chunks, [Path(image_dir)] * threads, parts, [opts] * threads))
        return _merge_and_match(chunks, tmp, database, opts, threads)


class _DatabaseNotWritten(Exception):
    """A database could not be created or written in a child process."""


@contextlib.contextmanager
def _writing():
    """Database writes: pycolmap raises RuntimeError where SQLite cannot create or write the
    file (a full disk, where COLMAP itself does not abort) and sqlite3 its own error, neither
    with an errno."""
    try:
        yield
    except (RuntimeError, sqlite3.Error):
        raise _DatabaseNotWritten from None


@contextlib.contextmanager
def _write_failures(output: Path):
    """COLMAP aborts the process when a database write fails (a full disk), so the work runs in
    child processes: a child's death, or a database it could not write, is one line naming
    ``output``."""
    try:
        yield
    except (BrokenProcessPool, _DatabaseNotWritten):
        raise failed_write(output, output.parent, "COLMAP aborted writing the database") from None


def _in_child(output: Path, work, *args):
    """``work(*args)`` in a child process (see _write_failures)."""
    with ProcessPoolExecutor(max_workers=1, mp_context=_FORK) as pool, _write_failures(output):
        return pool.submit(work, *args).result()


def extraction_options(opts: FeatureOptions) -> dict:
    """``pycolmap.extract_features``'s keyword options for ``opts``: on the CPU, one thread."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    reader.camera_params = opts.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.num_threads = 1
    extraction.use_gpu = False
    extraction.sift.max_num_features = opts.max_num_features
    return {"camera_mode": CAMERA_MODE[opts.single_camera], "reader_options": reader,
            "extraction_options": extraction, "device": pycolmap.Device.cpu}


def _extract(database: Path, image_dir: Path, image_names: list[str], opts: FeatureOptions) -> None:
    started = time.perf_counter()
    with _writing():
        pycolmap.Database.open(str(database)).close()  # so that an empty chunk has COLMAP's tables too
        if image_names:  # (no names would mean every image of the folder)
            pycolmap.extract_features(database, image_dir, image_names=image_names, **extraction_options(opts))
    keys = {} if opts.single_camera else _camera_keys(database, image_dir)
    connection = sqlite3.connect(database)
    with _writing(), connection:
        connection.execute(f"CREATE TABLE {CHUNK_TABLE} (seconds REAL NOT NULL, camera_keys TEXT NOT NULL)")
        connection.execute(f"INSERT INTO {CHUNK_TABLE} VALUES (?, ?)", (time.perf_counter() - started, json.dumps(keys)))
    connection.close()


def _camera_keys(database: Path, image_dir: Path) -> dict[str, str | None]:
    """Camera id -> the EXIF key (make, model, focal length, size) COLMAP's automatic mode
    gave it a camera by, read from its first image; None for an image without one."""
    with pycolmap.Database.open(str(database)) as db:
        first = {}
        for image in sorted(db.read_all_images(), key=lambda im: im.image_id):
            first.setdefault(image.camera_id, image.name)
    return {str(camera): pycolmap.Bitmap.read(str(image_dir / name), False).exif_camera_model()
            for camera, name in first.items()}


def merge_chunks(chunks: list[Path], database: Path, single_camera: bool) -> float:
    """Write the chunks' cameras, rigs, frames, images, pose priors, keypoints and descriptors
    into the empty ``database`` as one extraction of all their images would have: image ids
    by image name (COLMAP sorts the names it is given); one camera for all (single_camera) or,
    as COLMAP's automatic mode, one per EXIF key across chunks (an image without one has its
    own); a rig per camera. Returns the chunks' extraction seconds in all."""
    cameras_by_key: dict[str, int] = {}
    camera_ids: dict[tuple[int, int], int] = {}  # (chunk, its camera id) -> merged camera id
    with contextlib.ExitStack() as stack:
        records = [_chunk_record(chunk) for chunk in chunks]
        dbs = [stack.enter_context(pycolmap.Database.open(str(chunk))) for chunk in chunks]
        cameras = [{camera.camera_id: camera for camera in db.read_all_cameras()} for db in dbs]
        priors = [{prior.corr_data_id.id: prior for prior in db.read_all_pose_priors()} for db in dbs]
        images = sorted(((image.name, k, image) for k, db in enumerate(dbs) for image in db.read_all_images()),
                        key=lambda entry: entry[0])
        with _writing():
            merged = stack.enter_context(pycolmap.Database.open(str(database)))
        for name, k, image in images:
            keypoints, descriptors = dbs[k].read_keypoints(image.image_id), dbs[k].read_descriptors(image.image_id)
            with _writing():
                if (k, image.camera_id) not in camera_ids:
                    camera_ids[k, image.camera_id] = _merged_camera(
                        merged, cameras[k][image.camera_id], records[k][1].get(str(image.camera_id)), single_camera,
                        cameras_by_key, name)
                _write_image(merged, name, camera_ids[k, image.camera_id], priors[k].get(image.image_id),
                             keypoints, descriptors)
    return sum(seconds for seconds, _ in records)


def _write_image(merged: pycolmap.Database, name: str, camera_id: int, prior: pycolmap.PosePrior | None,
                 keypoints, descriptors: pycolmap.FeatureDescriptors) -> None:
    """The next image of ``merged`` with its frame (in its camera's rig), pose prior and features."""
    image = pycolmap.Image(name=name, camera_id=camera_id, image_id=merged.num_images() + 1)
    merged.write_image(image, use_image_id=True)
    frame = pycolmap.Frame()
    frame.frame_id = image.image_id
    frame.rig_id = camera_id  # rigs are made one per camera, in step
    frame.add_data_id(image.data_id)
    merged.write_frame(frame, use_frame_id=True)
    if prior is not None:
        prior.corr_data_id = image.data_id
        merged.write_pose_prior(prior)
    merged.write_keypoints(image.image_id, keypoints)
    merged.write_descriptors(image.image_id, descriptors)


def _chunk_record(chunk: Path) -> tuple[float, dict[str, str | None]]:
    """A chunk's extraction seconds and camera keys (its CHUNK_TABLE row)."""
    connection = sqlite3.connect(chunk)
    seconds, keys = connection.execute(f"SELECT seconds, camera_keys FROM {CHUNK_TABLE}").fetchone()
    connection.close()
    return seconds, json.loads(keys)


def _merged_camera(merged: pycolmap.Database, camera: pycolmap.Camera, key: str | None, single_camera: bool,
                   cameras_by_key: dict[str, int], image_name: str) -> int:
    """The merged database's camera for a chunk's camera, written with its rig when new."""
    if single_camera and merged.num_cameras():
        shared = merged.read_camera(1)
        if (shared.width, shared.height) != (camera.width, camera.height):
            raise InputError(f"{image_name}: {camera.width}x{camera.height}, the scene's one camera is "
                             f"{shared.width}x{shared.height}; rerun ingest, or set single_camera: false")
        return 1
    if key is not None and key in cameras_by_key:
        return cameras_by_key[key]
    camera.camera_id = merged.num_cameras() + 1
    merged.write_camera(camera, use_camera_id=True)
    rig = pycolmap.Rig()
    rig.rig_id = camera.camera_id
    rig.add_ref_sensor(camera.sensor_id)
    merged.write_rig(rig, use_rig_id=True)
    if key is not None:
        cameras_by_key[key] = camera.camera_id
    return camera.camera_id


def _merge_and_match(chunks: list[Path], database: Path, output: Path, opts: FeatureOptions, threads: int) -> dict:
    """The chunks merged into ``database`` (the temporary of ``output``) and matched, each
    step in child processes (see _write_failures); the summary of the matched database."""
    started = time.perf_counter()
    extraction_seconds = _in_child(output, merge_chunks, chunks, database, opts.single_camera)
    merged = time.perf_counter()
    processes = _match(database, output, opts, threads)
    return {**_in_child(output, _database_summary, database),
            "extraction_chunks": len(chunks),
            "extraction_seconds": round(extraction_seconds, 3),
            "merge_seconds": round(merged - started, 3),
            "matching_processes": processes,
            "matching_seconds": round(time.perf_counter() - merged, 3)}


def _database_summary(database: Path) -> dict:
    with pycolmap.Database.open(str(database)) as db:
        return {"images": int(db.num_images()),
                "keypoints": int(db.num_keypoints()),
                "matched_pairs": int(db.num_matched_image_pairs()),
                "verified_pairs": int(db.num_verified_image_pairs()),
                "inlier_matches": int(db.num_inlier_matches())}


def _match(database: Path, output: Path, opts: FeatureOptions, threads: int) -> int:
    """Exhaustive or sequential matching: COLMAP's own pair list (its pair generator, as its
    exhaustive or sequential matcher would make it), matched in blocks (_match_in_blocks)."""
    return _match_in_blocks(database, output, _in_child(output, pair_list, database, opts), threads)


def _match_in_blocks(database: Path, output: Path, pairs: list[tuple[str, str]], threads: int) -> int:
    """Match and verify (seeded) ``pairs`` into ``database`` in up to ``threads`` processes of
    one matching thread each; returns how many ran.

    The list is cut into contiguous blocks; each process matches one block on a copy of
    ``database`` without its matches, and the blocks' matches and two-view geometries are
    copied into ``database`` by pair id. A pair's matches and seeded verification depend on
    that pair alone (measured: identical pair for pair for any cut), so the database is the
    same for any thread count. COLMAP's matcher threads sharing one process did not give
    that: now and then a pair got other raw matches (docs/guide.md, Checking a rerun); unseeded
    RANSAC gave other inlier counts (3592-3616 on the tiny test scene).
    """
    if not pairs:
        return 0
    count = min(threads, len(pairs))
    size = -(-len(pairs) // count)
    blocks = [pairs[k * size:(k + 1) * size] for k in range(count)]
    copies = [database.with_name(f"{database.name}-match-{k:04d}.db") for k in range(count)]
    try:
        with ProcessPoolExecutor(max_workers=count, mp_context=_FORK) as pool, _write_failures(output):
            list(pool.map(_match_block, [database] * count, copies, blocks))
            with _writing():  # SQLite only, no COLMAP to abort: in this process
                _copy_matches(copies, database)
    finally:
        for copy in copies:
            copy.unlink(missing_ok=True)
    return count


def pair_list(database: Path, opts: FeatureOptions) -> list[tuple[str, str]]:
    """The image pairs (by name) COLMAP's exhaustive or sequential matcher would match, in its order."""
    with pycolmap.Database.open(str(database)) as db:
        if opts.matching == "sequential":
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = opts.overlap
            generator = pycolmap.SequentialPairGenerator(pairing, db)
        else:
            generator = pycolmap.ExhaustivePairGenerator(pycolmap.ExhaustivePairingOptions(), db)
        pairs = generator.all_pairs()
        names = {image.image_id: image.name for image in db.read_all_images()}
    return [(names[a], names[b]) for a, b in pairs]


def _match_block(database: Path, copy: Path, pairs: list[tuple[str, str]]) -> None:
    shutil.copyfile(database, copy)
    with _writing(), pycolmap.Database.open(str(copy)) as db:
        db.clear_matches()
        db.clear_two_view_geometries()
    _match_listed(copy, pairs)


def _copy_matches(copies: list[Path], database: Path) -> None:
    """Every block's matches and two-view geometries into ``database``, row for row in one
    transaction; a pair ``database`` already has is kept, as COLMAP's matcher skips it.
    Copied as SQLite rows: pycolmap's readers leave out the pairs whose matching found
    nothing, which COLMAP writes too (so that it never matches them again)."""
    connection = sqlite3.connect(database)
    try:
        with connection:
            for k, copy in enumerate(copies):
                connection.execute(f"ATTACH DATABASE ? AS block{k}", (str(copy),))
                for table in ("matches", "two_view_geometries"):
                    connection.execute(f"INSERT OR IGNORE INTO {table} SELECT * FROM block{k}.{table}")
    finally:
        connection.close()


def _matching_options() -> tuple[pycolmap.FeatureMatchingOptions, pycolmap.TwoViewGeometryOptions]:
    """One matching thread (parallel matching is in processes, _match_in_blocks), seeded RANSAC."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = 1
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    return matching, verification


def match_listed_pairs(database: Path, pairs: list[tuple[str, str]], threads: int, output: Path) -> None:
    """Match and verify the image ``pairs`` (by name) into ``database`` in place, as the
    features stage matches (_match_in_blocks; a failure names ``output``, the file
    ``database`` is the temporary of)."""
    _match_in_blocks(Path(database), Path(output), list(pairs), threads)


def _match_listed(database: Path, pairs: list[tuple[str, str]]) -> None:
    matching, verification = _matching_options()
    with tempfile.TemporaryDirectory(prefix=".pairs-", dir=database.parent) as scratch:
        listing = Path(scratch) / "pairs.txt"
        listing.write_text("".join(f"{a} {b}\n" for a, b in pairs))
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(listing)
        with _writing():
            pycolmap.match_image_pairs(database, matching_options=matching, pairing_options=pairing,
                                       verification_options=verification, device=pycolmap.Device.cpu)


def scene_options(scene_cfg: dict) -> FeatureOptions:
    """A scene's feature options; a synthetic scene's camera is known from its render settings."""
    opts = FeatureOptions.from_scene(scene_cfg)
    if "synthetic" in scene_cfg and not opts.camera_params:
        from semval.synthetic.render import camera_prior
        from semval.synthetic.scene import SyntheticOptions

        synthetic = SyntheticOptions.from_config(scene_cfg["synthetic"])
        opts = replace(opts, camera_params=camera_prior(synthetic, opts.camera_model))
    return opts


def extract_stage(scene_config: dict, images: Path, manifest: Path, chunk: int, chunks: int, output: Path) -> None:
    """One ``extract_features`` job: chunk ``chunk`` of ``chunks`` of the manifest's images."""
    names = chunk_names(read_manifest(manifest)["name"].tolist(), chunk, chunks)
    extract_chunk(images, names, output, scene_options(scene_config))
    logger.info("chunk %d of %d: %d images", chunk, chunks, len(names))


def features_stage(files: FeaturesFiles, scene_config: dict) -> dict:
    """The features stage: the scene's matched database and a JSON summary of it.

    The workflow extracts in ``extract_features`` jobs and passes their databases as
    ``files.chunks``; without them (the stage run by hand) the manifest's images are
    extracted here first, in ``files.threads`` chunks at once. Matching runs in
    ``files.threads`` processes (_match_in_blocks).
    """
    if not files.chunks and (files.images is None or files.manifest is None):
        raise InputError("the features stage needs the chunk databases, or the images and their manifest")
    opts = scene_options(scene_config)
    if files.chunks:
        summary = match_chunks(files.chunks, files.database, opts, files.threads)
    else:
        summary = build_database(files.images, read_manifest(files.manifest)["name"].tolist(), files.database, opts,
                                 files.threads)
    summary["scene"] = files.scene
    write_text(Path(files.summary), json.dumps(summary, indent=2))
    logger.info("%s: %s", files.scene, summary)
    return summary
