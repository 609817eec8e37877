"""Repair by refinement: correct the raw model where it stands instead of mapping it again.

The verdict gives each image group a correction (reference frame from group frame). Moving
every group's images by it gives the corrected model. Its 3D points were made from the fold's
wrong tracks, so they are dropped and triangulated again from the kept matches with the
corrected poses held (COLMAP's point triangulator: tracks created, completed and merged).
The pairs that model still contradicts, by the epipolar or the transfer test, are the
doppelganger pairs the epipolar test alone could not see (a sideways walk's repeats): they
are removed and the points made again without them. Bundle adjustment (poses free, a robust
loss against the tracks the fold left) then alternates with re-triangulation until the
cameras settle, as the mapper's own global refinement does. An image left unplaced (its group
had no correction, or the raw run did not register it) is registered by the incremental
mapper continuing from that model with its frames held.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.registration.pairs import Pose
from semval.registration.verdict import RegistrationOptions, gather_evidence, robust_extent
from semval.sfm.mapping import image_count, incremental_options


@dataclass(frozen=True)
class RefineOptions:
    """The config's ``repair:`` block (defaults and why: the schema)."""

    refine: bool  # try the refinement before a re-mapping
    refine_rounds: int  # at most this many rounds of bundle adjustment and re-triangulation ...
    refine_iterations: int  # ... each adjustment at most this many solver iterations ...
    settle_tolerance: float  # ... until no camera moves more than this share of the camera extent

    @classmethod
    def from_config(cls, block: dict | None = None) -> RefineOptions:
        return options_from_config(cls, "repair", block)


@dataclass
class Refinement:
    """A refined model and what it took."""

    model: pycolmap.Reconstruction
    refuted: pd.DataFrame  # the kept pairs the triangulated model contradicts (pair table rows): removed
    rounds: int  # rounds of bundle adjustment until the cameras settled
    added: int  # images registered by the mapper continuing from the refined model


def corrected_model(rec: pycolmap.Reconstruction, poses: dict[str, Pose]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with each image at its corrected pose; images without one deregistered."""
    model = pycolmap.Reconstruction(rec)
    for image_id in list(model.reg_image_ids()):
        image = model.image(image_id)
        pose = poses.get(image.name)
        if pose is None:
            model.deregister_frame(image.frame_id)
        else:
            model.frame(image.frame_id).set_cam_from_world(
                image.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t))
    return model


def triangulate(model: pycolmap.Reconstruction, database: Path, image_dir: Path, scratch: Path, seed: int,
                threads: int, clear: bool) -> pycolmap.Reconstruction:
    """``model``'s points triangulated from ``database``'s verified matches with its poses held
    (``clear``: from nothing; else existing tracks continued, completed and merged)."""
    output = Path(tempfile.mkdtemp(prefix="triangulated-", dir=scratch))
    return pycolmap.triangulate_points(model, database, image_dir, output, clear_points=clear,
                                       options=incremental_options(seed, threads))


def bundle_adjust(model: pycolmap.Reconstruction, threads: int, iterations: int) -> None:
    """Poses, points and intrinsics refined together, under a Cauchy loss: on the synthetic
    square the squared loss left the corrected groups 1-3 cm apart after five rounds, the
    Cauchy loss 0.6 cm after two, as far as a mapping from scratch gets."""
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.solver_options.max_num_iterations = iterations
    options.ceres.solver_options.num_threads = threads
    pycolmap.bundle_adjustment(model, options)


def centres(model: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    return {model.image(i).name: np.asarray(model.image(i).projection_center()) for i in model.reg_image_ids()}


def settle(model: pycolmap.Reconstruction, database: Path, image_dir: Path, scratch: Path, seed: int, threads: int,
           opts: RefineOptions) -> tuple[pycolmap.Reconstruction, int]:
    """Bundle adjustment and re-triangulation in turn until no camera moves more than
    ``settle_tolerance`` of the camera extent in a round (at most ``refine_rounds``)."""
    for rounds in range(1, opts.refine_rounds + 1):
        before = centres(model)
        bundle_adjust(model, threads, opts.refine_iterations)
        after = centres(model)
        extent = robust_extent(np.stack(list(after.values())))
        moved = max(float(np.linalg.norm(after[n] - before[n])) for n in after)
        if moved <= opts.settle_tolerance * max(extent, 1e-12) or rounds == opts.refine_rounds:
            return model, rounds
        model = triangulate(model, database, image_dir, scratch, seed, threads, clear=False)
    return model, 0


def register_rest(model: pycolmap.Reconstruction, database: Path, image_dir: Path, scratch: Path, seed: int,
                  threads: int) -> tuple[pycolmap.Reconstruction, int]:
    """The images of ``database`` that ``model`` leaves unregistered, registered by the
    incremental mapper continuing from it with its frames held; the model unchanged when
    none is left or none can be added."""
    if model.num_reg_images() >= image_count(database):
        return model, 0
    start = Path(tempfile.mkdtemp(prefix="refined-", dir=scratch))
    model.write(str(start))
    options = incremental_options(seed, threads)
    options.fix_existing_frames = True
    output = Path(tempfile.mkdtemp(prefix="continued-", dir=scratch))
    continued = pycolmap.incremental_mapping(database, image_dir, output, options, input_path=start)
    best = max(continued.values(), key=lambda r: r.num_reg_images(), default=None)
    if best is None or best.num_reg_images() <= model.num_reg_images():
        return model, 0
    return best, int(best.num_reg_images() - model.num_reg_images())


def refine(rec: pycolmap.Reconstruction, poses: dict[str, Pose], database: Path, image_dir: Path, scratch: Path,
           remove: Callable[[pd.DataFrame], Path], neighbours: Callable[[str, str], bool], seed: int, threads: int,
           registration: RegistrationOptions, opts: RefineOptions) -> tuple[Refinement, Path]:
    """The refined model of ``rec`` with its groups at ``poses`` (module docstring), from the
    repair's edited ``database``; ``remove(pairs)`` writes a copy of that database without
    ``pairs`` and returns it; ``neighbours`` are the pairs never removed (the sequence prior).
    Returns the refinement and the database it was made from."""
    model = triangulate(corrected_model(rec, poses), database, image_dir, scratch, seed, threads, clear=True)
    table = gather_evidence(database, model, registration).table
    refuted = table[table["contradicted"]
                    & ~np.array([neighbours(a, b) for a, b in zip(table["image_name1"], table["image_name2"])],
                                dtype=bool)]
    if len(refuted):
        database = remove(refuted)
        model = triangulate(model, database, image_dir, scratch, seed, threads, clear=True)
    model, rounds = settle(model, database, image_dir, scratch, seed, threads, opts)
    model, added = register_rest(model, database, image_dir, scratch, seed, threads)
    if added:
        bundle_adjust(model, threads, opts.refine_iterations)
    logger.info("refined: %d images, %d points; %d more pairs the triangulated model contradicts removed; "
                "%d round(s) of adjustment; %d image(s) registered after", model.num_reg_images(),
                model.num_points3D(), len(refuted), rounds, added)
    return Refinement(model, refuted.reset_index(drop=True), rounds, added), database
