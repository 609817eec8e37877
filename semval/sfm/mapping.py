"""The reconstruct stage: one seeded COLMAP mapping run (incremental or global) through
pycolmap, its model and its ``reconstruction.json``."""

from __future__ import annotations

import contextlib
import json
import shutil
import sqlite3
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap
from tqdm import tqdm

from semval import logger
from semval.io import InputError, atomic_directory, write_model, write_text
from semval.sfm.files import ReconstructFiles

MAPPERS = ("incremental", "global")
GLOBAL_RETRY_SEED_STEP = 1000  # a global run's retry k maps with seed + 1000 k
# The mapping keys each mapper reads (the reconstruct rule's params: a key one mapper does not
# read reruns none of its runs).
MAPPER_KEYS: dict[str, tuple[str, ...]] = {
    "incremental": ("min_registered_fraction", "retry_init_min_tri_angle", "retry_init_min_num_inliers",
                    "retry_abs_pose_min_num_inliers", "retry_init_max_forward_motion"),
    "global": ("min_registered_fraction", "global_retry_seeds"),
}


@dataclass
class RunResult:
    """What a mapping run produced; written next to the model as ``reconstruction.json``."""

    mapper: str
    seed: int
    status: str  # ok | partial (fewer than mapping.min_registered_fraction registered) | failed
    reason: str = ""
    models: int = 0
    other_models: int = 0
    other_model_sizes: list[int] | None = None
    registered_images: int = 0
    seconds: float = 0.0
    repair: str = ""  # a repaired run: what was done (pairs removed and re-mapped, or copied)
    repair_decision: str = ""  # a repaired run: kept (refined or re-mapped, and better), rejected (raw copied) or copied
    repair_path: str = ""  # a repaired run: refined, remapped, or none (the raw model copied)
    repair_passes: int = 0  # a repaired run: passes of the repair kept (0: copied or rejected)
    retry: str = ""  # the incremental mapper's second try, or the global mapper's other seeds, if made
    model_seed: int | None = None  # the seed whose mapping is the model (a global retry's may differ)


@dataclass(frozen=True)
class MappingOptions:
    """The config's ``mapping`` block (defaults and their measured reasons: the schema)."""

    min_registered_fraction: float
    retry_init_min_tri_angle: float
    retry_init_min_num_inliers: int
    retry_abs_pose_min_num_inliers: int
    retry_init_max_forward_motion: float
    global_retry_seeds: int

    @classmethod
    def from_config(cls, block: dict | None = None) -> MappingOptions:
        from semval.config import options_from_config  # the schema (yaml), only where options are read

        return options_from_config(cls, "mapping", block)

    def retry_seeds(self, seed: int) -> list[int]:
        """The global mapper's further seeds, derived from the run's own (deterministic, and
        apart from the seeds the runs grid uses)."""
        return [seed + GLOBAL_RETRY_SEED_STEP * k for k in range(1, self.global_retry_seeds + 1)]

    def relaxed(self) -> str:
        return (f"init_min_tri_angle {self.retry_init_min_tri_angle:g}, init_min_num_inliers "
                f"{self.retry_init_min_num_inliers}, abs_pose_min_num_inliers {self.retry_abs_pose_min_num_inliers}, "
                f"init_max_forward_motion {self.retry_init_max_forward_motion:g}")


def incremental_options(seed: int, threads: int, relaxed: MappingOptions | None = None
                         ) -> pycolmap.IncrementalPipelineOptions:
    opts = pycolmap.IncrementalPipelineOptions()
    opts.random_seed = seed
    opts.num_threads = threads
    opts.mapper.random_seed = seed
    opts.mapper.num_threads = threads
    opts.triangulation.random_seed = seed
    if relaxed is not None:
        opts.mapper.init_min_tri_angle = relaxed.retry_init_min_tri_angle
        opts.mapper.init_min_num_inliers = relaxed.retry_init_min_num_inliers
        opts.mapper.abs_pose_min_num_inliers = relaxed.retry_abs_pose_min_num_inliers
        opts.mapper.init_max_forward_motion = relaxed.retry_init_max_forward_motion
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


SCRATCH_PREFIX = ".mapping-"


def _remove_killed_scratch(run_dir: Path) -> None:
    """A killed mapping job leaves its private database copy behind; a run folder belongs to
    one job, so whatever scratch is there when the next one starts is a leftover."""
    for leftover in run_dir.glob(f"{SCRATCH_PREFIX}*"):
        shutil.rmtree(leftover, ignore_errors=True)


def _progress_bar(total: int) -> tqdm:
    """One tick per registered image (the incremental mapper's ``next_image_callback``)."""
    return tqdm(total=total, desc="mapping", unit="image", mininterval=5.0)


def reconstruct(database: Path, image_dir: Path, output: Path, mapper: str, seed: int,
                threads: int, options: MappingOptions | None = None) -> RunResult:
    """Run one seeded mapping; keep the largest model in ``output`` (COLMAP binary).

    A run that registers nothing still succeeds as a job: ``output`` is left empty and the
    result says ``failed`` and why, so the rest of the workflow completes. An incremental run
    that registers fewer than ``options.min_registered_fraction`` of the images is tried
    once more with relaxed initialisation (a forward street walk has no wide-angle initial
    pair), a global one with ``options.global_retry_seeds`` seeds derived from its own, and
    the larger model kept; still below it, the run is ``partial``.
    """
    if mapper not in MAPPERS:
        raise InputError(f"runs.mappers: unknown mapper '{mapper}'; use one of {', '.join(MAPPERS)}")
    options = options or MappingOptions.from_config()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    result = RunResult(mapper=mapper, seed=seed, status="failed")
    _remove_killed_scratch(output.parent)
    with tempfile.TemporaryDirectory(prefix=SCRATCH_PREFIX, dir=output.parent) as scratch:
        total = image_count(database)
        opts = incremental_options(seed, threads) if mapper == "incremental" else _global_options(seed, threads)
        ranked, reason = _map(database, image_dir, Path(scratch) / "first", mapper, seed, opts, total)
        needed = options.min_registered_fraction * total
        result.model_seed = seed
        if mapper == "incremental" and _registered(ranked) < needed:
            retried, retry_reason = _map(database, image_dir, Path(scratch) / "retry", mapper, seed,
                                         incremental_options(seed, threads, options), total)
            result.retry = (f"the default initialisation registered {_registered(ranked)} of {total} images; "
                            f"retried with {options.relaxed()}: {_registered(retried)}")
            logger.warning("%s seed %d: %s", mapper, seed, result.retry)
            if _registered(retried) > _registered(ranked):
                ranked, reason = retried, retry_reason
        elif mapper == "global" and _registered(ranked) < needed and options.global_retry_seeds:
            ranked, reason = _retry_global(database, image_dir, Path(scratch), seed, threads, options, total,
                                           (ranked, reason), result)
        if ranked and ranked[0].num_reg_images() > 0:
            best = ranked[0]
            write_model(best, output)
            result.registered_images = int(best.num_reg_images())
            result.status, result.reason = registered_status(result.registered_images, total, options)
        else:
            with atomic_directory(output):
                pass
            result.reason = reason or (f"COLMAP {mapper} mapping registered no images "
                                       f"({total} in the database): too few verified matches between them")
        result.models = len(ranked)
        result.other_models = max(len(ranked) - 1, 0)
        result.other_model_sizes = [int(r.num_reg_images()) for r in ranked[1:]]
    result.seconds = round(time.perf_counter() - started, 3)
    return result


def _retry_global(database: Path, image_dir: Path, scratch: Path, seed: int, threads: int, options: MappingOptions,
                  total: int, first: tuple[list[pycolmap.Reconstruction], str], result: RunResult
                  ) -> tuple[list[pycolmap.Reconstruction], str]:
    """Global mapping hangs on its seed (a real street video: 60 of 60 with one seed, none
    with another): map with the derived seeds until one registers enough, keep the largest
    model, and say which seed made it."""
    best, tries = first, [f"seed {seed}: {_registered(first[0])}"]
    for retry_seed in options.retry_seeds(seed):
        attempt = _map(database, image_dir, scratch / f"seed{retry_seed}", "global", retry_seed,
                       _global_options(retry_seed, threads), total)
        tries.append(f"seed {retry_seed}: {_registered(attempt[0])}")
        if _registered(attempt[0]) > _registered(best[0]):
            best, result.model_seed = attempt, retry_seed
        if _registered(best[0]) >= options.min_registered_fraction * total:
            break
    result.retry = (f"registered of {total} images by seed: {', '.join(tries)}; "
                    f"the model is seed {result.model_seed}'s")
    logger.warning("global seed %d: %s", seed, result.retry)
    return best


def _map(database: Path, image_dir: Path, folder: Path, mapper: str, seed: int, opts, total: int
         ) -> tuple[list[pycolmap.Reconstruction], str]:
    """One mapping attempt in ``folder``: its models, largest first, and why it failed if it did.

    COLMAP writes to any database it opens (mappers included), so each attempt works on a
    private copy: the scene's shared database and its timestamp stay untouched.
    """
    folder.mkdir()
    private_db = folder / "database.db"
    shutil.copyfile(database, private_db)
    pycolmap.set_random_seed(seed)
    reason = ""
    try:
        if mapper == "incremental":
            with _progress_bar(total) as bar:
                models = pycolmap.incremental_mapping(private_db, image_dir, folder, options=opts,
                                                      next_image_callback=bar.update)
        else:
            models = pycolmap.global_mapping(private_db, image_dir, folder, options=opts)
    except RuntimeError as err:  # COLMAP gives up (e.g. no initial pair) by raising
        models = {}
        reason = f"COLMAP {mapper} mapping raised: {err}".splitlines()[0]
    ranked = sorted(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()), reverse=True)
    return ranked, reason


def registered_status(registered: int, total: int, options: MappingOptions) -> tuple[str, str]:
    """A model's status (ok, or partial below ``min_registered_fraction`` of the images) and why."""
    if registered >= options.min_registered_fraction * total:
        return "ok", ""
    return "partial", (f"registered {registered} of {total} images (fewer than "
                       f"mapping.min_registered_fraction {options.min_registered_fraction:g})")


def image_count(database: Path) -> int:
    """Images in the scene's database, read with SQLite read-only (COLMAP writes to what it opens)."""
    with contextlib.closing(sqlite3.connect(f"file:{Path(database).resolve()}?mode=ro", uri=True)) as db:
        return int(db.execute("SELECT COUNT(*) FROM images").fetchone()[0])


def _registered(ranked: list[pycolmap.Reconstruction]) -> int:
    return int(ranked[0].num_reg_images()) if ranked else 0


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


def reconstruct_stage(files: ReconstructFiles, options: MappingOptions) -> RunResult:
    """The reconstruct stage: one run's model and its ``reconstruction.json``."""
    result = reconstruct(files.database, files.images, files.output, files.mapper, files.seed, files.threads, options)
    write_run_result(result, files.result)
    logger.info("%s seed %d: %s %s", files.mapper, files.seed, result.status, result.reason)
    return result
