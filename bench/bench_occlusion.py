"""Benchmark and ground-truth check of surfaces, occlusion and semantic reprojection (issue 5).

Three parts, each printed:

1. ``precision``: which surface method to use by default. Points are sampled where the
   synthetic square's ground-truth cameras see its static geometry (random pixels, hit
   points with 2 cm noise, labels of the hit geometry), surfaces are built from the opaque
   ones by each method, and their area-weighted precision (share of surface within d of the
   GT opaque mesh) and coverage are measured. The same on the lead's runs of the square
   (aligned to the GT cameras), when ``results/square`` exists.
2. ``speed``: a Brighton-sized observation table (1,100 images, 340k points, mean track 5.6,
   about 1.9M observations; the track layout of ``bench/bench_validation.py``: each point seen
   by a few images of a 16-image window) in a street canyon: cameras walk down the street,
   points lie on the two facades, the road and trees, and 4 % are planted behind the facades
   (the erroneous points). Prints surface-building time, rays/s of the cast, and the
   occlusion stage (scene building + rays + flags) after surfaces, best of ``--repeats``.
   The occlusion stage needs only the table and the camera centres, so the table is built
   directly with numpy instead of through a pycolmap model (which bench_validation times).
3. ``doppelganger``: on each run in ``results/square/runs`` (read-only), the occlusion and
   reprojection flags against ground truth: a point is GT-erroneous when, after aligning the
   run to the GT cameras (``semval.evaluation.align_to``), it lies farther than ``--gt-distance``
   metres from the GT static mesh.
4. ``tolerance``: ``validation.occlusion_tolerance_fraction`` swept on the finished runs of
   every scene with ground truth in ``--config`` (the synthetic square, the Strecha sets),
   scored as score_run scores the workflow's validators.

    .venv/bin/python bench/bench_occlusion.py
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Collection
from pathlib import Path

import numpy as np
import open3d as o3d
import pandas as pd
import pycolmap

from semval.cameras import CameraCentres, ModelCameras, median_distance
from semval.classes import CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, CITYSCAPES_ID, CITYSCAPES_PALETTE
from semval.evaluation.cameras import align_to
from semval.evaluation.options import EvaluationOptions
from semval.evaluation.scoring import gt_point_errors, precision_recall, run_image_sizes
from semval.scale import box_diagonal
from semval.semantics.outputs import label_loader
from semval.synthetic.render import _rays, camera_intrinsics, camera_path
from semval.synthetic.scene import SyntheticOptions, build_scene
from semval.validation.observations import build_observations
from semval.validation.occlusion import OcclusionOptions, cast_occlusion, occluded_observations
from semval.validation.reprojection import reprojection_check
from semval.validation.stage import ValidationOptions
from semval.validation.surfaces import (
    MeshOptions,
    build_surfaces,
    extract_planes,
    majority_points,
    mesh_surface,
    surface_precision,
)
from semval.validation.validators import group_label_ids

ROOT = Path(__file__).resolve().parents[1]
OPAQUE = group_label_ids(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "opaque")
DYNAMIC_NOT_SKY = [i for i in group_label_ids(CITYSCAPES_CLASSES, CITYSCAPES_GROUPS, "dynamic")
                   if i != CITYSCAPES_ID["sky"]]
METHODS = {
    "planes": lambda xyz, lab, scale: extract_planes(xyz, lab, WORKFLOW.planes(), scale),
    "mesh-alpha": lambda xyz, lab, scale: mesh_surface(xyz, lab, scale, MeshOptions("alpha")),
    "mesh-ball-pivoting": lambda xyz, lab, scale: mesh_surface(xyz, lab, scale, MeshOptions("ball_pivoting")),
}

# The workflow's validation defaults (the schema's), and the seed's occlusion rule: any one
# observation behind a surface at 2% of the median distance.
WORKFLOW = ValidationOptions.from_config()
SEED_RULE = OcclusionOptions(tolerance_fraction=0.02, min_fraction=None, min_support=None)


def opaque_reference(mesh: o3d.geometry.TriangleMesh) -> o3d.geometry.TriangleMesh:
    """The triangles of a GT mesh (coloured by class palette) whose class is opaque."""
    colour = np.round(np.asarray(mesh.vertex_colors) * 255).astype(int)
    opaque_vertex = np.zeros(len(colour), dtype=bool)
    for label in OPAQUE:
        opaque_vertex |= (colour == CITYSCAPES_PALETTE[label].astype(int)).all(axis=1)
    triangles = np.asarray(mesh.triangles)
    keep = opaque_vertex[triangles].all(axis=1)
    return o3d.geometry.TriangleMesh(mesh.vertices, o3d.utility.Vector3iVector(triangles[keep]))


def precision_part(args) -> dict:
    opts = SyntheticOptions.from_config({"duplicate_facades": True})
    scene = build_scene(opts)
    cam = camera_intrinsics(opts)
    rng = np.random.default_rng(0)
    hits, labels, distances = [], [], []
    for rot, centre in camera_path(opts):
        rays = _rays(cam, rot, centre)
        rays = rays[rng.choice(len(rays), args.pixels_per_image, replace=False)]
        answer = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
        t = answer["t_hit"].numpy()
        ok = np.isfinite(t)
        hits.append(rays[ok, :3] + rays[ok, 3:] * t[ok, None])
        labels.append(scene.labels_of_geometry[answer["geometry_ids"].numpy()[ok].astype(np.int64)])
        distances.append(t[ok] * np.linalg.norm(rays[ok, 3:], axis=1))
    xyz = np.vstack(hits).astype(np.float64)
    xyz += rng.normal(0, 0.02, xyz.shape)
    label = np.concatenate(labels).astype(np.uint8)
    scale = float(np.median(np.concatenate(distances)))
    opaque = np.isin(label, OPAQUE)
    reference = opaque_reference(scene.static_mesh)
    print(f"\n== precision: {opaque.sum():,} opaque of {len(xyz):,} GT-visible points (2 cm noise), "
          f"scale (median camera distance) {scale:.2f} m")
    out = {"synthetic": {}, "runs": {}}
    for name, method in METHODS.items():
        start = time.perf_counter()
        surfaces = method(xyz[opaque], label[opaque], scale)
        seconds = time.perf_counter() - start
        figures = {f"precision@{d}": surface_precision(surfaces, reference, d)["precision"]
                   for d in args.precision_distances}
        figures["coverage@0.1"] = surface_precision(surfaces, reference, 0.1)["coverage"]
        figures.update(triangles=len(surfaces.triangles), seconds=seconds)
        out["synthetic"][name] = figures
        print(f"  {name:<20} " + "  ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}"
                                         for k, v in figures.items()))
    for run_dir, rec, obs, _gt, alignment in square_runs(args):
        if alignment is None:
            continue
        scale = median_distance(obs, ModelCameras.of(rec).by_id())
        points = majority_points(obs)
        chosen = np.isin(points.label_id, OPAQUE)
        gt_mesh = opaque_reference(o3d.io.read_triangle_mesh(str(args.square / "synthetic" / "mesh.ply")))
        row = {}
        for name, method in METHODS.items():
            surfaces = method(points.xyz[chosen], points.label_id[chosen], scale).transformed(alignment.apply)
            row[name] = surface_precision(surfaces, gt_mesh, 0.1)["precision"]
        out["runs"][run_dir.name] = row
        print(f"  run {run_dir.name:<18} (aligned, {alignment.inliers} inlier cameras) precision@0.1: "
              + "  ".join(f"{k} {v:.3f}" for k, v in row.items()))
    return out


# --------------------------------------------------------------------------- speed


def canyon_table(args, rng: np.random.Generator) -> tuple[pd.DataFrame, CameraCentres, np.ndarray]:
    """Street-canyon observation table at Brighton size; returns it, the centres, planted flags."""
    n_img, n_pts, window = args.images, args.points, 16
    step = 0.5
    centres = np.column_stack([np.arange(n_img) * step, np.zeros(n_img), np.full(n_img, 1.6)])
    first = rng.integers(0, n_img - window + 1, n_pts)
    x = (first + window / 2) * step + rng.normal(0, 2.0, n_pts)  # near the cameras that see it
    kind = rng.choice(4, n_pts, p=[0.80, 0.08, 0.08, 0.04])  # facade, road, tree, planted behind
    side = rng.choice([-1.0, 1.0], n_pts)
    y = np.select([kind == 0, kind == 1, kind == 2], [10.0 * side, rng.uniform(-8, 8, n_pts),
                                                      7.0 * side + rng.normal(0, 0.5, n_pts)],
                  13.0 * side + rng.uniform(0, 4, n_pts) * side)
    y = y + np.where(kind == 0, rng.normal(0, 0.03, n_pts), 0.0)
    z = np.select([kind == 1, kind == 2], [np.zeros(n_pts), rng.uniform(2, 6, n_pts)],
                  rng.uniform(0.2, 12.0, n_pts))
    label = np.select([kind == 0, kind == 1, kind == 2],
                      [CITYSCAPES_ID["building"], CITYSCAPES_ID["road"], CITYSCAPES_ID["vegetation"]],
                      CITYSCAPES_ID["building"]).astype(np.uint8)
    lengths = np.clip(rng.poisson(args.mean_track - 2, n_pts) + 2, 2, window)
    offsets = np.argsort(rng.random((n_pts, window)), axis=1)
    in_track = np.arange(window) < lengths[:, None]
    obs_point = np.repeat(np.arange(n_pts), lengths)
    obs_image = (first[:, None] + offsets)[in_track]
    xyz = np.column_stack([x, y, z])[obs_point]
    obs = pd.DataFrame({"point3D_id": obs_point.astype(np.int64) + 1,
                        "image_id": obs_image.astype(np.uint32) + 1,
                        "X": xyz[:, 0], "Y": xyz[:, 1], "Z": xyz[:, 2], "label_id": label[obs_point]})
    return obs, CameraCentres(np.arange(1, n_img + 1), centres), kind == 3


def speed_part(args) -> dict:
    obs, centres, planted = canyon_table(args, np.random.default_rng(args.seed))
    n = len(obs)
    print(f"\n== speed: {args.images} images, {args.points:,} points, {n:,} observations "
          f"(street canyon, {planted.sum():,} points planted behind the facades)")
    best = {"surfaces": np.inf, "cast": np.inf, "stage": np.inf}
    for _ in range(args.repeats):
        start = time.perf_counter()
        scale = median_distance(obs, centres)
        surfaces = build_surfaces(obs, OPAQUE, WORKFLOW.planes(), scale=scale)
        best["surfaces"] = min(best["surfaces"], time.perf_counter() - start)
        start = time.perf_counter()
        check = cast_occlusion(obs, centres, surfaces, OPAQUE, WORKFLOW.occlusion())  # the workflow's defaults
        drop = check(obs)  # rays (one cast) + point flags
        best["stage"] = min(best["stage"], time.perf_counter() - start)
        start = time.perf_counter()
        occluded_observations(obs, centres, check.scene, check.options)
        best["cast"] = min(best["cast"], time.perf_counter() - start)
    flagged = np.zeros(args.points, dtype=bool)
    flagged[obs["point3D_id"].to_numpy()[drop] - 1] = True
    rays_per_s = n / best["cast"]
    print(f"  surfaces: {surfaces.num_surfaces} planes, {len(surfaces.triangles):,} triangles, "
          f"built in {best['surfaces']:.2f} s")
    print(f"  rays: {n:,} in {best['cast']:.2f} s = {rays_per_s / 1e6:.2f} M rays/s (lookup + cast + own-surface pass)")
    print(f"  occlusion stage after surfaces (scene + rays + flags): {best['stage']:.2f} s")
    print(f"  flagged points {flagged.sum():,}: planted {np.sum(flagged & planted):,} of {planted.sum():,}, "
          f"not planted {np.sum(flagged & ~planted):,}")
    return {"observations": n, "surfaces_seconds": best["surfaces"], "cast_seconds": best["cast"],
            "rays_per_second": rays_per_s, "stage_seconds": best["stage"],
            "flagged": int(flagged.sum()), "planted_flagged": int(np.sum(flagged & planted)),
            "planted": int(planted.sum())}


# --------------------------------------------------------------------------- doppelganger


def square_runs(args):
    """(run dir, model, observation table, GT model, run->GT alignment) of each stored run."""
    runs = sorted((args.square / "runs").glob("*/sparse")) if (args.square / "runs").exists() else []
    gt = pycolmap.Reconstruction(str(args.square / "synthetic" / "gt_sparse")) if runs else None
    for sparse in runs:
        if not (sparse / "points3D.bin").exists():
            continue
        rec = pycolmap.Reconstruction(str(sparse))
        obs = build_observations(rec, label_loader(args.square / "synthetic" / "labels"), CITYSCAPES_CLASSES).frame
        run_poses, gt_poses = ModelCameras.of(rec).table(), ModelCameras.of(gt).table()
        common = run_poses.index.intersection(gt_poses.index)
        tgt = np.stack(gt_poses.loc[common, "centre"].to_numpy())
        alignment = align_to(np.stack(run_poses.loc[common, "centre"].to_numpy()), tgt,
                             0.05 * box_diagonal(tgt))
        yield sparse.parent, rec, obs, gt, alignment


def doppelganger_part(args) -> dict:
    out = {}
    if not (args.square / "runs").exists():
        print(f"\n== doppelganger: no runs at {args.square}/runs; skipped")
        return out
    reference = o3d.t.geometry.RaycastingScene()
    reference.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.io.read_triangle_mesh(str(args.square / "synthetic" / "mesh.ply"))))
    labels = label_loader(args.square / "synthetic" / "labels")
    print(f"\n== doppelganger: runs of {args.square} (GT-erroneous: > {args.gt_distance} m from the GT mesh "
          "after aligning to the GT cameras)")
    for run_dir, rec, obs, gt, alignment in square_runs(args):
        if alignment is None:
            print(f"  {run_dir.name}: no alignment to GT; skipped")
            continue
        centres = ModelCameras.of(rec).by_id()
        start = time.perf_counter()
        surfaces = build_surfaces(obs, OPAQUE, WORKFLOW.planes(), scale=median_distance(obs, centres))
        surface_s = time.perf_counter() - start
        check = cast_occlusion(obs, centres, surfaces, OPAQUE, SEED_RULE)
        occ_drop = check(obs)
        repro = reprojection_check(obs, rec, labels, check.scene, check.tolerance, WORKFLOW.reprojection(),
                                   num_classes=len(CITYSCAPES_CLASSES), ignore_ids=DYNAMIC_NOT_SKY)
        points = majority_points(obs)
        aligned = alignment.apply(points.xyz).astype(np.float32)
        gt_error = reference.compute_distance(o3d.core.Tensor(aligned)).numpy() > args.gt_distance
        erroneous = pd.Series(gt_error, index=points.point3D_id)
        occ_ids = pd.unique(obs["point3D_id"].to_numpy()[occ_drop])
        rep_ids = repro.points["point3D_id"].to_numpy()[repro.points["flagged"].to_numpy()]
        run_poses, gt_poses = ModelCameras.of(rec).table(), ModelCameras.of(gt).table()
        outliers = repro.images.loc[repro.images["outlier"], "image_name"].tolist()
        centre_err = {name: float(np.linalg.norm(alignment.apply(run_poses.loc[name, "centre"][None])[0]
                                                 - gt_poses.loc[name, "centre"]))
                      for name in run_poses.index.intersection(gt_poses.index)}
        bad_images = sorted(n for n, e in centre_err.items() if e > alignment.threshold)
        row = {
            "points": len(points.xyz), "gt_erroneous": int(gt_error.sum()),
            "aligned_inlier_cameras": alignment.inliers, "surfaces": surfaces.num_surfaces,
            "surface_seconds": surface_s, "tolerance": check.tolerance,
            "occlusion_flagged": len(occ_ids), "occlusion_flagged_erroneous": int(erroneous.loc[occ_ids].sum()),
            "reprojection_flagged": len(rep_ids),
            "reprojection_flagged_erroneous": int(erroneous.loc[rep_ids].sum()),
            "outlier_images": outliers,
            "outlier_images_misregistered": sum(n in bad_images for n in outliers),
            "misregistered_images": len(bad_images),
        }
        out[run_dir.name] = row
        print(f"  {run_dir.name}: {row['points']:,} points, {row['gt_erroneous']:,} GT-erroneous "
              f"({row['gt_erroneous'] / max(row['points'], 1):.0%}); {row['aligned_inlier_cameras']} of "
              f"{len(centre_err)} cameras align; {row['surfaces']} planes")
        print(f"    occlusion: {row['occlusion_flagged']:,} flagged, {row['occlusion_flagged_erroneous']:,} "
              f"GT-erroneous ({row['occlusion_flagged_erroneous'] / max(row['occlusion_flagged'], 1):.0%})")
        print(f"    reprojection: {row['reprojection_flagged']:,} flagged, "
              f"{row['reprojection_flagged_erroneous']:,} GT-erroneous "
              f"({row['reprojection_flagged_erroneous'] / max(row['reprojection_flagged'], 1):.0%}); "
              f"outlier images {len(outliers)} ({row['outlier_images_misregistered']} of them among the "
              f"{len(bad_images)} cameras off their GT position)")
    return out


def tolerance_part(args) -> dict:
    """validation.occlusion_tolerance_fraction swept on every finished run of every scene with
    ground truth in ``--config``: surfaces and label groups as the validate rule builds them,
    flags scored as score_run scores them (GT-erroneous: GT-camera triangulation > 4 px), so
    the 0.02 row reproduces the run's unoccluded row in statistics.parquet."""
    import yaml

    from semval.evaluation.ground_truth import load_ground_truth
    from semval.semantics.config import SegmentationConfig, scene_segmentation
    from semval.sfm.mapping import load_model

    config = yaml.safe_load(args.config.read_text())
    out = {}
    print(f"\n== tolerance: occlusion flags per tolerance fraction, runs under {args.results}")
    for scene, scene_cfg in config["scenes"].items():
        scene_dir = args.results / scene
        synthetic = scene_dir / "synthetic" if "synthetic" in scene_cfg else None
        gt_path = synthetic / "gt_sparse" if synthetic else scene_cfg.get("ground_truth")
        runs = sorted(scene_dir.glob("runs/*/observations.parquet"))
        if not gt_path or not runs:
            print(f"  {scene}: no ground truth or no validated runs; skipped")
            continue
        gt_path = Path(gt_path) if Path(gt_path).is_absolute() else args.config_root / gt_path
        gt = load_ground_truth(gt_path)
        classes, groups = SegmentationConfig.from_mapping(scene_segmentation(scene_cfg, synthetic)).label_space()
        opaque = group_label_ids(classes, groups, "opaque")
        for observations in runs:
            rec = load_model(observations.parent / "sparse")
            obs = pd.read_parquet(observations)
            if rec is None or obs.empty:
                continue
            rows = tolerance_sweep(obs, rec, gt, opaque, args.tolerance_fractions, args.min_fractions)
            out[f"{scene}/{observations.parent.name}"] = rows
            print(f"  {scene}/{observations.parent.name}: {obs.point3D_id.nunique():,} points")
            for r in rows:
                rule = "any occluded" if r["min_fraction"] is None else f">= {r['min_fraction']:g} occluded"
                print(f"    {r['fraction']:<6g} ({r['tolerance']:.3f}), {rule:16s}: {r['flagged_points']:6,} flagged, "
                      f"P {r['precision']:.2f}  R {r['recall']:.2f}  F1 {r['f1']:.2f}")
    return out


def tolerance_sweep(obs: pd.DataFrame, rec: pycolmap.Reconstruction, gt: pycolmap.Reconstruction,
                    opaque: Collection[int], fractions: list[float],
                    min_fractions: list[float | None] = (None,)) -> list[dict]:
    """Flagged points, precision, recall and F1 of the occlusion check per tolerance fraction
    and flagging rule (``validation.occlusion_min_fraction``; None: any occluded observation)."""

    centres = ModelCameras.of(rec).by_id()
    surfaces = build_surfaces(obs, opaque, WORKFLOW.planes(), scale=median_distance(obs, centres))
    truth = gt_point_errors(obs, gt, EvaluationOptions.from_config().max_reprojection_error, run_image_sizes(rec))
    codes, ids = pd.factorize(obs["point3D_id"].to_numpy(), sort=False)
    truth = truth.reindex(ids)
    evaluable = truth["gt_evaluable"].to_numpy(dtype=bool)
    erroneous = truth["gt_erroneous"].to_numpy(dtype=bool)
    rows = []
    for fraction in fractions:
        for min_fraction in min_fractions:
            options = ValidationOptions.from_config({"occlusion_tolerance_fraction": fraction,
                                                     "occlusion_min_fraction": min_fraction})
            check = cast_occlusion(obs, centres, surfaces, opaque, options.occlusion())
            flagged = np.bincount(codes[check(obs)], minlength=len(ids)) > 0
            rows.append({"fraction": fraction, "min_fraction": min_fraction, "tolerance": check.tolerance,
                         **precision_recall(flagged[evaluable], erroneous[evaluable])})
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--parts", nargs="+", default=["precision", "speed", "doppelganger", "tolerance"])
    parser.add_argument("--images", type=int, default=1100)
    parser.add_argument("--points", type=int, default=340_000)
    parser.add_argument("--mean-track", type=float, default=5.6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--pixels-per-image", type=int, default=1500)
    parser.add_argument("--precision-distances", type=float, nargs="+", default=[0.05, 0.1, 0.2])
    parser.add_argument("--square", type=Path, default=ROOT / "results" / "square")
    parser.add_argument("--gt-distance", type=float, default=0.5, help="metres from the GT mesh")
    parser.add_argument("--tolerance-fractions", type=float, nargs="+", default=[0.005, 0.01, 0.02, 0.04, 0.08],
                        help="occlusion tolerances to sweep, as fractions of the median camera-point distance")
    parser.add_argument("--min-fractions", nargs="+", default=[None, 0.5],
                        type=lambda v: None if v.lower() == "none" else float(v),
                        help="validation.occlusion_min_fraction values to sweep ('none': any occluded observation)")
    parser.add_argument("--config", type=Path, default=ROOT / "config" / "config.yaml",
                        help="workflow config whose scenes with ground truth the tolerance part sweeps")
    parser.add_argument("--results", type=Path, default=ROOT / "results")
    parser.add_argument("--config-root", type=Path, default=ROOT,
                        help="the workflow directory relative paths in --config are resolved against")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "bench_occlusion.json")
    args = parser.parse_args()
    result = {}
    if "precision" in args.parts:
        result["precision"] = precision_part(args)
    if "speed" in args.parts:
        result["speed"] = speed_part(args)
    if "doppelganger" in args.parts:
        result["doppelganger"] = doppelganger_part(args)
    if "tolerance" in args.parts:
        result["tolerance"] = tolerance_part(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2, default=str))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
