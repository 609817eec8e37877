"""COLMAP stages through pycolmap: features + matching into a database, seeded mapping runs."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import semval  # noqa: F401  (import order: cv2 before pycolmap)
import pycolmap

from semval.io import InputError, atomic_directory, write_text

MAPPERS = ("incremental", "global")


@dataclass(frozen=True)
class FeatureOptions:
    """Per-scene feature and matching settings (config keys of a scene)."""

    camera_model: str = "SIMPLE_RADIAL"
    max_image_size: int = 1600
    max_num_features: int = 8192
    matching: str = "exhaustive"  # exhaustive | sequential
    overlap: int = 10  # sequential matching: neighbours per image
    camera_params: str = ""  # known intrinsics in the camera model's order ("" = from EXIF/guess)

    @classmethod
    def from_scene(cls, scene_cfg: dict) -> "FeatureOptions":
        known = set(cls.__dataclass_fields__)
        return cls(**{k: v for k, v in scene_cfg.items() if k in known})


def build_database(image_dir: Path, image_names: list[str], database: Path,
                   opts: FeatureOptions, threads: int) -> dict:
    """Extract SIFT features (one shared camera) and match them; write ``database`` atomically.

    Matching is done once per scene and shared by every run of it. Extraction runs on one
    thread and two-view verification is seeded: measured here, multi-threaded CPU extraction
    gave different keypoints for the same images and unseeded RANSAC different inlier counts
    (3592-3616 on the tiny test scene), so two runs of one config gave different tables.
    Matching itself keeps ``threads`` (seeded, it gave identical databases).
    """
    database = Path(database)
    database.parent.mkdir(parents=True, exist_ok=True)
    tmp = database.with_name(f".{database.name}.tmp")
    tmp.unlink(missing_ok=True)
    started = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = opts.camera_model
    reader.camera_params = opts.camera_params
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = opts.max_image_size
    extraction.num_threads = 1
    extraction.use_gpu = False
    extraction.sift.max_num_features = opts.max_num_features
    pycolmap.extract_features(tmp, image_dir, image_names=image_names,
                              camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)
    extracted = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.use_gpu = False
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = 0
    if opts.matching == "sequential":
        pairing = pycolmap.SequentialPairingOptions()
        pairing.overlap = opts.overlap
        pairing.num_threads = threads
        pycolmap.match_sequential(tmp, matching_options=matching, pairing_options=pairing,
                                  verification_options=verification, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(tmp, matching_options=matching, verification_options=verification,
                                  device=pycolmap.Device.cpu)
    db = pycolmap.Database.open(str(tmp))
    summary = {
        "images": int(db.num_images()),
        "keypoints": int(db.num_keypoints()),
        "matched_pairs": int(db.num_matched_image_pairs()),
        "verified_pairs": int(db.num_verified_image_pairs()),
        "inlier_matches": int(db.num_inlier_matches()),
        "extraction_seconds": round(extracted - started, 3),
        "matching_seconds": round(time.perf_counter() - extracted, 3),
    }
    db.close()
    tmp.replace(database)
    return summary


@dataclass
class RunResult:
    """What a mapping run produced; written next to the model as ``reconstruction.json``."""

    mapper: str
    seed: int
    status: str  # ok | failed
    reason: str = ""
    models: int = 0
    other_models: int = 0
    other_model_sizes: list[int] | None = None
    registered_images: int = 0
    seconds: float = 0.0


def run_id(mapper: str, seed: int, gating: str | None = None) -> str:
    """The run id of the config's ``runs`` grid, e.g. ``incremental-seed0``."""
    return f"{mapper}-seed{seed}" + (f"-{gating}" if gating and gating != "none" else "")


def _incremental_options(seed: int, threads: int) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.num_threads = threads
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = threads
    opts.triangulation.random_seed = seed
    return opts


def _global_options(seed: int, threads: int) -> pycolmap.GlobalPipelineOptions:
    opts = pycolmap.GlobalPipelineOptions()
    opts.random_seed = seed
    opts.num_threads = threads
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = threads
    opts.mapper.rotation_averaging.random_seed = seed
    opts.mapper.global_positioning.random_seed = seed
    opts.mapper.global_positioning.use_gpu = False
    opts.mapper.bundle_adjustment.ceres.use_gpu = False
    return opts


def _progress_printer(total: int):
    """A callback printing one progress line per registered image (hloc-style progress)."""
    state = {"n": 0, "t0": time.perf_counter()}

    def tick() -> None:
        state["n"] += 1
        elapsed = time.perf_counter() - state["t0"]
        print(f"[mapping] registered {state['n']}/{total} images, {elapsed:.1f} s", file=sys.stderr,
              flush=True)

    return tick


def reconstruct(database: Path, image_dir: Path, output: Path, mapper: str, seed: int,
                threads: int) -> RunResult:
    """Run one seeded mapping; keep the largest model in ``output`` (COLMAP binary).

    A run that registers nothing still succeeds as a job: ``output`` is left empty and the
    result says ``failed`` and why, so the rest of the workflow completes.
    """
    if mapper not in MAPPERS:
        raise InputError(f"runs.mappers: unknown mapper '{mapper}'; use one of {', '.join(MAPPERS)}")
    output = Path(output)
    pycolmap.set_random_seed(seed)
    started = time.perf_counter()
    result = RunResult(mapper=mapper, seed=seed, status="failed")
    with tempfile.TemporaryDirectory(prefix=".mapping-", dir=output.parent) as scratch:
        # COLMAP writes to any database it opens (mappers included); each run works on a
        # private copy so the scene's shared database and its timestamp stay untouched.
        private_db = Path(scratch) / "database.db"
        shutil.copyfile(database, private_db)
        db = pycolmap.Database.open(str(private_db))
        total = int(db.num_images())
        db.close()
        try:
            if mapper == "incremental":
                models = pycolmap.incremental_mapping(
                    private_db, image_dir, scratch, options=_incremental_options(seed, threads),
                    next_image_callback=_progress_printer(total))
            else:
                models = pycolmap.global_mapping(private_db, image_dir, scratch,
                                                 options=_global_options(seed, threads))
        except RuntimeError as err:  # COLMAP gives up (e.g. no initial pair) by raising
            models = {}
            result.reason = f"COLMAP {mapper} mapping raised: {err}".splitlines()[0]
        ranked = sorted(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()),
                        reverse=True)
        with atomic_directory(output) as tmp:
            if ranked and ranked[0].num_reg_images() > 0:
                best = ranked[0]
                best.write_binary(str(tmp))
                result.status = "ok"
                result.registered_images = int(best.num_reg_images())
            elif not result.reason:
                result.reason = (f"COLMAP {mapper} mapping registered no images "
                                 f"({total} in the database): too few verified matches between them")
        result.models = len(ranked)
        result.other_models = max(len(ranked) - 1, 0)
        result.other_model_sizes = [int(r.num_reg_images()) for r in ranked[1:]]
    result.seconds = round(time.perf_counter() - started, 3)
    return result


def write_run_result(result: RunResult, path: Path) -> None:
    write_text(Path(path), json.dumps(asdict(result), indent=2))


def read_run_result(path: Path) -> RunResult:
    return RunResult(**json.loads(Path(path).read_text()))


def load_model(path: Path) -> pycolmap.Reconstruction | None:
    """The model in ``path``, or None where the run produced none (an empty directory)."""
    path = Path(path)
    if not (path / "images.bin").exists():
        return None
    return pycolmap.Reconstruction(str(path))


def features_stage(scene: str, scene_cfg: dict, image_dir: Path, manifest: Path, database: Path,
                   summary_path: Path, synthetic_dir: Path | None, threads: int) -> dict:
    """The features stage: the scene's matched database and a JSON summary of it."""
    from semval.ingest import read_manifest

    opts = FeatureOptions.from_scene(scene_cfg)
    if "synthetic" in scene_cfg and not opts.camera_params:
        from semval.synthetic import SyntheticOptions, camera_prior

        synthetic = SyntheticOptions.from_config(scene_cfg["synthetic"])
        opts = replace(opts, camera_params=camera_prior(synthetic, opts.camera_model))
    names = read_manifest(manifest)["name"].tolist()
    summary = build_database(image_dir, names, database, opts, threads)
    summary["scene"] = scene
    write_text(Path(summary_path), json.dumps(summary, indent=2))
    print(f"[features] {scene}: {summary}", flush=True)
    return summary


def reconstruct_stage(database: Path, image_dir: Path, output: Path, result_path: Path,
                      mapper: str, seed: int, threads: int) -> RunResult:
    """The reconstruct stage: one run's model and its ``reconstruction.json``."""
    result = reconstruct(database, image_dir, output, mapper, seed, threads)
    write_run_result(result, result_path)
    print(f"[reconstruct] {mapper} seed {seed}: {result.status} {result.reason}".rstrip(), flush=True)
    return result
