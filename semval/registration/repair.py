"""Repair a folded run: remove the pairs the corrected model contradicts, then re-map once.

The verdict (:func:`semval.registration.verdict.judge`) gives mutually consistent image groups and,
for each, a correction (similarity, reference frame from group frame) estimated from the
frames that are neighbours across the group boundary (in capture order, or along the
spanning tree of a collection). Moving every group
by its correction gives the corrected hypothesis; every verified pair of the database is
checked against it with the verdict's epipolar test, and the pairs it contradicts (agree <
``min_agree``: the doppelganger pairs, which the fold satisfied) are deleted from a copy of
the database. The run is then mapped again with the same mapper and seed
(:func:`semval.sfm.mapping.reconstruct`). A run with a single group is not touched (no re-mapping:
the repaired run is a copy of the raw model and says so), so a correct model cannot be harmed;
and a re-mapped run is kept only when the same verdict, on the same database, trusts more of
its images than of the raw run's (:func:`repair_verdict`), so a repair never makes a run worse.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.io import atomic_directory, atomic_file, write_table
from semval.registration.order import CaptureOrder
from semval.registration.pairs import Pose, epipolar_agreement, model_poses, normalised, read_pairs
from semval.registration.verdict import RegistrationOptions, Verdict, judge, read_verdict
from semval.sfm.features import match_listed_pairs
from semval.sfm.mapping import MappingOptions, load_model, read_run_result, reconstruct, write_run_result

REPAIR_COLUMNS = ("image_id1", "image_id2", "image_name1", "image_name2", "inliers", "agree_raw",
                  "agree_corrected", "same_group", "reason")


def corrected_poses(rec: pycolmap.Reconstruction, verdict: Verdict) -> dict[str, Pose]:
    """Model poses with every group moved by its correction; images of groups without one are left out."""
    poses = model_poses(rec)
    return {n: poses[n].moved(d["correction"]) for d in verdict.groups.values() if d["correction"] is not None
            for n in d["images"]}


def blamed_pairs(database: Path, rec: pycolmap.Reconstruction, verdict: Verdict,
                 opts: RegistrationOptions) -> pd.DataFrame:
    """Verified pairs contradicted by the corrected model (empty when the run has one group)."""
    cols = list(REPAIR_COLUMNS)
    if len(verdict.groups) < 2:
        return pd.DataFrame(columns=cols)
    names, pairs, keypoints, matches = read_pairs(database)
    poses = corrected_poses(rec, verdict)
    raw = verdict.pairs.set_index(["image_id1", "image_id2"])["agree"]
    group = verdict.images.set_index("image_name")["group"]
    order = {n: k for k, n in enumerate(sorted(verdict.images.loc[verdict.images["registered"], "image_name"]))}
    rows = []
    for i, j, n in pairs[["image_id1", "image_id2", "inliers"]].itertuples(index=False):
        a, b = poses.get(names[i]), poses.get(names[j])
        if a is None or b is None:
            # An image whose group has no correction has no usable pose: with capture order it
            # keeps only its sequence neighbours' pairs (the prior the grouping uses), else all.
            if (verdict.ordered and names[i] in order and names[j] in order
                    and abs(order[names[i]] - order[names[j]]) > opts.sequence_window):
                rows.append((i, j, names[i], names[j], int(n), float(raw.get((i, j), np.nan)), np.nan,
                             bool(group[names[i]] == group[names[j]]),
                             "unplaced image, not a sequence neighbour"))
            continue
        if (verdict.ordered and names[i] in order and names[j] in order
                and abs(order[names[i]] - order[names[j]]) <= opts.sequence_window):
            continue  # sequence neighbours are the prior the grouping rests on: never blamed
        m = matches[(i, j)]
        agree = epipolar_agreement(normalised(a.camera, keypoints[i][m[:, 0]]),
                                   normalised(b.camera, keypoints[j][m[:, 1]]), a, b, opts.epipolar_px)
        if agree < opts.min_agree:
            same = bool(group[names[i]] == group[names[j]])
            rows.append((i, j, names[i], names[j], int(n), float(raw.get((i, j), np.nan)), agree, same,
                         "contradicted by corrected model" + (" (within group)" if same else
                                                              " (between groups)")))
    return pd.DataFrame(rows, columns=cols)


def loop_pairs(database: Path, poses: dict[str, Pose], verified: pd.DataFrame,
               opts: RegistrationOptions) -> list[tuple[str, str]]:
    """Image pairs never matched in ``database`` that the corrected model places as its
    ``verified`` pairs (the verdict's pair table: image_name1, image_name2, inliers) are
    placed: centres at most the ``loop_pair_quantile`` of their baselines apart, viewing
    directions at most that quantile of their angles; per image its ``loop_pairs_per_image``
    nearest.

    Sequential matching pairs frames by capture order only, so a walk that passes a place
    again has no pair between its passes but the doppelganger ones; once those are deleted
    its passes are a chain that drifts apart. The corrected model says which frames see the
    same place: these pairs, matched, let the re-mapping close the loops.
    """
    if opts.loop_pairs_per_image < 1 or len(poses) < 2:
        return []
    names = sorted(n for n in poses if not any(c.isspace() for c in n))  # COLMAP's pair list is space-separated
    index = {n: k for k, n in enumerate(names)}
    centres = np.stack([poses[n].centre for n in names])
    views = np.stack([poses[n].view for n in names])
    strong = verified[(verified["inliers"] >= opts.min_inliers) & verified["image_name1"].isin(index)
                      & verified["image_name2"].isin(index)]
    if strong.empty:
        return []
    a, b = strong["image_name1"].map(index).to_numpy(), strong["image_name2"].map(index).to_numpy()
    max_baseline = np.quantile(np.linalg.norm(centres[a] - centres[b], axis=1), opts.loop_pair_quantile)
    min_cosine = np.quantile(np.einsum("ij,ij->i", views[a], views[b]), 1 - opts.loop_pair_quantile)
    with pycolmap.Database.open(str(database)) as db:
        ids = {image.name: image.image_id for image in db.read_all_images()}
        pairs = set()
        for k, name in enumerate(names):
            distance = np.linalg.norm(centres - centres[k], axis=1)
            near = np.flatnonzero((distance <= max_baseline) & (views @ views[k] >= min_cosine))
            taken = 0
            for j in near[np.argsort(distance[near], kind="stable")]:
                if taken == opts.loop_pairs_per_image:
                    break
                if j == k or db.exists_matches(ids[name], ids[names[j]]):
                    continue
                pairs.add((min(name, names[j]), max(name, names[j])))
                taken += 1
    return sorted(pairs)


def edit_database(database: Path, out: Path, removed: pd.DataFrame, added: Callable[[Path], list[tuple[str, str]]],
                  threads: int) -> tuple[int, int]:
    """Write a copy of ``database`` to ``out`` (atomically) without the ``removed`` pairs'
    matches and two-view geometries and with the pairs ``added(copy)`` lists matched (listed
    before the removal, so that no removed pair comes back as never matched); returns the
    verified pairs left and the pairs matched."""
    with atomic_file(Path(out)) as tmp:
        shutil.copyfile(database, tmp)
        pairs = added(tmp)
        with pycolmap.Database.open(str(tmp)) as db:
            for i, j in removed[["image_id1", "image_id2"]].itertuples(index=False):
                db.delete_two_view_geometry(int(i), int(j))
                db.delete_matches(int(i), int(j))
        if pairs:
            match_listed_pairs(tmp, pairs, threads, Path(out))
        with pycolmap.Database.open(str(tmp)) as db:
            return int(db.num_verified_image_pairs()), len(pairs)


@dataclass(frozen=True)
class RunEvidence:
    """What the verdict says of one model on one database: the measure a repair must improve."""

    registered: int
    suspected: int
    contradicted_inliers: int  # inlier mass of the strong pairs the model contradicts

    @property
    def trusted(self) -> int:
        return self.registered - self.suspected

    @classmethod
    def of(cls, database: Path, rec: pycolmap.Reconstruction | None, opts: RegistrationOptions,
           order: CaptureOrder) -> RunEvidence:
        verdict = judge(database, rec, opts, order=order)
        registered = verdict.images["registered"]
        pairs = verdict.pairs
        return cls(int(registered.sum()), int((registered & verdict.images["misregistered"]).sum()),
                   int(pairs.loc[pairs["contradicted"], "inliers"].sum()))


def repair_verdict(raw: RunEvidence, repaired: RunEvidence) -> str:
    """Why the repaired run is not better than the raw one ("" when it is): judged by the same
    verdict on the same database (the repair's), it must trust more images (registered and
    not suspected) without contradicting more of the kept pairs."""
    if repaired.trusted <= raw.trusted:
        return (f"it trusts {repaired.trusted} images ({repaired.registered} registered, {repaired.suspected} "
                f"suspected) against the raw run's {raw.trusted}")
    if repaired.contradicted_inliers > raw.contradicted_inliers:
        return (f"it contradicts {repaired.contradicted_inliers} inliers of the kept pairs against the raw "
                f"run's {raw.contradicted_inliers}")
    return ""


def repair_stage(database: Path, image_dir: Path, model_dir: Path, base_result: Path, registration: Path,
                 registration_pairs: Path, registration_groups: Path, capture_order: Path, output_model: Path,
                 output_result: Path, output_table: Path, output_database: Path, threads: int,
                 options: RegistrationOptions, mapping: MappingOptions):
    """The repair stage: ``{run}-repaired``, mapped with the run's mapper and seed from a copy of
    its database without the pairs the verdict blames, and kept only when the same verdict
    finds it better than the raw run; else (or when the verdict blames nothing) the raw
    model and database copied, and ``reconstruction.json`` says why."""
    base = read_run_result(base_result)
    rec = load_model(model_dir)
    verdict = read_verdict(registration, registration_pairs, registration_groups)
    removed = blamed_pairs(database, rec, verdict, options)  # a failed run has one (empty) group: none
    write_table(removed, output_table)
    if removed.empty:
        result = replace(base, repair="nothing to repair (one consistent image group): raw model copied",
                         repair_decision="copied")
    else:
        result = _remap(database, image_dir, rec, verdict, removed, CaptureOrder.read(capture_order),
                        output_model, output_database, base, threads, options, mapping)
    if result.repair_decision != "kept":
        copy_database(database, output_database)
        with atomic_directory(Path(output_model)) as tmp:
            for source in sorted(Path(model_dir).iterdir()):
                shutil.copy2(source, tmp / source.name)
    write_run_result(result, output_result)
    logger.info("%s: %s; %s %s", Path(output_model).parent.name, result.repair, result.status, result.reason)
    return result


def _remap(database: Path, image_dir: Path, rec, verdict: Verdict, removed: pd.DataFrame, order: CaptureOrder,
           output_model: Path, output_database: Path, base, threads: int, options: RegistrationOptions,
           mapping: MappingOptions):
    """The re-mapped run, written to ``output_model`` and ``output_database`` when the verdict
    keeps it; a rejected one leaves them to the caller and says why (``repair_decision``)."""
    poses = corrected_poses(rec, verdict)
    with tempfile.TemporaryDirectory(prefix=".repair-", dir=Path(output_model).parent) as scratch:
        edited, candidate = Path(scratch) / "database.db", Path(scratch) / "sparse"
        left, matched = edit_database(database, edited, removed,
                                      lambda copy: loop_pairs(copy, poses, verdict.pairs, options), threads)
        result = reconstruct(edited, image_dir, candidate, base.mapper, base.seed, threads, mapping)
        done = (f"{len(removed)} verified pairs the verdict blames removed, {matched} pairs the corrected model "
                f"places together matched ({left} verified pairs in all), re-mapped with the {base.mapper} mapper "
                f"and seed {base.seed}")
        raw_evidence = RunEvidence.of(edited, rec, options, order)
        repaired_evidence = RunEvidence.of(edited, load_model(candidate), options, order)
        why = repair_verdict(raw_evidence, repaired_evidence) if result.status != "failed" else result.reason
        if why:
            logger.warning("%s: repair rejected: the re-mapped run is not better than the raw one (%s)",
                           Path(output_model).parent.name, why)
            return replace(base, repair=f"repair rejected ({done}): {why}; raw model copied",
                           repair_decision="rejected")
        shutil.move(edited, output_database)
        with atomic_directory(Path(output_model)) as tmp:
            for source in sorted(candidate.iterdir()):
                shutil.copy2(source, tmp / source.name)
    result.repair = (f"{done}; kept: it trusts {repaired_evidence.trusted} images against the raw run's "
                     f"{raw_evidence.trusted}")
    result.repair_decision = "kept"
    return result


def copy_database(database: Path, output: Path) -> None:
    """The unchanged database of a run with nothing to repair: a copy, not a link, as COLMAP
    writes to every database it opens and the scene's must stay untouched."""
    with atomic_file(Path(output)) as tmp:
        shutil.copyfile(database, tmp)
