"""Benchmark of the semantic reprojection check and the whole validate stage on a walk (issue 16).

The model is a video walk through a street that turns every ``--segment`` metres (left,
right, left...), built so that what each image observes is what it sees: facades of random
heights on both sides, a road, sky above; cameras look ahead along the street. Each image
samples ``points / images`` of its pixels, casts them into the street (Open3D) and triangulates
the hits as new points; a point's track is a random subset (mean length ``--mean-track``)
of the images within ``--window`` frames that see it unoccluded, at its exact projection
plus 0.3 px noise. Label maps are rendered from the same geometry (at a quarter of the
resolution, upscaled). At 1x it has the Brighton statistics (1,100 images, 340k points, about
1.9M observations); 2x and 4x are longer walks at the same points per image.

Per scale the raw model, label PNGs and run result are written as the workflow leaves them
(setup, timed apart), then ``semval.validation.stage.validate_run`` runs the whole validate
stage: each step's wall and CPU time is recorded by wrapping the stage module's functions,
the reprojection check among them. Printed: the check's time and projections per scale and
its growth exponent in the number of images (log of the time ratio over log of the image
ratio), the stage's steps and total. At the smallest scale the check is also rerun projecting
every point into every image (``neighbourhood_fraction=inf``, what the check did before
issue 16) and the tables compared, and its visibility decisions are audited against the
street's true geometry (:class:`ViewAudit`): how many of the views the images' own
observations hide are really occluded, how many visible ones they hide, and whether the
flagged points' conflicting views are ones the street hides. ``--demo`` does the same comparison on the validated runs
of ``make demo`` (the stage rerun into a scratch folder; results/ is only read).
The machine may be shared: figures are of one run each, CPU time is the steadier figure.

    nice -n 10 .venv/bin/python bench/bench_reprojection.py               # 1x, 2x, 4x
    nice -n 10 .venv/bin/python bench/bench_reprojection.py --scales 1 --demo
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pandas as pd
import pycolmap
from synthetic_model import model_from_observations

import semval.validation.reprojection as reprojection
import semval.validation.stage as stage
from semval.cameras import ModelCameras, median_distance
from semval.classes import CITYSCAPES_ID, UNLABELLED_ID
from semval.validation.points import reliable_votes
from semval.validation.reprojection import ImageDepths, PointNeighbourhoods, SeenDepths, reprojection_check
from semval.validation.surfaces import majority_points

ROOT = Path(__file__).resolve().parents[1]
WIDTH, HEIGHT, FOCAL = 640, 480, 500.0
LABEL_SCALE = 4  # label maps are rendered at 1/4 resolution and upscaled
EYE_HEIGHT = 1.6
BUILDING, ROAD, SKY = CITYSCAPES_ID["building"], CITYSCAPES_ID["road"], CITYSCAPES_ID["sky"]
# The stage's steps, timed by wrapping these names of semval.validation.stage.
STAGE_STEPS = ("load_model", "build_observations", "build_surfaces", "stage_masks", "write_surfaces_ply",
               "write_stage_models", "write_flagged_ply", "reprojection_check", "write_table",
               "write_observations", "write_labelled_points_csv", "write_labelled_ply")


# --------------------------------------------------------------------------- the walk


def street_polyline(length: float, segment: float) -> tuple[np.ndarray, np.ndarray]:
    """Corners of a street turning left, right, left... every ``segment`` metres, and the
    direction of each leg."""
    legs = max(1, math.ceil(length / segment))
    directions = np.array([[1.0, 0.0], [0.0, 1.0]])[np.arange(legs) % 2]
    corners = np.vstack([[0.0, 0.0], np.cumsum(directions * segment, axis=0)])
    return corners, directions


def street_mesh(corners: np.ndarray, directions: np.ndarray, half_width: float,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices, triangles and per-triangle label of the street: facades on both sides (in
    pieces of about 10 m, 8-20 m high), an end wall, and the road."""
    normals = directions @ np.array([[0.0, 1.0], [-1.0, 0.0]])  # left of each leg
    vertices, triangles, labels = [], [], []

    def quad(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, label: int) -> None:
        base = sum(len(v) for v in vertices)
        vertices.append(np.array([a, b, c, d]))
        triangles.append(np.array([[0, 1, 2], [0, 2, 3]]) + base)
        labels.extend([label, label])

    for side in (1.0, -1.0):
        # A wall line meets the next leg's at corner + side * w * (n_k + n_k+1).
        ends = np.vstack([corners[0] + side * half_width * normals[0] - half_width * directions[0],
                          corners[1:-1] + side * half_width * (normals[:-1] + normals[1:]),
                          corners[-1] + side * half_width * normals[-1] + half_width * directions[-1]])
        for start, end in zip(ends[:-1], ends[1:]):
            pieces = max(1, round(np.linalg.norm(end - start) / 10.0))
            cuts = start + np.linspace(0, 1, pieces + 1)[:, None] * (end - start)
            for a, b in zip(cuts[:-1], cuts[1:]):
                h = rng.uniform(8.0, 20.0)
                quad([*a, 0], [*b, 0], [*b, h], [*a, h], BUILDING)
    last = corners[-1] + half_width * directions[-1]
    quad([*(last + half_width * normals[-1]), 0], [*(last - half_width * normals[-1]), 0],
         [*(last - half_width * normals[-1]), 15], [*(last + half_width * normals[-1]), 15], BUILDING)
    for k in range(len(directions)):
        a, b = corners[k] - half_width * directions[k], corners[k + 1] + half_width * directions[k]
        n = half_width * normals[k]
        quad([*(a - n), 0], [*(b - n), 0], [*(b + n), 0], [*(a + n), 0], ROAD)
    return (np.vstack(vertices).astype(np.float64), np.vstack(triangles).astype(np.int32),
            np.asarray(labels, dtype=np.uint8))


def walk_poses(num_images: int, step: float, corners: np.ndarray, directions: np.ndarray,
               segment: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(images, 3, 3) cam_from_world rotations and (images, 3) centres: walking down the
    street's centre line, looking ahead with a few degrees of jitter."""
    s = np.arange(num_images) * step
    leg = np.minimum((s // segment).astype(int), len(directions) - 1)
    xy = corners[leg] + (s - leg * segment)[:, None] * directions[leg]
    centres = np.column_stack([xy, EYE_HEIGHT + rng.normal(0, 0.05, num_images)])
    heading = np.arctan2(directions[leg, 1], directions[leg, 0]) + np.radians(rng.normal(0, 3, num_images))
    pitch = np.radians(rng.normal(2, 1.5, num_images))
    forward = np.column_stack([np.cos(heading) * np.cos(pitch), np.sin(heading) * np.cos(pitch), np.sin(pitch)])
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right, axis=1, keepdims=True)
    down = np.cross(forward, right)
    return np.stack([right, down, forward], axis=1), centres


def pixel_rays(rotations: np.ndarray, centres: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(images x pixels, 6) float32 rays through pixel positions ``uv`` (pixels, 2) of each image."""
    local = np.column_stack([(uv[:, 0] - WIDTH / 2) / FOCAL, (uv[:, 1] - HEIGHT / 2) / FOCAL, np.ones(len(uv))])
    directions = np.einsum("pj,ijk->ipk", local, rotations)  # R^T d, per image
    origins = np.broadcast_to(centres[:, None, :], directions.shape)
    return np.concatenate([origins, directions], axis=2).reshape(-1, 6).astype(np.float32)


def cast(scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hit distance (inf: none) and triangle (-1: none) of each ray."""
    answer = scene.cast_rays(o3d.core.Tensor(rays))
    t_hit = answer["t_hit"].numpy()
    return t_hit, np.where(np.isfinite(t_hit), answer["primitive_ids"].numpy().astype(np.int64), -1)


def write_label_maps(scene, triangle_label: np.ndarray, rotations: np.ndarray, centres: np.ndarray,
                     names: list[str], directory: Path, batch: int = 200) -> None:
    """Render each image's label map (building, road, sky) at 1/LABEL_SCALE and write it full size."""
    directory.mkdir(parents=True, exist_ok=True)
    w, h = WIDTH // LABEL_SCALE, HEIGHT // LABEL_SCALE
    u, v = np.meshgrid((np.arange(w) + 0.5) * LABEL_SCALE, (np.arange(h) + 0.5) * LABEL_SCALE)
    uv = np.column_stack([u.ravel(), v.ravel()])
    for first in range(0, len(names), batch):
        t_hit, triangle = cast(scene, pixel_rays(rotations[first:first + batch], centres[first:first + batch], uv))
        label = np.where(np.isfinite(t_hit), triangle_label[np.maximum(triangle, 0)], SKY).reshape(-1, h, w)
        for name, small in zip(names[first:first + batch], label):
            full = np.repeat(np.repeat(small, LABEL_SCALE, axis=0), LABEL_SCALE, axis=1).astype(np.uint8)
            assert cv2.imwrite(str(directory / f"{Path(name).stem}.png"), full, [cv2.IMWRITE_PNG_COMPRESSION, 3])


def project(rotations: np.ndarray, centres: np.ndarray, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel position and depth of point k in image k (rows of equal length)."""
    cam = np.einsum("kij,kj->ki", rotations, xyz - centres)
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[:, :2] / cam[:, 2:3] * FOCAL + [WIDTH / 2, HEIGHT / 2]
    return uv, cam[:, 2]


def window_views(scene, rotations: np.ndarray, centres: np.ndarray, xyz: np.ndarray, images: np.ndarray,
                 chunk: int = 200_000) -> np.ndarray:
    """(points, window) bool: image ``images[p, j]`` sees point p (in frame, in front, nothing
    in between), in chunks of points to bound memory."""
    visible = np.zeros(images.shape, dtype=bool)
    for first in range(0, len(xyz), chunk):
        rows = images[first:first + chunk].ravel()
        points = np.repeat(xyz[first:first + chunk], images.shape[1], axis=0)
        uv, depth = project(rotations[rows], centres[rows], points)
        inside = (depth > 0.5) & (uv >= 0).all(axis=1) & (uv < [WIDTH, HEIGHT]).all(axis=1)
        segment = points - centres[rows]
        length = np.linalg.norm(segment, axis=1)
        t_hit, _ = cast(scene, np.hstack([centres[rows], segment / length[:, None]]).astype(np.float32))
        visible[first:first + chunk] = (inside & (t_hit >= 0.99 * length)).reshape(-1, images.shape[1])
    return visible


def build_walk(num_images: int, num_points: int, args, rng: np.random.Generator):
    """The walk's model (pycolmap), its street (Open3D scene and per-triangle labels, for the
    label maps) and the cameras' rotations and centres."""
    step = args.step
    corners, directions = street_polyline(num_images * step + args.segment, args.segment)
    vertices, triangles, triangle_label = street_mesh(corners, directions, args.half_width, rng)
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(triangles)
    scene.add_triangles(mesh)
    rotations, centres = walk_poses(num_images, step, corners, directions, args.segment, rng)

    # New points: random pixels of each image cast into the street (sky pixels give none).
    per_image = math.ceil(num_points / num_images * 2.0)
    uv = rng.random((num_images * per_image, 2)) * (WIDTH, HEIGHT)
    source = np.repeat(np.arange(num_images), per_image)
    local = np.column_stack([(uv[:, 0] - WIDTH / 2) / FOCAL, (uv[:, 1] - HEIGHT / 2) / FOCAL, np.ones(len(uv))])
    rays = np.concatenate([centres[source], np.einsum("pj,pjk->pk", local, rotations[source])], axis=1)
    t_hit, _ = cast(scene, rays.astype(np.float32))
    hit = np.isfinite(t_hit)
    xyz = (rays[hit, :3] + t_hit[hit, None] * rays[hit, 3:]).astype(np.float64)
    source = source[hit]

    # Which images of the window see each point; a track: the source image and a random subset
    # of the others that see it.
    unclipped = source[:, None] + np.arange(-args.window, args.window + 1)
    images = np.clip(unclipped, 0, num_images - 1)
    visible = window_views(scene, rotations, centres, xyz, images) & (unclipped == images)
    visible[:, args.window] = True  # the image it was sampled in
    wanted = np.minimum(rng.poisson(args.mean_track - 2, len(xyz)) + 2, visible.sum(axis=1))
    keys = np.where(visible, rng.random(visible.shape), np.inf)
    keys[:, args.window] = -1.0
    order = np.argsort(keys, axis=1)
    in_track = np.arange(images.shape[1]) < wanted[:, None]
    keep = np.flatnonzero(wanted >= 2)
    keep = np.sort(rng.choice(keep, min(num_points, len(keep)), replace=False))
    obs_point = np.repeat(np.arange(len(keep)), wanted[keep])
    obs_image = images[keep[obs_point], order[keep][in_track[keep]]]
    obs_xy, _ = project(rotations[obs_image], centres[obs_image], xyz[keep[obs_point]])
    obs_xy = np.clip(obs_xy + rng.normal(0, 0.3, obs_xy.shape), 0.0, [WIDTH - 1e-3, HEIGHT - 1e-3])
    camera = pycolmap.Camera(model="PINHOLE", width=WIDTH, height=HEIGHT,
                             params=[FOCAL, FOCAL, WIDTH / 2, HEIGHT / 2], camera_id=1)
    poses = [pycolmap.Rigid3d(pycolmap.Rotation3d(r), -r @ c) for r, c in zip(rotations, centres)]
    model = model_from_observations(camera, poses, xyz[keep], obs_point, obs_image, obs_xy, 1.0, rng)
    return model, scene, triangle_label, rotations, centres


# --------------------------------------------------------------------------- timing


class StageTimer:
    """Wall and CPU seconds per wrapped function of the stage module (summed over its calls);
    CPU seconds count every thread of the process (Open3D casts rays on all cores)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.cpu_seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, tuple] = {}
        self.returned: dict[str, object] = {}

    def wrap(self, name: str, function):
        @functools.wraps(function)
        def timed(*args, **kwargs):
            start, cpu = time.perf_counter(), time.process_time()
            value = function(*args, **kwargs)
            self.seconds[name] += time.perf_counter() - start
            self.cpu_seconds[name] += time.process_time() - cpu
            self.calls[name], self.returned[name] = (args, kwargs), value
            return value
        return timed

    def __enter__(self):
        self.originals = {name: getattr(stage, name) for name in STAGE_STEPS}
        for name, function in self.originals.items():
            setattr(stage, name, self.wrap(name, function))
        return self

    def __exit__(self, *exc) -> None:
        for name, function in self.originals.items():
            setattr(stage, name, function)


def projections(obs: pd.DataFrame, rec: pycolmap.Reconstruction, options, active, evidence) -> tuple[int, int]:
    """How many (image, point) projections the check makes, and how many every point into every
    image would be (the points it judges, as it selects them)."""
    votes = (np.ones(len(obs), bool) if active is None else active) & reliable_votes(obs, evidence.min_boundary_distance)
    points = majority_points(obs, active, votes, evidence.partition)
    xyz = points.xyz[points.label_id != UNLABELLED_ID]
    image_ids = list(rec.reg_image_ids())
    cell = options.neighbourhood_fraction * median_distance(obs, ModelCameras.of(rec).by_id())
    neighbourhood = PointNeighbourhoods(obs, image_ids, xyz, cell)
    return int(sum(len(neighbourhood(k)) for k in range(len(image_ids)))), len(image_ids) * len(xyz)


def compare(new, old) -> dict:
    """Where two check results differ (flags, outliers, expected pairs)."""
    return {"identical": bool(new.points.equals(old.points) and new.images.equals(old.images)),
            "expected_pairs": int(new.points["expected"].sum()), "expected_pairs_all": int(old.points["expected"].sum()),
            "flagged": int(new.points["flagged"].sum()), "flagged_all": int(old.points["flagged"].sum()),
            "flags_differing": int((new.points["flagged"] != old.points["flagged"]).sum()),
            "outliers": int(new.images["outlier"].sum()), "outliers_all": int(old.images["outlier"].sum()),
            "outliers_differing": int((new.images["outlier"] != old.images["outlier"]).sum())}


class ViewAudit:
    """The check's visibility decisions during one stage run, against the walk's geometry.

    Wraps the check's pieces to record, for every ``every``-th image, each in-frame view of
    a point (image centre, point, whether the image's own observations hide it) and each view
    counted as a conflict; ``measure`` then casts every recorded view in the true street."""

    def __init__(self, every: int = 5):
        self.every, self.row, self.centre = every, -1, np.zeros(3)
        self.views: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # centre, points, hidden
        self.conflicts: list[tuple[np.ndarray, np.ndarray]] = []  # centre, points

    def __enter__(self):
        self.saved = (SeenDepths.of_image, ImageDepths.hidden, reprojection._ConflictCounts.add)
        of_image, hidden, add = self.saved
        audit = self

        def of_image_logged(depths, row, image, camera):
            audit.row, audit.centre = row, image.projection_center()
            return of_image(depths, row, image, camera)

        def hidden_logged(grid, points, *rest):
            result = hidden(grid, points, *rest)
            if audit.row % audit.every == 0:
                audit.views.append((audit.centre.copy(), points.copy(), result.copy()))
            return result

        def add_logged(counts, row, idx, centre, conflict):
            if row % audit.every == 0:
                audit.conflicts.append((centre.copy(), idx[conflict].copy()))
            return add(counts, row, idx, centre, conflict)

        SeenDepths.of_image, ImageDepths.hidden, reprojection._ConflictCounts.add = \
            of_image_logged, hidden_logged, add_logged
        return self

    def __exit__(self, *exc):
        SeenDepths.of_image, ImageDepths.hidden, reprojection._ConflictCounts.add = self.saved

    def measure(self, scene, xyz: np.ndarray, flagged: np.ndarray) -> dict:
        """Shares of the recorded views that the street really hides (``xyz``: the check's
        judged points in its order; ``flagged``: its point flags)."""
        def occluded(pairs):
            if not pairs:
                return np.zeros(0, bool)
            centre = np.concatenate([np.broadcast_to(c, (len(p), 3)) for c, p in pairs])
            target = xyz[np.concatenate([p for c, p in pairs])]
            ray = target - centre
            dist = np.linalg.norm(ray, axis=1)
            t_hit, _ = cast(scene, np.concatenate([centre, ray / dist[:, None]], axis=1).astype(np.float32))
            return t_hit < dist - 0.05
        hidden = np.concatenate([h for _, _, h in self.views]) if self.views else np.zeros(0, bool)
        truly = occluded([(c, p) for c, p, _ in self.views])
        flagged_conflicts = [(c, p[flagged[p]]) for c, p in self.conflicts]
        conflict_occluded = occluded(flagged_conflicts)
        return {"views": int(len(hidden)), "hidden": float(hidden.mean()) if len(hidden) else 0.0,
                "hidden_truly_occluded": float(truly[hidden].mean()) if hidden.any() else float("nan"),
                "occluded_hidden": float(hidden[truly].mean()) if truly.any() else float("nan"),
                "visible_hidden": float(hidden[~truly].mean()) if (~truly).any() else float("nan"),
                "flagged_conflicts": int(len(conflict_occluded)),
                "flagged_conflicts_occluded": float(conflict_occluded.mean()) if len(conflict_occluded) else float("nan")}


def run_scale(scale: int, args, work: Path, exhaustive: bool, audit_views: bool) -> dict:
    rng = np.random.default_rng(args.seed + scale)
    num_images, num_points = args.images * scale, args.points * scale
    run_dir = work / f"scale{scale}"
    start = time.perf_counter()
    rec, scene, triangle_label, rotations, centres = build_walk(num_images, num_points, args, rng)
    (run_dir / "sparse").mkdir(parents=True)
    rec.write_binary(str(run_dir / "sparse"))
    names = [rec.image(i).name for i in rec.reg_image_ids()]
    write_label_maps(scene, triangle_label, rotations, centres, names, run_dir / "labels")
    (run_dir / "reconstruction.json").write_text(json.dumps({"mapper": "synthetic", "seed": args.seed,
                                                             "status": "ok", "reason": ""}))
    setup = time.perf_counter() - start
    outputs = stage.ValidationOutputs.in_folder(run_dir)
    seg_cfg = {"masks": str(run_dir / "labels"), "classes": "cityscapes"}
    load = os.getloadavg()[0]
    with StageTimer() as timer:
        start, cpu = time.perf_counter(), time.process_time()
        frame = stage.validate_run(stage.ValidateFiles.in_folder("walk", run_dir, run_dir / "labels"), outputs,
                                   seg_cfg, stage.ValidationOptions.from_config())
        total, total_cpu = time.perf_counter() - start, time.process_time() - cpu
    check_args, check_kwargs = timer.calls["reprojection_check"]
    if audit_views:  # rerun the check alone, recorded, on the stage's own inputs
        with ViewAudit() as audit:
            audited = reprojection_check(*check_args, **check_kwargs)
        judged = audited.points["point3D_id"].to_numpy()
        judged_xyz = np.array([rec.point3D(int(i)).xyz for i in judged]).reshape(-1, 3)
        audit_figures = audit.measure(scene, judged_xyz, audited.points["flagged"].to_numpy())
    obs, options = check_args[0], check_args[5]
    projected, every = projections(obs, rec, options, check_kwargs["active"], check_kwargs["evidence"])
    rows = frame.set_index("stage")
    result = {
        "scale": scale, "images": rec.num_reg_images(), "points": rec.num_points3D(), "observations": len(obs),
        "mean_track_length": rec.compute_mean_track_length(), "setup_seconds": setup,
        "load_average": [load, os.getloadavg()[0]],
        "stage_seconds": total, "stage_cpu_seconds": total_cpu, "steps_seconds": dict(timer.seconds),
        "steps_cpu_seconds": dict(timer.cpu_seconds),
        "reprojection_seconds": timer.seconds["reprojection_check"],
        "reprojection_cpu_seconds": timer.cpu_seconds["reprojection_check"],
        "projections": projected, "projections_every_point": every,
        "reprojection_row": {k: rows.loc["reprojection", k] for k in ("flagged_points", "outlier_images",
                                                                       "median_image_score")},
        "points_per_stage": rows["points"].to_dict(),
    }
    if audit_views:
        result["visibility_audit"] = audit_figures
    if exhaustive:
        new = timer.returned["reprojection_check"]
        start, cpu = time.perf_counter(), time.process_time()
        every_point = reprojection_check(*check_args[:5], dataclasses.replace(options, neighbourhood_fraction=np.inf),
                                         **check_kwargs)
        result["every_point_seconds"] = time.perf_counter() - start
        result["every_point_cpu_seconds"] = time.process_time() - cpu
        result["against_every_point"] = compare(new, every_point)
    return result


def print_scale(r: dict) -> None:
    print(f"\n== {r['scale']}x: {r['images']:,} images, {r['points']:,} points, {r['observations']:,} observations "
          f"(mean track {r['mean_track_length']:.2f}); setup {r['setup_seconds']:.0f} s; "
          f"load average {r['load_average'][0]:.1f} before the stage, {r['load_average'][1]:.1f} after")
    print(f"  validate stage {r['stage_seconds']:.1f} s wall, {r['stage_cpu_seconds']:.1f} s CPU; steps (wall/CPU s): "
          + ", ".join(f"{name} {seconds:.1f}/{r['steps_cpu_seconds'][name]:.1f}"
                      for name, seconds in sorted(r["steps_seconds"].items(), key=lambda kv: -kv[1])))
    print(f"  reprojection check {r['reprojection_seconds']:.2f} s wall, {r['reprojection_cpu_seconds']:.2f} s CPU, "
          f"{r['projections']:,} projections "
          f"({r['projections'] / r['images']:,.0f} per image; every point into every image: "
          f"{r['projections_every_point']:,}, x{r['projections_every_point'] / max(r['projections'], 1):.0f}); "
          f"row {r['reprojection_row']}")
    if "visibility_audit" in r:
        a = r["visibility_audit"]
        print(f"  visibility against the street (every 5th image, {a['views']:,} views in frame): the images' own "
              f"observations hide {a['hidden']:.1%} of them, of which {a['hidden_truly_occluded']:.1%} are occluded in "
              f"the street; they hide {a['occluded_hidden']:.1%} of the occluded views and {a['visible_hidden']:.1%} "
              f"of the visible ones; the flagged points' {a['flagged_conflicts']:,} conflicting views: "
              f"{a['flagged_conflicts_occluded']:.1%} occluded in the street")
    if "against_every_point" in r:
        c = r["against_every_point"]
        print(f"  every point into every image: {r['every_point_seconds']:.2f} s wall, {r['every_point_cpu_seconds']:.2f} s CPU "
              f"(x{r['every_point_cpu_seconds'] / r['reprojection_cpu_seconds']:.1f} CPU); identical tables: {c['identical']}; "
              f"expected pairs {c['expected_pairs']:,} vs {c['expected_pairs_all']:,}, flagged {c['flagged']} vs "
              f"{c['flagged_all']} ({c['flags_differing']} differ), outliers {c['outliers']} vs {c['outliers_all']} "
              f"({c['outliers_differing']} differ)")


def demo_part(results: Path) -> dict:
    """On each validated run of ``make demo``: the check as the stage calls it against every
    point into every image (inputs rebuilt as the stage builds them; nothing written)."""
    out = {}
    runs = sorted(p.parent for p in (results / "square" / "runs").glob("*/reprojection_points.parquet"))
    print(f"\n== demo: {len(runs)} validated runs under {results / 'square'}")
    for run_dir in runs:
        with StageTimer() as timer, tempfile.TemporaryDirectory(prefix="semval-demo-") as scratch:
            stage.validate_run(stage.ValidateFiles.in_folder("square", run_dir, results / "square" / "labels"),
                               stage.ValidationOutputs.in_folder(Path(scratch)),
                               {"masks": str(results / "square" / "synthetic" / "labels"), "classes": "cityscapes"},
                               stage.ValidationOptions.from_config())
        check_args, check_kwargs = timer.calls["reprojection_check"]
        new = timer.returned["reprojection_check"]
        every_point = reprojection_check(*check_args[:5], dataclasses.replace(check_args[5], neighbourhood_fraction=np.inf),
                                         **check_kwargs)
        rec = stage.load_model(run_dir / "sparse")
        projected, every = projections(check_args[0], rec, check_args[5], check_kwargs["active"], check_kwargs["evidence"])
        out[run_dir.name] = {**compare(new, every_point), "projections": projected, "projections_every_point": every}
        c = out[run_dir.name]
        print(f"  {run_dir.name}: identical tables {c['identical']}; expected pairs {c['expected_pairs']:,}, "
              f"flagged {c['flagged']}, outliers {c['outliers']}; projections {projected:,} of {every:,}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scales", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--images", type=int, default=1100)
    parser.add_argument("--points", type=int, default=340_000)
    parser.add_argument("--mean-track", type=float, default=5.6)
    parser.add_argument("--window", type=int, default=10, help="frames either side a point can be matched in")
    parser.add_argument("--step", type=float, default=0.8, help="metres walked per frame")
    parser.add_argument("--segment", type=float, default=40.0, help="metres between turns")
    parser.add_argument("--half-width", type=float, default=6.0, help="street half width, metres")
    parser.add_argument("--no-exhaustive", action="store_true",
                        help="skip the every-point-into-every-image rerun at the smallest scale")
    parser.add_argument("--demo", action="store_true", help="also compare on the runs of make demo")
    parser.add_argument("--results", type=Path, default=ROOT / "results")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "out" / "bench_reprojection.json")
    args = parser.parse_args()

    results = []
    with tempfile.TemporaryDirectory(prefix="semval-bench-") as scratch:
        for scale in sorted(args.scales):
            smallest = scale == min(args.scales)
            results.append(run_scale(scale, args, Path(scratch), not args.no_exhaustive and smallest, smallest))
            print_scale(results[-1])
    if len(results) > 1:
        base = results[0]
        print("\ngrowth in the number of images (exponent = log time ratio / log image ratio):")
        for r in results[1:]:
            ratio = r["images"] / base["images"]
            for key, name in (("reprojection_seconds", "reprojection check, wall"),
                              ("reprojection_cpu_seconds", "reprojection check, CPU"),
                              ("stage_seconds", "validate stage, wall"), ("stage_cpu_seconds", "validate stage, CPU")):
                print(f"  {name:<26} {base['scale']}x -> {r['scale']}x: x{r[key] / base[key]:.2f} for x{ratio:.0f} images, "
                      f"exponent {math.log(r[key] / base[key]) / math.log(ratio):.2f}")
    demo = demo_part(args.results) if args.demo else {}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"scales": results, "demo": demo}, indent=2, default=str))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
