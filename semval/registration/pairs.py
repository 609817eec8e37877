"""Pair tests: does the run's model place each verified image pair as its matches say?

Every verified pair of the database (its two-view inlier matches) is checked against the
model in three ways, because each misses a kind of misplacement the others see:

* ``agree``: the share of inlier matches whose Sampson error under the model's relative pose
  (intrinsics included) is below ``epipolar_px`` (COLMAP's own verification threshold). The
  matches were verified with that tolerance, so a pair the model places right keeps nearly
  all of them. For cameras that walk sideways every displacement along the walking
  direction leaves the epipolar lines in place: this test cannot see it.
* ``transfer``: the share of inlier matches with a 3D point on one side whose point,
  projected into the other image, lands within ``epipolar_px`` of the matched keypoint.
  A displacement along the epipolar lines moves the projection along them, off the keypoint.
* ``shared`` / ``conflicting``: the shares of inlier matches whose two keypoints observe the
  same 3D point / two different ones (missing and conflicting correspondences).

A pair with at least ``min_inliers`` inliers is **contradicted** when ``agree`` or (with at
least ``min_inliers`` matches to transfer) ``transfer`` is below ``min_agree``.

:class:`Evidence` holds the pairs, the run's poses and points and this table: what the
sequence, the order-free forest and the verdict work from.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval.cameras import ModelCameras
from semval.sfm.database import private_database

PAIR_COLUMNS = ("image_id1", "image_id2", "image_name1", "image_name2", "inliers", "agree", "transfer",
                "transferable", "shared", "conflicting", "contradicted")


@dataclass(frozen=True)
class Pose:
    """A registered image of a model: cam_from_world (R, t), its centre, camera and the 3D
    point id of each keypoint (-1: none)."""

    image_id: int
    R: np.ndarray
    t: np.ndarray
    camera: pycolmap.Camera
    point3D_ids: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t

    @property
    def view(self) -> np.ndarray:
        """The optical axis in the world frame (third row of cam_from_world's rotation)."""
        return self.R[2]

    def moved(self, T: np.ndarray) -> Pose:
        """The pose after the world moves by similarity ``T`` (4x4, scale in the rotation block)."""
        scale = np.cbrt(np.linalg.det(T[:3, :3]))
        rotation = T[:3, :3] / scale
        R = self.R @ rotation.T
        centre = scale * rotation @ self.centre + T[:3, 3]
        return Pose(self.image_id, R, -R @ centre, self.camera, self.point3D_ids)

    def project(self, xyz: np.ndarray) -> np.ndarray:
        """Pixel positions of world points (inf where a point is not in front)."""
        cam = xyz @ self.R.T + self.t
        front = cam[:, 2] > 1e-9
        out = np.full((len(xyz), 2), np.inf)
        if front.any():
            out[front] = np.asarray(self.camera.img_from_cam(np.ascontiguousarray(cam[front])))
        return out


def model_poses(rec: pycolmap.Reconstruction) -> dict[str, Pose]:
    """Each registered image's :class:`Pose` (its camera from semval.cameras), by name."""
    cameras = ModelCameras.of(rec)
    out = {}
    for k, name in enumerate(cameras.names):
        image = rec.image(int(cameras.image_ids[k]))
        ids = np.full(image.num_points2D(), -1, np.int64)  # only the keypoints with a 3D point visited
        observed = np.asarray(image.get_observation_point2D_idxs(), np.int64)
        ids[observed] = np.fromiter((p.point3D_id for p in image.get_observation_points2D()), np.int64,
                                    count=len(observed))
        out[name] = Pose(int(cameras.image_ids[k]), cameras.rotations[k], cameras.translations[k], cameras.cameras[k],
                         ids)
    return out


def point_array(rec: pycolmap.Reconstruction) -> tuple[np.ndarray, np.ndarray]:
    """The model's 3D point ids (sorted) and their positions, for vectorised look-ups."""
    ids = np.array(sorted(rec.points3D), dtype=np.int64)
    xyz = np.array([rec.points3D[int(p)].xyz for p in ids]).reshape(-1, 3)
    return ids, xyz


def positions(points: tuple[np.ndarray, np.ndarray], ids: np.ndarray) -> np.ndarray:
    """The positions of the model's 3D points ``ids``, looked up in :func:`point_array`'s arrays
    (every id must be one of the model's: ids come from its images' keypoints)."""
    sorted_ids, xyz = points
    return xyz[np.searchsorted(sorted_ids, np.asarray(ids, dtype=np.int64))].reshape(-1, 3)


def read_pairs(database) -> tuple[dict[int, str], pd.DataFrame, dict[int, np.ndarray], dict]:
    """Image names by id, the verified pairs (id1, id2, inliers) with their inlier matches, keypoints."""
    with private_database(database) as db:
        names = {int(im.image_id): im.name for im in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
        rows, matches = [], {}
        for pid, tvg in zip(pair_ids, geometries):
            m = np.asarray(tvg.inlier_matches)
            if len(m) == 0:
                continue
            i, j = pycolmap.pair_id_to_image_pair(int(pid))
            rows.append((int(i), int(j), len(m), int(tvg.config)))
            matches[(int(i), int(j))] = m
        keypoints = {i: np.asarray(db.read_keypoints(i))[:, :2] for i in names}
    pairs = pd.DataFrame(rows, columns=["image_id1", "image_id2", "inliers", "config"])
    return names, pairs, keypoints, matches


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def epipolar_agreement(xi: np.ndarray, xj: np.ndarray, a: Pose, b: Pose, tol_px: float) -> float:
    """Share of normalised correspondences (xi in a -> xj in b) within ``tol_px`` Sampson error."""
    R = b.R @ a.R.T
    t = b.t - R @ a.t
    norm = np.linalg.norm(t)
    focal = focal_length(a.camera)
    hi = np.c_[xi, np.ones(len(xi))]
    hj = np.c_[xj, np.ones(len(xj))]
    if norm < 1e-9:  # coincident centres: rotation transfer error
        p = hi @ R.T
        err = np.linalg.norm(p[:, :2] / p[:, 2:3] - xj, axis=1) * focal
        return float((err < tol_px).mean())
    E = _skew(t / norm) @ R
    Ex = hi @ E.T
    Etx = hj @ E
    num = np.einsum("ij,ij->i", hj, Ex) ** 2
    den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    err = np.sqrt(num / np.maximum(den, 1e-18)) * focal
    return float((err < tol_px).mean())


def transfer_agreement(match: np.ndarray, kp_a: np.ndarray, kp_b: np.ndarray, a: Pose, b: Pose,
                       points: tuple[np.ndarray, np.ndarray], tol_px: float) -> tuple[float, int]:
    """Share of the matches (rows a-keypoint, b-keypoint) with a 3D point on either side whose
    point projects within ``tol_px`` of the other side's keypoint, and how many were tested."""
    hits = total = 0
    for source, target, k_source, k_target, kp in ((a, b, match[:, 0], match[:, 1], kp_b),
                                                   (b, a, match[:, 1], match[:, 0], kp_a)):
        seen = source.point3D_ids[k_source]
        keep = seen >= 0
        if not keep.any():
            continue
        error = np.linalg.norm(target.project(positions(points, seen[keep])) - kp[k_target[keep]], axis=1)
        hits += int((error < tol_px).sum())
        total += int(keep.sum())
    return (hits / total if total else float("nan")), total


def focal_length(camera: pycolmap.Camera) -> float:
    return float(np.mean([camera.params[i] for i in camera.focal_length_idxs()]))


def normalised(camera: pycolmap.Camera, keypoints: np.ndarray) -> np.ndarray:
    return np.asarray(camera.cam_from_img(np.ascontiguousarray(keypoints, dtype=np.float64)))


def pair_table(names: dict[int, str], pairs: pd.DataFrame, keypoints, matches, poses: dict[str, Pose],
               points: tuple[np.ndarray, np.ndarray], opts) -> pd.DataFrame:
    """Per verified pair with both images registered: the tests of the module docstring."""
    rows = []
    cache: dict[int, np.ndarray] = {}

    def norm_kp(i):
        if i not in cache:
            cache[i] = normalised(poses[names[i]].camera, keypoints[i])
        return cache[i]

    for i, j, inliers in pairs[["image_id1", "image_id2", "inliers"]].itertuples(index=False):
        ni, nj = names[i], names[j]
        if ni not in poses or nj not in poses:
            continue
        m = matches[(i, j)]
        a, b = poses[ni], poses[nj]
        agree = epipolar_agreement(norm_kp(i)[m[:, 0]], norm_kp(j)[m[:, 1]], a, b, opts.epipolar_px)
        transfer, transferable = transfer_agreement(m, keypoints[i], keypoints[j], a, b, points, opts.epipolar_px)
        pi, pj = a.point3D_ids[m[:, 0]], b.point3D_ids[m[:, 1]]
        both = (pi >= 0) & (pj >= 0)
        rows.append((i, j, ni, nj, int(inliers), agree, transfer, transferable,
                     float((both & (pi == pj)).mean()), float((both & (pi != pj)).mean())))
    table = pd.DataFrame(rows, columns=list(PAIR_COLUMNS[:-1]))
    table["contradicted"] = contradicted(table, opts)
    return table


def contradicted(table: pd.DataFrame, opts) -> pd.Series:
    """Strong pairs the model contradicts: by the epipolar test, or by transfer where enough
    of the pair's matches have a 3D point to transfer."""
    strong = table["inliers"] >= opts.min_inliers
    transfer_fails = (table["transferable"] >= opts.min_inliers) & (table["transfer"] < opts.min_agree)
    return strong & ((table["agree"] < opts.min_agree) | transfer_fails)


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

    def verified(self, opts) -> list[tuple[str, str]]:
        """Strong pairs as name tuples, in database order: a set's order follows the hash seed,
        and the order of the pairs is the order of a junction's correspondences, which moves
        its seeded RANSAC."""
        strong = self.table[self.table["inliers"] >= opts.min_inliers]
        return list(zip(strong["image_name1"], strong["image_name2"]))


def gather_evidence(database: Path, rec: pycolmap.Reconstruction | None, opts) -> Evidence:
    """The database's verified pairs, the run's poses and points, and the pairs' tests (``opts``: the
    registration options)."""
    names, pairs, keypoints, matches = read_pairs(database)
    poses = model_poses(rec) if rec is not None else {}
    points = point_array(rec) if rec is not None else (np.zeros(0, np.int64), np.zeros((0, 3)))
    return Evidence(names, pairs, keypoints, matches, poses, points,
                    pair_table(names, pairs, keypoints, matches, poses, points, opts), rec)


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
