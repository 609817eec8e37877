"""Benchmark of the validation core on a Brighton-sized model (issue 4).

Builds a synthetic model with the pycolmap Reconstruction API and writes it as the run's raw
binary model (setup, timed apart) at the Brighton statistics (1,100 images, 340k points,
mean track 5.6, so about 1.9M observations) with blocky random label PNGs, then times:
loading the raw model, reading its observations (in bulk from the model's files, as the
validate stage does),
labelling them (PNG decoding included),
semantic consistency, motion removal, the validated sequence, writing the three stage models
and their statistics rows; the Parquet, CSV and PLY outputs are timed as extras. Repeats at
1x, 2x and 4x (images and points scaled together) to show the cost stays linear. The machine
may be shared: each step reports its fastest of ``--repeats`` runs, in wall and CPU seconds.

    .venv/bin/python bench/bench_validation.py            # 1x, 2x, 4x
    .venv/bin/python bench/bench_validation.py --scales 1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from synthetic_model import model_from_observations

from semval.cameras import ModelCameras
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID, CITYSCAPES_PALETTE
from semval.io import write_table
from semval.semantics.outputs import label_loader
from semval.statistics import rows_to_frame, statistics_row
from semval.validation.observations import (
    build_observations,
    read_model_observations,
    write_labelled_points_csv,
)
from semval.validation.ply import write_labelled_ply
from semval.validation.stage import ValidationOptions, sky_ids
from semval.validation.validators import (
    group_label_ids,
    motion_removal,
    semantic_consistency,
    violation_points,
)
from semval.validation.writer import apply_drop, stage_masks, validation_steps, write_model

WIDTH, HEIGHT, CELL = 640, 480, 16  # label maps are 40 x 30 cells of one label each
# Label frequencies of an urban facade scene (the rest spread evenly over the other classes).
LABEL_SHARE = {"building": 0.40, "road": 0.12, "sidewalk": 0.10, "vegetation": 0.08, "sky": 0.05,
               "car": 0.05, "wall": 0.04, "pole": 0.03, "person": 0.02}
ON_LABEL = 0.9  # share of observations placed on their point's true label (Brighton: 1 in 3 points violates)
DEFAULT_OUT = Path(__file__).resolve().parent / "out"


def label_probabilities() -> np.ndarray:
    share = np.full(len(CITYSCAPES_CLASSES), 0.0)
    for name, p in LABEL_SHARE.items():
        share[CITYSCAPES_ID[name]] = p
    rest = share == 0
    share[rest] = (1.0 - share.sum()) / rest.sum()
    return share


def write_label_pngs(directory: Path, count: int, compression: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` blocky label PNGs; returns the cell labels, shape (count, rows, cols).

    ``compression`` < 0 keeps OpenCV's default PNG parameters, whose files decode about 3x
    slower in OpenCV 5 than an explicit ``IMWRITE_PNG_COMPRESSION`` level.
    """
    params = [cv2.IMWRITE_PNG_COMPRESSION, compression] if compression >= 0 else []
    directory.mkdir(parents=True, exist_ok=True)
    cells = rng.choice(len(CITYSCAPES_CLASSES), size=(count, HEIGHT // CELL, WIDTH // CELL),
                       p=label_probabilities()).astype(np.uint8)
    for k in range(count):
        label_map = np.kron(cells[k], np.ones((CELL, CELL), dtype=np.uint8))
        assert cv2.imwrite(str(directory / f"label_{k:05d}.png"), label_map, params)
    return cells


def keypoints_on_labels(
    cells: np.ndarray, image_label_map: np.ndarray, labels: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """A keypoint for each (image, wanted label): inside a random cell of that label if any."""
    n_maps, rows, cols = cells.shape
    flat = cells.reshape(n_maps, -1)
    order = np.argsort(flat, axis=1, kind="stable")  # cells of each map grouped by label
    counts = np.stack([np.bincount(f, minlength=len(CITYSCAPES_CLASSES)) for f in flat])
    starts = np.cumsum(counts, axis=1) - counts
    maps = image_label_map
    available = counts[maps, labels]
    pick = starts[maps, labels] + np.floor(rng.random(len(labels)) * np.maximum(available, 1)).astype(np.int64)
    cell = np.where(available > 0, order[maps, np.minimum(pick, rows * cols - 1)], rng.integers(0, rows * cols, len(labels)))
    return np.column_stack([(cell % cols) * CELL, (cell // cols) * CELL]) + rng.random((len(labels), 2)) * CELL


def build_model(
    num_images: int, num_points: int, mean_track: float, cells: np.ndarray,
    untriangulated_ratio: float, rng: np.random.Generator,
) -> pycolmap.Reconstruction:
    """A video-like model: each point is seen by a few images of a 16-image window."""
    window = 16
    lengths = np.clip(rng.poisson(mean_track - 2, num_points) + 2, 2, window)
    first = rng.integers(0, num_images - window + 1, num_points)
    offsets = np.argsort(rng.random((num_points, window)), axis=1)
    in_track = np.arange(window) < lengths[:, None]
    obs_point = np.repeat(np.arange(num_points), lengths)
    obs_image = (first[:, None] + offsets)[in_track]
    true_label = rng.choice(len(CITYSCAPES_CLASSES), size=num_points, p=label_probabilities())
    obs_label = np.where(rng.random(len(obs_point)) < ON_LABEL, true_label[obs_point],
                         rng.integers(0, len(CITYSCAPES_CLASSES), len(obs_point)))
    image_map = np.arange(num_images) % len(cells)
    xy = keypoints_on_labels(cells, image_map[obs_image], obs_label, rng)

    camera = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 500.0, WIDTH, HEIGHT)
    poses = [pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([0.05 * i, 0.0, 0.0])) for i in range(num_images)]
    positions = rng.normal(size=(num_points, 3)) * (20.0, 5.0, 20.0)
    return model_from_observations(camera, poses, positions, obs_point, obs_image, xy, untriangulated_ratio, rng)


class Timer:
    """Wall and CPU seconds per step; over repeats each step keeps its fastest run."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    @contextmanager
    def step(self, name: str):
        wall, cpu = time.perf_counter(), time.process_time()
        yield
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        self.wall[name] = min(wall, self.wall.get(name, wall))
        self.cpu[name] = min(cpu, self.cpu.get(name, cpu))


def validate_run(raw_dir: Path, run_dir: Path, label_of_image: Callable[[str], np.ndarray],
                 dynamic: list[int], fields: dict, timer: Timer):
    """The timed core: what the workflow does for one run once the raw model and labels exist."""
    with timer.step("load_raw_model"):
        rec = pycolmap.Reconstruction(raw_dir)
    with timer.step("read_observations"):
        arrays = read_model_observations(raw_dir)  # in bulk from the model's files, as the workflow does
    with timer.step("label"):
        table = build_observations(arrays, label_of_image, CITYSCAPES_CLASSES)
    obs = table.frame
    with timer.step("consistency"):
        consistent = semantic_consistency(obs, min_track_length=2)
    with timer.step("sky_at_infinity"):  # the widest ray angle of every point (motion removal's sky rule)
        sky = ValidationOptions.from_config({}).sky(obs, ModelCameras.of(rec).by_id(),
                                                    sky_ids(CITYSCAPES_CLASSES, dynamic))
    with timer.step("motion_removal"):
        static = motion_removal(obs, dynamic, sky=sky)
    with timer.step("stage_masks"):
        masks = stage_masks(obs, validation_steps(dynamic, sky=sky))  # all three masks, as the workflow does
    assert np.array_equal(consistent, masks["consistent"]) and np.array_equal(static, masks["static"])
    models = {}
    for stage, drop in masks.items():
        with timer.step(f"apply_{stage}"):
            models[stage] = apply_drop(rec, obs, drop)
        with timer.step(f"write_{stage}"):
            write_model(models[stage], run_dir / stage)
    with timer.step("statistics"):
        rows = [statistics_row(rec, stage="raw", **fields)] + [
            statistics_row(models[stage], stage=stage, reference=rec,
                           violation_points=violation_points(obs, drop), **fields)
            for stage, drop in masks.items()]
        write_table(rows_to_frame(rows), run_dir / "statistics.parquet")
    return rec, table, masks, rows


def run_scale(scale: int, args: argparse.Namespace, cells: np.ndarray, labels_dir: Path, work: Path) -> dict:
    rng = np.random.default_rng(args.seed + scale)
    setup_start = time.perf_counter()
    run_dir = work / f"scale{scale}"
    raw_dir = run_dir / "sparse"  # the run's raw model, as the SfM stage leaves it
    raw_dir.mkdir(parents=True)
    build_model(args.images * scale, args.points * scale, args.mean_track, cells,
                args.untriangulated_ratio, rng).write_binary(raw_dir)
    setup = time.perf_counter() - setup_start
    read_label = label_loader(labels_dir)
    label_of_image: Callable[[str], np.ndarray] = (
        lambda name: read_label(f"label_{int(name[6:11]) % len(cells):05d}.png"))
    dynamic = group_label_ids(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "dynamic")
    fields = {"scene": "bench", "run": f"scale{scale}", "mapper": "synthetic", "seed": args.seed}

    timer = Timer()
    for _ in range(args.repeats):
        rec, table, masks, rows = validate_run(raw_dir, run_dir, label_of_image, dynamic, fields, timer)
    # consistency and motion_removal are timed alone for their rates; stage_masks repeats them.
    core_steps = [name for name in timer.wall if name not in ("consistency", "motion_removal")]
    obs = table.frame
    extras = Timer()
    with extras.step("parquet"):  # the table's own columns: the cost of the write, not the file's layout
        write_table(obs, run_dir / "observations.parquet")
    with extras.step("csv"):
        write_labelled_points_csv(obs, run_dir / "labelled_points.csv")
    with extras.step("ply_raw_and_validated"):
        write_labelled_ply(obs, run_dir / "raw.ply", CITYSCAPES_PALETTE)
        write_labelled_ply(obs, run_dir / "validated.ply", CITYSCAPES_PALETTE, masks["validated"])

    n = len(obs)
    per_stage = {row["stage"]: {k: row[k] for k in ("points", "observations", "mean_track_length",
                                                     "points_removed", "observations_removed")}
                 | ({"violation_points": row["violation_points"]} if "violation_points" in row else {})
                 for row in rows}
    shutil.rmtree(run_dir, ignore_errors=True)
    return {
        "scale": scale, "images": int(rec.num_images()), "points": int(rec.num_points3D()),
        "observations": n, "mean_track_length": float(rec.compute_mean_track_length()),
        "keypoints_outside_image": table.outside_image, "repeats": args.repeats,
        "setup_seconds": setup, "wall_seconds": timer.wall, "cpu_seconds": timer.cpu,
        "core_wall_seconds": sum(timer.wall[k] for k in core_steps),
        "core_cpu_seconds": sum(timer.cpu[k] for k in core_steps),
        "extra_wall_seconds": extras.wall,
        "observations_per_second": {
            "table (read + label)": n / (timer.wall["read_observations"] + timer.wall["label"]),
            "label": n / timer.wall["label"],
            "consistency": n / timer.wall["consistency"],
            "motion_removal": n / timer.wall["motion_removal"],
        },
        "stages": per_stage,
    }


def print_result(result: dict) -> None:
    n = result["observations"]
    print(f"\n== scale {result['scale']}x: {result['images']} images, {result['points']:,} points, "
          f"{n:,} observations (mean track {result['mean_track_length']:.2f}); "
          f"setup (model building) {result['setup_seconds']:.1f} s; best of {result['repeats']}")
    print(f"  {'step':<22} {'wall s':>7} {'cpu s':>7} {'M obs/s (wall)':>15}")
    for name, wall in result["wall_seconds"].items():
        print(f"  {name:<22} {wall:7.3f} {result['cpu_seconds'][name]:7.3f} {n / wall / 1e6:15.2f}")
    print(f"  {'core total':<22} {result['core_wall_seconds']:7.3f} {result['core_cpu_seconds']:7.3f}"
          "   (without the lone consistency/motion_removal; stage_masks runs them)")
    for name, wall in result["extra_wall_seconds"].items():
        print(f"  extra {name:<16} {wall:7.3f}")
    for stage, figures in result["stages"].items():
        print(f"  {stage:<10} {figures}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--images", type=int, default=1100)
    parser.add_argument("--points", type=int, default=340_000)
    parser.add_argument("--mean-track", type=float, default=5.6)
    parser.add_argument("--untriangulated-ratio", type=float, default=1.0,
                        help="keypoints without a 3D point per triangulated keypoint")
    parser.add_argument("--png-compression", type=int, default=3,
                        help="IMWRITE_PNG_COMPRESSION of the label PNGs; -1: OpenCV's defaults")
    parser.add_argument("--repeats", type=int, default=2, help="runs per scale; fastest per step kept")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT / "bench_validation.json")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="semval-bench-") as scratch:
        work = Path(scratch)
        start = time.perf_counter()
        cells = write_label_pngs(work / "labels", args.images, args.png_compression,
                                 np.random.default_rng(args.seed))
        labels_setup = time.perf_counter() - start
        print(f"setup: {args.images} label PNGs {WIDTH}x{HEIGHT} (compression {args.png_compression}) "
              f"in {labels_setup:.1f} s")
        results = []
        for scale in args.scales:
            results.append(run_scale(scale, args, cells, work / "labels", work))
            print_result(results[-1])

    base = results[0]
    print("\nscaling (core seconds per million observations; linear = flat):")
    for result in results:
        wall, cpu, n = result["core_wall_seconds"], result["core_cpu_seconds"], result["observations"]
        print(f"  {result['scale']}x  {n:>10,} obs  wall {wall:6.2f} s ({wall / n * 1e6:5.2f} s/M)  "
              f"cpu {cpu:6.2f} s ({cpu / n * 1e6:5.2f} s/M)  x{wall / base['core_wall_seconds']:.2f} wall "
              f"for x{n / base['observations']:.2f} obs")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "pycolmap": pycolmap.__version__},
        "label_png_compression": args.png_compression, "label_png_setup_seconds": labels_setup,
        "results": results,
    }, indent=2))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
