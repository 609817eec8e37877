"""Sequence segments and their corrections: a run's registered frames in capture order, cut
where a consecutive pair is contradicted, and the similarity that maps each segment into the
first one's frame across the cuts (chained along the sequence).

A cut is a junction across which the two-view geometry says the frames are neighbours while
the model says not. The 3D points the straddling pairs' matched keypoints observe give a
similarity between the two segments, refined over every pair between them; or the frames
placed by PnP give its rotation; whichever lets more of the straddling matches reproject is
the junction's correction (:class:`Junctions`). The order-free verdict uses the same
junctions across the bridges of its spanning forest (:mod:`semval.registration.order_free`).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pandas as pd
import pycolmap

from semval.evaluation.cameras import align_to
from semval.registration.pairs import Evidence, positions
from semval.scale import box_diagonal

# The verdict's unit of length: the diagonal of the 5-95 percentile box of the points (or
# cameras), which a camera thrown km away must not set (semval.scale).
ROBUST_PERCENTILE = 5.0


def _correspondences(ev: Evidence, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D correspondences of pair (i, j): (point in j's group, point in i's)."""
    m = ev.matches[(i, j)]
    pi, pj = ev.poses[ev.names[i]].point3D_ids[m[:, 0]], ev.poses[ev.names[j]].point3D_ids[m[:, 1]]
    ok = (pi >= 0) & (pj >= 0) & (pi != pj)
    return positions(ev.points, pj[ok]), positions(ev.points, pi[ok])


def _sim3_matrix(al) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = al.scale * al.rotation
    T[:3, 3] = al.translation
    return T


def apply_similarity(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    return X @ T[:3, :3].T + T[:3, 3]


def rotation_deg(T: np.ndarray) -> float:
    """The rotation angle of similarity ``T`` (scale divided out)."""
    R = T[:3, :3] / np.cbrt(np.linalg.det(T[:3, :3]))
    return float(np.degrees(pycolmap.Rotation3d(R).angle_to(pycolmap.Rotation3d())))


def sequence_segments(reg: list[str], ev: Evidence, opts) -> tuple[list[list[str]], dict]:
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
                      opts) -> list[np.ndarray | None]:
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
    correction = Junctions(ev, seg_of, lambda x, y: abs(pos[x] - pos[y]) <= opts.sequence_window, opts)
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
        if T_t is None and contradicted_share(ev.table, set(segments[t]), opts) < opts.image_contradicted:
            T_t = chained[t - 1]
        chained.append(T_t)
    return chained


class Junctions:
    """The correction across a cut between two segments (``seg_of``: image -> segment), from the
    verified pairs between them; the pairs ``near`` each other along the backbone straddle the
    cut (the window), all of them refine the estimate."""

    def __init__(self, ev: Evidence, seg_of: dict[str, int], near: Callable[[str, str], bool],
                 opts):
        self.ev, self.seg_of, self.near, self.opts = ev, seg_of, near, opts
        self.verified, self.by_name = ev.verified(opts), ev.by_name
        self.extent_points = box_diagonal(ev.points[1], ROBUST_PERCENTILE) if len(ev.points[1]) else 1.0

    def __call__(self, r: int, t: int) -> np.ndarray | None:
        """ref_from_group similarity mapping segment t into segment r's frame, or None."""
        ev, seg_of = self.ev, self.seg_of
        between = [(self.by_name[x], self.by_name[y]) for x, y in self.verified
                   if {seg_of.get(x), seg_of.get(y)} == {r, t}]
        window = [(i, j) for i, j in between if self.near(ev.names[i], ev.names[j])]
        return _segment_correction(ev, window, between, seg_of, r, self.extent_points, self.opts)


def contradicted_share(table: pd.DataFrame, inside: set[str], opts) -> float:
    """Share of the inlier mass of strong pairs between ``inside`` and the rest that is contradicted."""
    cross = table[(table["inliers"] >= opts.min_inliers)
                  & (table["image_name1"].isin(inside) != table["image_name2"].isin(inside))]
    return float((cross["inliers"] * cross["contradicted"]).sum() / max(cross["inliers"].sum(), 1))


def _segment_correction(ev: Evidence, window, between, seg_of, s, extent_points, opts):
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
    src, tgt = _oriented_correspondences(ev, window, seg_of, s)
    candidates = []
    al = align_to(src, tgt, thr) if len(src) >= opts.min_correspondences else None
    if al is not None and al.inliers >= opts.min_correspondences:
        T = _sim3_matrix(al)
        src2, tgt2 = _oriented_correspondences(ev, between, seg_of, s)
        if len(src2) >= opts.min_correspondences:
            keep = np.linalg.norm(apply_similarity(T, src2) - tgt2, axis=1) < 2 * thr
            if keep.sum() >= max(opts.min_correspondences, al.inliers):
                al2 = align_to(src2[keep], tgt2[keep], thr)
                if al2 is not None and al2.inliers >= al.inliers:
                    T = _sim3_matrix(al2)
        candidates.append(T)
    # The mapper may keep no 3D point on the group side of the straddling matches (global
    # mapping drops inconsistent tracks): then PnP's own scale and translation are all there is.
    pnp = _pnp_correction(ev, window, seg_of, s, opts)
    if pnp is not None:
        candidates.append(pnp)
        rotation = pnp[:3, :3] / np.cbrt(np.linalg.det(pnp[:3, :3]))
        fitted = _fit_scale_translation(src, tgt, rotation, thr, opts.min_correspondences)
        if fitted is not None:
            candidates.append(fitted)
    if len(candidates) < 2:
        return candidates[0] if candidates else None
    support = [_window_support(T, ev, window, seg_of, s, opts) for T in candidates]
    return candidates[int(np.argmax(support))]


def _oriented_correspondences(ev: Evidence, pairs, seg_of, s) -> tuple[np.ndarray, np.ndarray]:
    """3D-3D correspondences over ``pairs``: (point in the other segment, point in segment s)."""
    group, ref = [], []
    for i, j in ((min(i, j), max(i, j)) for i, j in pairs):
        src, tgt = _correspondences(ev, i, j)
        if seg_of.get(ev.names[i]) != s:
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


def _window_support(T, ev: Evidence, window, seg_of, s, opts) -> float:
    """Share of the ``window`` pairs' matches that reproject once the other segment is moved by
    ``T``: each side's 3D point of a match, projected into the other side's frame, within
    ``epipolar_px`` of that frame's keypoint. A transfer test, not an epipolar one: a turn about
    the vertical moves points along the horizontal epipolar lines of a sideways step, unseen by
    the epipolar test, but not onto their keypoints."""
    poses, matches, keypoints, names = ev.poses, ev.matches, ev.keypoints, ev.names
    hits = total = 0
    for i, j in ((min(i, j), max(i, j)) for i, j in window):
        ref, grp = (i, j) if seg_of.get(names[i]) == s else (j, i)
        a, b = poses[names[ref]], poses[names[grp]]
        m = matches[(i, j)]
        m_ref, m_grp = (m[:, 0], m[:, 1]) if ref == i else (m[:, 1], m[:, 0])
        for ids, kp, target, moved in ((a.point3D_ids[m_ref], keypoints[grp][m_grp], b.moved(T), False),
                                       (b.point3D_ids[m_grp], keypoints[ref][m_ref], a, True)):
            seen = ids >= 0
            if not seen.any():
                continue
            xyz = positions(ev.points, ids[seen])
            if moved:
                xyz = apply_similarity(T, xyz)
            error = np.linalg.norm(target.project(xyz) - kp[seen], axis=1)  # inf behind the camera
            hits += int((error < opts.epipolar_px).sum())
            total += len(error)
    return hits / total if total else 0.0


def _pnp_correction(ev: Evidence, window, seg_of, s, opts) -> np.ndarray | None:
    """ref_from_group similarity from absolute poses (PnP on segment s's 3D points) of the
    group's frames in ``window``: rotation = chordal mean of the per-frame corrections, scale
    from the frames' baselines, translation = mean residual."""
    rec, poses, matches, names = ev.rec, ev.poses, ev.matches, ev.names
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
        xyz = positions(ev.points, ids)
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
