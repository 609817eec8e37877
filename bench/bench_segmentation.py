"""Accuracy and throughput of the segmentation stage on CamVid 0016E5 (needs ../shared).

    .venv/bin/python bench/bench_segmentation.py [--frames N] [--threads 2]

(1) mIoU of the Cityscapes preset through the stage for each resize strategy,
(2) agreement of the ADE20K preset after its own mapping to CamVid classes,
(3) the stage's images/s against a bare ``session.run`` loop on pre-resized images.
Tables go to stdout, all figures to bench/out/segmentation.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from semval.semantics.config import SegmentationConfig
from semval.semantics.inference import resize_image
from semval.semantics.stage import LabelSource, label_source, read_image_rgb, segment_images

ROOT = Path(__file__).resolve().parents[1]
CAMVID = ROOT.parent / "shared" / "data" / "camvid-0016E5"
CAMVID_CLASSES = ("Sky", "Building", "Pole", "Road", "Pavement", "Tree", "SignSymbol", "Fence",
                  "Car", "Pedestrian", "Bicyclist")
CAMVID_IGNORE = 11

# Cityscapes trainId -> CamVid id (mapping of ../shared/README.md).
CITYSCAPES_TO_CAMVID = np.array([3, 4, 1, 1, 7, 2, 6, 6, 5, 5, 0, 9, 10, 8, 8, 8, 8, 10, 10], np.uint8)
# ADE20K-31 id -> CamVid id; classes CamVid lacks map to the ignore id and so count as wrong.
ADE20K_TO_CAMVID_BY_NAME = {
    "sky": 0, "wall": 1, "building": 1, "house": 1, "door": 1, "windowpane": 1, "road": 3,
    "sidewalk": 4, "tree": 5, "plant": 5, "grass": 5, "earth": 5, "field": 5, "car": 8, "person": 9,
}

VARIANTS = {
    "stretch (anchor: nearest)": {"strategy": "stretch", "upsample": "nearest"},
    "stretch": {"strategy": "stretch"},
    "letterbox": {"strategy": "letterbox"},
    "tile": {"strategy": "tile"},
    "tile (nearest)": {"strategy": "tile", "upsample": "nearest"},
    "stretch+flip": {"strategy": "stretch", "flip": True},
    "tile+flip": {"strategy": "tile", "flip": True},
    "tile x1.25": {"strategy": "tile", "scales": [1.25]},
    "stretch+scales 1,1.5": {"strategy": "stretch", "scales": [1.0, 1.5]},
    "tile+scales 1,1.25": {"strategy": "tile", "scales": [1.0, 1.25]},
}


def confusion(gt: np.ndarray, pred: np.ndarray, classes: int) -> np.ndarray:
    valid = gt != CAMVID_IGNORE
    return np.bincount(gt[valid].astype(np.int64) * classes + pred[valid], minlength=classes * classes
                       ).reshape(classes, classes)


def scores(matrix: np.ndarray, present_only: bool = False) -> dict:
    tp = np.diag(matrix).astype(float)
    union = matrix.sum(0) + matrix.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    if present_only:
        iou = np.where(matrix.sum(0) > 0, iou, np.nan)
    return {"miou": float(np.nanmean(iou[:len(CAMVID_CLASSES)]) * 100),
            "pixel_acc": float(tp.sum() / matrix.sum() * 100),
            "iou": {name: round(float(v) * 100, 1) for name, v in zip(CAMVID_CLASSES, iou)}}


def cpu_seconds() -> float:
    times = os.times()
    return times.user + times.system


def run_stage(frames: list[Path], config: dict, threads: int, to_camvid: np.ndarray,
              source: LabelSource | None = None) -> tuple[np.ndarray, float, float]:
    """Confusion matrix over all frames, wall and CPU seconds per image, through segment_images.

    Without ``source`` a fresh one is built, as a job does (its start-up is not timed).
    """
    source = source or label_source(config, threads)
    lut = np.full(256, CAMVID_IGNORE, np.uint8)
    lut[:len(to_camvid)] = to_camvid
    with tempfile.TemporaryDirectory() as out:
        start, cpu_start = time.perf_counter(), cpu_seconds()
        segment_images(frames, Path(out), source)
        seconds = (time.perf_counter() - start) / len(frames)
        cpu = (cpu_seconds() - cpu_start) / len(frames)
        matrix = np.zeros((len(CAMVID_CLASSES) + 1,) * 2, np.int64)
        for frame in frames:
            labels = cv2.imread(str(Path(out) / "labels" / f"{frame.stem}.png"), cv2.IMREAD_UNCHANGED)
            gt = cv2.imread(str(CAMVID / "labels" / frame.name), cv2.IMREAD_UNCHANGED)
            matrix += confusion(gt, lut[labels], len(CAMVID_CLASSES) + 1)
    return matrix, seconds, cpu


def bare_loop_seconds(frames: list[Path], segmenter) -> tuple[float, float]:
    """Wall and CPU seconds per image of session.run alone on images already resized to the
    network input, fetching the same outputs as the stage."""
    entry = segmenter.entry
    batch = [np.ascontiguousarray(resize_image(cv2.imread(str(f))[:, :, ::-1], entry.input_size))[None]
             for f in frames]
    outputs = [entry.scores_output, entry.ids_output]
    start, cpu_start = time.perf_counter(), cpu_seconds()
    for tensor in batch:
        segmenter.session.run(outputs, {entry.input_name: tensor})
    return (time.perf_counter() - start) / len(frames), (cpu_seconds() - cpu_start) / len(frames)


def job_start_up_seconds(frame: Path, config: dict, threads: int) -> tuple[LabelSource, float]:
    """A job's one-time cost before its steady state: model check and load, first inference."""
    start = time.perf_counter()
    source = label_source(config, threads)
    source.start(frame, read_image_rgb(frame))()
    return source, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=0, help="use the first N frames (0: all 101)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--rounds", type=int, default=3, help="alternating timing/throughput rounds")
    parser.add_argument("--timing-frames", type=int, default=20, help="frames per timing round")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), help="names from VARIANTS")
    args = parser.parse_args()
    if not CAMVID.is_dir():
        sys.exit(f"{CAMVID} not found: the benchmark needs ../shared beside the project root")
    frames = sorted((CAMVID / "images").glob("*.png"))[:args.frames or None]
    results: dict = {"frames": len(frames), "threads": args.threads, "strategies": {}}

    default = SegmentationConfig.from_mapping({})
    print(f"CamVid 0016E5, {len(frames)} frames, {args.threads} threads; stage default: strategy="
          f"{default.strategy} scales={list(default.scales)} flip={default.flip} upsample={default.upsample}")
    header = f"{'variant':28s} {'mIoU':>5s} {'acc':>5s} " + " ".join(f"{c[:6]:>6s}" for c in CAMVID_CLASSES)
    print("\n(1) Cityscapes preset -> CamVid, per-class IoU\n" + header)
    for name in args.variants:
        matrix, _, _ = run_stage(frames, VARIANTS[name], args.threads, CITYSCAPES_TO_CAMVID)
        row = scores(matrix) | {"config": VARIANTS[name]}
        results["strategies"][name] = row
        print(f"{name:28s} {row['miou']:5.1f} {row['pixel_acc']:5.1f} "
              + " ".join(f"{v:6.1f}" for v in row["iou"].values()), flush=True)

    # Time per image: alternate the variants over a subset, keep each one's best round
    # (the machine is shared, so a single pass mostly measures the neighbours).
    timing_frames = frames[:args.timing_frames]
    best = {name: float("inf") for name in args.variants}
    for _ in range(args.rounds):
        for name in args.variants:
            best[name] = min(best[name], run_stage(timing_frames, VARIANTS[name], args.threads,
                                                   CITYSCAPES_TO_CAMVID)[1])
    anchor = best.get("stretch (anchor: nearest)", min(best.values()))
    print(f"\ntime per image (best of {args.rounds} alternating rounds on {len(timing_frames)} frames, "
          f"read + infer + write)\n{'variant':28s} {'mIoU':>5s} {'s/img':>6s} {'x plain':>7s}")
    for name in args.variants:
        row = results["strategies"][name]
        row |= {"seconds_per_image": best[name], "x_plain_time": best[name] / anchor}
        print(f"{name:28s} {row['miou']:5.1f} {best[name]:6.3f} {best[name] / anchor:6.2f}x")

    from semval.semantics.presets import PRESETS
    ade_lut = np.full(len(PRESETS["ade20k"].classes), CAMVID_IGNORE, np.uint8)
    for class_name, camvid_id in ADE20K_TO_CAMVID_BY_NAME.items():
        ade_lut[PRESETS["ade20k"].classes.index(class_name)] = camvid_id
    print("\n(2) ADE20K preset -> CamVid (mIoU over the classes it can express)\n" + header)
    results["ade20k"] = {}
    for name in ("stretch", "tile"):
        matrix, _, _ = run_stage(frames, {"model": "ade20k", **VARIANTS[name]}, args.threads, ade_lut)
        row = scores(matrix, present_only=True)
        results["ade20k"][name] = row
        print(f"{'ade20k ' + name:28s} {row['miou']:5.1f} {row['pixel_acc']:5.1f} "
              + " ".join(f"{v:6.1f}" for v in row["iou"].values()), flush=True)

    # Steady state, as inside a job: one warm session serves both loops. Alternate the two
    # loops on chunks of frames and compare each pair, since only runs close in time see
    # the same load on a shared machine. CPU seconds per image are printed too: both loops
    # keep the two cores busy, so their CPU ratio is the load-independent view of the overhead.
    anchor_config = VARIANTS["stretch (anchor: nearest)"]
    source, start_up = job_start_up_seconds(frames[0], anchor_config, args.threads)
    chunks = [frames[i:i + args.timing_frames] for i in range(0, len(frames), args.timing_frames)]
    bare_rounds, stage_rounds, bare_cpu, stage_cpu = [], [], [], []
    for _ in range(args.rounds):
        for chunk in chunks:
            wall, cpu = bare_loop_seconds(chunk, source.segmenter)
            bare_rounds.append(wall)
            bare_cpu.append(cpu)
            _, wall, cpu = run_stage(chunk, anchor_config, args.threads, CITYSCAPES_TO_CAMVID, source)
            stage_rounds.append(wall)
            stage_cpu.append(cpu)
    paired = np.array(bare_rounds) / np.array(stage_rounds)
    bare, stage = min(bare_rounds), min(stage_rounds)
    cpu_ratio = float(np.median(bare_cpu) / np.median(stage_cpu))
    results["throughput"] = {"bare_images_per_s": 1 / bare, "stage_images_per_s": 1 / stage,
                             "ratio_of_best": bare / stage, "ratio_median_paired": float(np.median(paired)),
                             "bare_cpu_ms_per_image": float(np.median(bare_cpu) * 1000),
                             "stage_cpu_ms_per_image": float(np.median(stage_cpu) * 1000),
                             "cpu_ratio": cpu_ratio, "job_start_up_s": start_up,
                             "bare_rounds_s": bare_rounds, "stage_rounds_s": stage_rounds}
    print(f"\n(3) throughput (stretch, one pass, warm session; {len(paired)} alternating rounds of "
          f"{args.timing_frames} frames)\n"
          f"bare session.run {1 / bare:.2f} img/s, stage {1 / stage:.2f} img/s (read, infer, write 3 files): "
          f"ratio of best rounds {bare / stage:.2f}, median paired ratio {np.median(paired):.2f}\n"
          f"CPU per image: bare {np.median(bare_cpu) * 1000:.0f} ms, stage {np.median(stage_cpu) * 1000:.0f} ms "
          f"(ratio {cpu_ratio:.2f}); a job's start-up (model check, load, first image) {start_up:.2f} s")

    out = ROOT / "bench" / "out"
    out.mkdir(parents=True, exist_ok=True)
    (out / "segmentation.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {out / 'segmentation.json'}")


if __name__ == "__main__":
    main()
