"""Repair a folded run: remove the pairs the corrected model contradicts, then refine or re-map.

The verdict (:func:`semval.registration.verdict.judge`) gives mutually consistent image groups and,
for each, a correction (similarity, reference frame from group frame) estimated from the
frames that are neighbours across the group boundary (in capture order, or along the
spanning tree of a collection). Moving every group by its correction gives the corrected
hypothesis; every verified pair of the database is checked against it with the verdict's
epipolar test, and the pairs it contradicts (agree < ``min_agree``: the doppelganger pairs,
which the fold satisfied) are deleted from a copy of the database. The raw model is then
refined under the corrections (:mod:`semval.registration.refine`: re-triangulated from the
kept matches and bundle-adjusted), first without the loop pairs (never-matched images the
corrected model places together) and, only where that fails, again with them matched; where
no refined model is better, the run is mapped again with the same mapper and seed
(:func:`semval.sfm.mapping.reconstruct`). A run with a
single group is not touched (the repaired run is a copy of the raw model and says so), so a
correct model cannot be harmed; and a refined or re-mapped run is kept only when the same
verdict, on the same database, trusts more of its images than of the raw run's
(:func:`repair_verdict`), so a repair never makes a run worse.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.io import atomic_directory, write_model, write_table
from semval.registration.files import RepairFiles
from semval.registration.order import CaptureOrder
from semval.registration.pairs import Pose, epipolar_agreement, model_poses, normalised, read_pairs
from semval.registration.refine import RepairOptions, refine
from semval.registration.verdict import RegistrationOptions, Verdict, judge, read_verdict
from semval.sfm.database import copy_database, edited_copy
from semval.sfm.features import match_listed_pairs
from semval.sfm.mapping import (
    MappingOptions,
    RunResult,
    image_count,
    load_model,
    read_run_result,
    reconstruct,
    registered_status,
    write_run_result,
)

REPAIR_COLUMNS = ("image_id1", "image_id2", "image_name1", "image_name2", "inliers", "agree_raw",
                  "agree_corrected", "same_group", "reason")


def corrected_poses(rec: pycolmap.Reconstruction, verdict: Verdict, max_scale: float) -> dict[str, Pose]:
    """Model poses with every group moved by its correction. Images of groups without one, or
    with one that scales the group by more than ``max_scale`` either way, are left out: a fold
    moves a group rigidly, and a group the mapper collapsed (a synthetic street's global run
    needed a scale of 4,421) has no geometry left to move."""
    poses = model_poses(rec)
    usable = {g: d["correction"] for g, d in verdict.groups.items() if d["correction"] is not None
              and 1 / max_scale <= np.cbrt(np.linalg.det(d["correction"][:3, :3])) <= max_scale}
    return {n: poses[n].moved(usable[g]) for g, d in verdict.groups.items() if g in usable for n in d["images"]}


def sequence_neighbours(verdict: Verdict, order: CaptureOrder, opts: RegistrationOptions) -> Callable[[str, str], bool]:
    """Whether two images are sequence neighbours (within ``sequence_window`` of each other
    among the registered images in ``order``, the scene's capture order): the prior the
    grouping rests on, so the repair never removes their pairs. Without capture order there
    are none."""
    registered = set(verdict.images.loc[verdict.images["registered"], "image_name"])
    position = {n: k for k, n in enumerate(n for n in order.sequence if n in registered)}

    def near(a: str, b: str) -> bool:
        return (verdict.ordered and a in position and b in position
                and abs(position[a] - position[b]) <= opts.sequence_window)
    return near


def blamed_pairs(database: Path, poses: dict[str, Pose], verdict: Verdict, order: CaptureOrder,
                 opts: RegistrationOptions) -> pd.DataFrame:
    """Verified pairs contradicted by the corrected model ``poses`` (empty when the run has one group)."""
    cols = list(REPAIR_COLUMNS)
    if len(verdict.groups) < 2:
        return pd.DataFrame(columns=cols)
    names, pairs, keypoints, matches = read_pairs(database)
    raw = verdict.pairs.set_index(["image_id1", "image_id2"])["agree"]
    group = verdict.images.set_index("image_name")["group"]
    near = sequence_neighbours(verdict, order, opts)
    rows = []
    for i, j, n in pairs[["image_id1", "image_id2", "inliers"]].itertuples(index=False):
        a, b = poses.get(names[i]), poses.get(names[j])
        if a is None or b is None:
            # An image whose group has no correction has no usable pose: with capture order it
            # keeps only its sequence neighbours' pairs (the prior the grouping uses), else all.
            registered = group.get(names[i], -1) >= 0 and group.get(names[j], -1) >= 0
            if verdict.ordered and registered and not near(names[i], names[j]):
                rows.append((i, j, names[i], names[j], int(n), float(raw.get((i, j), np.nan)), np.nan,
                             bool(group[names[i]] == group[names[j]]),
                             "unplaced image, not a sequence neighbour"))
            continue
        if near(names[i], names[j]):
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
    with edited_copy(database, out) as tmp:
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
    conflicting: int | None = None  # conflicting image pairs (order-free verdicts only; order_free.py)

    @property
    def trusted(self) -> int:
        return self.registered - self.suspected

    @classmethod
    def of(cls, database: Path, rec: pycolmap.Reconstruction | None, opts: RegistrationOptions,
           order: CaptureOrder) -> RunEvidence:
        return cls.of_verdict(judge(database, rec, opts, order=order))

    @classmethod
    def of_verdict(cls, verdict: Verdict) -> RunEvidence:
        registered = verdict.images["registered"]
        pairs = verdict.pairs
        return cls(int(registered.sum()), int((registered & verdict.images["misregistered"]).sum()),
                   int(pairs.loc[pairs["contradicted"], "inliers"].sum()), verdict.conflicting)


def repair_verdict(raw: RunEvidence, repaired: RunEvidence) -> str:
    """Why the repaired run is not better than the raw one ("" when it is): judged by the same
    verdict on the same database (the repair's), it must trust more images (registered and
    not suspected) without contradicting more of the kept pairs. Without capture order the
    kept pairs are the repair's own choice (it removed those that showed the fold), so the
    model must also hold fewer conflicting image pairs, which rest on the model alone: they
    are the only evidence of a fold there."""
    if repaired.trusted <= raw.trusted:
        return (f"it trusts {repaired.trusted} images ({repaired.registered} registered, {repaired.suspected} "
                f"suspected) against the raw run's {raw.trusted}")
    if repaired.contradicted_inliers > raw.contradicted_inliers:
        return (f"it contradicts {repaired.contradicted_inliers} inliers of the kept pairs against the raw "
                f"run's {raw.contradicted_inliers}")
    if raw.conflicting is not None and repaired.conflicting is not None and repaired.conflicting >= raw.conflicting:
        return (f"it holds {repaired.conflicting} conflicting image pairs (views of one surface that share "
                f"almost none of its points), not fewer than the raw run's {raw.conflicting}")
    return ""


def repair_stage(files: RepairFiles, options: RegistrationOptions, mapping: MappingOptions, repair: RepairOptions):
    """The repair stage: ``{run}-repaired``, the raw model refined with its groups moved by
    their corrections (:mod:`semval.registration.refine`), or else mapped again with the run's
    mapper and seed, each from a copy of the database without the pairs the verdict blames and
    kept only when the same verdict finds it better than the raw run; else (or when the verdict
    blames nothing) the raw model and database copied. ``reconstruction.json`` and
    ``repair.parquet`` (``repair_path``) say which path was taken and why."""
    base = read_run_result(files.result)
    rec = load_model(files.model)
    verdict = read_verdict(*files.verdict())
    poses = corrected_poses(rec, verdict, repair.max_correction_scale) if rec is not None else {}
    order = CaptureOrder.read(files.capture_order)
    removed = blamed_pairs(files.database, poses, verdict, order, options)  # a failed run has one group: none
    if removed.empty:
        why = ("one consistent image group" if len(verdict.groups) < 2 else
               f"{len(verdict.groups)} groups, but no pair to remove: no group besides the reference has a usable "
               f"correction (none, or one scaling it more than repair.max_correction_scale "
               f"{repair.max_correction_scale:g}) and, without capture order, nothing marks its pairs")
        result = replace(base, repair=f"nothing to repair ({why}): raw model copied", repair_decision="copied",
                         repair_path="none")
    else:
        result, removed = _passes(files, rec, verdict, poses, removed, base, order, options, mapping, repair)
    write_table(removed.assign(repair_path=result.repair_path), files.table)
    if result.repair_decision != "kept":
        copy_database(files.database, files.output_database)
        with atomic_directory(Path(files.output)) as tmp:
            for source in sorted(Path(files.model).iterdir()):
                shutil.copy2(source, tmp / source.name)
    write_run_result(result, files.output_result)
    logger.info("%s: %s; %s %s", Path(files.output).parent.name, result.repair, result.status, result.reason)
    return result


@dataclass
class Candidate:
    """A repaired model waiting to be kept or rejected: which path made it, from which database."""

    path: str  # refined | remapped
    model: pycolmap.Reconstruction | None
    database: Path  # the edited database it was made from, and judged on
    steps: str  # what was done, for reconstruction.json
    removed: pd.DataFrame  # every pair removed for it (repair.parquet)
    why: str  # why it is not better than the raw run ("" when it is)
    trusted: int  # registered and not suspected by its own verdict
    suspected: int
    raw_trusted: int  # the raw run's, on the same database


class _Attempts:
    """The candidates of one repair, made in a scratch folder and judged against the raw model on
    the database each was made from (the raw model's evidence judged once per database)."""

    def __init__(self, files: RepairFiles, rec, verdict: Verdict, removed: pd.DataFrame, base: RunResult,
                 options: RegistrationOptions, mapping: MappingOptions, scratch: Path):
        self.files, self.rec, self.verdict, self.removed, self.base = files, rec, verdict, removed, base
        self.options, self.mapping, self.scratch = options, mapping, scratch
        self.order = CaptureOrder.read(files.capture_order)
        self.raw_evidence: dict[Path, RunEvidence] = {}
        self.candidates: list[Candidate] = []

    def refined(self, poses: dict[str, Pose], database: Path, repair: RepairOptions, loops: str) -> Candidate:
        threads = self.files.threads
        refined, refined_database = refine(
            self.rec, poses, database, self.files.images, self.scratch,
            lambda pairs: _without(database, self.scratch / f"refined-{database.stem}.db", pairs, threads),
            sequence_neighbours(self.verdict, self.order, self.options), self.base.seed, threads, self.options, repair)
        steps = (f"the groups moved by their corrections ({loops}), {len(refined.refuted)} more pairs the "
                 f"triangulated model contradicts removed, bundle-adjusted"
                 + (f", {refined.added} image(s) registered after" if refined.added else ""))
        removed = pd.concat([self.removed, refuted_rows(refined.refuted, self.verdict)], ignore_index=True)
        return self._judged("refined", refined.model, refined_database, steps, removed)

    def remapped(self, database: Path) -> RunResult:
        remapped = reconstruct(database, self.files.images, self.scratch / "sparse", self.base.mapper,
                               self.base.seed, self.files.threads, self.mapping)
        candidate = self._judged("remapped", load_model(self.scratch / "sparse"), database,
                                 f"re-mapped with the {self.base.mapper} mapper and seed {self.base.seed}",
                                 self.removed)
        if remapped.status == "failed":
            candidate.why = remapped.reason
        return remapped

    def _judged(self, path: str, model, database: Path, steps: str, removed: pd.DataFrame) -> Candidate:
        candidate = _judged_candidate(path, model, database, steps, removed, self.rec, self.options, self.order,
                                      self.raw_evidence)
        self.candidates.append(candidate)
        return candidate


def _passes(files: RepairFiles, rec, verdict: Verdict, poses: dict[str, Pose], removed: pd.DataFrame,
            base: RunResult, order: CaptureOrder, options: RegistrationOptions, mapping: MappingOptions,
            repair: RepairOptions) -> tuple[RunResult, pd.DataFrame]:
    """The repair made again from its own kept model while that model's verdict still suspects
    images, up to ``repair.passes`` passes, each judged on the scene's database and kept only
    when the verdict finds it better than the last: a fold the first pass only half mended (a
    cereal box's global run, its first frames split into five groups) is a fold of the
    repaired model, with groups and corrections of its own. A re-mapping waits for the last
    pass (or for a pass whose refinement is not better), since another refinement costs a
    fraction of it."""
    started = time.perf_counter()
    result, removed, suspected = _repair(files, rec, verdict, poses, removed, base, options, mapping, repair,
                                         last_pass=repair.passes == 1)
    passes = int(result.repair_decision == "kept")
    steps = [result.repair]
    while passes and passes < repair.passes and suspected:
        model = load_model(files.output)
        again = judge(files.database, model, options, order=order)
        moved = corrected_poses(model, again, repair.max_correction_scale)
        blamed = blamed_pairs(files.database, moved, again, order, options)
        if blamed.empty:
            break
        last = passes + 1 == repair.passes
        following, following_removed, following_suspected = _repair(files, model, again, moved, blamed, base,
                                                                    options, mapping, repair, last_pass=last)
        steps.append(f"pass {passes + 1}: {following.repair}")
        if following.repair_decision != "kept" and not last and repair.refine:
            # the re-mapping deferred to the last pass, made now that no refinement is better
            following, following_removed, following_suspected = _repair(
                files, model, again, moved, blamed, base, options, mapping, replace(repair, refine=False))
            steps.append(f"pass {passes + 1}, re-mapped: {following.repair}")
        if following.repair_decision != "kept":
            break
        passes += 1
        result, removed, suspected = following, following_removed, following_suspected
    return replace(result, repair="; ".join(steps), repair_passes=passes,
                   seconds=round(time.perf_counter() - started, 3) if passes else result.seconds), removed


def _repair(files: RepairFiles, rec, verdict: Verdict, poses: dict[str, Pose], removed: pd.DataFrame,
            base: RunResult, options: RegistrationOptions, mapping: MappingOptions,
            repair: RepairOptions, last_pass: bool = True) -> tuple[RunResult, pd.DataFrame, int]:
    """The repaired run and every pair removed for it, written to ``files.output`` and
    ``files.output_database`` when the verdict keeps it; a rejected one leaves them to the caller
    and says why (``repair_decision``), and the kept model's suspects (0 when rejected). The
    refinement goes first, on the database without the
    blamed pairs; only where that model fails the check or its own verdict still suspects
    images are the loop pairs matched and the refinement made again with them. With capture
    order a re-mapping (with the loop pairs) is tried where no refined model passes, or, in
    the ``last_pass`` of the repair, none passes without suspects (before that, another pass
    refines the suspects first, at a fraction of a mapping's cost); of the passing models the
    one trusting more images is kept (the first on a tie)."""
    started = time.perf_counter()
    Path(files.output).parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".repair-", dir=Path(files.output).parent) as folder:
        scratch = Path(folder)
        attempts = _Attempts(files, rec, verdict, removed, base, options, mapping, scratch)
        listed: list[tuple[str, str]] = []

        def list_loop_pairs(copy: Path) -> list[tuple[str, str]]:
            listed.extend(loop_pairs(copy, poses, verdict.pairs, options))  # before the removal
            return []  # listed, not matched: matched only where the refinement needs them

        plain = scratch / "plain.db"
        left, _ = edit_database(files.database, plain, removed, list_loop_pairs, files.threads)
        with_loops = plain if not listed else None
        if repair.refine:
            first = attempts.refined(poses, plain, repair, "no loop pairs matched" if listed else "no loop pair to match")
            if listed and (first.why or first.suspected):
                with_loops = _with_loop_pairs(plain, listed, files.threads)
                attempts.refined(poses, with_loops, repair, f"{len(listed)} loop pairs matched")
        remapped = None
        # Without capture order nothing tells a re-mapping that folded again from a repaired run
        # (docs/folds.md: a shuffled set's global run re-mapped to a worse layout with fewer
        # suspects), so there the refinement is the repair unless it is switched off.
        if not attempts.candidates or (attempts.order.ordered
                                       and all(c.why or (c.suspected and last_pass) for c in attempts.candidates)):
            with_loops = with_loops or _with_loop_pairs(plain, listed, files.threads)
            remapped = attempts.remapped(with_loops)
        done = (f"{len(removed)} verified pairs the verdict blames removed ({left} verified pairs left), "
                f"{len(listed)} loop pairs the corrected model places together listed")
        return _kept(files, attempts, base, remapped, done, started)


def _with_loop_pairs(plain: Path, listed: list[tuple[str, str]], threads: int) -> Path:
    """A copy of the ``plain`` database (without the blamed pairs) with the ``listed`` loop
    pairs matched: never matched before, so none of them is a removed pair."""
    out = plain.with_name("loops.db")
    edit_database(plain, out, pd.DataFrame(columns=["image_id1", "image_id2"]), lambda copy: listed, threads)
    return out


def _kept(files: RepairFiles, attempts: _Attempts, base: RunResult, remapped: RunResult | None, done: str,
          started: float) -> tuple[RunResult, pd.DataFrame, int]:
    """The best passing candidate written out, or the rejection, as the run's result, with the
    images the kept model's own verdict still suspects."""
    tried = "; ".join(f"{c.path}: {c.steps}" + (f", not better ({c.why})" if c.why else "")
                      for c in attempts.candidates)
    passing = [c for c in attempts.candidates if not c.why]
    if not passing:
        logger.warning("%s: repair rejected: no repaired model is better than the raw one (%s)",
                       Path(files.output).parent.name, tried)
        return replace(base, repair=f"repair rejected ({done}; {tried}); raw model copied",
                       repair_decision="rejected", repair_path="none"), attempts.removed, 0
    kept = max(passing, key=lambda c: c.trusted)  # the first on a tie
    write_model(kept.model, files.output)
    shutil.move(kept.database, files.output_database)
    registered = int(kept.model.num_reg_images())
    status, reason = registered_status(registered, image_count(files.database), attempts.mapping)
    result = remapped if kept.path == "remapped" else replace(base, models=1, other_models=0, other_model_sizes=[],
                                                              retry="")
    result = replace(result, status=status, reason=reason, registered_images=registered,
                     seconds=round(time.perf_counter() - started, 3),
                     repair=f"{kept.path} ({done}; {tried}); kept: {kept.trusted} trusted images against the raw "
                            f"run's {kept.raw_trusted}",
                     repair_decision="kept", repair_path=kept.path)
    return result, kept.removed, kept.suspected


def _judged_candidate(path: str, model, database: Path, steps: str, removed: pd.DataFrame, rec,
                      options: RegistrationOptions, order: CaptureOrder,
                      raw_evidence: dict[Path, RunEvidence]) -> Candidate:
    """A candidate with the verdict's judgement of it against the raw model, both on its
    database (``raw_evidence``: the raw model's, by database, judged once per database)."""
    if database not in raw_evidence:
        raw_evidence[database] = RunEvidence.of(database, rec, options, order)
    raw = raw_evidence[database]
    evidence = RunEvidence.of(database, model, options, order)
    return Candidate(path, model, database, steps, removed, repair_verdict(raw, evidence), evidence.trusted,
                     evidence.suspected, raw.trusted)


def _without(database: Path, out: Path, pairs: pd.DataFrame, threads: int) -> Path:
    """A copy of ``database`` at ``out`` without ``pairs`` (image_id1, image_id2)."""
    edit_database(database, out, pairs, lambda copy: [], threads)
    return out


def refuted_rows(refuted: pd.DataFrame, verdict: Verdict) -> pd.DataFrame:
    """repair.parquet rows of the pairs the refined model's triangulation contradicted."""
    raw = verdict.pairs.set_index(["image_id1", "image_id2"])["agree"]
    group = verdict.images.set_index("image_name")["group"]
    rows = [(r.image_id1, r.image_id2, r.image_name1, r.image_name2, int(r.inliers),
             float(raw.get((r.image_id1, r.image_id2), np.nan)), float(r.agree),
             bool(group[r.image_name1] == group[r.image_name2]),
             f"contradicted by the refined model (agree {r.agree:.2f}, transfer {r.transfer:.2f})")
            for r in refuted.itertuples()]
    return pd.DataFrame(rows, columns=list(REPAIR_COLUMNS))
