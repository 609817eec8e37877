"""The order-free evidence of the true poses against the runs': would any verdict that works
from the matches alone prefer the truth to a fold?

For each case folder of ``bench/fold_study.py --work DIR`` (its scene with ``gt_sparse``, its
``database.db`` and its runs), the true poses are put on the run model with the most
registered images (same database ids and cameras, GT intrinsics) and points are triangulated
from the database's verified matches with the poses held fixed. That model, each raw run and
each repaired run are then judged by the pair tests (semval.registration.pairs: strong pairs
contradicted, and their inliers) and the conflicting views (semval.registration.order_free).
Where the truth contradicts more than a fold does, the matches favour the fold, and only
evidence beside them (capture order) can choose the truth. Prints a table, writes JSON.

Usage: .venv/bin/python bench/truth_evidence.py CASE [CASE ...] [--out bench/out/truth_evidence.json]
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pycolmap

from semval.evaluation.cameras import camera_errors
from semval.evaluation.options import EvaluationOptions
from semval.registration.order_free import overlap_table
from semval.registration.pairs import gather_evidence
from semval.registration.verdict import RegistrationOptions
from semval.sfm.mapping import load_model

OPTIONS = RegistrationOptions.from_config()
THRESHOLD = EvaluationOptions.from_config().threshold_fraction


def true_model(case: Path, runs: dict[str, pycolmap.Reconstruction]) -> pycolmap.Reconstruction:
    """The true poses and intrinsics on the run model with the most registered images, points
    triangulated from the database's matches (COLMAP writes to the database it opens: a copy)."""
    truth = pycolmap.Reconstruction(str(case / "scene" / "gt_sparse"))
    true_images = {image.name: image for image in truth.images.values()}
    base = max(runs.values(), key=lambda rec: rec.num_reg_images())
    model = pycolmap.Reconstruction(base)
    for image in model.images.values():
        true = true_images[image.name]
        model.frame(image.frame_id).rig_from_world = true.cam_from_world()
        true_camera, camera = truth.cameras[true.camera_id], model.cameras[image.camera_id]
        params = np.zeros(len(camera.params))  # distortion 0: the renderer's pinhole
        params[list(camera.focal_length_idxs())] = true_camera.mean_focal_length()
        params[list(camera.principal_point_idxs())] = true_camera.principal_point_x, true_camera.principal_point_y
        camera.params = params
    with tempfile.TemporaryDirectory() as scratch:
        database = Path(scratch) / "database.db"
        shutil.copyfile(case / "database.db", database)
        return pycolmap.triangulate_points(model, str(database), str(case / "scene" / "images"), scratch)


def evidence(case: Path, rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction) -> dict:
    ev = gather_evidence(case / "database.db", rec, OPTIONS)
    strong = ev.table[ev.table["inliers"] >= OPTIONS.min_inliers]
    contradicted = strong[strong["contradicted"]]
    return {"registered": int(rec.num_reg_images()), "points": int(rec.num_points3D()),
            "strong_pairs": len(strong), "contradicted_pairs": len(contradicted),
            "contradicted_inliers": int(contradicted["inliers"].sum()),
            "strong_inliers": int(strong["inliers"].sum()),
            "conflicting_views": int(overlap_table(ev.poses, ev.points, OPTIONS)["conflicting"].sum()),
            "gt_within": round(camera_errors(rec, gt, THRESHOLD)[1]["fraction_within"], 2)}


def study(case: Path) -> list[dict]:
    """The truth's row and every run's (raw and repaired) of one case folder."""
    gt = pycolmap.Reconstruction(str(case / "scene" / "gt_sparse"))
    runs = {run.name: rec for run in sorted(case.glob("*-*"))
            if (run / "sparse").is_dir() and (rec := load_model(run / "sparse")) is not None}
    raw = {name: rec for name, rec in runs.items() if not name.endswith("-repaired")}
    models = {"truth": true_model(case, raw), **runs}
    return [{"case": case.name, "model": name, **evidence(case, rec, gt)} for name, rec in models.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("cases", type=Path, nargs="+", help="case folders of fold_study.py --work")
    parser.add_argument("--out", type=Path, default=Path("bench/out/truth_evidence.json"))
    args = parser.parse_args()
    rows = []
    print(f"{'case':34s} {'model':24s} {'reg':>4s} {'strong':>6s} {'contra':>6s} {'inliers':>8s} {'conflict':>8s} {'within':>6s}")
    for case in args.cases:
        for row in study(case):
            rows.append(row)
            print(f"{row['case']:34s} {row['model']:24s} {row['registered']:4d} {row['strong_pairs']:6d} "
                  f"{row['contradicted_pairs']:6d} {row['contradicted_inliers']:8d} {row['conflicting_views']:8d} "
                  f"{row['gt_within']:6.2f}", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
