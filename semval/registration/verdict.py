"""Registration verdict without ground truth: which images of a run are mis-registered (folded)?

Evidence lives in the match graph: every verified pair is tested against the run's model
(:mod:`semval.registration.pairs`: epipolar agreement, transfer of its 3D points, shared and
conflicting points); a strong pair that fails a test is **contradicted**.

Groups. When the scene has a capture order (:mod:`semval.registration.order`: a video,
sequential matching, EXIF times or names that are markedly the strongest neighbours), the
sequence is the backbone: consecutive registered frames are cut where their pair is
contradicted, giving segments. A cut link is a junction across which the two-view geometry
says the frames are neighbours while the model says not; the 3D points the two frames'
matched keypoints observe give a similarity transform between the segments (the correction),
refined over every pair between them; or the frames placed by PnP give its rotation, whichever
lets more of the straddling pairs' matches reproject. Transforms are chained along the
sequence; segments whose chained transforms agree (camera centres within ``group_tolerance``
of the camera extent, rotation within ``group_rotation_deg``) are one group. Without capture
order every registered image is one group (the per-image cues are still reported), unless
``order_free``: then a spanning forest of the strong pairs stands in for the sequence, kept
from joining the two sides of a fold by their conflicting views
(:mod:`semval.registration.conflicts`).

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
from semval.evaluation.cameras import XYZ, Alignment, align_to, camera_errors
from semval.evaluation.options import EvaluationOptions
from semval.io import write_table, write_text
from semval.registration.conflicts import conflicts_by_image, overlap_table
from semval.registration.files import RegistrationFiles
from semval.registration.order import CaptureOrder, OrderOptions, decide_order
from semval.registration.pairs import Pose, model_poses, pair_table, point_array, read_pairs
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
    conflicting: int | None = None  # conflicting image pairs (conflicts.py; None: not measured, ordered runs)


# --------------------------------------------------------------------------- geometry

# The verdict's unit of length: the diagonal of the 5-95 percentile box of the points (or
# cameras), which a camera thrown km away must not set (semval.scale).
ROBUST_PERCENTILE = 5.0


def _correspondences(rec: pycolmap.Reconstruction, poses: dict, matches, names, pairs_between):
    """3D-3D correspondences (point in image 1's model, point in image 2's) over the given pairs."""
    src, tgt = [], []
    for i, j in pairs_between:
        m = matches[(i, j)]
        pi, pj = poses[names[i]].point3D_ids[m[:, 0]], poses[names[j]].point3D_ids[m[:, 1]]
        ok = (pi >= 0) & (pj >= 0) & (pi != pj)
        for p, q in zip(pi[ok], pj[ok]):
            src.append(rec.points3D[int(q)].xyz)  # in j's group
            tgt.append(rec.points3D[int(p)].xyz)  # in i's group
    return np.array(src).reshape(-1, 3), np.array(tgt).reshape(-1, 3)


def _sim3_matrix(al) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = al.scale * al.rotation
    T[:3, 3] = al.translation
    return T


def _apply(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def _rotation_deg(T: np.ndarray) -> float:
    """The rotation angle of similarity ``T`` (scale divided out)."""
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return float(np.degrees(pycolmap.Rotation3d(R).angle_to(pycolmap.Rotation3d())))


# --------------------------------------------------------------------------- verdict


@dataclass
class Evidence:
    """What the verdict of one run rests on: the database's pairs and the run's model."""

    names: dict[int, str]
    pairs: pd.DataFrame  # every verified pair: image_id1, image_id2, inliers
    keypoints: dict[int, np.ndarray]
    matches: dict[tuple[int, int], np.ndarray]
    poses: dict[str, Pose]
    points: tuple[np.ndarray, np.ndarray]
    table: pd.DataFrame  # pair_table
    rec: pycolmap.Reconstruction | None

    @property
    def by_name(self) -> dict[str, int]:
        return {n: i for i, n in self.names.items()}

    @property
    def contradicted(self) -> set[frozenset[str]]:
        """The contradicted pairs as unordered name pairs."""
        return {frozenset((r.image_name1, r.image_name2)) for r in self.table.itertuples() if r.contradicted}

    def verified(self, opts: RegistrationOptions) -> list[tuple[str, str]]:
        """Strong pairs as name tuples, in database order: a set's order follows the hash seed,
        and the order of the pairs is the order of a junction's correspondences, which moves
        its seeded RANSAC."""
        strong = self.table[self.table["inliers"] >= opts.min_inliers]
        return list(zip(strong["image_name1"], strong["image_name2"]))


def gather_evidence(database: Path, rec: pycolmap.Reconstruction | None, opts: RegistrationOptions) -> Evidence:
    names, pairs, keypoints, matches = read_pairs(database)
    poses = model_poses(rec) if rec is not None else {}
    points = point_array(rec) if rec is not None else (np.zeros(0, np.int64), np.zeros((0, 3)))
    return Evidence(names, pairs, keypoints, matches, poses, points,
                    pair_table(names, pairs, keypoints, matches, poses, points, opts), rec)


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
        groups = tree_groups(reg, ev, opts, conflicts_by_image(overlaps))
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


def sequence_segments(reg: list[str], ev: Evidence, opts: RegistrationOptions) -> tuple[list[list[str]], dict]:
    """Registered frames in capture order cut where a consecutive pair is contradicted, and
    each frame's step from the previous one in units of the median step (``sequence_score``)."""
    contradicted = ev.contradicted
    steps = [np.linalg.norm(ev.poses[a].centre - ev.poses[b].centre) for a, b in zip(reg, reg[1:])]
    step = max(float(np.median(steps)) if steps else 0.0, 1e-12)
    segments: list[list[str]] = [[reg[0]]]
    link_far = {}
    for (a, b), length in zip(zip(reg, reg[1:]), steps):
        link_far[b] = length / step
        if frozenset((a, b)) in contradicted:
            segments.append([])
        segments[-1].append(b)
    return segments, link_far


def chain_corrections(segments: list[list[str]], reg: list[str], ev: Evidence,
                      opts: RegistrationOptions) -> list[np.ndarray | None]:
    """Corrections (segment frame -> first segment's frame) chained along the sequence.

    Segment t is related to the nearest earlier segment r with a known correction through
    the verified pairs straddling the cut within ``sequence_window`` frames (the sequence
    prior: frames that close in capture order are true neighbours), so a lone unusable frame
    does not break it. A segment without any correction stands apart only when most of the
    inlier mass of its verified pairs to other frames contradicts the model; otherwise the
    cut is taken as a spurious contradiction.
    """
    seg_of = {n: s for s, seg in enumerate(segments) for n in seg}
    pos = {n: k for k, n in enumerate(reg)}
    correction = _Junctions(ev, seg_of, lambda x, y: abs(pos[x] - pos[y]) <= opts.sequence_window, opts)
    chained: list[np.ndarray | None] = [np.eye(4)]
    for t in range(1, len(segments)):
        T_t = None
        first = pos[segments[t][0]]
        for r in range(t - 1, -1, -1):
            if pos[segments[r][-1]] < first - opts.sequence_window:
                break
            if chained[r] is None:
                continue
            T = correction(r, t)
            if T is not None:
                T_t = chained[r] @ T
                break
        if T_t is None and _contradicted_share(ev.table, set(segments[t]), opts) < opts.image_contradicted:
            T_t = chained[t - 1]
        chained.append(T_t)
    return chained


class _Junctions:
    """The correction across a cut between two segments (``seg_of``: image -> segment), from the
    verified pairs between them; the pairs ``near`` each other along the backbone straddle the
    cut (the window), all of them refine the estimate."""

    def __init__(self, ev: Evidence, seg_of: dict[str, int], near: Callable[[str, str], bool],
                 opts: RegistrationOptions):
        self.ev, self.seg_of, self.near, self.opts = ev, seg_of, near, opts
        self.verified, self.by_name = ev.verified(opts), ev.by_name
        self.extent_points = box_diagonal(ev.points[1], ROBUST_PERCENTILE) if len(ev.points[1]) else 1.0

    def __call__(self, r: int, t: int) -> np.ndarray | None:
        """ref_from_group similarity mapping segment t into segment r's frame, or None."""
        ev, seg_of = self.ev, self.seg_of
        between = [(self.by_name[x], self.by_name[y]) for x, y in self.verified
                   if {seg_of.get(x), seg_of.get(y)} == {r, t}]
        window = [(i, j) for i, j in between if self.near(ev.names[i], ev.names[j])]
        return _segment_correction(ev.rec, ev.poses, ev.matches, ev.keypoints, ev.names, window, between, seg_of, r,
                                   self.extent_points, self.opts)


class DisjointSets:
    """Union-find over hashable items (path halving): ``union(a, b)`` puts a's set under b's root."""

    def __init__(self, items):
        self.parent = {x: x for x in items}

    def find(self, x):
        while self.parent[x] != x:
            self.parent[x] = self.parent[self.parent[x]]
            x = self.parent[x]
        return x

    def union(self, a, b) -> bool:
        """Join a's set to b's; False when they were one set already."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return False
        self.parent[ra] = rb
        return True


class Backbone:
    """The order-free stand-in for capture order: a maximum spanning forest of the strong pairs
    between registered images that the model places right, by inliers (ties in database
    order), that never joins two parts holding a conflicting pair
    (:mod:`semval.registration.conflicts`). Its edges are taken as true neighbours, as
    consecutive frames are in a sequence: an image's strongest partners are its neighbours in
    capture order in every ordered set here (docs/folds.md). Where duplicated structure makes
    a doppelganger pair as strong, the conflicts keep the forest from joining the fold's two
    sides through it, and a pair that closes more conflicting triangles than consistent ones
    is tried last. Parts are related across the strong pairs between them that the model
    contradicts (``bridges``, the strongest per two parts): a fold breaks the true pairs
    between its sides."""

    def __init__(self, reg: list[str], ev: Evidence, opts: RegistrationOptions,
                 conflicts: dict[str, set[str]] | None = None):
        registered = set(reg)
        conflicts = conflicts or {}
        rows = [(r.inliers, k, r.image_name1, r.image_name2, r.contradicted) for k, r in enumerate(ev.table.itertuples())
                if r.inliers >= opts.min_inliers and r.image_name1 in registered and r.image_name2 in registered]
        linked: dict[str, set[str]] = {n: set() for n in reg}
        for _, _, a, b, contradicted in rows:
            if not contradicted:
                linked[a].add(b)
                linked[b].add(a)

        def frustrated(a: str, b: str) -> bool:
            """More of a's partners conflict with b (and b's with a) than a and b share: the
            pair closes more conflicting triangles than consistent ones, as a doppelganger
            pair between the two sides of a fold does, however strong."""
            none: set[str] = set()
            against = len(linked[a] & conflicts.get(b, none)) + len(linked[b] & conflicts.get(a, none))
            return against > len(linked[a] & linked[b])

        rows.sort(key=lambda e: (frustrated(e[2], e[3]), -e[0], e[1]))
        sets = DisjointSets(reg)
        members = {n: {n} for n in reg}
        self.edges: list[tuple[str, str]] = []

        def join(a: str, b: str, *per_root: dict[str, set[str]]) -> None:
            """Join a's part to b's, merging each per-root set along with the members."""
            ra, rb = sets.find(a), sets.find(b)
            sets.union(a, b)  # rb is the root
            for by_root in (members, *per_root):
                by_root[rb] |= by_root.pop(ra)
            self.edges.append((a, b))

        barred = {n: set(conflicts.get(n, ())) for n in reg}  # per root: images its part conflicts with
        for _, _, a, b, contradicted in rows:
            ra, rb = sets.find(a), sets.find(b)
            if not contradicted and ra != rb and not barred[ra] & members[rb]:
                join(a, b, barred)
        # Conflicts alone do not make a fold: two parts that strong pairs link and that no strong
        # pair between them contradicts are one (the few conflicting views of a correct model).
        against: dict[str, set[str]] = {root: set() for root in members}  # per root: images a strong
        for _, _, a, b, contradicted in rows:  # pair contradicts with a member of its part
            if contradicted:
                against[sets.find(a)].add(b)
                against[sets.find(b)].add(a)
        for _, _, a, b, contradicted in rows:
            ra, rb = sets.find(a), sets.find(b)
            if not contradicted and ra != rb and not against[ra] & members[rb]:
                join(a, b, against)
        self.part = {n: sets.find(n) for n in reg}
        self.across = {frozenset((a, b)) for _, _, a, b, contradicted in rows
                       if contradicted and self.part[a] != self.part[b]}
        bridged: set[frozenset[str]] = set()
        self.bridges: list[tuple[str, str]] = []
        for _, _, a, b, _ in sorted(rows, key=lambda e: (-e[0], e[1])):  # the strongest
            parts = frozenset((self.part[a], self.part[b]))
            if frozenset((a, b)) in self.across and parts not in bridged:
                bridged.add(parts)
                self.bridges.append((a, b))
        self.neighbours: dict[str, list[str]] = {n: [] for n in reg}
        for a, b in self.edges:
            self.neighbours[a].append(b)
            self.neighbours[b].append(a)
        self._bridge_ends = self.bridges + [(b, a) for a, b in self.bridges]  # both ways round
        self.window = opts.sequence_window
        self._near: dict[str, dict[str, int]] = {}

    def near(self, x: str, y: str) -> bool:
        """Within ``sequence_window`` edges of each other along the forest, a bridge counting
        as an edge: across two parts, only the contradicted strong pairs that straddle their
        bridge, as a junction's do in a sequence."""
        if self.part[x] == self.part[y]:
            return self._hops(x).get(y, self.window + 1) <= self.window
        if frozenset((x, y)) not in self.across:
            return False
        return any(self._hops(a).get(x, self.window) + self._hops(b).get(y, self.window) < self.window
                   for a, b in self._bridge_ends)

    def _hops(self, x: str) -> dict[str, int]:
        """Images within ``sequence_window`` forest edges of x, and how many edges away."""
        if x not in self._near:
            hops, frontier = {x: 0}, [x]
            for k in range(1, self.window + 1):
                frontier = [m for n in frontier for m in self.neighbours[n] if m not in hops]
                hops.update(dict.fromkeys(frontier, k))
            self._near[x] = hops
        return self._near[x]


def tree_groups(reg: list[str], ev: Evidence, opts: RegistrationOptions,
                conflicts: dict[str, set[str]] | None = None) -> dict[int, dict]:
    """The verdict's groups without capture order: the backbone forest's parts are the
    segments; across each bridge between two parts, the correction from the pairs near it
    (``Backbone.near``) maps the child segment into its parent's frame, chained from the
    largest segment; segments whose chained corrections agree are one group."""
    tree = Backbone(reg, ev, opts, conflicts)
    root_of = tree.part
    sizes = pd.Series(root_of).value_counts()
    roots = sorted(sizes.index, key=lambda r: (-sizes[r], r))
    seg_index = {root: k for k, root in enumerate(roots)}
    segments: list[list[str]] = [[] for _ in roots]
    for n in reg:
        segments[seg_index[root_of[n]]].append(n)
    seg_of = {n: s for s, seg in enumerate(segments) for n in seg}
    chained: list[np.ndarray | None] = [None] * len(segments)
    chained[0] = np.eye(4)
    correction = _Junctions(ev, seg_of, tree.near, opts)
    pending = list(tree.bridges)
    while pending:  # breadth first over the tree of segments, from the largest
        step = next(((a, b) for a, b in pending if (chained[seg_of[a]] is None) != (chained[seg_of[b]] is None)), None)
        if step is None:
            break
        pending.remove(step)
        a, b = step if chained[seg_of[step[0]]] is not None else step[::-1]
        r, t = seg_of[a], seg_of[b]
        T = correction(r, t)
        if T is None:  # the other way round: the parent's frames placed on the child's points
            T = correction(t, r)
            T = None if T is None else np.linalg.inv(T)
        if T is not None:
            chained[t] = chained[r] @ T
        elif _contradicted_share(ev.table, set(segments[t]), opts) < opts.image_contradicted:
            chained[t] = chained[r]
        else:
            chained[t] = None
            pending = [e for e in pending if seg_of[e[0]] != t and seg_of[e[1]] != t]
    return group_segments(segments, chained, ev, opts, tree.near)


def _contradicted_share(table: pd.DataFrame, inside: set[str], opts: RegistrationOptions) -> float:
    """Share of the inlier mass of strong pairs between ``inside`` and the rest that is contradicted."""
    cross = table[(table["inliers"] >= opts.min_inliers)
                  & (table["image_name1"].isin(inside) != table["image_name2"].isin(inside))]
    return float((cross["inliers"] * cross["contradicted"]).sum() / max(cross["inliers"].sum(), 1))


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
    junction = _Junctions(ev, seg_of, near, opts)

    def moved(D: np.ndarray, s: int) -> float:
        cs = np.stack([ev.poses[n].centre for n in segments[s]])
        return float(np.linalg.norm(_apply(D, cs) - cs, axis=1).max())

    for a, b in direct_joins(near_mass):
        T = junction(a, b)
        if T is None or (_rotation_deg(T) < opts.group_rotation_deg
                         and moved(T, b) < opts.group_tolerance * max(extent, 1e-12)):
            sets.union(b, a)

    for s_ in range(len(segments)):
        for r_ in range(s_):
            Ts, Tr = chained[s_], chained[r_]
            if Ts is None or Tr is None or find(s_) == find(r_):
                continue
            D = np.linalg.inv(Tr) @ Ts
            if _rotation_deg(D) >= opts.group_rotation_deg:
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


def _segment_correction(rec, poses, matches, keypoints, names, window, between, seg_of, s, extent_points, opts):
    """Correction mapping another segment into segment s's frame: of the candidates, the one
    under which most of the ``window`` pairs' (straddling the cut) matches reproject.

    Two estimates fail in different places, so both are made and the image evidence decides:
    a similarity fitted to the window's 3D-3D correspondences (refined over all verified pairs
    ``between`` the segments) leaves its rotation loose when those points are clustered (most
    of them inliers, the rotation degrees off); the rotation of the window frames placed by
    PnP against segment s's points is fixed by the image rays, with scale and translation then
    fitted to the same correspondences, but rests on a few frames' points. A rotation error
    moves the segment's far cameras by its angle times their distance, which decides whether
    two segments of one frame are seen as one group.
    """
    thr = opts.sim3_tolerance * extent_points
    src, tgt = _oriented_correspondences(rec, poses, matches, names, window, seg_of, s)
    candidates = []
    al = align_to(src, tgt, thr) if len(src) >= opts.min_correspondences else None
    if al is not None and al.inliers >= opts.min_correspondences:
        T = _sim3_matrix(al)
        src2, tgt2 = _oriented_correspondences(rec, poses, matches, names, between, seg_of, s)
        if len(src2) >= opts.min_correspondences:
            keep = np.linalg.norm(_apply(T, src2) - tgt2, axis=1) < 2 * thr
            if keep.sum() >= max(opts.min_correspondences, al.inliers):
                al2 = align_to(src2[keep], tgt2[keep], thr)
                if al2 is not None and al2.inliers >= al.inliers:
                    T = _sim3_matrix(al2)
        candidates.append(T)
    # The mapper may keep no 3D point on the group side of the straddling matches (global
    # mapping drops inconsistent tracks): then PnP's own scale and translation are all there is.
    pnp = _pnp_correction(rec, poses, matches, names, window, seg_of, s, opts)
    if pnp is not None:
        candidates.append(pnp)
        rotation = pnp[:3, :3] / np.cbrt(np.linalg.det(pnp[:3, :3]))
        fitted = _fit_scale_translation(src, tgt, rotation, thr, opts.min_correspondences)
        if fitted is not None:
            candidates.append(fitted)
    if len(candidates) < 2:
        return candidates[0] if candidates else None
    support = [_window_support(T, rec, poses, matches, keypoints, names, window, seg_of, s, opts) for T in candidates]
    return candidates[int(np.argmax(support))]


def _oriented_correspondences(rec, poses, matches, names, pairs, seg_of, s) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D correspondences over ``pairs``: (point in the other segment, point in segment s)."""
    group, ref = [], []
    for i, j in ((min(i, j), max(i, j)) for i, j in pairs):
        src, tgt = _correspondences(rec, poses, matches, names, [(i, j)])
        if seg_of.get(names[i]) != s:
            src, tgt = tgt, src
        group.append(src)
        ref.append(tgt)
    if not group:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(group), np.concatenate(ref)


def _fit_scale_translation(src, tgt, rotation, thr, min_inliers, iterations=10) -> np.ndarray | None:
    """``tgt ~ scale * rotation @ src + translation`` for a fixed rotation: least squares over
    the correspondences within 2 ``thr``, from medians (spread ratio, then offset), until they
    settle."""
    if len(src) < min_inliers:
        return None
    rotated = src @ rotation.T
    spread = np.median(np.linalg.norm(rotated - np.median(rotated, axis=0), axis=1))
    scale = float(np.median(np.linalg.norm(tgt - np.median(tgt, axis=0), axis=1)) / max(spread, 1e-12))
    translation, keep = np.median(tgt - scale * rotated, axis=0), None
    for _ in range(iterations):
        inliers = np.linalg.norm(scale * rotated + translation - tgt, axis=1) < 2 * thr
        if inliers.sum() < min_inliers:
            return None
        if keep is not None and (inliers == keep).all():
            break
        keep = inliers
        a, b = rotated[keep] - rotated[keep].mean(axis=0), tgt[keep] - tgt[keep].mean(axis=0)
        scale = float((a * b).sum() / max((a * a).sum(), 1e-12))
        translation = tgt[keep].mean(axis=0) - scale * rotated[keep].mean(axis=0)
    T = np.eye(4)
    T[:3, :3] = scale * rotation
    T[:3, 3] = translation
    return T


def _window_support(T, rec, poses, matches, keypoints, names, window, seg_of, s, opts) -> float:
    """Share of the ``window`` pairs' matches that reproject once the other segment is moved by
    ``T``: each side's 3D point of a match, projected into the other side's frame, within
    ``epipolar_px`` of that frame's keypoint. A transfer test, not an epipolar one: a turn about
    the vertical moves points along the horizontal epipolar lines of a sideways step, unseen by
    the epipolar test, but not onto their keypoints."""
    scale = np.cbrt(np.linalg.det(T[:3, :3]))
    rotation = T[:3, :3] / scale
    hits = total = 0
    for i, j in ((min(i, j), max(i, j)) for i, j in window):
        ref, grp = (i, j) if seg_of.get(names[i]) == s else (j, i)
        a, b = poses[names[ref]], poses[names[grp]]
        m = matches[(i, j)]
        m_ref, m_grp = (m[:, 0], m[:, 1]) if ref == i else (m[:, 1], m[:, 0])
        R_b = b.R @ rotation.T
        t_b = -R_b @ (scale * rotation @ b.centre + T[:3, 3])
        for ids, kp, R, t, camera, moved in ((a.point3D_ids[m_ref], keypoints[grp][m_grp], R_b, t_b, b.camera, False),
                                             (b.point3D_ids[m_grp], keypoints[ref][m_ref], a.R, a.t, a.camera, True)):
            seen = ids >= 0
            if not seen.any():
                continue
            xyz = np.array([rec.points3D[int(p)].xyz for p in ids[seen]])
            if moved:
                xyz = _apply(T, xyz)
            cam = xyz @ R.T + t
            front = cam[:, 2] > 1e-9
            error = np.full(len(cam), np.inf)
            error[front] = np.linalg.norm(np.asarray(camera.img_from_cam(cam[front])) - kp[seen][front], axis=1)
            hits += int((error < opts.epipolar_px).sum())
            total += len(error)
    return hits / total if total else 0.0


def _pnp_correction(rec, poses, matches, names, window, seg_of, s, opts) -> np.ndarray | None:
    """ref_from_group similarity from absolute poses (PnP on segment s's 3D points) of the
    group's frames in ``window``: rotation = chordal mean of the per-frame corrections, scale
    from the frames' baselines, translation = mean residual."""
    per_frame: dict[int, tuple[list, list]] = {}
    for i, j in window:
        ref, grp = (i, j) if seg_of.get(names[i]) == s else (j, i)
        m = matches[(i, j)]
        mr, mg = (m[:, 0], m[:, 1]) if ref == i else (m[:, 1], m[:, 0])
        p3 = poses[names[ref]].point3D_ids[mr]
        ok = p3 >= 0
        xy, ids = per_frame.setdefault(grp, ([], []))
        xy.append(mg[ok])
        ids.append(p3[ok])
    est, model = [], []
    for grp, (kp_idx, ids) in per_frame.items():
        kp_idx, ids = np.concatenate(kp_idx), np.concatenate(ids)
        _, first = np.unique(kp_idx, return_index=True)
        kp_idx, ids = kp_idx[first], ids[first]
        if len(ids) < max(opts.min_correspondences, 12):
            continue
        im = rec.image(poses[names[grp]].image_id)
        xy = np.array([im.points2D[int(k)].xy for k in kp_idx])
        xyz = np.array([rec.points3D[int(p)].xyz for p in ids])
        options = pycolmap.AbsolutePoseEstimationOptions()
        options.ransac.random_seed = 0
        answer = pycolmap.estimate_and_refine_absolute_pose(xy, xyz, rec.cameras[im.camera_id], options)
        if answer is None or int(answer["num_inliers"]) < opts.min_correspondences:
            continue
        pose = answer["cam_from_world"]
        R2 = np.asarray(pose.rotation.matrix())
        est.append((R2, -R2.T @ np.asarray(pose.translation)))
        model.append((poses[names[grp]].R, poses[names[grp]].centre))
    if not est:
        return None
    M = sum(R2.T @ R for (R2, _), (R, _) in zip(est, model))
    U, _, Vt = np.linalg.svd(M)
    Rc = U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt
    ce = np.array([c for _, c in est])
    cm = np.array([c for _, c in model])
    ratios = [np.linalg.norm(ce[a] - ce[b]) / np.linalg.norm(cm[a] - cm[b])
              for a in range(len(ce)) for b in range(a + 1, len(ce)) if np.linalg.norm(cm[a] - cm[b]) > 1e-9]
    scale = float(np.median(ratios)) if ratios else 1.0
    T = np.eye(4)
    T[:3, :3] = scale * Rc
    T[:3, 3] = (ce - cm @ T[:3, :3].T).mean(axis=0)
    return T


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


def gt_scores(img: pd.DataFrame) -> dict:
    """:func:`verdict_scores` with the tie rules: the groups of the largest group's size (the
    reference is one of them) are all candidate references; and when the suspected images are
    exactly half of the registered ones (a fold of two equal halves, one of them perhaps cut
    into two groups), calling the other half is as right."""
    sizes = img[img["registered"]].groupby("group").size()
    best = verdict_scores(img, sorted(sizes[sizes == sizes.max()].index) if len(sizes) else None)
    registered = img["registered"]
    if 2 * int((registered & img["misregistered"]).sum()) == int(registered.sum()):
        other = verdict_scores(img.assign(misregistered=registered & ~img["misregistered"]))
        if other["fp"] + other["fn"] < best["fp"] + best["fn"]:
            best = other
    return best


def verdict_scores(img: pd.DataFrame, tied: list[int] | None = None) -> dict:
    """Precision/recall of ``misregistered`` vs ``gt_misregistered`` over registered images.

    ``tied``: groups of the reference's size; in such an even split either may be called the
    reference (the groups are what must be right), so the best of them is scored.
    """
    r = img[img["registered"]]
    best = None
    for ref in (tied or [None]):
        called = r["misregistered"] if ref is None else (r["group"] != ref)
        tp = int((called & r["gt_misregistered"]).sum())
        fp = int((called & ~r["gt_misregistered"]).sum())
        fn = int((~called & r["gt_misregistered"]).sum())
        score = {"tp": tp, "fp": fp, "fn": fn, "gt_misregistered": tp + fn, "called": tp + fp,
                 "precision": tp / (tp + fp) if tp + fp else 1.0, "recall": tp / (tp + fn) if tp + fn else 1.0}
        if best is None or score["fp"] + score["fn"] < best["fp"] + best["fn"]:
            best = score
    return best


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
    write_verdict(verdict, *files.verdict())
    flagged = int(verdict.images["misregistered"].sum())
    logger.info("%s/%s: %d group(s), %d of %d registered images suspected mis-registered; capture order: %s%s "
                "(%.2f s)", files.scene, files.run, len(verdict.groups), flagged, int(verdict.images["registered"].sum()),
                verdict.order, "" if verdict.ordered else " (no sequence verdict: image groups not formed)",
                verdict.seconds)
    return verdict
