"""How COLMAP folds the synthetic square (or street: --layout street), and what the
registration verdict and the repair make of it: per layout (distinct facades, all copied, one pair copied), number of
distinguishing objects, mapper and seed, the raw run's camera-centre errors, the verdict's
precision and recall against GT (an even split scores the better tied reference), and the
repaired run's. Prints a table (the README's fold figures come from here).

Usage: .venv/bin/python bench/fold_study.py [--images 36] [--objects 0 2 4] [--pair-objects 0] [--seeds 0 1]
       [--layout square|street] [--size M] [--unordered] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from contextlib import nullcontext
from dataclasses import replace
from pathlib import Path

import pycolmap

from semval.evaluation.cameras import camera_errors
from semval.evaluation.options import EvaluationOptions
from semval.registration.files import CaptureOrderFiles, RepairFiles
from semval.registration.order import CaptureOrder, capture_order_stage
from semval.registration.refine import RepairOptions
from semval.registration.repair import repair_stage
from semval.registration.scores import gt_scores
from semval.registration.verdict import (
    RegistrationOptions,
    add_repair_moves,
    judge,
    order_options,
    reference_images,
    write_verdict,
)
from semval.runs import repaired_run
from semval.sfm.features import FeatureOptions, build_database
from semval.sfm.mapping import MappingOptions, load_model, read_run_result, reconstruct, write_run_result
from semval.synthetic.render import camera_prior, image_names, render_scene
from semval.synthetic.scene import SyntheticOptions

THRESHOLD = EvaluationOptions.from_config().threshold_fraction
REGISTRATION = RegistrationOptions.from_config()
REFINE = RepairOptions.from_config()
SENSITIVITY = False
# Each registration threshold at half and double its default (or a plausible range).
VARIANTS = {"min_agree": [0.3, 0.7], "min_inliers": [15, 60], "epipolar_px": [2.0, 8.0],
            "sequence_window": [2, 5], "group_rotation_deg": [5.0, 20.0], "group_tolerance": [0.05, 0.2]}


def sensitivity(db: Path, rec, gt) -> dict:
    """(tp, fp, fn) of the verdict under each variant of one registration threshold."""
    out = {}
    for key, values in VARIANTS.items():
        for value in values:
            scores = gt_scores(judge(db, rec, replace(REGISTRATION, **{key: value}), gt=gt,
                                     threshold_fraction=THRESHOLD).images)
            out[f"{key}={value}"] = (scores.get("tp", 0), scores.get("fp", 0), scores.get("fn", 0))
    return out


def moved_scores(img, raw, repaired, gt) -> tuple[int, int, int]:
    """tp, fp, fn of the images the repair moved (the repaired run's ``moved_by_repair``)
    against the images GT places off when the raw run is aligned to GT on the verdict's
    reference group, the frame the repair moves the others in (no tie of an even split)."""
    moved = add_repair_moves(img, raw, repaired, img, THRESHOLD).set_index("image_name").moved_by_repair
    per, summary = camera_errors(raw, gt, THRESHOLD, anchor=reference_images(img))
    off = per.set_index("image_name").centre_error.reindex(moved.index) > summary["threshold"]
    registered = img.set_index("image_name").registered.reindex(moved.index)
    moved, off = moved[registered], off[registered]
    return int((moved & off).sum()), int((moved & ~off).sum()), int((~moved & off).sum())


def judge_and_repair(db: Path, images: Path, run: Path, gt: pycolmap.Reconstruction, threads: int) -> dict:
    """The workflow's registration and repair stages on one mapped run (``run/sparse``)."""
    rec = load_model(run / "sparse")
    start = time.perf_counter()
    order = run / "capture_order.json"
    capture_order_stage(CaptureOrderFiles(scene=run.name, source="synthetic", matching="exhaustive", order="auto",
                                          database=db, images=images, output=order), order_options(REGISTRATION))
    verdict = judge(db, rec, REGISTRATION, gt=gt, threshold_fraction=THRESHOLD, order=CaptureOrder.read(order))
    verdict_seconds = time.perf_counter() - start
    files = [run / "registration.parquet", run / "pairs.parquet", run / "registration.json"]
    write_verdict(verdict, *files)
    repaired = run.with_name(repaired_run(run.name))
    shutil.rmtree(repaired, ignore_errors=True)
    start = time.perf_counter()
    result = repair_stage(RepairFiles.in_folders(run, repaired, tuple(files), db, images, order, threads), REGISTRATION,
                          MappingOptions.from_config(), REFINE)
    repair_seconds = time.perf_counter() - start
    registered = verdict.images[verdict.images.registered]
    scores = gt_scores(verdict.images)
    fixed = load_model(repaired / "sparse")
    summary = camera_errors(fixed, gt, THRESHOLD)[1] if fixed is not None else {}
    moved = moved_scores(verdict.images, rec, fixed, gt) if fixed is not None else (0, 0, 0)
    return {"groups": len(verdict.groups), "gt_misregistered": scores.get("gt_misregistered"),
            "suspected": int(registered.misregistered.sum()), "verdict_precision": scores.get("precision"),
            "verdict_recall": scores.get("recall"), "verdict_seconds": round(verdict_seconds, 2),
            "repaired_registered": result.registered_images,
            "repaired_median_centre_error_m": summary.get("median_centre_error"),
            "repaired_max_centre_error_m": summary.get("max_centre_error"),
            "repaired_fraction_within": summary.get("fraction_within"),
            "repair_seconds": round(repair_seconds, 1), "repair_decision": result.repair_decision,
            "repair_path": result.repair_path,
            "order": verdict.order,
            "tp_fp_fn": (scores.get("tp", 0), scores.get("fp", 0), scores.get("fn", 0)),
            "moved_tp_fp_fn": moved,
            "sensitivity": sensitivity(db, rec, gt) if SENSITIVITY else {}}


def study(images: int, objects: list[int], pair_objects: list[int], seeds: list[int], mappers: list[str],
          threads: int, width: int, height: int, unordered: bool = False, layout: str = "square",
          size: float | None = None, keep: Path | None = None, work: Path | None = None) -> list[dict]:
    """``keep``: a folder to copy each case into (scene, database, runs) whose repaired run
    places fewer than 0.95 of the cameras, for study (global mapping differs between sessions).
    ``work``: a folder where every case's scene, database and raw runs are kept and reused, so a
    change of the verdict or the repair is measured again without rendering and mapping."""
    rows = []
    cases = [(False, 0)] + [(True, k) for k in objects] + [("pair", k) for k in pair_objects]
    for duplicate, k in cases:
        opts = SyntheticOptions.from_config({"num_images": images, "duplicate_facades": duplicate,
                                             "distinguishing_objects": k, "width": width, "height": height,
                                             "unordered": unordered, "layout": layout,
                                             **({"size": size} if size else {})})
        case_name = f"{layout}-{size or 'default'}-{'unordered' if unordered else 'ordered'}-{duplicate}-{k}"
        with tempfile.TemporaryDirectory() if work is None else nullcontext(work / case_name) as folder:
            tmp = Path(folder)
            scene = tmp / "scene"
            db = tmp / "database.db"
            if not db.exists():
                shutil.rmtree(tmp, ignore_errors=True)
                render_scene(opts, scene)
                build_database(scene / "images", image_names(opts), tmp / "database.partial.db",
                               FeatureOptions.from_scene({"synthetic": {}, "max_image_size": max(width, height),
                                                          "camera_params": camera_prior(opts, "SIMPLE_RADIAL")}),
                               threads)
                (tmp / "database.partial.db").rename(db)
            gt = pycolmap.Reconstruction(str(scene / "gt_sparse"))
            for mapper in mappers:
                for seed in seeds:
                    run = tmp / f"{mapper}-{seed}"
                    t0 = time.perf_counter()
                    if (run / "reconstruction.json").exists():
                        result = read_run_result(run / "reconstruction.json")
                    else:
                        shutil.rmtree(run, ignore_errors=True)
                        result = reconstruct(db, scene / "images", run / "sparse", mapper, seed, threads)
                        write_run_result(result, run / "reconstruction.json")
                    rec = load_model(run / "sparse")
                    summary = camera_errors(rec, gt, THRESHOLD)[1] if rec is not None else {}
                    row = {"layout": layout, "unordered": unordered, "duplicate_facades": duplicate, "distinguishing_objects": k,
                           "mapper": mapper, "seed": seed, "status": result.status,
                           "registered": result.registered_images, "images": images,
                           "median_centre_error_m": summary.get("median_centre_error"),
                           "max_centre_error_m": summary.get("max_centre_error"),
                           "fraction_within": summary.get("fraction_within"),
                           "seconds": result.seconds if work is not None else round(time.perf_counter() - t0, 1),
                           **judge_and_repair(db, scene / "images", run, gt, threads)}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    if keep is not None and (row["repaired_fraction_within"] or 0) < 0.95:
                        case = keep / f"{layout}-{duplicate}-{k}-{mapper}-{seed}"
                        shutil.rmtree(case, ignore_errors=True)
                        shutil.copytree(tmp, case, dirs_exist_ok=True)
    return rows


def main() -> None:
    global REGISTRATION, REFINE
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--images", type=int, default=36)
    parser.add_argument("--objects", type=int, nargs="+", default=[0, 1, 2, 4])
    parser.add_argument("--pair-objects", type=int, nargs="*", default=[0, 2],
                        help="distinguishing objects of the half-symmetric layout (duplicate_facades: pair)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--mappers", nargs="+", default=["incremental", "global"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--out", type=Path, default=Path("bench/out/fold_study.json"))
    parser.add_argument("--keep", type=Path, help="copy cases whose repaired run is under 0.95 within here")
    parser.add_argument("--remap", action="store_true",
                        help="repair by re-mapping only, without trying the refinement first (repair.refine false)")
    parser.add_argument("--order-free", action=argparse.BooleanOptionalAction, default=REGISTRATION.order_free,
                        help="judge runs without capture order on the spanning forest (registration.order_free, on by "
                             "default; --no-order-free: one group)")
    parser.add_argument("--unordered", action="store_true",
                        help="name the photos in a seeded shuffle (synthetic.unordered): a collection without capture order")
    parser.add_argument("--layout", choices=["square", "street"], default="square",
                        help="street: a row of houses walked sideways (synthetic.layout)")
    parser.add_argument("--size", type=float, default=None, help="the square's side or the street's length (m)")
    parser.add_argument("--work", type=Path,
                        help="keep every case's scene, database and raw runs here and reuse them (re-judge without re-mapping)")
    parser.add_argument("--sensitivity", action="store_true",
                        help="also re-judge every raw run with each registration threshold varied")
    args = parser.parse_args()
    REGISTRATION = replace(REGISTRATION, order_free=args.order_free)
    REFINE = replace(REFINE, refine=not args.remap)
    global SENSITIVITY
    SENSITIVITY = args.sensitivity
    rows = study(args.images, args.objects, args.pair_objects, args.seeds, args.mappers, args.threads,
                 args.width, args.height, args.unordered, args.layout, args.size, args.keep, args.work)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))
    print(f"\n{'facades':>10} {'objects':>7} {'mapper':>11} {'seed':>4} {'reg':>7} {'median m':>8} {'max m':>8} "
          f"{'within':>6} | {'GT off':>6} {'called':>6} {'P':>5} {'R':>5} {'verdict s':>9} | {'repaired':>8} "
          f"{'median m':>8} {'max m':>8} {'within':>6}")
    layout = {False: "distinct", True: "duplicate", "pair": "pair"}
    for r in rows:
        nan = float("nan")
        print(f"{layout[r['duplicate_facades']]:>10} {r['distinguishing_objects']:>7} {r['mapper']:>11} {r['seed']:>4} "
              f"{r['registered']:>3}/{r['images']:<3} {(r['median_centre_error_m'] or nan):>8.2f} "
              f"{(r['max_centre_error_m'] or nan):>8.2f} {(r['fraction_within'] or 0):>6.2f} | "
              f"{r['gt_misregistered'] or 0:>6} {r['suspected']:>6} {(r['verdict_precision'] or nan):>5.2f} "
              f"{(r['verdict_recall'] or nan):>5.2f} {r['verdict_seconds']:>9.2f} | "
              f"{r['repaired_registered']:>3}/{r['images']:<4} {(r['repaired_median_centre_error_m'] or nan):>8.3f} "
              f"{(r['repaired_max_centre_error_m'] or nan):>8.2f} {(r['repaired_fraction_within'] or 0):>6.2f}")


    def pooled(triples) -> str:
        tp, fp, fn = (sum(x[i] for x in triples) for i in range(3))
        return f"tp {tp:>4} fp {fp:>3} fn {fn:>3}  precision {tp / max(tp + fp, 1):.3f}  recall {tp / max(tp + fn, 1):.3f}"

    print(f"\npooled verdict over {len(rows)} runs: {pooled([r['tp_fp_fn'] for r in rows])}")
    print(f"moved by the repair (GT aligned on the verdict's reference group): "
          f"{pooled([r['moved_tp_fp_fn'] for r in rows])}")
    folded = [r for r in rows if (r["gt_misregistered"] or 0) > 0]
    print(f"repaired runs within 0.95: {sum((r['repaired_fraction_within'] or 0) >= 0.95 for r in rows)} of "
          f"{len(rows)} ({sum((r['repaired_fraction_within'] or 0) >= 0.95 for r in folded)} of {len(folded)} folded)")
    print(f"verdict time / mapping time: at most {max(r['verdict_seconds'] / max(r['seconds'], 1e-9) for r in rows):.3f}")
    if rows and rows[0]["sensitivity"]:
        print("\nsensitivity (pooled over the raw runs):")
        for variant in rows[0]["sensitivity"]:
            print(f"  {variant:<24} {pooled([r['sensitivity'][variant] for r in rows])}")


if __name__ == "__main__":
    main()
