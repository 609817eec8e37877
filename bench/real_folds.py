"""The registration verdict and the repair on real photo sets: those with duplicate structure
(``../shared/data/duplicate-structure``: books, cereal, oats), in capture order and as an
unordered collection (the same photos under shuffled names, their EXIF removed), renamed
(shuffled names, EXIF kept: merged or renamed photos of one camera), as two cameras' folders
merged (two-cameras: the first half of the pass under another camera's EXIF model, its clock
2 hours ahead, named so that the second half comes first), and the
correct real scenes where the verdict must do no harm (Strecha herzjesu-p8 and fountain-p11
with GT cameras, Sceaux castle, every 4th frame of CamVid 0016E5 matched sequentially, and
all its 101 frames: the verdict's cost beside the mapping's at 100 images).

The duplicate-structure sets have no GT cameras; each was taken in one pass, so the known
layout is the capture order itself: a correct model places each photo beside its neighbours
in capture order, a folded one places photos taken far apart in the pass beside each other.
Per run this prints the verdict (order evidence, groups, suspects), the repair's decision
and the images it moved from their raw places, the layout check of the raw and the
repaired model (:func:`layout`), with GT the share of cameras within 5% of the GT
camera extent, and for a run repaired with capture order, both models judged on the scene's
database as if it had none (``repaired_without_order``: does the evidence a verdict without
capture order has prefer the repair the capture order made, by the repair's own measure?).

Databases and raw models are cached in ``--work`` (default ``/tmp/semval-real-folds``), so
rerunning after a change of the verdict re-judges without re-mapping; ``--fresh`` remaps.

Usage: .venv/bin/python bench/real_folds.py [--sets books cereal oats] [--modes ordered unordered renamed two-cameras]
"""

from __future__ import annotations

import argparse
import io
import json
import shutil
import time
from dataclasses import asdict, replace
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap

from semval.evaluation.cameras import camera_errors
from semval.evaluation.ground_truth import load_ground_truth
from semval.registration.files import CaptureOrderFiles, RepairFiles
from semval.registration.order import CaptureOrder, capture_order_stage
from semval.registration.refine import RepairOptions
from semval.registration.repair import RunEvidence, repair_stage, repair_verdict
from semval.registration.verdict import RegistrationOptions, Verdict, add_repair_moves, judge, order_options, write_verdict
from semval.runs import repaired_run, run_id
from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.ingest import ingest_folder
from semval.sfm.mapping import MappingOptions, load_model, read_run_result, reconstruct, write_run_result

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
# name -> (image folder under SHARED, scene settings, GT folder or None, every k-th image)
SETS = {
    **{name: (f"duplicate-structure/{name}", {"single_camera": False}, None, 1) for name in ("books", "cereal", "oats")},
    "herzjesu": ("strecha-herzjesu-p8/images", {"camera_model": "PINHOLE"}, "strecha-herzjesu-p8/gt_dense_cameras", 1),
    "fountain": ("strecha-fountain-p11/images", {"camera_model": "PINHOLE"}, "strecha-fountain-p11/gt_dense_cameras", 1),
    "sceaux": ("sceaux-castle/images", {}, None, 1),
    "camvid": ("camvid-0016E5/images", {"max_image_size": 480, "matching": "sequential"}, None, 4),
    "camvid101": ("camvid-0016E5/images", {"max_image_size": 480, "matching": "sequential"}, None, 1),
}
THRESHOLD = 0.05
REGISTRATION = RegistrationOptions.from_config()
REFINE = RepairOptions.from_config()
SHUFFLE_SEED = 7


def strip_exif(data: bytes) -> bytes:
    """A JPEG's bytes without its APP1 (EXIF, XMP) segments: no capture time, same pixels."""
    out, k = bytearray(data[:2]), 2
    while k + 4 <= len(data) and data[k] == 0xFF:
        marker, length = data[k + 1], int.from_bytes(data[k + 2:k + 4], "big")
        if marker == 0xDA:  # start of scan: the rest is image data
            break
        if marker != 0xE1:
            out += data[k:k + 2 + length]
        k += 2 + length
    return bytes(out + data[k:])


def other_camera(data: bytes, hours: float) -> bytes:
    """A JPEG's bytes as another camera of the same model line took them: its EXIF Model's last
    letter changed and its times (DateTime, DateTimeOriginal, DateTimeDigitized) ``hours``
    later, each string rewritten in place at its length, so the pixels stay byte for byte."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        exif = image.getexif()
        model = str(exif[0x0110]).rstrip("\x00")
        stamps = {str(v).rstrip("\x00") for v in (exif.get(0x0132), *(exif.get_ifd(0x8769).get(t) for t in (0x9003, 0x9004)))
                  if v}
    header = data[:65536]
    header = header.replace(model.encode(), (model[:-1] + ("Y" if model[-1] != "Y" else "Z")).encode(), 1)
    for stamp in stamps:
        later = datetime.strptime(stamp, "%Y:%m:%d %H:%M:%S") + timedelta(hours=hours)
        header = header.replace(stamp.encode(), later.strftime("%Y:%m:%d %H:%M:%S").encode())
    return header + data[65536:]


def source_name(mode: str, k: int, count: int, suffix: str) -> str:
    """Capture index ``k``'s file name in ``mode``: shuffled names (unordered, renamed), or two
    cameras' folders merged (two-cameras: the first half of the pass named B-..., the second
    A-..., so that name order lists the second camera first)."""
    if mode == "two-cameras":
        return f"B-{k:03d}{suffix}" if k < count // 2 else f"A-{k:03d}{suffix}"
    return f"photo-{np.random.default_rng(SHUFFLE_SEED).permutation(count)[k]:03d}{suffix}"


def prepare_images(name: str, mode: str, work: Path) -> tuple[Path, dict[str, int]]:
    """The set's images as the workflow ingests them, and each ingested name's capture index."""
    folder, _, _, step = SETS[name]
    files = sorted(p for p in (SHARED / folder).iterdir() if p.suffix.lower() in (".jpg", ".png"))[::step]
    source = work / f"{name}-{mode}" / "source"
    if not source.exists():
        source.mkdir(parents=True)
        for k, f in enumerate(files):
            if mode == "ordered":
                (source / f.name).symlink_to(f)
                continue
            data = f.read_bytes()
            if mode == "unordered":
                data = strip_exif(data)
            elif mode == "two-cameras" and k < len(files) // 2:
                data = other_camera(data, hours=2)  # its clock ahead: its photos come last in time order too
            (source / source_name(mode, k, len(files), f.suffix)).write_bytes(data)
    if mode != "ordered":
        index = {source_name(mode, k, len(files), f.suffix): k for k, f in enumerate(files)}
    else:
        index = {f.name: k for k, f in enumerate(files)}
    images = work / f"{name}-{mode}" / "images"
    if not images.exists():
        ingest_folder(source, images, single_camera=SETS[name][1].get("single_camera", True))
    return images, index


def layout(rec: pycolmap.Reconstruction | None, index: dict[str, int], window: int = 3) -> dict:
    """The one-pass layout check: ``order_rho``, the Spearman correlation of capture-index
    distance and camera distance over all pairs of registered photos (a pass that does not
    come back: near 1 when the model lays the photos out in capture order, low when a fold
    puts photos from both ends of the pass together); ``shortcuts``, photos whose nearest
    camera in the model was taken more than ``window`` photos before or after it."""
    if rec is None or rec.num_reg_images() < 3:
        return {"registered": 0 if rec is None else rec.num_reg_images(), "order_rho": np.nan, "shortcuts": np.nan}
    names = sorted((rec.image(i).name for i in rec.reg_image_ids()), key=index.get)
    centres = {rec.image(i).name: np.asarray(rec.image(i).projection_center()) for i in rec.reg_image_ids()}
    c = np.stack([centres[n] for n in names])
    k = np.array([index[n] for n in names])
    d = np.linalg.norm(c[:, None] - c[None], axis=2)
    upper = np.triu_indices(len(names), 1)
    rho = pd.Series(np.abs(k[:, None] - k[None])[upper]).rank().corr(pd.Series(d[upper]).rank())
    np.fill_diagonal(d, np.inf)
    nearest = k[np.argmin(d, axis=1)]
    return {"registered": len(names), "order_rho": round(float(rho), 3),
            "shortcuts": int((np.abs(nearest - k) > window).sum())}


def mapped_run(name: str, mode: str, mapper: str, seed: int, work: Path, fresh: bool) -> dict:
    base = work / f"{name}-{mode}"
    images, index = prepare_images(name, mode, work)
    db = base / "database.db"
    settings = SETS[name][1]
    if fresh or not db.exists():
        opts = FeatureOptions.from_scene({"images": str(images), **settings})
        build_database(images, sorted(p.name for p in images.iterdir()), db, opts, 2)
    run = base / f"{mapper}-seed{seed}"
    if fresh or not (run / "reconstruction.json").exists():
        shutil.rmtree(run, ignore_errors=True)
        result = reconstruct(db, images, run / "sparse", mapper, seed, 1)
        write_run_result(result, run / "reconstruction.json")
    rec = load_model(run / "sparse")
    order = run / "capture_order.json"
    capture_order_stage(CaptureOrderFiles(scene=name, source="images", matching=settings.get("matching", "exhaustive"),
                                          order="auto", database=db, images=images, output=order),
                        order_options(REGISTRATION))
    started = time.perf_counter()
    verdict = judge(db, rec, REGISTRATION, order=CaptureOrder.read(order))
    seconds = time.perf_counter() - started
    free, free_seconds = None, 0.0
    if REGISTRATION.order_free:  # the order-free verdict's cost on the same model, whatever its order
        free, free_seconds = verdict, seconds  # a run without capture order was judged so already
        if verdict.ordered:
            started = time.perf_counter()
            free = judge(db, rec, REGISTRATION, order=CaptureOrder("none"))
            free_seconds = time.perf_counter() - started
    files = [run / "registration.parquet", run / "registration_pairs.parquet", run / "registration.json"]
    write_verdict(verdict, *files)
    repaired = base / repaired_run(run_id(mapper, seed))
    shutil.rmtree(repaired, ignore_errors=True)
    outcome = repair_stage(RepairFiles.in_folders(run, repaired, tuple(files), db, images, order, 1), REGISTRATION,
                           MappingOptions.from_config(), REFINE)
    suspects = verdict.images[verdict.images["misregistered"]]["image_name"].map(index).sort_values().tolist()
    fixed = load_model(repaired / "sparse")
    moves = add_repair_moves(verdict.images, rec, fixed, verdict.images, THRESHOLD)
    moved = moves[moves["moved_by_repair"]]["image_name"].map(index).sort_values().tolist()
    without_order = (order_free_evidence(db, free, fixed) if verdict.ordered and outcome.repair_decision == "kept"
                     else None)
    gt = load_ground_truth(SHARED / SETS[name][2]) if SETS[name][2] and mode == "ordered" else None
    within = {k: camera_errors(model, gt, THRESHOLD)[1]["fraction_within"] if gt is not None and model is not None
              else None for k, model in (("raw", rec), ("repaired", fixed))}
    return {"set": name, "mode": mode, "run": f"{mapper}-seed{seed}", "order": verdict.order,
            "groups": len(verdict.groups), "suspected": len(suspects), "suspected_capture_index": suspects,
            "verdict_s": round(seconds, 2), "mapping_s": read_run_result(run / "reconstruction.json").seconds,
            "order_free_verdict_s": round(free_seconds, 2) if free is not None else None,
            "order_free_suspected": int(free.images["misregistered"].sum()) if free is not None else None,
            "raw": layout(rec, index), "repair_decision": outcome.repair_decision, "repair_path": outcome.repair_path,
            "repair": outcome.repair,
            "moved_by_repair_capture_index": moved, "repaired": layout(fixed, index),
            "gt_within_raw": within["raw"], "gt_within_repaired": within["repaired"],
            "repaired_without_order": without_order}


def order_free_evidence(db: Path, free: Verdict, fixed: pycolmap.Reconstruction) -> dict:
    """The raw model (``free``: its verdict without capture order) and the repair made with
    capture order, both judged on the scene's database as if it had none: the evidence a
    verdict without capture order has (trusted images, contradicted inliers, conflicting
    views), and whether by the repair's measure (:func:`repair_verdict`) that evidence prefers
    the repair."""
    raw = RunEvidence.of_verdict(free)
    repaired = RunEvidence.of(db, fixed, REGISTRATION, CaptureOrder("none"))
    why = repair_verdict(raw, repaired)
    return {"raw": asdict(raw) | {"trusted": raw.trusted}, "repaired": asdict(repaired) | {"trusted": repaired.trusted},
            "kept": not why, "why": why}


def main() -> None:
    global REGISTRATION, REFINE
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS))
    parser.add_argument("--modes", nargs="+", default=["ordered", "unordered", "renamed", "two-cameras"],
                        choices=["ordered", "unordered", "renamed", "two-cameras"])
    parser.add_argument("--mappers", nargs="+", default=["incremental", "global"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0])
    parser.add_argument("--work", type=Path, default=Path("/tmp/semval-real-folds"))
    parser.add_argument("--fresh", action="store_true")
    parser.add_argument("--remap", action="store_true",
                        help="repair by re-mapping only, without trying the refinement first (repair.refine false)")
    parser.add_argument("--order-free", action=argparse.BooleanOptionalAction, default=REGISTRATION.order_free,
                        help="judge runs without capture order on the spanning forest (registration.order_free, on by "
                             "default; --no-order-free: one group); "
                             "every run is also judged as if it had no capture order (order_free_verdict_s)")
    args = parser.parse_args()
    REGISTRATION = replace(REGISTRATION, order_free=args.order_free)
    REFINE = replace(REFINE, refine=not args.remap)
    if not SHARED.is_dir():
        raise SystemExit(f"{SHARED}: the shared data sets are not there (../shared beside the project)")
    rows = []
    for name in args.sets:
        for mode in args.modes:
            for mapper in args.mappers:
                for seed in args.seeds:
                    row = mapped_run(name, mode, mapper, seed, args.work, args.fresh)
                    rows.append(row)
                    print(json.dumps(row, default=str), flush=True)


if __name__ == "__main__":
    main()
