"""The verdict without capture order: conflicting views, and the spanning forest that stands in
for the sequence.

Conflicting views are image pairs the model places looking at the same surface that share
(almost) none of its points.

Evidence without capture order (Heinly et al. 2014, missing correspondences). When a fold lays
two places onto one, the cameras of both sides look at the same spot of the model, but each
observes only its own points there: the structure the places do not share (background,
context, objects) is triangulated twice, side by side, and never seen by the other side's
images. Two images that truly see one surface share many of its points (their matches were
triangulated together). So a pair whose overlap in the model is large and whose shared
points are few cannot both be placed right. The doppelganger structure itself does not show
it (its tracks were merged by the fold and are shared): the test needs some unique structure
in view, and a scene copied to the last brick gives none.

The forest (:class:`Backbone`) is a maximum spanning forest of the strong pairs the model
places right that never joins two parts holding a conflicting pair; its parts are the
segments, related across the contradicted pairs between them as a sequence's segments are
across a junction (:mod:`semval.registration.sequence`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd

from semval.registration.pairs import DisjointSets, Evidence, Pose
from semval.registration.sequence import Junctions, contradicted_share

OVERLAP_COLUMNS = ("image_name1", "image_name2", "visible", "shared", "conflicting")


def observation_matrix(poses: dict[str, Pose], point_ids: np.ndarray) -> np.ndarray:
    """Which image (column, in ``sorted(poses)`` order) observes which model point (row, in
    ``point_ids`` order, sorted: the model's own, :func:`semval.registration.pairs.point_array`)."""
    names = sorted(poses)
    observed = np.zeros((len(point_ids), len(names)), bool)
    for column, name in enumerate(names):
        ids = poses[name].point3D_ids
        observed[np.searchsorted(point_ids, ids[ids >= 0]), column] = True
    return observed


def visible_counts(poses: dict[str, Pose], xyz: np.ndarray, observed: np.ndarray, max_angle_deg: float,
                   depth_ratio: float) -> np.ndarray:
    """``visible[a, b]``: how many of image a's points image b would see as a does: in front
    of b and inside its frame, its ray within ``max_angle_deg`` of a's and its depth within
    ``depth_ratio`` of a's either way (views under which SIFT matches the same spot)."""
    names = sorted(poses)
    cos_max = np.cos(np.radians(max_angle_deg))
    centres = np.stack([poses[n].centre for n in names]) if names else np.zeros((0, 3))
    visible = np.zeros((len(names), len(names)), np.int64)
    for a in range(len(names)):
        X = xyz[observed[:, a]]
        if not len(X):
            continue
        ray_a = X - centres[a]
        depth_a = np.linalg.norm(ray_a, axis=1)
        for b, other in enumerate(names):
            if b == a:
                continue
            ray_b = X - centres[b]
            depth_b = np.linalg.norm(ray_b, axis=1)
            near = (((ray_a * ray_b).sum(axis=1) > cos_max * depth_a * depth_b)
                    & (depth_b < depth_ratio * depth_a) & (depth_b * depth_ratio > depth_a))
            if not near.any():
                continue
            camera = poses[other].camera
            uv = poses[other].project(X[near])
            visible[a, b] = int((np.isfinite(uv[:, 0]) & (uv[:, 0] >= 0) & (uv[:, 0] < camera.width)
                                 & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)).sum())
    return visible


def overlap_table(poses: dict[str, Pose], points: tuple[np.ndarray, np.ndarray], opts) -> pd.DataFrame:
    """Per pair of registered images that overlap in the model or share a point: ``visible``
    (each one's points the other would see, both ways), ``shared`` (points both observe) and
    ``conflicting``: at least ``conflict_min_visible`` visible, and fewer shared than
    ``conflict_max_shared`` of them."""
    names = sorted(poses)
    ids, xyz = points
    observed = observation_matrix(poses, ids)
    visible = visible_counts(poses, xyz, observed, opts.conflict_max_angle_deg, opts.conflict_depth_ratio)
    visible = visible + visible.T
    as_int = observed.astype(np.int32)
    shared = as_int.T @ as_int
    a, b = np.triu_indices(len(names), 1)
    keep = (visible[a, b] > 0) | (shared[a, b] > 0)
    a, b = a[keep], b[keep]
    labels = np.asarray(names, dtype=object)
    table = pd.DataFrame({"image_name1": labels[a], "image_name2": labels[b],
                          "visible": visible[a, b], "shared": shared[a, b]})
    table["conflicting"] = ((table["visible"] >= opts.conflict_min_visible)
                            & (table["shared"] < opts.conflict_max_shared * table["visible"]))
    return table[list(OVERLAP_COLUMNS)]


def conflicts_by_image(table: pd.DataFrame) -> dict[str, set[str]]:
    """Each image's conflicting partners."""
    out: dict[str, set[str]] = {}
    for a, b in table.loc[table["conflicting"], ["image_name1", "image_name2"]].itertuples(index=False):
        out.setdefault(a, set()).add(b)
        out.setdefault(b, set()).add(a)
    return out


class Backbone:
    """The order-free stand-in for capture order: a maximum spanning forest of the strong pairs
    between registered images that the model places right, by inliers (ties in database
    order), that never joins two parts holding a conflicting pair
    (above). Its edges are taken as true neighbours, as
    consecutive frames are in a sequence: an image's strongest partners are its neighbours in
    capture order in every ordered set here (docs/folds.md). Where duplicated structure makes
    a doppelganger pair as strong, the conflicts keep the forest from joining the fold's two
    sides through it, and a pair that closes more conflicting triangles than consistent ones
    is tried last. Parts are related across the strong pairs between them that the model
    contradicts (``bridges``, the strongest per two parts): a fold breaks the true pairs
    between its sides."""

    def __init__(self, reg: list[str], ev: Evidence, opts,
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


def tree_segments(reg: list[str], ev: Evidence, opts, conflicts: dict[str, set[str]] | None = None
                  ) -> tuple[list[list[str]], list[np.ndarray | None], Callable[[str, str], bool]]:
    """The segments of the verdict without capture order, their chained corrections and the
    neighbour relation its groups are formed under: the backbone forest's parts are the
    segments; across each bridge between two parts, the correction from the pairs near it
    (``Backbone.near``) maps the child segment into its parent's frame, chained from the
    largest segment (the verdict groups segments whose chained corrections agree)."""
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
    correction = Junctions(ev, seg_of, tree.near, opts)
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
        elif contradicted_share(ev.table, set(segments[t]), opts) < opts.image_contradicted:
            chained[t] = chained[r]
        else:
            chained[t] = None
            pending = [e for e in pending if seg_of[e[0]] != t and seg_of[e[1]] != t]
    return segments, chained, tree.near
