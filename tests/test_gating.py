"""Semantic match gating on a hand-built database, and a gated tiny scene that still maps."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap
import pytest
from conftest import ROOT, TINY_SYNTHETIC

import semval.sfm.gating as gating
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID
from semval.sfm.database import database_match_matrix, match_matrix
from semval.sfm.files import GateFiles
from semval.sfm.gating import (
    gate_matches,
    gate_stage,
    keypoint_labels,
    label_codes,
    match_matrices,
)

SEMVAL = Path(sys.executable).with_name("semval")
W, H = 64, 48
UNDEFINED = pycolmap.TwoViewGeometryConfiguration.UNDEFINED
UNCALIBRATED = pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED

# Keypoint index ranges of every hand-built image, by the class under them.
BUILDING, WALL, VEGETATION, CAR, OUTSIDE = (range(0, 40), range(40, 60), range(60, 70),
                                            range(70, 90), range(90, 92))


def _label_map() -> np.ndarray:
    labels = np.empty((H, W), np.uint8)
    labels[:, :16] = CITYSCAPES_ID["building"]
    labels[:, 16:32] = CITYSCAPES_ID["wall"]
    labels[:24, 32:] = CITYSCAPES_ID["vegetation"]
    labels[24:, 32:] = CITYSCAPES_ID["car"]
    return labels


def _keypoints() -> np.ndarray:
    rng = np.random.default_rng(0)
    kp = np.zeros((92, 6), np.float32)
    kp[:, 2] = 1.0  # affine shape a11 = a22 = 1
    kp[:, 5] = 1.0
    boxes = [(BUILDING, (0, 16, 0, 48)), (WALL, (16, 32, 0, 48)), (VEGETATION, (32, 64, 0, 24)),
             (CAR, (32, 64, 24, 48))]
    for rows, (x0, x1, y0, y1) in boxes:
        kp[rows.start:rows.stop, 0] = rng.uniform(x0, x1 - 1e-3, len(rows))
        kp[rows.start:rows.stop, 1] = rng.uniform(y0, y1 - 1e-3, len(rows))
    kp[OUTSIDE.start] = (-3.0, 10.0, 1, 0, 0, 1)
    kp[OUTSIDE.start + 1] = (W + 0.5, 10.0, 1, 0, 0, 1)
    return kp


def _pairs(a, b) -> np.ndarray:
    return np.stack([np.asarray(list(a)), np.asarray(list(b))], axis=1).astype(np.uint32)


# Inlier matches of the verified pairs (image ids 1..4).
PAIR_12 = np.concatenate([
    _pairs(range(0, 20), range(0, 20)),      # 20 building-building
    _pairs(range(20, 30), range(40, 50)),    # 10 building-wall: exact mismatch, same group
    _pairs(range(70, 75), range(70, 75)),    # 5 car-car: dynamic
    _pairs(range(30, 33), range(60, 63)),    # 3 building-vegetation: mismatch in both modes
    _pairs(range(90, 92), range(33, 35)),    # 2 outside the image: unlabelled
])
PAIR_13 = np.concatenate([_pairs(range(0, 10), range(0, 10)),      # 10 building-building
                          _pairs(range(10, 20), range(40, 50))])   # 10 building-wall
PAIR_23 = _pairs(range(70, 90), range(70, 90))                       # 20 car-car
F = np.array([[0, -1e-3, 0.1], [1e-3, 0, -0.2], [-0.1, 0.2, 1.0]])


@pytest.fixture()
def hand_scene(tmp_path):
    """A database of 4 images (64x48) with known keypoints, labels and verified pairs."""
    labels_dir = tmp_path / "labels"
    labels_dir.mkdir()
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_PINHOLE", 80.0, W, H)
    camera_id = db.write_camera(camera)
    for i in range(4):
        image_id = db.write_image(pycolmap.Image(name=f"im{i}.jpg", camera_id=camera_id))
        db.write_keypoints(image_id, _keypoints())
        cv2.imwrite(str(labels_dir / f"im{i}.png"), _label_map())
    for (a, b), inliers in {(1, 2): PAIR_12, (1, 3): PAIR_13, (2, 3): PAIR_23}.items():
        db.write_matches(a, b, inliers)
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = UNCALIBRATED
        geometry.F = F
        geometry.inlier_matches = inliers
        db.write_two_view_geometry(a, b, geometry)
    db.write_matches(3, 4, _pairs(range(5), range(5)))  # matched, failed verification
    failed = pycolmap.TwoViewGeometry()
    failed.config = pycolmap.TwoViewGeometryConfiguration.DEGENERATE
    db.write_two_view_geometry(3, 4, failed)
    db.close()
    return db_path, labels_dir


def _digest(path):
    return hashlib.sha1(path.read_bytes()).hexdigest(), os.stat(path).st_mtime_ns


def _gate(hand_scene, tmp_path, mode):
    db_path, labels_dir = hand_scene
    out = tmp_path / f"gated-{mode}.db"
    segmentation = {"masks": str(labels_dir), "classes": "cityscapes"}
    files = GateFiles(scene="hand", database=db_path, labels=labels_dir, output=out,
                      stats=tmp_path / f"gating-{mode}.parquet", pairs=tmp_path / f"pairs-{mode}.parquet")
    stats = gate_stage(files, segmentation, gating.GatingOptions(mode, None))
    return out, stats.iloc[0], pd.read_parquet(tmp_path / f"pairs-{mode}.parquet")


def _read(db_path, a, b):
    db = pycolmap.Database.open(str(db_path))
    geometry = db.read_two_view_geometry(a, b)
    db.close()
    return geometry


def test_keypoint_labels_floor_and_outside():
    label_map = np.arange(12, dtype=np.uint8).reshape(3, 4)
    xy = np.array([[0.0, 0.0], [3.99, 2.99], [1.5, 1.2], [4.0, 0.0], [-0.01, 1.0], [0.0, 3.0]])
    assert keypoint_labels(xy, label_map).tolist() == [0, 11, 5, 255, 255, 255]
    assert keypoint_labels(xy[:1] + 2, label_map, scale=(0.5, 0.5)).tolist() == [5]


def test_group_codes_follow_the_first_group_and_dynamic_is_flagged():
    codes, dynamic = label_codes(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "group")
    cid = CITYSCAPES_ID
    assert codes[cid["building"]] == codes[cid["wall"]] == codes[cid["fence"]]
    assert codes[cid["road"]] == codes[cid["terrain"]] != codes[cid["building"]]
    assert codes[cid["sky"]] == codes[cid["vegetation"]]  # transparent; sky is also dynamic
    assert codes[cid["car"]] != codes[cid["person"]]  # only in `dynamic`: their own groups
    assert dynamic[cid["car"]] and dynamic[cid["sky"]] and not dynamic[cid["building"]]
    assert codes[255] == -1 and codes[len(CITYSCAPES_CLASSES)] == -1
    exact, _ = label_codes(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "exact")
    assert exact[cid["building"]] != exact[cid["wall"]]
    with pytest.raises(ValueError, match="unknown mode"):
        label_codes(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "fuzzy")


def test_exact_mode_on_the_hand_built_database(hand_scene, tmp_path):
    before = _digest(hand_scene[0])
    out, row, pairs = _gate(hand_scene, tmp_path, "exact")
    assert _digest(hand_scene[0]) == before  # the scene's database is never opened

    kept = _read(out, 1, 2)
    assert kept.config == UNCALIBRATED and np.allclose(kept.F, F)
    assert kept.inlier_matches.tolist() == PAIR_12[:20].tolist()
    for a, b in ((1, 3), (2, 3)):  # below 15 inliers: kept as a pair that failed verification
        dropped = _read(out, a, b)
        assert dropped.config == UNDEFINED and len(dropped.inlier_matches) == 0
    assert _read(out, 3, 4).config == pycolmap.TwoViewGeometryConfiguration.DEGENERATE

    db = pycolmap.Database.open(str(out))
    assert len(db.read_matches(1, 3)) == 20  # raw matches untouched
    _, inliers = db.read_two_view_geometry_num_inliers()
    db.close()
    assert sorted(inliers) == [20]

    expected = dict(pairs_before=3, pairs_after=1, pairs_dropped=2, pairs_reduced=1,
                    matches_before=80, matches_after=20, matches_dropped=60, dropped_unlabelled=2,
                    dropped_label_mismatch=13 + 10, dropped_dynamic=5 + 20,
                    dropped_pair_below_minimum=10, images=4, min_num_inliers=15)
    assert {k: row[k] for k in expected} == expected
    assert row["mode"] == "exact" and row["scene"] == "hand"
    by_pair = pairs.set_index(["image_id1", "image_id2"])
    assert by_pair.loc[(1, 3), "status"] == "dropped" and by_pair.loc[(1, 2), "status"] == "reduced"
    assert by_pair.loc[(1, 3), ["dropped_label_mismatch", "dropped_pair_below_minimum"]].tolist() == [10, 10]
    assert (3, 4) not in by_pair.index  # no inliers: nothing to gate


def test_group_mode_keeps_same_group_matches(hand_scene, tmp_path):
    out, row, _ = _gate(hand_scene, tmp_path, "group")
    assert _read(out, 1, 2).inlier_matches.tolist() == PAIR_12[:30].tolist()
    assert _read(out, 1, 3).inlier_matches.tolist() == PAIR_13.tolist()
    assert _read(out, 1, 3).config == UNCALIBRATED
    assert len(_read(out, 2, 3).inlier_matches) == 0
    assert (row["pairs_after"], row["matches_after"], row["dropped_label_mismatch"],
            row["dropped_dynamic"], row["dropped_pair_below_minimum"]) == (2, 50, 3, 25, 0)


def test_a_lower_minimum_keeps_small_pairs(hand_scene, tmp_path):
    db_path, labels_dir = hand_scene
    row, _ = gating.gate_database(db_path, labels_dir, CITYSCAPES_CLASSES, CITYSCAPES_GROUPS,
                                  "exact", tmp_path / "g.db", min_num_inliers=10)
    assert len(_read(tmp_path / "g.db", 1, 3).inlier_matches) == 10
    assert (row["pairs_after"], row["dropped_pair_below_minimum"]) == (2, 0)


def test_match_matrices_before_and_after(hand_scene, tmp_path):
    _, _, pairs = _gate(hand_scene, tmp_path, "exact")
    before, after = match_matrices(pairs, [f"im{i}.jpg" for i in range(4)])
    assert before.loc["im0.jpg", "im1.jpg"] == before.loc["im1.jpg", "im0.jpg"] == 40
    assert before.loc["im1.jpg", "im2.jpg"] == 20 and after.loc["im1.jpg", "im2.jpg"] == 0
    assert after.to_numpy().sum() == 2 * 20 and np.all(np.diag(before) == 0)
    assert list(match_matrix(pairs).index) == ["im0.jpg", "im1.jpg", "im2.jpg"]
    assert database_match_matrix(tmp_path / "gated-exact.db").loc["im0.jpg", "im1.jpg"] == 20


def test_gate_matches_is_vectorised_over_pairs():
    rng = np.random.default_rng(2)
    counts = np.array([30, 0, 16, 40])
    labels = rng.choice([2, 3, 13], size=(counts.sum(), 2)).astype(np.uint8)
    codes, dynamic = label_codes(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "exact")
    result = gate_matches(labels[:, 0], labels[:, 1], counts, codes, dynamic, 15)
    same = (labels[:, 0] == labels[:, 1]) & (labels[:, 0] != 13)
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    for i, (s, n) in enumerate(zip(starts, counts)):
        ok = int(same[s:s + n].sum())
        assert result.inliers_after[i] == (ok if ok >= 15 else 0)
        assert result.keep[s:s + n].sum() == result.inliers_after[i]
    total = sum(result.dropped[r].sum() for r in gating.REASONS) + result.inliers_after.sum()
    assert total == counts.sum()


def test_command_line_writes_the_outputs_and_the_log(hand_scene, tmp_path):
    db_path, labels_dir = hand_scene
    segmentation = json.dumps({"masks": str(labels_dir), "classes": "cityscapes"})
    log = tmp_path / "logs" / "gate.log"
    subprocess.run([str(SEMVAL), "--log", str(log), "gate", "--scene", "hand",
                    "--database", str(db_path), "--labels", str(labels_dir), "--segmentation", segmentation,
                    "--options", json.dumps({"mode": "group"}), "--output",
                    str(tmp_path / "out.db"), "--stats", str(tmp_path / "stats.parquet"),
                    "--pairs", str(tmp_path / "pairs.parquet")], check=True, cwd=ROOT)
    assert pd.read_parquet(tmp_path / "stats.parquet")["matches_after"].tolist() == [50]
    assert "[gating] hand (group)" in log.read_text()
    bad = subprocess.run([str(SEMVAL), "gate", "--scene", "hand", "--database", str(tmp_path / "no.db"),
                          "--labels", str(labels_dir), "--segmentation", segmentation,
                          "--output", str(tmp_path / "x.db"), "--stats", str(tmp_path / "x.parquet"),
                          "--pairs", str(tmp_path / "y.parquet")],
                         capture_output=True, text=True, cwd=ROOT)
    assert bad.returncode == 2 and "database missing" in bad.stderr


@pytest.mark.slow
def test_the_gated_tiny_scene_maps(tiny_scene, tmp_path):
    """Gated with COLMAP's minimum, and with a minimum high enough to drop weak pairs (written
    as pairs that failed verification): both mappers read the result and register the scene."""
    from semval.sfm.features import FeatureOptions, build_database
    from semval.sfm.mapping import reconstruct
    from semval.synthetic.render import camera_prior, image_names
    from semval.synthetic.scene import SyntheticOptions

    opts = SyntheticOptions.from_config(TINY_SYNTHETIC)
    db = tmp_path / "database.db"
    build_database(tiny_scene / "images", image_names(opts), db,
                   FeatureOptions.from_scene({"max_image_size": 320,
                                              "camera_params": camera_prior(opts, "SIMPLE_RADIAL")}),
                   threads=2)
    segmentation = {"masks": str(tiny_scene / "labels"), "classes": "cityscapes"}
    stats = gate_stage(GateFiles(scene="tiny", database=db, labels=tiny_scene / "labels",
                                 output=tmp_path / "database-semantic.db", stats=tmp_path / "gating.parquet",
                                 pairs=tmp_path / "gating_pairs.parquet"), segmentation, gating.GatingOptions("exact", None))
    row = stats.iloc[0]
    assert 0 < row["matches_after"] < row["matches_before"] and row["dropped_dynamic"] > 0
    assert row["pairs_after"] >= 11
    result = reconstruct(tmp_path / "database-semantic.db", tiny_scene / "images", tmp_path / "run",
                         "incremental", 0, threads=1)
    assert result.status == "ok" and result.registered_images >= 10, result

    strict = gate_stage(GateFiles(scene="tiny", database=db, labels=tiny_scene / "labels", output=tmp_path / "strict.db",
                                  stats=tmp_path / "strict.parquet", pairs=tmp_path / "strict_pairs.parquet"),
                        segmentation, gating.GatingOptions("group", 60)).iloc[0]
    assert strict["pairs_dropped"] > 0 and strict["dropped_pair_below_minimum"] > 0
    for mapper in ("incremental", "global"):
        result = reconstruct(tmp_path / "strict.db", tiny_scene / "images", tmp_path / f"strict-{mapper}",
                             mapper, 0, threads=1)
        assert result.status == "ok" and result.registered_images >= 10, (mapper, result)
