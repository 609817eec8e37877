"""Benchmark of semantic match gating (issue 8): time per million inlier matches.

Builds (setup, timed apart) a synthetic database with the pycolmap Database API: ``--images``
images of ``--keypoints`` keypoints each at 640x480, blocky random Cityscapes label PNGs, and
verified pairs of each image with its ``--window`` next ones holding ``--matches`` inlier
matches in all (default about 1M); 80% of the matches join keypoints of the same label, the
rest random keypoints. Then times the stage's steps:

* copy: the scene's database copied to the output (the original is never opened);
* read: pycolmap reads of images, keypoints, two-view geometries, and the label PNGs
  (decoding included) with the per-image keypoint label lookup;
* filter (the target, >= 5M matches/s): the labels of both keypoints of every match (one
  gather) and the gate itself (label/group comparison, dynamic classes, per-pair counts,
  the pair minimum); also split in its two parts;
* write: the reduced and dropped pairs written back (``update_two_view_geometry`` in one
  transaction).

The machine may be shared: the filter reports its fastest of ``--repeats`` runs, in wall
and CPU seconds; the I/O steps are timed once per repeat of the whole stage (fastest kept).

    .venv/bin/python bench/bench_gating.py
    .venv/bin/python bench/bench_gating.py --matches 250000 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID
from semval.sfm import gating

TARGET = 5e6  # matches per second, the filtering itself
WIDTH, HEIGHT, CELL = 640, 480, 16
LABEL_SHARE = {"building": 0.40, "road": 0.12, "sidewalk": 0.10, "vegetation": 0.08, "sky": 0.05,
               "car": 0.05, "wall": 0.04, "pole": 0.03, "person": 0.02}
SAME_LABEL = 0.8
DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def label_probabilities() -> np.ndarray:
    share = np.zeros(len(CITYSCAPES_CLASSES))
    for name, p in LABEL_SHARE.items():
        share[CITYSCAPES_ID[name]] = p
    rest = share == 0
    share[rest] = (1.0 - share.sum()) / rest.sum()
    return share


def build_database(directory: Path, num_images: int, num_keypoints: int, window: int,
                   num_matches: int, rng: np.random.Generator) -> tuple[Path, Path, int]:
    """The synthetic database and label PNGs; returns (database, labels dir, inlier matches)."""
    labels_dir = directory / "labels"
    labels_dir.mkdir(parents=True)
    db_path = directory / "database.db"
    db = pycolmap.Database.open(str(db_path))
    camera_id = db.write_camera(pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0,
                                                                       WIDTH, HEIGHT))
    keypoint_labels = []
    transaction = pycolmap.DatabaseTransaction(db)
    for k in range(num_images):
        cells = rng.choice(len(CITYSCAPES_CLASSES), size=(HEIGHT // CELL, WIDTH // CELL),
                           p=label_probabilities()).astype(np.uint8)
        label_map = np.kron(cells, np.ones((CELL, CELL), dtype=np.uint8))
        name = f"image_{k:05d}.jpg"
        assert cv2.imwrite(str(labels_dir / f"image_{k:05d}.png"), label_map,
                           [cv2.IMWRITE_PNG_COMPRESSION, 1])
        image_id = db.write_image(pycolmap.Image(name=name, camera_id=camera_id))
        assert image_id == k + 1
        kp = np.zeros((num_keypoints, 6), np.float32)
        kp[:, 0] = rng.uniform(0, WIDTH, num_keypoints)
        kp[:, 1] = rng.uniform(0, HEIGHT, num_keypoints)
        kp[:, 2] = kp[:, 5] = 1.0
        db.write_keypoints(image_id, kp)
        keypoint_labels.append(label_map[kp[:, 1].astype(int), kp[:, 0].astype(int)])
    pairs = [(a, b) for a in range(num_images) for b in range(a + 1, min(a + 1 + window, num_images))]
    per_pair = max(num_matches // len(pairs), 1)
    # Keypoints of each image grouped by label, to draw same-label partners.
    by_label = [(np.argsort(l, kind="stable"), np.bincount(l, minlength=256)) for l in keypoint_labels]
    total = 0
    for a, b in pairs:
        n = int(rng.integers(per_pair // 2, per_pair * 3 // 2 + 1))
        i1 = rng.integers(0, num_keypoints, n)
        order, counts = by_label[b]
        starts = np.cumsum(counts) - counts
        want = keypoint_labels[a][i1]
        have = counts[want]
        same = (rng.random(n) < SAME_LABEL) & (have > 0)
        pick = starts[want] + np.floor(rng.random(n) * np.maximum(have, 1)).astype(np.int64)
        i2 = np.where(same, order[np.minimum(pick, num_keypoints - 1)], rng.integers(0, num_keypoints, n))
        geometry = pycolmap.TwoViewGeometry()
        geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        geometry.inlier_matches = np.column_stack([i1, i2]).astype(np.uint32)
        db.write_two_view_geometry(a + 1, b + 1, geometry)
        total += n
    del transaction
    db.close()
    return db_path, labels_dir, total


def fastest(fn, repeats: int) -> tuple[float, float, object]:
    best_wall, best_cpu, value = float("inf"), float("inf"), None
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        value = fn()
        best_wall = min(best_wall, time.perf_counter() - w)
        best_cpu = min(best_cpu, time.process_time() - c)
    return best_wall, best_cpu, value


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=60)
    parser.add_argument("--keypoints", type=int, default=8000)
    parser.add_argument("--window", type=int, default=8)
    parser.add_argument("--matches", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--mode", choices=gating.MODES, default="group")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT / "bench_gating.json")
    args = parser.parse_args()
    rng = np.random.default_rng(8)
    codes, dynamic = gating.label_codes(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, args.mode)
    minimum = gating.default_min_num_inliers()

    with tempfile.TemporaryDirectory(prefix="bench-gating-") as scratch:
        scratch = Path(scratch)
        t = time.perf_counter()
        db_path, labels_dir, total = build_database(scratch, args.images, args.keypoints,
                                                    args.window, args.matches, rng)
        setup = time.perf_counter() - t
        size_mb = db_path.stat().st_size / 1e6

        # The whole stage, step by step, fastest of the repeats.
        steps = {k: float("inf") for k in ("copy", "read", "filter", "write", "stage")}
        for r in range(args.repeats):
            out = scratch / f"gated-{r}.db"
            t0 = time.perf_counter()
            shutil.copyfile(db_path, out)
            t1 = time.perf_counter()
            db = pycolmap.Database.open(str(out))
            scene = gating.read_scene_matches(db, labels_dir)
            t2 = time.perf_counter()
            result = gating.gate_scene(scene, codes, dynamic, minimum)
            t3 = time.perf_counter()
            gating.write_gated(db, scene, result)
            db.close()
            t4 = time.perf_counter()
            for key, value in (("copy", t1 - t0), ("read", t2 - t1), ("filter", t3 - t2),
                               ("write", t4 - t3), ("stage", t4 - t0)):
                steps[key] = min(steps[key], value)
            out.unlink()

        # The filter alone, and its two parts, on the in-memory arrays.
        f_wall, f_cpu, result = fastest(lambda: gating.gate_scene(scene, codes, dynamic, minimum),
                                        args.repeats)
        l_wall, _, (label1, label2) = fastest(lambda: gating.match_labels(scene), args.repeats)
        g_wall, _, _ = fastest(lambda: gating.gate_matches(label1, label2, scene.counts, codes,
                                                           dynamic, minimum), args.repeats)

    kept = int(result.inliers_after.sum())
    per_million = lambda seconds: seconds / total * 1e6  # noqa: E731
    figures = {
        "matches": total, "pairs": int(len(scene.counts)), "images": args.images,
        "keypoints_per_image": args.keypoints, "mode": args.mode, "database_mb": round(size_mb, 1),
        "matches_kept": kept, "pairs_dropped": int((result.inliers_after == 0).sum()),
        "dropped": {k: int(v.sum()) for k, v in result.dropped.items()},
        "setup_seconds": round(setup, 2),
        "filter_seconds": f_wall, "filter_cpu_seconds": f_cpu,
        "filter_seconds_per_million": per_million(f_wall),
        "filter_matches_per_second": total / f_wall,
        "ratio_to_target": total / f_wall / TARGET,
        "label_gather_seconds_per_million": per_million(l_wall),
        "gate_seconds_per_million": per_million(g_wall),
        "io_seconds_per_million": {k: per_million(steps[k]) for k in ("copy", "read", "write")},
        "stage_seconds_per_million": per_million(steps["stage"]),
        "repeats": args.repeats, "python": platform.python_version(), "numpy": np.__version__,
        "pycolmap": pycolmap.__version__,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(figures, indent=2))
    print(f"{total:,} inlier matches in {figures['pairs']} pairs of {args.images} images "
          f"({args.mode} mode, database {size_mb:.0f} MB, setup {setup:.1f} s)")
    print(f"kept {kept:,} matches; dropped {figures['dropped']}, {figures['pairs_dropped']} pairs")
    print(f"filter:  {per_million(f_wall) * 1e3:7.1f} ms per million matches "
          f"({total / f_wall / 1e6:.1f}M matches/s, CPU {f_cpu / total * 1e9:.0f} ns/match) "
          f"= {figures['ratio_to_target']:.1f}x the 5M/s target")
    print(f"  label gather {per_million(l_wall) * 1e3:.1f} ms, gate {per_million(g_wall) * 1e3:.1f} ms per million")
    for key in ("copy", "read", "write"):
        print(f"{key + ':':8} {per_million(steps[key]) * 1e3:7.1f} ms per million matches (database I/O)")
    print(f"stage:   {per_million(steps['stage']) * 1e3:7.1f} ms per million matches, all steps")
    print(f"figures written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
