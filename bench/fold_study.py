"""How COLMAP folds the synthetic square: camera-centre error vs duplicated facades and
the number of distinguishing objects. Prints a table (the README's fold figures come from here).

Usage: .venv/bin/python bench/fold_study.py [--images 36] [--objects 0 2 4] [--seeds 0 1]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import pycolmap  # noqa: E402

from semval.evaluation.cameras import camera_errors  # noqa: E402
from semval.evaluation.options import EvaluationOptions  # noqa: E402
from semval.sfm.features import FeatureOptions, build_database  # noqa: E402
from semval.sfm.mapping import load_model, reconstruct  # noqa: E402
from semval.synthetic.render import camera_prior, image_names, render_scene  # noqa: E402
from semval.synthetic.scene import SyntheticOptions  # noqa: E402

THRESHOLD = EvaluationOptions.from_config().threshold_fraction


def study(images: int, objects: list[int], seeds: list[int], mappers: list[str], threads: int,
          width: int, height: int) -> list[dict]:
    rows = []
    cases = [(False, 0)] + [(True, k) for k in objects]
    for duplicate, k in cases:
        opts = SyntheticOptions.from_config({"num_images": images, "duplicate_facades": duplicate,
                                             "distinguishing_objects": k, "width": width, "height": height})
        with tempfile.TemporaryDirectory() as tmp:
            scene = Path(tmp) / "scene"
            render_scene(opts, scene)
            db = Path(tmp) / "database.db"
            build_database(scene / "images", image_names(opts), db,
                           FeatureOptions.from_scene({"synthetic": {}, "max_image_size": max(width, height),
                                                      "camera_params": camera_prior(opts, "SIMPLE_RADIAL")}),
                           threads)
            gt = pycolmap.Reconstruction(str(scene / "gt_sparse"))
            for mapper in mappers:
                for seed in seeds:
                    out = Path(tmp) / f"{mapper}-{seed}"
                    t0 = time.perf_counter()
                    result = reconstruct(db, scene / "images", out, mapper, seed, threads)
                    rec = load_model(out)
                    summary = camera_errors(rec, gt, THRESHOLD)[1] if rec is not None else {}
                    row = {"duplicate_facades": duplicate, "distinguishing_objects": k,
                           "mapper": mapper, "seed": seed, "status": result.status,
                           "registered": result.registered_images, "images": images,
                           "median_centre_error_m": summary.get("median_centre_error"),
                           "max_centre_error_m": summary.get("max_centre_error"),
                           "fraction_within": summary.get("fraction_within"),
                           "seconds": round(time.perf_counter() - t0, 1)}
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--images", type=int, default=36)
    parser.add_argument("--objects", type=int, nargs="+", default=[0, 1, 2, 4])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--mappers", nargs="+", default=["incremental", "global"])
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--out", type=Path, default=Path("bench/out/fold_study.json"))
    args = parser.parse_args()
    rows = study(args.images, args.objects, args.seeds, args.mappers, args.threads,
                 args.width, args.height)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=2))
    print(f"\n{'facades':>10} {'objects':>7} {'mapper':>11} {'seed':>4} {'reg':>7} "
          f"{'median err m':>12} {'max err m':>9} {'within 5%':>9}")
    for r in rows:
        print(f"{'duplicate' if r['duplicate_facades'] else 'distinct':>10} {r['distinguishing_objects']:>7} "
              f"{r['mapper']:>11} {r['seed']:>4} {r['registered']:>3}/{r['images']:<3} "
              f"{(r['median_centre_error_m'] or float('nan')):>12.2f} {(r['max_centre_error_m'] or float('nan')):>9.2f} "
              f"{(r['fraction_within'] or 0):>9.2f}")


if __name__ == "__main__":
    main()
