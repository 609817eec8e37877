"""The reconstruct stage: one seeded COLMAP mapping run (incremental or global) through
pycolmap, its model and its ``reconstruction.json``."""

from __future__ import annotations

import json
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import pycolmap
from tqdm import tqdm

from semval import logger
from semval.io import InputError, atomic_directory, write_model, write_text

MAPPERS = ("incremental", "global")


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
    repair: str = ""  # a repaired run: what was done (pairs removed and re-mapped, or copied)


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
                threads: int) -> RunResult:
    """Run one seeded mapping; keep the largest model in ``output`` (COLMAP binary).

    A run that registers nothing still succeeds as a job: ``output`` is left empty and the
    result says ``failed`` and why, so the rest of the workflow completes.
    """
    if mapper not in MAPPERS:
        raise InputError(f"runs.mappers: unknown mapper '{mapper}'; use one of {', '.join(MAPPERS)}")
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(seed)
    started = time.perf_counter()
    result = RunResult(mapper=mapper, seed=seed, status="failed")
    _remove_killed_scratch(output.parent)
    with tempfile.TemporaryDirectory(prefix=SCRATCH_PREFIX, dir=output.parent) as scratch:
        # COLMAP writes to any database it opens (mappers included); each run works on a
        # private copy so the scene's shared database and its timestamp stay untouched.
        private_db = Path(scratch) / "database.db"
        shutil.copyfile(database, private_db)
        with pycolmap.Database.open(str(private_db)) as db:
            total = int(db.num_images())
        try:
            if mapper == "incremental":
                with _progress_bar(total) as bar:
                    models = pycolmap.incremental_mapping(
                        private_db, image_dir, scratch, options=_incremental_options(seed, threads),
                        next_image_callback=bar.update)
            else:
                models = pycolmap.global_mapping(private_db, image_dir, scratch,
                                                 options=_global_options(seed, threads))
        except RuntimeError as err:  # COLMAP gives up (e.g. no initial pair) by raising
            models = {}
            result.reason = f"COLMAP {mapper} mapping raised: {err}".splitlines()[0]
        ranked = sorted(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()),
                        reverse=True)
        if ranked and ranked[0].num_reg_images() > 0:
            best = ranked[0]
            write_model(best, output)
            result.status = "ok"
            result.registered_images = int(best.num_reg_images())
        else:
            with atomic_directory(output):
                pass
            if not result.reason:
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


def reconstruct_stage(database: Path, image_dir: Path, output: Path, result_path: Path,
                      mapper: str, seed: int, threads: int) -> RunResult:
    """The reconstruct stage: one run's model and its ``reconstruction.json``."""
    result = reconstruct(database, image_dir, output, mapper, seed, threads)
    write_run_result(result, result_path)
    logger.info("%s seed %d: %s %s", mapper, seed, result.status, result.reason)
    return result
