"""Semantic match gating: drop verified matches whose labels disagree before COLMAP maps.

The gate works on a copy of the scene's database (COLMAP writes to any database it opens,
and a changed timestamp would make Snakemake rerun every job downstream of it). For each
verified image pair it looks up the label of both keypoints of every inlier match and
drops, in this order of precedence (each dropped match is counted under one reason):

* ``unlabelled``: a keypoint outside its image or on a pixel that is no class
  (``UNLABELLED_ID`` or a value beyond the class table): it cannot be shown to agree, as
  in the validators' semantic consistency;
* ``label_mismatch``: the two labels differ (mode ``exact``) or their groups differ
  (mode ``group``; a class's group is the first of opaque/transparent/ground/... that
  names it, ``dynamic`` aside; a class in no group is its own group);
* ``dynamic``: either keypoint is on a class of the ``dynamic`` group;
* ``pair_below_minimum``: the surviving matches of a pair left with fewer than COLMAP's
  minimum inliers (``TwoViewGeometryOptions().min_num_inliers``, 15).

A dropped pair is written as COLMAP itself writes a pair that failed geometric
verification: its two-view geometry stays, with config ``UNDEFINED`` and no inlier
matches, so every mapper ignores it (they use pairs with at least ``min_num_matches``
inliers) and the record that the pair was matched and tested stays. A reduced pair keeps
its config and F/E/H/relative pose with the surviving inliers. Raw matches are untouched.

Label lookup is vectorised: one gather per image for its keypoints' labels, then one
gather over all inlier matches of the scene at once.

The ``gate`` rule (workflow/rules/gating.smk) calls :func:`gate_stage` through ``semval gate``.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval import logger
from semval.classes import UNLABELLED_ID
from semval.config import options_from_config
from semval.io import InputError, write_table
from semval.semantics.config import SegmentationConfig
from semval.semantics.outputs import label_loader
from semval.sfm.database import edited_copy, match_matrix
from semval.sfm.files import GateFiles

MODES = ("exact", "group")
REASONS = ("unlabelled", "label_mismatch", "dynamic", "pair_below_minimum")
DYNAMIC_GROUP = "dynamic"

STATS_COLUMNS = (
    "scene", "mode", "min_num_inliers", "images", "pairs_before", "pairs_after", "pairs_dropped",
    "pairs_reduced", "matches_before", "matches_after", "matches_dropped",
    *(f"dropped_{r}" for r in REASONS),
    "read_seconds", "filter_seconds", "write_seconds", "filter_matches_per_second",
)
PAIR_COLUMNS = (
    "image_id1", "image_id2", "image_name1", "image_name2", "inliers_before", "inliers_after",
    *(f"dropped_{r}" for r in REASONS), "status",
)


def default_min_num_inliers() -> int:
    """COLMAP's minimum number of inliers for a verified pair (15)."""
    return int(pycolmap.TwoViewGeometryOptions().min_num_inliers)


# --- label codes -------------------------------------------------------------------------------

def label_codes(class_names: Sequence[str], groups: Mapping[str, Sequence[str]], mode: str,
                ) -> tuple[np.ndarray, np.ndarray]:
    """Lookup tables over all 256 uint8 label values: (comparison code, is dynamic).

    Code -1 marks a value that is no class (unlabelled). In ``exact`` mode the code is the
    class id; in ``group`` mode it is the index of the class's first non-dynamic group, or
    ``len(groups) + class id`` for a class in no group.
    """
    if mode not in MODES:
        raise InputError(f"gating.mode: unknown mode '{mode}'; use one of {', '.join(MODES)}")
    index = {name: i for i, name in enumerate(class_names)}
    for group, members in groups.items():
        unknown = [m for m in members if m not in index]
        if unknown:
            raise InputError(f"segmentation.groups.{group}: classes not in the class table: "
                             f"{', '.join(unknown)}")
    n = min(len(class_names), UNLABELLED_ID)
    codes = np.full(256, -1, dtype=np.int32)
    codes[:n] = np.arange(n)
    if mode == "group":
        named = [g for g in groups if g != DYNAMIC_GROUP]
        codes[:n] += len(named)
        for g_index, group in reversed(list(enumerate(named))):  # the first group wins
            for member in groups[group]:
                if index[member] < n:
                    codes[index[member]] = g_index
    dynamic = np.zeros(256, dtype=bool)
    for member in groups.get(DYNAMIC_GROUP, ()):
        if index[member] < n:
            dynamic[index[member]] = True
    return codes, dynamic


def keypoint_labels(keypoints_xy: np.ndarray, label_map: np.ndarray,
                    scale: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """Label of each keypoint: pixel (floor(x), floor(y)); outside the image = UNLABELLED_ID.

    ``scale`` maps keypoint coordinates (the camera's resolution) to the label map's.
    """
    h, w = label_map.shape[:2]
    x = np.floor(keypoints_xy[:, 0].astype(np.float64) * scale[0])
    y = np.floor(keypoints_xy[:, 1].astype(np.float64) * scale[1])
    inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = np.full(len(keypoints_xy), UNLABELLED_ID, dtype=np.uint8)
    out[inside] = label_map[y[inside].astype(np.intp), x[inside].astype(np.intp)]
    return out


# --- the filter (pure numpy, what the benchmark times) ----------------------------------------

@dataclass
class GateResult:
    """Per-pair outcome of :func:`gate_matches` (arrays over the input pairs)."""

    keep: np.ndarray  # (matches,) bool: the match survives (pair minimum included)
    inliers_before: np.ndarray  # (pairs,)
    inliers_after: np.ndarray  # (pairs,) 0 for a dropped pair
    dropped: dict[str, np.ndarray]  # reason -> (pairs,) matches dropped for that reason


def gate_matches(label1: np.ndarray, label2: np.ndarray, counts: np.ndarray, codes: np.ndarray,
                 dynamic: np.ndarray, min_num_inliers: int) -> GateResult:
    """Gate all inlier matches at once.

    ``label1``/``label2``: uint8 label of each match's two keypoints, matches grouped by pair
    (``counts`` matches per pair, in order); ``codes``/``dynamic``: from :func:`label_codes`.
    """
    table = reason_table(codes, dynamic)
    key = (label1.astype(np.uint16) << 8) | label2
    reason = table[key]  # 0 keep, then the index of the match's reason in REASONS, plus 1
    num_pairs = len(counts)
    pair_of = np.repeat(np.arange(num_pairs, dtype=np.int64), counts)
    by_reason = np.bincount(pair_of * 4 + reason, minlength=4 * num_pairs).reshape(num_pairs, 4)
    kept = by_reason[:, 0]
    below = kept < min_num_inliers
    keep = reason == 0
    if below.any():
        keep &= ~below[pair_of]
    return GateResult(
        keep=keep, inliers_before=np.asarray(counts, dtype=np.int64),
        inliers_after=np.where(below, 0, kept),
        dropped={"unlabelled": by_reason[:, 1], "label_mismatch": by_reason[:, 2],
                 "dynamic": by_reason[:, 3], "pair_below_minimum": np.where(below, kept, 0)})


def reason_table(codes: np.ndarray, dynamic: np.ndarray) -> np.ndarray:
    """(65536,) uint8 over ``label1 << 8 | label2``: 0 keep, 1 unlabelled, 2 label mismatch,
    3 dynamic (the first that applies, in this order)."""
    c1, c2 = codes[:, None], codes[None, :]
    unlabelled = (c1 < 0) | (c2 < 0)
    mismatch = c1 != c2
    dyn = dynamic[:, None] | dynamic[None, :]
    table = np.where(unlabelled, 1, np.where(mismatch, 2, np.where(dyn, 3, 0)))
    return table.astype(np.uint8).ravel()


# --- the database ------------------------------------------------------------------------------

@dataclass
class SceneMatches:
    """Everything the gate reads from a database, as flat arrays."""

    image_names: dict[int, str]
    pair_image_ids: np.ndarray  # (pairs, 2) image_id1 < image_id2
    geometries: list  # pycolmap.TwoViewGeometry per pair
    counts: np.ndarray  # (pairs,) inlier matches
    matches: np.ndarray  # (matches, 2) keypoint indices, grouped by pair in order
    keypoint_labels: np.ndarray  # (keypoints of all images,) uint8, image after image
    keypoint_offset: np.ndarray  # (max image id + 2,) first keypoint of each image id
    keypoint_count: np.ndarray  # (max image id + 1,) keypoints of each image id


def read_scene_matches(db: pycolmap.Database, labels_dir: Path) -> SceneMatches:
    """The verified pairs with inliers of an open database and the label of every keypoint."""
    load = label_loader(Path(labels_dir))
    cameras = {c.camera_id: c for c in db.read_all_cameras()}
    images = sorted(db.read_all_images(), key=lambda im: im.image_id)
    names = {int(im.image_id): im.name for im in images}
    max_id = max(names, default=0)
    per_image = []
    for im in images:
        xy = db.read_keypoints(im.image_id)[:, :2] if db.exists_keypoints(im.image_id) else np.zeros((0, 2))
        label_map = load(im.name)
        cam = cameras.get(im.camera_id)
        scale = (1.0, 1.0)
        if cam is not None and (cam.width, cam.height) != (label_map.shape[1], label_map.shape[0]):
            scale = (label_map.shape[1] / cam.width, label_map.shape[0] / cam.height)
        per_image.append((int(im.image_id), keypoint_labels(xy, label_map, scale)))
    sizes = np.zeros(max_id + 1, dtype=np.int64)
    for image_id, labels in per_image:
        sizes[image_id] = len(labels)
    offset = np.zeros(max_id + 2, dtype=np.int64)
    offset[1:] = np.cumsum(sizes)
    all_labels = np.full(int(offset[-1]), UNLABELLED_ID, dtype=np.uint8)
    for image_id, labels in per_image:
        all_labels[offset[image_id]:offset[image_id] + len(labels)] = labels

    pair_ids, geometries = db.read_two_view_geometries()
    chosen, ids, matches = [], [], []
    for pair_id, geometry in zip(pair_ids, geometries):
        inliers = geometry.inlier_matches
        if len(inliers) == 0:
            continue  # failed verification: nothing to gate
        chosen.append(geometry)
        ids.append(pycolmap.pair_id_to_image_pair(pair_id))
        matches.append(inliers)
    return SceneMatches(
        image_names=names, pair_image_ids=np.asarray(ids, dtype=np.int64).reshape(-1, 2),
        geometries=chosen,
        counts=np.fromiter((len(m) for m in matches), dtype=np.int64, count=len(matches)),
        matches=np.concatenate(matches) if matches else np.zeros((0, 2), np.uint32),
        keypoint_labels=all_labels, keypoint_offset=offset, keypoint_count=sizes)


def match_labels(scene: SceneMatches) -> tuple[np.ndarray, np.ndarray]:
    """The labels of both keypoints of every inlier match (one gather over all of them)."""
    pair_of = np.repeat(np.arange(len(scene.counts)), scene.counts)
    labels = []
    for side in (0, 1):
        image_of = scene.pair_image_ids[:, side]
        index = scene.matches[:, side].astype(np.int64)
        bad = index >= scene.keypoint_count[image_of][pair_of]
        if bad.any():
            raise InputError(f"database: {int(bad.sum())} inlier matches index keypoints that do "
                             "not exist; rebuild the database (features stage)")
        labels.append(scene.keypoint_labels[scene.keypoint_offset[image_of][pair_of] + index])
    return labels[0], labels[1]


def gate_scene(scene: SceneMatches, codes: np.ndarray, dynamic: np.ndarray,
               min_num_inliers: int) -> GateResult:
    """The filtering itself (what the benchmark times): label lookup of the matches and gate."""
    label1, label2 = match_labels(scene)
    return gate_matches(label1, label2, scene.counts, codes, dynamic, min_num_inliers)


def write_gated(db: pycolmap.Database, scene: SceneMatches, result: GateResult) -> None:
    """Write the reduced and dropped pairs (one transaction); unchanged pairs are not touched."""
    ends = np.cumsum(scene.counts)
    starts = ends - scene.counts
    transaction = pycolmap.DatabaseTransaction(db)
    for i, geometry in enumerate(scene.geometries):
        after = int(result.inliers_after[i])
        if after == scene.counts[i]:
            continue
        if after == 0:
            geometry.config = pycolmap.TwoViewGeometryConfiguration.UNDEFINED
            geometry.inlier_matches = np.zeros((0, 2), dtype=np.uint32)
        else:
            keep = result.keep[starts[i]:ends[i]]
            geometry.inlier_matches = np.ascontiguousarray(geometry.inlier_matches[keep])
        db.update_two_view_geometry(int(scene.pair_image_ids[i, 0]), int(scene.pair_image_ids[i, 1]),
                                    geometry)
    del transaction  # commits


def pair_table(scene: SceneMatches, result: GateResult) -> pd.DataFrame:
    ids = scene.pair_image_ids
    before, after = result.inliers_before, result.inliers_after
    status = np.where(after == 0, "dropped", np.where(after < before, "reduced", "unchanged"))
    frame = pd.DataFrame({
        "image_id1": ids[:, 0].astype(np.int64), "image_id2": ids[:, 1].astype(np.int64),
        "image_name1": [scene.image_names.get(int(i), "") for i in ids[:, 0]],
        "image_name2": [scene.image_names.get(int(i), "") for i in ids[:, 1]],
        "inliers_before": before, "inliers_after": after,
        **{f"dropped_{r}": result.dropped[r] for r in REASONS}, "status": status,
    })
    return frame[list(PAIR_COLUMNS)]


def summary_row(scene_name: str, mode: str, min_num_inliers: int, images: int, pairs: pd.DataFrame,
                timings: Mapping[str, float]) -> dict:
    """The scene's statistics row. Pairs are the verified pairs with inlier matches (a pair
    that failed verification has none and is not gated); ``pairs_dropped`` are those the
    gate left without any; ``dropped_*`` count matches by their first reason."""
    before, after = pairs["inliers_before"], pairs["inliers_after"]
    matches_before = int(before.sum())
    row = dict(
        scene=scene_name, mode=mode, min_num_inliers=int(min_num_inliers), images=int(images),
        pairs_before=int((before > 0).sum()), pairs_after=int((after > 0).sum()),
        pairs_dropped=int(((before > 0) & (after == 0)).sum()),
        pairs_reduced=int(((after > 0) & (after < before)).sum()),
        matches_before=matches_before, matches_after=int(after.sum()),
        matches_dropped=matches_before - int(after.sum()),
        **{f"dropped_{r}": int(pairs[f"dropped_{r}"].sum()) for r in REASONS},
        read_seconds=round(timings["read"], 4), filter_seconds=round(timings["filter"], 6),
        write_seconds=round(timings["write"], 4),
        filter_matches_per_second=(matches_before / timings["filter"]) if timings["filter"] > 0 else float("nan"),
    )
    return row


def gate_database(database: Path, labels_dir: Path, class_names: Sequence[str],
                  groups: Mapping[str, Sequence[str]], mode: str, output_database: Path,
                  min_num_inliers: int | None = None, scene: str = "",
                  ) -> tuple[dict, pd.DataFrame]:
    """Write the gated copy of ``database`` to ``output_database`` (atomically).

    The original is only copied, never opened. Returns the summary row and the pair table.
    """
    database, output_database = Path(database), Path(output_database)
    if not database.is_file():
        raise InputError(f"{database}: database missing; run the features stage")
    min_num_inliers = default_min_num_inliers() if min_num_inliers is None else int(min_num_inliers)
    codes, dynamic = label_codes(class_names, groups, mode)
    with edited_copy(database, output_database) as tmp:
        with pycolmap.Database.open(str(tmp)) as db:
            t0 = time.perf_counter()
            matches = read_scene_matches(db, labels_dir)
            t1 = time.perf_counter()
            result = gate_scene(matches, codes, dynamic, min_num_inliers)
            t2 = time.perf_counter()
            write_gated(db, matches, result)
            images = int(db.num_images())
        t3 = time.perf_counter()
    pairs = pair_table(matches, result)
    row = summary_row(scene, mode, min_num_inliers, images, pairs,
                      {"read": t1 - t0, "filter": t2 - t1, "write": t3 - t2})
    return row, pairs


@dataclass(frozen=True)
class GatingOptions:
    """The config's ``gating:`` block (defaults in the schema)."""

    mode: str  # exact | group
    min_num_inliers: int | None  # None: COLMAP's minimum

    @classmethod
    def from_config(cls, block: dict | None = None) -> GatingOptions:
        return options_from_config(cls, "gating", block)


def gate_stage(files: GateFiles, segmentation: dict, options: GatingOptions) -> pd.DataFrame:
    """The gate stage: the gated database, its one-row statistics table and its pair table
    (``segmentation``: the scene's resolved segmentation block, for its label space)."""
    classes, groups = SegmentationConfig.from_mapping(segmentation).label_space()
    mode, scene = options.mode, files.scene
    row, pairs = gate_database(files.database, files.labels, classes, groups, mode, files.output,
                               options.min_num_inliers, scene)
    stats = pd.DataFrame([row], columns=list(STATS_COLUMNS))
    write_table(stats, Path(files.stats))
    write_table(pairs.assign(scene=scene), Path(files.pairs))
    logger.info(f"{scene} ({mode}): pairs {row['pairs_before']} -> {row['pairs_after']}, "
                f"matches {row['matches_before']} -> {row['matches_after']} "
                f"(unlabelled {row['dropped_unlabelled']}, label mismatch {row['dropped_label_mismatch']}, "
                f"dynamic {row['dropped_dynamic']}, pair below minimum {row['dropped_pair_below_minimum']}); "
                f"filter {row['filter_matches_per_second'] / 1e6:.1f}M matches/s")
    return stats


# --- the report's match matrices --------------------------------------------------------------

def match_matrices(pairs: pd.DataFrame, image_names: Sequence[str] | None = None,
                   ) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(before, after) match matrices of one scene's pair table, in the same image order."""
    if image_names is None:
        image_names = sorted(set(pairs["image_name1"]) | set(pairs["image_name2"]))
    return (match_matrix(pairs, "inliers_before", image_names),
            match_matrix(pairs, "inliers_after", image_names))


# --- command line ------------------------------------------------------------------------------
