"""Registration verdict without ground truth: which images of a run are mis-registered (folded)?

Evidence lives in the match graph: every verified pair is tested against the run's model
(:mod:`semval.registration.pairs`: epipolar agreement, transfer of its 3D points, shared and
conflicting points); a strong pair that fails a test is **contradicted**.

Groups. When the scene has a capture order (:mod:`semval.registration.order`: a video,
sequential matching, EXIF times or names that are markedly the strongest neighbours), the
sequence is the backbone: consecutive registered frames are cut where their pair is
contradicted, giving segments, and the correction across each cut (a similarity between the
segments) is chained along the sequence (:mod:`semval.registration.sequence`). Segments
whose chained corrections agree (camera centres within ``group_tolerance`` of the camera
extent, rotation within ``group_rotation_deg``) are one group. Without capture
order a spanning forest of the strong pairs stands in for the sequence, kept from joining
the two sides of a fold by their conflicting views (:mod:`semval.registration.order_free`);
with ``order_free`` off every registered image is one group (the per-image cues are still
reported).

The reference group is the largest (ties: lower semantic conflict, then first in sequence);
images of other groups are ``misregistered``, their verdict ``ambiguous`` when the reference
won only by a tie.

Repair (:mod:`semval.registration.repair`) moves each group by its correction and removes the pairs that
the corrected model contradicts.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.config import options_from_config
from semval.evaluation.cameras import XYZ, Alignment, camera_errors
from semval.evaluation.options import EvaluationOptions
from semval.io import write_table, write_text
from semval.registration.files import RegistrationFiles
from semval.registration.order import CaptureOrder, OrderOptions, decide_order
from semval.registration.order_free import conflicts_by_image, overlap_table, tree_segments
from semval.registration.pairs import DisjointSets, Evidence, gather_evidence
from semval.registration.sequence import (
    ROBUST_PERCENTILE,
    Junctions,
    apply_similarity,
    chain_corrections,
    rotation_deg,
    sequence_segments,
)
from semval.scale import box_diagonal


@dataclass(frozen=True)
class RegistrationOptions:
    """The config's ``registration:`` block (defaults and why they hold for any scene: the schema)."""

    epipolar_px: float  # Sampson error tolerance
    min_agree: float  # a pair keeping fewer of its inliers under the model is contradicted
    min_inliers: int  # pairs with fewer verified inliers are not judged
    ordered_fraction: float  # names are in capture order when this share of consecutive pairs is verified
    group_tolerance: float  # segments are one group when their correction moves centres less (x extent)
    group_rotation_deg: float  # ... and rotates them less
    loop_tolerance: float  # a loop closure joins segments whose corrections move centres less (x extent)
    sequence_window: int  # frames this close in capture order are taken as true neighbours
    min_correspondences: int  # 3D-3D correspondences needed to estimate a correction
    sim3_tolerance: float  # RANSAC threshold of a correction, fraction of the point extent
    image_contradicted: float  # a segment without a correction stands apart above this contradicted share
    loop_pairs_per_image: int  # the repair matches up to this many never-matched images per image ...
    loop_pair_quantile: float  # ... placed within this quantile of the verified pairs' baseline and angle
    order_free: bool  # without capture order, groups from a maximum spanning tree of the strong pairs
    conflict_min_visible: int  # a pair conflicts when the model shows each this many of the other's points ...
    conflict_max_shared: float  # ... and they share fewer than this share of them
    conflict_max_angle_deg: float  # a point counts as visible to the other image when its rays meet within this ...
    conflict_depth_ratio: float  # ... and its depths are within this ratio
    order_window: int  # capture order by names: are an image's strongest partners this close in name ...
    order_partners: int  # ... for each image's this many strongest partners ...
    order_permutations: int  # ... against this many random name orders ...
    order_significance: float  # ... significant at this p

    @classmethod
    def from_config(cls, block: dict | None = None) -> RegistrationOptions:
        return options_from_config(cls, "registration", block)


@dataclass
class Verdict:
    images: pd.DataFrame  # the registration table (one row per scene image)
    pairs: pd.DataFrame  # per verified pair: image names, inliers, agree, shared, conflicting, contradicted
    groups: dict[int, dict] = field(default_factory=dict)  # id -> images, correction (4x4 ref_from_group), size
    reference: int = -1
    ordered: bool = False
    seconds: float = 0.0
    gt_alignment: Alignment | None = None  # gt_from_run of the gt_* columns (None: no GT, or it failed)
    order: str = "none"  # the capture order's evidence (semval.registration.order.ORDER_EVIDENCE)
    conflicting: int | None = None  # conflicting image pairs (order_free.py; None: not measured, ordered runs)


# --------------------------------------------------------------------------- verdict


def default_order(ev: Evidence, opts: RegistrationOptions) -> CaptureOrder:
    """The order a run judged outside the workflow gets: decided from its pairs by name
    (the workflow's capture_order stage also knows the source and the EXIF times)."""
    counts = pd.DataFrame({"image_name1": ev.pairs["image_id1"].map(ev.names),
                           "image_name2": ev.pairs["image_id2"].map(ev.names), "inliers": ev.pairs["inliers"]})
    return decide_order("images", "exhaustive", "auto", list(ev.names.values()), counts, {}, order_options(opts))


def order_options(opts: RegistrationOptions) -> OrderOptions:
    return OrderOptions(**{f.name: getattr(opts, f.name) for f in fields(OrderOptions)})


def judge(database: Path, rec: pycolmap.Reconstruction | None, opts: RegistrationOptions,
          semantic: pd.DataFrame | None = None, gt: pycolmap.Reconstruction | None = None,
          observations: pd.DataFrame | None = None, threshold_fraction: float | None = None,
          order: CaptureOrder | None = None) -> Verdict:
    """The registration verdict of one run.

    ``order``: the scene's capture order (None: decided from the pairs by name). Optional
    evidence reported per image (and, for ``semantic``, breaking ties of the largest groups):
    ``semantic`` (reprojection_images table: image_name, conflict_score) and ``observations``
    (observation table: image_name, occluded) for the occlusion cue.
    """
    started = time.perf_counter()
    ev = gather_evidence(database, rec, opts)
    conflicting = None
    order = order if order is not None else default_order(ev, opts)
    rank = {n: k for k, n in enumerate(order.sequence)}
    reg = sorted(ev.poses, key=lambda n: (rank.get(n, len(rank)), n))
    if order.ordered and reg:
        segments, link_far = sequence_segments(reg, ev, opts)
        chained = chain_corrections(segments, reg, ev, opts)
        pos = {n: k for k, n in enumerate(reg)}
        groups = group_segments(segments, chained, ev, opts,
                                lambda x, y: abs(pos[x] - pos[y]) <= opts.sequence_window)
    elif opts.order_free and len(reg) > 2:
        link_far = {}
        overlaps = overlap_table(ev.poses, ev.points, opts)
        conflicting = int(overlaps["conflicting"].sum())
        segments, chained, near = tree_segments(reg, ev, opts, conflicts_by_image(overlaps))
        groups = group_segments(segments, chained, ev, opts, near)
    else:
        link_far = {}
        groups = {0: {"images": list(reg), "correction": np.eye(4)}}
    img = image_cues(ev, link_far, semantic, observations, opts)
    img, reference = call_reference(img, groups)
    alignment = None
    if gt is not None and rec is not None:
        img, alignment = add_ground_truth(img, rec, gt, threshold_fraction)
    return Verdict(img, ev.table, groups, reference, order.ordered, round(time.perf_counter() - started, 3),
                   alignment, order.order, conflicting)


def group_segments(segments: list[list[str]], chained: list[np.ndarray | None], ev: Evidence,
                   opts: RegistrationOptions, near: Callable[[str, str], bool]) -> dict[int, dict]:
    """Segments clustered by chained correction: one group when the corrections agree
    (centres within group_tolerance x the camera extent, rotation within group_rotation_deg),
    or (loop closure) when they agree in rotation and a verified pair between two segments
    that are not backbone neighbours (``near``: within sequence_window along the backbone) is
    consistent with the model and the corrections move one relative to the other by less than
    loop_tolerance of the extent: chained translations drift over several junctions, rotations
    much less, but a street folded along its walk is a shift by whole repeats of its facades,
    whose doppelganger pairs between non-neighbour segments look like loop closures. Segments
    joined by neighbour pairs are related by their junction's own correction, which has no
    drift to forgive: a pair consistent with the model there but not a neighbour is the fold's
    doppelganger pair (a fold satisfies those by definition), not a loop closure; neighbour
    pairs the model places right, though, join them directly, as long as the junction's own
    correction (from the matches straddling it) keeps them in place: on a street folded by
    one repeat, the doppelganger pairs across a thrown-away frame are placed right too, while
    the straddling matches move the later segment a repeat along the walk."""
    seg_of = {n: s for s, seg in enumerate(segments) for n in seg}
    # The extent of the segments of several frames: frames the mapper threw kilometres away are
    # segments of their own, and three of a 36-frame street's set the 95th percentile alone.
    framed = [n for seg in segments if len(seg) > 1 for n in seg] or [n for seg in segments for n in seg]
    extent = box_diagonal(np.stack([ev.poses[n].centre for n in framed]), ROBUST_PERCENTILE)
    consistent, near_mass = set(), {}  # near_mass: segment pair -> [consistent, contradicted] inliers
    for r in ev.table.itertuples():
        a, b = seg_of.get(r.image_name1), seg_of.get(r.image_name2)
        if r.inliers >= opts.min_inliers and a is not None and b is not None and a != b:
            if near(r.image_name1, r.image_name2):
                near_mass.setdefault((min(a, b), max(a, b)), [0, 0])[int(r.contradicted)] += r.inliers
            elif not r.contradicted:
                consistent.add((min(a, b), max(a, b)))
    consistent -= set(near_mass)
    sets = DisjointSets(range(len(segments)))
    find = sets.find
    junction = Junctions(ev, seg_of, near, opts)

    def moved(D: np.ndarray, s: int) -> float:
        cs = np.stack([ev.poses[n].centre for n in segments[s]])
        return float(np.linalg.norm(apply_similarity(D, cs) - cs, axis=1).max())

    for a, b in direct_joins(near_mass):
        T = junction(a, b)
        if T is None or (rotation_deg(T) < opts.group_rotation_deg
                         and moved(T, b) < opts.group_tolerance * max(extent, 1e-12)):
            sets.union(b, a)

    for s_ in range(len(segments)):
        for r_ in range(s_):
            Ts, Tr = chained[s_], chained[r_]
            if Ts is None or Tr is None or find(s_) == find(r_):
                continue
            D = np.linalg.inv(Tr) @ Ts
            if rotation_deg(D) >= opts.group_rotation_deg:
                continue
            shift = moved(D, s_)
            closes_loop = (r_, s_) in consistent and shift < opts.loop_tolerance * max(extent, 1e-12)
            if shift < opts.group_tolerance * max(extent, 1e-12) or closes_loop:
                sets.union(s_, r_)
    gid_of_root = {root: g for g, root in enumerate(sorted({find(x) for x in range(len(segments))}))}
    groups: dict[int, dict] = {}
    for s_, seg in enumerate(segments):
        root = find(s_)
        groups.setdefault(gid_of_root[root], {"images": [], "correction": chained[root]})["images"].extend(seg)
    return groups


def direct_joins(near_mass: dict[tuple[int, int], list[int]]) -> list[tuple[int, int]]:
    """Segment pairs whose neighbour pairs the model places right, outweighing those it
    contradicts (``near_mass``: [consistent, contradicted] inliers), joined directly: a lone
    wrong frame cuts the sequence twice, and the segments on either side of it agree with each
    other whatever the corrections chained through it say. Not where a third segment agrees
    that way with one of the two and is contradicted by the other: then the two hold different
    placements, and the pairs that agree between them are the fold's own (a street folded by
    one repeat of its facades: frames 0-7 and 10-17 agree through the doppelganger pair 7-10,
    while frame 8 agrees with 10-17 and contradicts 0-7); the chained corrections decide."""
    agree = {pair for pair, (agreeing, contradicting) in near_mass.items() if agreeing > contradicting}
    disagree = set(near_mass) - agree

    def key(x, y):
        return (min(x, y), max(x, y))

    segments = {s for pair in near_mass for s in pair}
    return [(a, b) for a, b in sorted(agree)
            if not any((key(c, a) in agree and key(c, b) in disagree) or (key(c, b) in agree and key(c, a) in disagree)
                       for c in segments - {a, b})]


def image_cues(ev: Evidence, link_far: dict, semantic: pd.DataFrame | None, observations: pd.DataFrame | None,
               opts: RegistrationOptions) -> pd.DataFrame:
    """One row per scene image: the per-image cues, registered, and the camera in the run's
    frame (centre and optical axis)."""
    img = pd.DataFrame({"image_name": sorted(ev.names.values())})
    strong = ev.table[ev.table["inliers"] >= opts.min_inliers]
    cols = ["image_name", "inliers", "contradicted"]
    long = pd.concat([strong.rename(columns={"image_name1": "image_name"})[cols],
                      strong.rename(columns={"image_name2": "image_name"})[cols]])
    long["w"] = long["inliers"] * long["contradicted"]
    per = long.groupby("image_name").agg(w=("w", "sum"), n=("inliers", "sum"))
    img["geometric_score"] = img["image_name"].map(per["w"] / per["n"]).astype(float)
    img["sequence_score"] = img["image_name"].map(lambda n: link_far.get(n, np.nan)).astype(float)
    img["semantic_score"] = (img["image_name"].map(semantic.set_index("image_name")["conflict_score"]).astype(float)
                             if semantic is not None and len(semantic) else np.nan)
    img["occlusion_score"] = (img["image_name"].map(observations.groupby("image_name")["occluded"].mean())
                              .astype(float) if observations is not None else np.nan)
    img["registered"] = img["image_name"].isin(ev.poses)
    centres, views = np.full((len(img), 3), np.nan), np.full((len(img), 3), np.nan)
    for k, name in enumerate(img["image_name"]):
        if name in ev.poses:
            centres[k], views[k] = ev.poses[name].centre, ev.poses[name].view
    return img.assign(**{f"centre_{axis}": centres[:, k] for k, axis in enumerate(XYZ)},
                      **{f"view_{axis}": views[:, k] for k, axis in enumerate(XYZ)})


def call_reference(img: pd.DataFrame, groups: dict[int, dict]) -> tuple[pd.DataFrame, int]:
    """The reference group (largest; ties broken by lower semantic conflict, then sequence
    position) and each image's group, misregistered and verdict."""
    gmap = {n: g for g, d in groups.items() for n in d["images"]}
    img["group"] = img["image_name"].map(gmap).fillna(-1).astype(int)
    sizes = {g: len(d["images"]) for g, d in groups.items()}
    sem = img.groupby("group")["semantic_score"].mean()
    ranked = sorted(groups, key=lambda g: (-sizes[g], np.nan_to_num(sem.get(g, np.nan), nan=0.0), g))
    reference = ranked[0] if ranked else -1
    tie = len(ranked) > 1 and sizes[ranked[1]] == sizes[ranked[0]]
    img["misregistered"] = img["registered"] & (img["group"] != reference)
    img["verdict"] = np.where(~img["registered"], "unregistered",
                              np.where(img["misregistered"], "ambiguous" if tie else "misregistered", "ok"))
    for g, d in groups.items():
        d["size"] = sizes[g]
    first = ["image_name", "geometric_score", "sequence_score", "semantic_score", "occlusion_score", "registered",
             "group", "misregistered", "verdict"]
    return img[first + [c for c in img.columns if c not in first]], reference


def add_ground_truth(img: pd.DataFrame, rec, gt, threshold_fraction: float) -> tuple[pd.DataFrame, Alignment | None]:
    """The GT columns and the gt_from_run alignment they were measured after:
    gt_centre_error, gt_rotation_error_deg, gt_misregistered (centre error above the
    threshold gt_fraction_within uses: ``evaluation.threshold_fraction`` of the GT extent), the
    run's centre and viewing direction in the GT frame (gt_aligned_x..z, gt_aligned_view_x..z)
    and the GT camera's (gt_centre_x..z, gt_view_x..z, gt_up_x..z: the image's up direction,
    also for images the run did not register)."""
    per, summary = camera_errors(rec, gt, threshold_fraction)
    per = per.rename(columns={"centre_error": "gt_centre_error", "rotation_error_deg": "gt_rotation_error_deg",
                              **{c: f"gt_{c}" for c in per.columns if c.startswith("aligned_")}})
    img = img.merge(per, on="image_name", how="left")
    img["gt_misregistered"] = img["registered"] & ~(img["gt_centre_error"] < summary["threshold"])
    first = ["gt_centre_error", "gt_rotation_error_deg", "gt_misregistered"]
    rest = [c for c in per.columns if c != "image_name" and c not in first]
    return img[[c for c in img.columns if c not in first + rest] + first + rest], summary["alignment"]


def reference_images(table: pd.DataFrame) -> list[str]:
    """The images a registration table trusts (registered, in the reference group): the frame a
    repair keeps in place and moves the other groups towards."""
    return table.loc[table["registered"] & ~table["misregistered"], "image_name"].tolist()


def add_repair_moves(img: pd.DataFrame, raw: pycolmap.Reconstruction | None, rec: pycolmap.Reconstruction | None,
                     raw_verdict: pd.DataFrame, threshold_fraction: float) -> pd.DataFrame:
    """A repaired run's images as the repair moved them from their raw places, without GT: the
    raw model aligned to the repaired one on the raw verdict's reference group (which the repair
    keeps in place and corrects the other groups towards), ``repair_shift`` (m) and
    ``moved_by_repair`` (a shift above the GT threshold, ``evaluation.threshold_fraction`` of
    the repaired cameras' extent). The raw verdict can miss images of a fold that a later pass
    or the re-triangulation moves; these columns name every image that was misplaced. A failed
    raw or repaired run (no model) moves nothing."""
    img = img.drop(columns=["repair_shift", "moved_by_repair"], errors="ignore")
    if raw is None or rec is None:
        return img.assign(repair_shift=np.nan, moved_by_repair=False)
    per, summary = camera_errors(raw, rec, threshold_fraction, anchor=reference_images(raw_verdict))
    shift = per.set_index("image_name")["centre_error"].rename("repair_shift")
    img = img.merge(shift, left_on="image_name", right_index=True, how="left")
    img["moved_by_repair"] = img["repair_shift"] > summary["threshold"]
    return img


# --------------------------------------------------------------------------- files and the stage


def write_verdict(verdict: Verdict, table: Path, pairs: Path, groups: Path) -> None:
    """registration.parquet (per image), its pair table, and registration.json: the groups with
    their corrections and ``gt_alignment`` (the gt_from_run similarity of the gt_* columns:
    scale, rotation 3x3, translation, inliers, threshold in metres; null without GT or when the
    alignment failed), with which the report maps the run's points into the GT frame."""
    write_table(verdict.images, table)
    write_table(verdict.pairs, pairs)
    record = {"reference": int(verdict.reference), "ordered": bool(verdict.ordered), "order": verdict.order,
              "seconds": verdict.seconds, "conflicting_pairs": verdict.conflicting,
              "gt_alignment": None if verdict.gt_alignment is None else verdict.gt_alignment.to_json(),
              "groups": {str(g): {"images": list(d["images"]), "size": int(d["size"]),
                                  "correction": None if d["correction"] is None else np.asarray(d["correction"]).tolist()}
                         for g, d in verdict.groups.items()}}
    write_text(groups, json.dumps(record, indent=2))


def read_verdict(table: Path, pairs: Path, groups: Path) -> Verdict:
    record = json.loads(Path(groups).read_text())
    parsed = {int(g): {"images": d["images"], "size": d["size"],
                       "correction": None if d["correction"] is None else np.asarray(d["correction"])}
              for g, d in record["groups"].items()}
    alignment = record.get("gt_alignment")  # absent in files written before it was recorded
    return Verdict(pd.read_parquet(table), pd.read_parquet(pairs), parsed, record["reference"],
                   record["ordered"], record["seconds"], None if alignment is None else Alignment.from_json(alignment),
                   record.get("order", "names" if record["ordered"] else "none"), record.get("conflicting_pairs"))


def registration_stage(files: RegistrationFiles, options: RegistrationOptions, evaluation: EvaluationOptions
                       ) -> Verdict:
    """The registration stage: the run's per-image verdict and the evidence behind it
    (``evaluation``: its camera threshold, for the GT columns)."""
    from semval.evaluation.ground_truth import load_ground_truth
    from semval.sfm.mapping import load_model

    rec = load_model(files.model)
    semantic = pd.read_parquet(files.reprojection)
    occluded = pd.read_parquet(files.observations, columns=["image_name", "occluded"])  # the occlusion cue
    gt = load_ground_truth(Path(files.ground_truth)) if files.ground_truth else None
    verdict = judge(files.database, rec, options, semantic=semantic if "conflict_score" in semantic else None,
                    gt=gt, observations=occluded,
                    threshold_fraction=evaluation.threshold_fraction, order=CaptureOrder.read(files.capture_order))
    if (files.raw_model is None) != (files.raw_table is None):
        raise ValueError("registration: --raw-model and --raw-table go together (a repaired run's raw run)")
    if files.raw_model is not None:
        verdict.images = add_repair_moves(verdict.images, load_model(files.raw_model), rec,
                                          pd.read_parquet(files.raw_table), evaluation.threshold_fraction)
    write_verdict(verdict, *files.verdict())
    flagged = int(verdict.images["misregistered"].sum())
    logger.info("%s/%s: %d group(s), %d of %d registered images suspected mis-registered; capture order: %s%s "
                "(%.2f s)", files.scene, files.run, len(verdict.groups), flagged, int(verdict.images["registered"].sum()),
                verdict.order, "" if verdict.ordered else " (no sequence verdict: image groups not formed)",
                verdict.seconds)
    if files.raw_model is not None:
        logger.info("%s/%s: the repair moved %d image(s) from their raw places", files.scene, files.run,
                    int(verdict.images["moved_by_repair"].sum()))
    return verdict
