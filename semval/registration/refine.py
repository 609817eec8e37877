"""Repair by refinement: correct the raw model where it stands instead of mapping it again.

The verdict gives each image group a correction (reference frame from group frame). Moving
every group's images by it gives the corrected model. Its 3D points were made from the fold's
wrong tracks, so they are dropped and triangulated again from the kept matches with the
corrected poses held (COLMAP's incremental triangulator over every image, tracks completed
and merged). The pairs that model still contradicts, by the epipolar or the transfer test,
are the doppelganger pairs the epipolar test alone could not see (a sideways walk's
repeats): they are removed and the points made again without them. Then COLMAP's own global
refinement runs (bundle adjustment with the poses free, tracks completed and merged, points
filtered, until few observations change), under a robust loss against the tracks the fold
left. Images not linked to the largest connected part of the refined model are deregistered.
An image left unplaced (its group had no correction, it lost its links, or the raw run did
not register it) is registered by the incremental mapper continuing from that model with its
frames held.
"""

from __future__ import annotations

import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.registration.pairs import DisjointSets, Pose, gather_evidence
from semval.registration.verdict import RegistrationOptions
from semval.sfm.mapping import image_count, incremental_options


@dataclass(frozen=True)
class RepairOptions:
    """The config's ``repair:`` block (defaults and why: the schema)."""

    max_correction_scale: float  # a group's correction scaling it more than this either way is not used
    refine: bool  # try the refinement before a re-mapping
    refine_rounds: int  # at most this many rounds of global refinement ...
    refine_iterations: int  # ... each bundle adjustment at most this many solver iterations ...
    max_refinement_change: float  # ... until fewer than this share of the observations change in a round
    passes: int  # the repair made again from its kept model while that one's verdict suspects images, at most

    @classmethod
    def from_config(cls, block: dict | None = None) -> RepairOptions:
        return options_from_config(cls, "repair", block)


@dataclass
class Refinement:
    """A refined model and what it took."""

    model: pycolmap.Reconstruction
    refuted: pd.DataFrame  # the kept pairs the triangulated model contradicts (pair table rows): removed
    added: int  # images registered by the mapper continuing from the refined model


def corrected_model(rec: pycolmap.Reconstruction, poses: dict[str, Pose]) -> pycolmap.Reconstruction:
    """A copy of ``rec`` with each image at its corrected pose, without 3D points; images
    without a corrected pose deregistered."""
    model = pycolmap.Reconstruction(rec)
    for image_id in list(model.reg_image_ids()):
        image = model.image(image_id)
        pose = poses.get(image.name)
        if pose is None:
            model.deregister_frame(image.frame_id)
        else:
            model.frame(image.frame_id).set_cam_from_world(
                image.camera_id, pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t))
    model.delete_all_points2D_and_points3D()
    return model


def triangulated(model: pycolmap.Reconstruction, database: Path,
                 options: pycolmap.IncrementalPipelineOptions) -> pycolmap.IncrementalMapper:
    """A mapper on ``database``'s verified matches holding ``model`` (its poses, without
    points), every registered image triangulated and the tracks completed and merged; the
    caller ends the reconstruction. Every image is loaded, also one the repair left without
    any verified pair (the cache leaves those out by default, and an image of the model
    without its keypoints makes bundle adjustment reject the model as inconsistent)."""
    options_cache = pycolmap.DatabaseCacheOptions()
    options_cache.load_all_images = True
    with pycolmap.Database.open(str(database)) as db:
        cache = pycolmap.DatabaseCache.create(db, options_cache)
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(model)
    triangulation = options.get_triangulation()
    for image_id in model.reg_image_ids():
        mapper.triangulate_image(triangulation, image_id)
    mapper.complete_and_merge_tracks(triangulation)
    return mapper


def adjustment_options(threads: int, iterations: int) -> pycolmap.BundleAdjustmentOptions:
    """Poses, points and intrinsics refined together under a Cauchy loss: on the synthetic
    square the squared loss left the corrected groups 1-3 cm apart after five rounds, the
    Cauchy loss 0.6 cm after two, as far as a mapping from scratch gets."""
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.solver_options.max_num_iterations = iterations
    options.ceres.solver_options.num_threads = threads
    return options


def connected_images(model: pycolmap.Reconstruction, min_shared: int) -> set[int]:
    """The registered images of the largest component of the graph linking two images that
    share at least ``min_shared`` 3D points. The repair removes the pairs across a fold, so a
    group may keep no strong link to the rest; bundle adjustment then moves it freely (a 60 m
    street's refined model put its first 8 frames 4.8 km from the others)."""
    shared: dict[tuple[int, int], int] = {}
    for point in model.points3D.values():
        images = sorted({element.image_id for element in point.track.elements})
        for k, a in enumerate(images):
            for b in images[k + 1:]:
                shared[(a, b)] = shared.get((a, b), 0) + 1
    registered = list(model.reg_image_ids())
    sets = DisjointSets(registered)
    for (a, b), count in shared.items():
        if count >= min_shared:
            sets.union(a, b)
    roots = [sets.find(i) for i in registered]
    sizes = Counter(roots)
    largest = max(sizes, key=lambda r: (sizes[r], -r), default=None)
    return {i for i, r in zip(registered, roots) if r == largest}


def register_rest(model: pycolmap.Reconstruction, database: Path, image_dir: Path, scratch: Path, seed: int,
                  threads: int, paired: set[str]) -> tuple[pycolmap.Reconstruction, int]:
    """The images of ``database`` that ``model`` leaves unregistered, registered by the
    incremental mapper continuing from it with its frames held; the model unchanged when
    none is left or none can be added. ``paired``: the images with a verified pair in
    ``database``. One without has no correspondence to register by, and the mapper is not
    started for such images alone (it would still bundle-adjust the whole model once)."""
    if model.num_reg_images() >= image_count(database):
        return model, 0
    registered = {model.image(i).name for i in model.reg_image_ids()}
    if not paired - registered:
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
           registration: RegistrationOptions, opts: RepairOptions) -> tuple[Refinement, Path]:
    """The refined model of ``rec`` with its groups at ``poses`` (module docstring), from the
    repair's edited ``database``; ``remove(pairs)`` writes a copy of that database without
    ``pairs`` and returns it; ``neighbours`` are the pairs never removed (the sequence prior).
    Returns the refinement and the database it was made from."""
    options = incremental_options(seed, threads)
    model = corrected_model(rec, poses)
    triangulated(model, database, options).end_reconstruction(False)
    evidence = gather_evidence(database, model, registration)
    table = evidence.table
    refuted = table[table["contradicted"]
                    & ~np.array([neighbours(a, b) for a, b in zip(table["image_name1"], table["image_name2"])],
                                dtype=bool)]
    removed = set(zip(refuted["image_id1"], refuted["image_id2"]))
    paired = {evidence.names[k] for pair in zip(evidence.pairs["image_id1"], evidence.pairs["image_id2"])
              if pair not in removed for k in pair}  # the verified pairs of the database refined from
    if len(refuted):
        database = remove(refuted)
        model.delete_all_points2D_and_points3D()
    mapper = triangulated(model, database, options)
    mapper.iterative_global_refinement(opts.refine_rounds, opts.max_refinement_change, options.get_mapper(),
                                       adjustment_options(threads, opts.refine_iterations),
                                       options.get_triangulation(), False)
    mapper.end_reconstruction(False)
    connected = connected_images(model, registration.min_correspondences)
    for image_id in [i for i in model.reg_image_ids() if i not in connected]:
        model.deregister_frame(model.image(image_id).frame_id)
    model, added = register_rest(model, database, image_dir, scratch, seed, threads, paired)
    logger.info("refined: %d images, %d points; %d more pairs the triangulated model contradicts removed; "
                "%d image(s) registered after", model.num_reg_images(), model.num_points3D(), len(refuted), added)
    return Refinement(model, refuted.reset_index(drop=True), added), database
