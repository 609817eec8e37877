"""Rendering the square: the camera ring, ray casting per pixel, and the written scene
(images, label PNGs, GT cameras as a COLMAP text model, GT mesh)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
from tqdm import tqdm

from semval.classes import CITYSCAPES_ID
from semval.io import atomic_directory, write_image
from semval.synthetic.scene import DISTINGUISHING_KINDS, Scene, SyntheticOptions, build_scene

PEOPLE_FACADE_MARGIN = 0.5  # metres: where a walker turning back turns (body radius 0.28)


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, factor: int) -> PinholeCamera:
        return PinholeCamera(self.width * factor, self.height * factor, self.fx * factor,
                             self.fy * factor, self.cx * factor, self.cy * factor)


def camera_intrinsics(opts: SyntheticOptions) -> PinholeCamera:
    f = (opts.width / 2) / math.tan(math.radians(opts.fov_degrees) / 2)
    return PinholeCamera(opts.width, opts.height, f, f, opts.width / 2, opts.height / 2)


def camera_prior(opts: SyntheticOptions, camera_model: str) -> str:
    """The known intrinsics as COLMAP ``camera_params`` for ``camera_model`` (what EXIF would give)."""
    cam = camera_intrinsics(opts)
    params = {
        "SIMPLE_PINHOLE": (cam.fx, cam.cx, cam.cy),
        "PINHOLE": (cam.fx, cam.fy, cam.cx, cam.cy),
        "SIMPLE_RADIAL": (cam.fx, cam.cx, cam.cy, 0.0),
        "RADIAL": (cam.fx, cam.cx, cam.cy, 0.0, 0.0),
        "OPENCV": (cam.fx, cam.fy, cam.cx, cam.cy, 0.0, 0.0, 0.0, 0.0),
    }.get(camera_model)
    return "" if params is None else ",".join(f"{v:.6g}" for v in params)


def camera_path(opts: SyntheticOptions) -> list[tuple[np.ndarray, np.ndarray]]:
    """(R cam_from_world, centre) for each frame: a walk on a ring, looking outward with jitter
    (``layout: street``: a sideways walk along the row of houses, looking at them).

    ``path_degrees`` over 360 walks the ring several times in small steps, a video-like walk;
    each frame draws its own height, heading and pitch jitter, so a later loop passes the same
    places with other views, not copies of the first loop's."""
    rng = np.random.default_rng(opts.seed + 1)
    radius = opts.ring_radius * opts.size
    poses = []
    for i in range(opts.num_images):
        if opts.layout == "street":  # sideways along the row, 3 m short of each end, facing the houses
            theta = math.pi / 2
            x = -opts.size / 2 + 3 + (opts.size - 6) * i / max(opts.num_images - 1, 1)
            centre = np.array([x, 0.0, 1.6 + float(rng.normal(0, 0.08))])
        else:
            theta = math.radians(opts.path_degrees) * i / opts.num_images
            centre = np.array([radius * math.cos(theta), radius * math.sin(theta),
                               1.6 + float(rng.normal(0, 0.08))])
        heading = theta + math.radians(float(rng.normal(0, 6)))
        pitch = math.radians(14 + float(rng.normal(0, 2)))
        forward = np.array([math.cos(heading) * math.cos(pitch), math.sin(heading) * math.cos(pitch),
                            math.sin(pitch)])
        right = np.cross(forward, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        poses.append((np.stack([right, down, forward]), centre))
    return poses


def _rays(cam: PinholeCamera, rot: np.ndarray, centre: np.ndarray) -> np.ndarray:
    """One ray per pixel centre (COLMAP convention: pixel i spans [i, i+1))."""
    u, v = np.meshgrid(np.arange(cam.width) + 0.5, np.arange(cam.height) + 0.5)
    dirs_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    dirs = dirs_cam.reshape(-1, 3) @ rot  # = (R^T d) row-wise
    origins = np.broadcast_to(centre, dirs.shape)
    return np.concatenate([origins, dirs], axis=1).astype(np.float32)


def _sample(texture: np.ndarray, cols: np.ndarray, rows: np.ndarray, wrap: bool) -> np.ndarray:
    """Bilinear texture lookup of many points (cv2.remap on a column of points)."""
    n = cols.size
    width = 1024
    pad = (-n) % width
    mx = np.pad(cols.astype(np.float32), (0, pad)).reshape(-1, width)
    my = np.pad(rows.astype(np.float32), (0, pad)).reshape(-1, width)
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_REFLECT
    out = cv2.remap(texture, mx, my, cv2.INTER_LINEAR, borderMode=border)
    return out.reshape(-1, 3)[:n]


def render_frame(scene: Scene, rot: np.ndarray, centre: np.ndarray, frame: int,
                 cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """Render (RGB uint8 image, uint8 trainId label map) of one frame."""
    opts = scene.options
    ss = max(1, opts.supersample)
    colour = _shade(scene, _rays(cam.scaled(ss), rot, centre), centre, frame)
    colour = colour.reshape(cam.height * ss, cam.width * ss, 3)
    if ss > 1:
        colour = cv2.resize(colour, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
    image = (np.clip(colour, 0, 1) * 255 + 0.5).astype(np.uint8)
    label = _labels(scene, _rays(cam, rot, centre), frame).reshape(cam.height, cam.width)
    return image, label


def _cast(scene: Scene, rays: np.ndarray, frame: int):
    """Cast against static geometry and the frame's people; return t, geometry index, normals."""
    ans = scene.raycaster.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    gid = ans["geometry_ids"].numpy().astype(np.int64)
    normals = ans["primitive_normals"].numpy()
    gid[~np.isfinite(t)] = -1
    person_t, person_idx = _cast_people(scene, rays, frame)
    closer = person_t < t
    t = np.where(closer, person_t, t)
    gid = np.where(closer, -2 - person_idx, gid)  # people: -2, -3, ...
    return t, gid, normals


def people_positions(scene: Scene, frame: int) -> np.ndarray:
    """Each walker's foot point at ``frame``: straight on, or with ``people_turn_back`` reflected
    back into the square at 0.5 m from the facades, so a long walk keeps meeting people."""
    starts = np.array([start for start, _ in scene.people])
    positions = starts + np.array([velocity for _, velocity in scene.people]) * frame
    if not scene.options.people_turn_back:
        return positions
    low = -(scene.options.size / 2 - PEOPLE_FACADE_MARGIN)
    span = -2 * low
    folded = np.mod(positions[:, :2] - low, 2 * span)
    positions[:, :2] = low + np.where(folded > span, 2 * span - folded, folded)
    return positions


def _cast_people(scene: Scene, rays: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Hit distance and index of the walking people at ``frame`` (a small scene built per frame)."""
    if not scene.people:
        return np.full(rays.shape[0], np.inf, np.float32), np.zeros(rays.shape[0], np.int64)
    walkers = o3d.t.geometry.RaycastingScene()
    for position in people_positions(scene, frame):
        body = o3d.geometry.TriangleMesh.create_cylinder(radius=0.28, height=1.75, resolution=16)
        body.translate(position + np.array([0, 0, 0.875]))
        walkers.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(body))
    ans = walkers.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    idx = ans["geometry_ids"].numpy().astype(np.int64)
    idx[~np.isfinite(t)] = 0
    return t, idx


def _shade(scene: Scene, rays: np.ndarray, centre: np.ndarray, frame: int) -> np.ndarray:
    t, gid, normals = _cast(scene, rays, frame)
    dirs = rays[:, 3:]
    points = rays[:, :3] + dirs * np.where(np.isfinite(t), t, 0)[:, None]
    colour = np.empty((rays.shape[0], 3), np.float32)
    # Sky: a plain gradient by elevation (no features: a real sky gives SIFT little).
    elev = dirs[:, 2] / np.linalg.norm(dirs, axis=1)
    sky = gid == -1
    colour[sky] = np.stack([0.55 - 0.25 * elev[sky], 0.7 - 0.2 * elev[sky], 0.95 + 0 * elev[sky]], axis=1)
    order = np.argsort(gid, kind="stable")
    bounds = np.searchsorted(gid[order], np.arange(-1, len(scene.materials) + 1))
    for g, m in enumerate(scene.materials):
        sel = order[bounds[g + 1]:bounds[g + 2]]
        if sel.size == 0:
            continue
        tex = scene.textures[m.texture]
        p = points[sel]
        if m.kind == "facade":
            local = (p - m.origin) @ m.axes.T
            ppm = scene.options.texture_px_per_m
            colour[sel] = _sample(tex, local[:, 0] * ppm, (m.wall_height - local[:, 2]) * ppm, False)
        elif m.kind == "ground":
            ppm = tex.shape[0] / scene.options.size
            half = scene.options.size / 2
            colour[sel] = _sample(tex, (p[:, 0] + half) * ppm, (half - p[:, 1]) * ppm, False)
        else:
            local = (p - m.origin) @ m.axes.T
            n_local = normals[sel] @ m.axes.T
            axis = np.argmax(np.abs(n_local), axis=1)
            a = np.where(axis == 0, local[:, 1], local[:, 0])
            b = np.where(axis == 2, local[:, 1], local[:, 2])
            colour[sel] = _sample(tex, a * 64, b * 64, True)
    people = gid <= -2
    if people.any():
        idx = -2 - gid[people]
        shirt = np.array([[0.8, 0.2, 0.2], [0.2, 0.3, 0.8], [0.9, 0.8, 0.2], [0.3, 0.7, 0.3]])
        legs = points[people, 2] < 0.9
        colour[people] = np.where(legs[:, None], 0.15, shirt[idx % len(shirt)])
    # Lambertian sun + ambient on surfaces (people and sky excluded).
    sun = np.array([0.4, -0.3, 0.85])
    sun /= np.linalg.norm(sun)
    lit = gid >= 0
    colour[lit] *= (0.65 + 0.45 * np.clip(normals[lit] @ sun, 0, 1))[:, None]
    return colour


def _labels(scene: Scene, rays: np.ndarray, frame: int) -> np.ndarray:
    t, gid, _ = _cast(scene, rays, frame)
    labels = np.full(rays.shape[0], CITYSCAPES_ID["sky"], np.uint8)
    surf = gid >= 0
    labels[surf] = scene.labels_of_geometry[gid[surf]]
    labels[gid <= -2] = CITYSCAPES_ID["person"]
    ground = surf & (labels == CITYSCAPES_ID["road"])
    if ground.any():
        p = rays[ground, :3] + rays[ground, 3:] * t[ground, None]
        edge = np.maximum(np.abs(p[:, 0]), np.abs(p[:, 1]))
        labels[np.flatnonzero(ground)[edge > scene.options.size / 2 - 2.5]] = CITYSCAPES_ID["sidewalk"]
    return labels


def ground_truth_model(cam: PinholeCamera, poses, names: list[str]) -> pycolmap.Reconstruction:
    """GT cameras as a COLMAP reconstruction (one PINHOLE camera, every image registered)."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=cam.width, height=cam.height,
                             params=[cam.fx, cam.fy, cam.cx, cam.cy], camera_id=1)
    rec.add_camera_with_trivial_rig(camera)
    for i, ((rot, centre), name) in enumerate(zip(poses, names), start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=i)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(rot), -rot @ centre)
        rec.add_image_with_trivial_frame(image, pose)
    return rec


def image_names(opts: SyntheticOptions) -> list[str]:
    """Frame k's name: frame_0000.jpg, ... (more digits from 10,000 frames, so names still sort
    in walk order); ``unordered``: photo_NNNN.jpg numbered by a seeded shuffle, a collection
    whose names say nothing of the capture order."""
    digits = max(4, len(str(opts.num_images - 1)))
    if opts.unordered:
        shuffled = np.random.default_rng([opts.seed, 1]).permutation(opts.num_images)
        return [f"photo_{int(k):0{digits}d}.jpg" for k in shuffled]
    return [f"frame_{i:0{digits}d}.jpg" for i in range(opts.num_images)]


def render_scene(options: SyntheticOptions, output: Path) -> dict:
    """Render every frame and write images/, labels/, gt_sparse/ (text), mesh.ply, scene.json."""
    with atomic_directory(Path(output)) as tmp:
        (tmp / "images").mkdir()
        (tmp / "labels").mkdir()
        scene = build_scene(options)
        cam = camera_intrinsics(options)
        poses = camera_path(options)
        names = image_names(options)
        frames = enumerate(zip(poses, names))
        for i, ((rot, centre), name) in tqdm(frames, total=len(names), desc="render", unit="image",
                                             mininterval=5.0):
            image, label = render_frame(scene, rot, centre, i, cam)
            write_image(tmp / "images" / name, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), jpeg_quality=92)
            write_image(tmp / "labels" / (Path(name).stem + ".png"), label)
        gt = ground_truth_model(cam, poses, names)
        (tmp / "gt_sparse").mkdir()
        gt.write_text(str(tmp / "gt_sparse"))
        o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), scene.static_mesh)
        info = {"options": asdict(options), "images": names,
                "distinguishing": [DISTINGUISHING_KINDS[i % 4] for i in range(options.distinguishing_objects)]}
        (tmp / "scene.json").write_text(json.dumps(info, indent=2))
    return info
