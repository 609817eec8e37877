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
    """The cross-product matrices of rows ``t`` (n, 3) -> (n, 3, 3)."""
    zero = np.zeros(len(t))
    return np.stack([np.stack([zero, -t[:, 2], t[:, 1]], axis=1), np.stack([t[:, 2], zero, -t[:, 0]], axis=1),
                     np.stack([-t[:, 1], t[:, 0], zero], axis=1)], axis=1)


def _homogeneous(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.ones((len(x), 1))], axis=1)


def relative_pose(a: Pose, b: Pose) -> tuple[np.ndarray, np.ndarray]:
    """b's camera from a's camera: (R, t)."""
    R = b.R @ a.R.T
    return R, b.t - R @ a.t


def sampson_errors(xi: np.ndarray, xj: np.ndarray, R: np.ndarray, t: np.ndarray, focal: np.ndarray,
                   pose: np.ndarray) -> np.ndarray:
    """Per correspondence (normalised xi -> xj, one row each), its Sampson error in pixels under
    relative pose ``pose`` of R (k, 3, 3), t (k, 3) and focal (k,); where a pose's centres
    coincide, the rotation's transfer error."""
    hi, hj = _homogeneous(xi), _homogeneous(xj)
    norm = np.linalg.norm(t, axis=1)
    still = norm < 1e-9
    E = np.zeros((len(t), 3, 3))
    E[~still] = _skew(t[~still] / norm[~still, None]) @ R[~still]
    err = np.empty(len(xi))
    rows = still[pose]
    if rows.any():
        p = np.einsum("nij,nj->ni", R[pose[rows]], hi[rows])
        err[rows] = np.linalg.norm(p[:, :2] / p[:, 2:3] - xj[rows], axis=1) * focal[pose[rows]]
    rows = ~rows
    per_row = E[pose[rows]]
    Ex = np.einsum("nij,nj->ni", per_row, hi[rows])
    Etx = np.einsum("nj,nji->ni", hj[rows], per_row)
    num = np.einsum("ij,ij->i", hj[rows], Ex) ** 2
    den = Ex[:, 0] ** 2 + Ex[:, 1] ** 2 + Etx[:, 0] ** 2 + Etx[:, 1] ** 2
    err[rows] = np.sqrt(num / np.maximum(den, 1e-18)) * focal[pose[rows]]
    return err


def epipolar_agreement(xi: np.ndarray, xj: np.ndarray, a: Pose, b: Pose, tol_px: float) -> float:
    """Share of normalised correspondences (xi in a -> xj in b) within ``tol_px`` Sampson error."""
    R, t = relative_pose(a, b)
    err = sampson_errors(xi, xj, R[None], t[None], np.array([focal_length(a.camera)]), np.zeros(len(xi), int))
    return float((err < tol_px).mean())


def transfer_errors(ids: np.ndarray, targets: np.ndarray, keypoints: np.ndarray, poses: list[Pose],
                    points: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """Per match seen by a 3D point ``ids`` on its source side: how far (px) the point projects
    from the matched ``keypoints`` in the target image (index ``targets`` into ``poses``);
    inf behind that camera. One projection per target image."""
    error = np.full(len(ids), np.inf)
    xyz = positions(points, ids)
    by_target = np.argsort(targets, kind="stable")
    bounds = np.searchsorted(targets[by_target], np.arange(len(poses) + 1))
    for k in range(len(poses)):
        rows = by_target[bounds[k]:bounds[k + 1]]
        if len(rows):
            error[rows] = np.linalg.norm(poses[k].project(xyz[rows]) - keypoints[rows], axis=1)
    return error


def focal_length(camera: pycolmap.Camera) -> float:
    return float(np.mean([camera.params[i] for i in camera.focal_length_idxs()]))


def normalised(camera: pycolmap.Camera, keypoints: np.ndarray) -> np.ndarray:
    return np.asarray(camera.cam_from_img(np.ascontiguousarray(keypoints, dtype=np.float64)))


def pair_table(names: dict[int, str], pairs: pd.DataFrame, keypoints, matches, poses: dict[str, Pose],
               points: tuple[np.ndarray, np.ndarray], opts) -> pd.DataFrame:
    """Per verified pair with both images registered: the tests of the module docstring, on
    every pair's inlier matches at once."""
    listed = [(i, j, int(n)) for i, j, n in pairs[["image_id1", "image_id2", "inliers"]].itertuples(index=False)
              if names[i] in poses and names[j] in poses]
    if not listed:
        table = pd.DataFrame([], columns=list(PAIR_COLUMNS[:-1]))
        table["contradicted"] = contradicted(table, opts)
        return table
    inlier_matches = [matches[(i, j)] for i, j, _ in listed]
    sizes = np.array([len(m) for m in inlier_matches])
    pair = np.repeat(np.arange(len(listed)), sizes)  # each match's pair

    def stacked(of_image, side: int) -> np.ndarray:
        """Every match's value on ``side`` (0: image 1, 1: image 2): of_image(image id)[its keypoint]."""
        return np.concatenate([of_image(p[side])[m[:, side]] for p, m in zip(listed, inlier_matches)])

    pose_of = {i: poses[names[i]] for p in listed for i in p[:2]}
    normal = {i: normalised(pose.camera, keypoints[i]) for i, pose in pose_of.items()}
    relative = [relative_pose(pose_of[i], pose_of[j]) for i, j, _ in listed]
    R, t = np.stack([r for r, _ in relative]), np.stack([v for _, v in relative])
    focal = np.array([focal_length(pose_of[i].camera) for i, _, _ in listed])
    epipolar = sampson_errors(stacked(normal.get, 0), stacked(normal.get, 1), R, t, focal, pair)
    agree = np.bincount(pair, epipolar < opts.epipolar_px, minlength=len(listed)) / sizes

    ids = [stacked(lambda i: pose_of[i].point3D_ids, side) for side in (0, 1)]
    kps = [stacked(keypoints.get, side) for side in (0, 1)]
    images = sorted(pose_of)
    code = {image: k for k, image in enumerate(images)}
    targets = [np.repeat([code[p[side]] for p in listed], sizes) for side in (0, 1)]
    target_poses = [pose_of[i] for i in images]
    hits, tested = np.zeros(len(listed)), np.zeros(len(listed), np.int64)
    for source, target in ((0, 1), (1, 0)):
        seen = ids[source] >= 0
        error = transfer_errors(ids[source][seen], targets[target][seen], kps[target][seen], target_poses, points)
        hits += np.bincount(pair[seen], error < opts.epipolar_px, minlength=len(listed))
        tested += np.bincount(pair[seen], minlength=len(listed))
    both = (ids[0] >= 0) & (ids[1] >= 0)
    table = pd.DataFrame({
        "image_id1": [i for i, _, _ in listed], "image_id2": [j for _, j, _ in listed],
        "image_name1": [names[i] for i, _, _ in listed], "image_name2": [names[j] for _, j, _ in listed],
        "inliers": [n for _, _, n in listed], "agree": agree,
        "transfer": np.divide(hits, tested, out=np.full(len(listed), np.nan), where=tested > 0),
        "transferable": tested,
        "shared": np.bincount(pair, both & (ids[0] == ids[1]), minlength=len(listed)) / sizes,
        "conflicting": np.bincount(pair, both & (ids[0] != ids[1]), minlength=len(listed)) / sizes})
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
