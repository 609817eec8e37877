"""Built-in synthetic doppelganger scene: a square lined with facades, rendered by ray casting.

The scene exists to reproduce the failure the workflow validates against: with
``duplicate_facades`` the opposite facades (and the ground) are 180-degree copies of each
other, so SIFT matches join the two sides and COLMAP folds the square. A configurable number
of distinguishing objects (tree, shop sign, parked car, graffiti) stands on one side only, so
a correct reconstruction stays possible in principle, as in a real square.

Everything is rendered with Open3D's ``RaycastingScene``: per pixel we find the hit surface,
look up its material (facade texture, ground texture, object texture, sky) and its
Cityscapes trainId. Outputs: JPEG images, label PNGs, the ground-truth cameras as a COLMAP
text model with the same image names, and the ground-truth static mesh as PLY.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import semval  # noqa: F401  (import order: cv2 before pycolmap)
import cv2
import numpy as np
import open3d as o3d
import pycolmap

from semval.classes import CITYSCAPES_ID, CITYSCAPES_PALETTE
from semval.io import atomic_directory, write_image

CITYSCAPES_PALETTE_F = CITYSCAPES_PALETTE.astype(np.float64) / 255.0  # mesh vertex colours
DISTINGUISHING_KINDS = ("tree", "sign", "car", "graffiti")
FACADE_HEIGHT_FLOORS = 3.2  # metres per storey


@dataclass(frozen=True)
class SyntheticOptions:
    """Parameters of the synthetic square (config key ``synthetic:``)."""

    size: float = 20.0  # side of the square, metres
    floors: int = 3
    duplicate_facades: bool = True
    distinguishing_objects: int = 2
    num_images: int = 36
    width: int = 640
    height: int = 480
    fov_degrees: float = 65.0
    ring_radius: float = 0.2  # camera ring radius as a fraction of the square's size
    path_degrees: float = 360.0  # how much of the ring the camera walks
    parked_cars: int = 1  # per side pair (placed 180-degree symmetric when duplicated)
    people: int = 4
    seed: int = 0
    supersample: int = 2
    texture_px_per_m: int = 96

    @classmethod
    def from_config(cls, cfg: dict) -> "SyntheticOptions":
        known = {f for f in cls.__dataclass_fields__}
        return cls(**{k: v for k, v in cfg.items() if k in known})


# --------------------------------------------------------------------------- textures


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise in [0, 1] with features about ``cell`` pixels across."""
    gh = max(2, int(math.ceil(shape[0] / cell)) + 1)
    gw = max(2, int(math.ceil(shape[1] / cell)) + 1)
    grid = rng.random((gh, gw), dtype=np.float32)
    return cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _fractal_noise(rng: np.random.Generator, shape: tuple[int, int], cells=(64, 16, 4, 1.5)) -> np.ndarray:
    """Noise at several scales (so SIFT finds features near and far), zero mean."""
    total = np.zeros(shape, np.float32)
    for k, cell in enumerate(cells):
        total += (_value_noise(rng, shape, cell) - 0.5) * (0.6 ** k)
    return total


@dataclass
class FacadeStyle:
    """What makes one facade look unlike another: material, colours, window layout."""

    wall_rgb: tuple[float, float, float]
    material: str  # brick | plaster | stone
    window_width: float
    window_height: float
    window_spacing: float
    window_offset: float
    frame_rgb: tuple[float, float, float]
    door_positions: tuple[float, ...]
    shopfront: bool
    cornice_rgb: tuple[float, float, float]


def _random_style(rng: np.random.Generator, width_m: float) -> FacadeStyle:
    spacing = float(rng.uniform(2.2, 3.6))
    return FacadeStyle(
        wall_rgb=tuple(float(c) for c in rng.uniform(0.25, 0.85, 3)),
        material=str(rng.choice(["brick", "plaster", "stone"])),
        window_width=float(rng.uniform(0.8, 1.5)),
        window_height=float(rng.uniform(1.2, 2.0)),
        window_spacing=spacing,
        window_offset=float(rng.uniform(0, spacing)),
        frame_rgb=tuple(float(c) for c in rng.uniform(0.0, 1.0, 3)),
        door_positions=tuple(float(p) for p in rng.uniform(1.5, width_m - 1.5, int(rng.integers(1, 3)))),
        shopfront=bool(rng.random() < 0.5),
        cornice_rgb=tuple(float(c) for c in rng.uniform(0.3, 0.95, 3)),
    )


def facade_texture(rng: np.random.Generator, style: FacadeStyle, width_m: float, height_m: float,
                   floors: int, ppm: int) -> np.ndarray:
    """An RGB float32 facade image (row 0 = top of the wall, column 0 = left seen from inside)."""
    h, w = int(round(height_m * ppm)), int(round(width_m * ppm))
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32) / ppm  # metres from top-left
    z = height_m - ys  # height above ground
    wall = np.empty((h, w, 3), np.float32)
    wall[:] = style.wall_rgb
    grain = _fractal_noise(rng, (h, w))
    if style.material == "brick":
        brick_h, brick_w = 0.075, 0.22
        row = np.floor(z / brick_h)
        shifted = xs + (row % 2) * brick_w / 2
        col = np.floor(shifted / brick_w)
        brick_id = (row * 7919 + col * 104729).astype(np.int64)
        tint = (np.sin(brick_id * 12.9898) * 43758.5453) % 1.0  # per-brick variation
        wall *= (0.8 + 0.35 * tint)[..., None]
        mortar = ((z % brick_h) < 0.012) | ((shifted % brick_w) < 0.012)
        wall[mortar] = (0.78, 0.76, 0.72)
    elif style.material == "stone":
        block_h, block_w = 0.45, 0.9
        row = np.floor(z / block_h)
        shifted = xs + (row % 2) * block_w / 3
        joint = ((z % block_h) < 0.02) | ((shifted % block_w) < 0.02)
        wall *= (0.9 + 0.2 * ((np.floor(shifted / block_w) * 31 + row * 17) % 5 / 4))[..., None]
        wall[joint] *= 0.55
    wall *= (1.0 + 0.35 * grain)[..., None]

    # Windows: a regular grid per storey, each with frame, mullions, sill and a dim reflection.
    floor_h = height_m / floors
    n_cols = int((width_m - style.window_offset) // style.window_spacing) + 1
    for f in range(floors):
        base = f * floor_h + 0.9
        if f == 0 and style.shopfront:
            continue
        for c in range(n_cols):
            x0 = style.window_offset + c * style.window_spacing
            if x0 + style.window_width > width_m - 0.3 or x0 < 0.3:
                continue
            if f == 0 and any(abs(x0 + style.window_width / 2 - d) < 1.5 for d in style.door_positions):
                continue
            _paint_window(wall, ppm, height_m, x0, base, style, rng)
    if style.shopfront:
        _paint_shopfront(wall, ppm, height_m, width_m, style, rng)
    for d in style.door_positions:
        _paint_rect(wall, ppm, height_m, d - 0.6, 0.0, d + 0.6, 2.3, np.array(style.frame_rgb) * 0.5)
        _paint_rect(wall, ppm, height_m, d - 0.5, 0.0, d + 0.5, 2.2,
                    np.array(style.frame_rgb) * 0.8 + 0.1 * rng.random(3))
    # Cornices between storeys.
    for f in range(1, floors + 1):
        zc = f * floor_h - 0.15
        _paint_rect(wall, ppm, height_m, 0, zc, width_m, zc + 0.2, np.array(style.cornice_rgb))
    return np.clip(wall, 0, 1)


def _paint_rect(img, ppm, height_m, x0, z0, x1, z1, rgb):
    r0, r1 = int((height_m - z1) * ppm), int((height_m - z0) * ppm)
    c0, c1 = int(x0 * ppm), int(x1 * ppm)
    img[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = rgb


def _paint_window(wall, ppm, height_m, x0, z0, style, rng):
    ww, wh = style.window_width, style.window_height
    frame = np.array(style.frame_rgb)
    _paint_rect(wall, ppm, height_m, x0 - 0.08, z0 - 0.08, x0 + ww + 0.08, z0 + wh + 0.08, frame)
    r0, r1 = int((height_m - z0 - wh) * ppm), int((height_m - z0) * ppm)
    c0, c1 = int(x0 * ppm), int((x0 + ww) * ppm)
    gh, gw = r1 - r0, c1 - c0
    yy, xx = np.mgrid[0:gh, 0:gw].astype(np.float32)
    glass = 0.12 + 0.25 * (xx / max(gw, 1)) * (1 - yy / max(gh, 1)) + 0.05 * rng.random()
    pane = np.stack([glass * 0.8, glass * 0.9, glass * 1.1], axis=-1)
    if rng.random() < 0.5:  # a curtain on one side
        cw = int(gw * rng.uniform(0.2, 0.45))
        pane[:, :cw] = rng.uniform(0.3, 0.9, 3)
    wall[r0:r1, c0:c1] = pane
    mull = max(1, int(0.05 * ppm))
    wall[r0:r1, c0 + gw // 2 - mull // 2: c0 + gw // 2 + mull] = frame
    wall[r0 + gh // 3 - mull // 2: r0 + gh // 3 + mull, c0:c1] = frame
    _paint_rect(wall, ppm, height_m, x0 - 0.15, z0 - 0.2, x0 + ww + 0.15, z0 - 0.08, frame * 0.7 + 0.2)


def _paint_shopfront(wall, ppm, height_m, width_m, style, rng):
    x = 0.6
    while x < width_m - 3.0:
        w = float(rng.uniform(2.0, 3.5))
        _paint_rect(wall, ppm, height_m, x, 0.3, x + w, 2.6, np.array(style.frame_rgb) * 0.4)
        _paint_rect(wall, ppm, height_m, x + 0.1, 0.4, x + w - 0.1, 2.5, (0.15, 0.17, 0.2))
        x += w + float(rng.uniform(0.8, 2.0))


def graffiti(rng: np.random.Generator, texture: np.ndarray, ppm: int, height_m: float) -> np.ndarray:
    """Paint colourful strokes near the ground of a copy of ``texture``."""
    out = texture.copy()
    h, w = out.shape[:2]
    x0 = int(rng.uniform(0.2, 0.6) * w)
    for _ in range(14):
        pts = np.stack([x0 + rng.normal(0, 1.2 * ppm, 6), h - rng.uniform(0.3, 2.0, 6) * ppm], axis=1)
        colour = tuple(float(c) for c in rng.uniform(0, 1, 3))
        cv2.polylines(out, [pts.astype(np.int32)], False, colour, thickness=int(0.08 * ppm) + 1)
    return out


def ground_texture(rng: np.random.Generator, size: float, sidewalk: float, ppm: int,
                   symmetric: bool) -> np.ndarray:
    """Asphalt in the middle, paving stones along the facades; 180-degree symmetric if asked."""
    n = int(round(size * ppm))
    noise = _fractal_noise(rng, (n, n), cells=(48, 12, 3, 1.2))
    if symmetric:
        noise = 0.5 * (noise + noise[::-1, ::-1])
    ys, xs = (np.mgrid[0:n, 0:n].astype(np.float32) + 0.5) / ppm - size / 2
    edge = np.maximum(np.abs(xs), np.abs(ys))
    on_sidewalk = edge > size / 2 - sidewalk
    img = np.empty((n, n, 3), np.float32)
    img[:] = (0.32, 0.32, 0.34)
    paver = (np.abs(xs) % 0.4 < 0.02) | (np.abs(ys) % 0.4 < 0.02)
    img[on_sidewalk] = (0.62, 0.58, 0.55)
    img[on_sidewalk & paver] = (0.42, 0.40, 0.38)
    img *= (1.0 + 0.6 * noise)[..., None]
    curb = np.abs(edge - (size / 2 - sidewalk)) < 0.08
    img[curb] = (0.8, 0.8, 0.78)
    return np.clip(img, 0, 1)


def object_texture(rng: np.random.Generator, rgb, px: int = 128, stripes: bool = False) -> np.ndarray:
    """A small tileable-enough texture for an object (noise, optional stripes)."""
    noise = _fractal_noise(rng, (px, px), cells=(32, 8, 2))
    img = np.empty((px, px, 3), np.float32)
    img[:] = rgb
    if stripes:
        band = (np.arange(px) // 10 % 2).astype(np.float32)
        img *= (0.7 + 0.5 * band)[None, :, None]
    img *= (1.0 + 0.6 * noise)[..., None]
    return np.clip(img, 0, 1)


# --------------------------------------------------------------------------- geometry


@dataclass
class Material:
    """How to colour a hit: a texture and the mapping from 3D point to texture pixel."""

    kind: str  # facade | ground | object
    texture: int
    label: int
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    axes: np.ndarray = field(default_factory=lambda: np.eye(3))  # rows: local x, y, z in world
    wall_height: float = 0.0


@dataclass
class Scene:
    options: SyntheticOptions
    raycaster: o3d.t.geometry.RaycastingScene
    materials: list[Material]  # indexed by Open3D geometry id
    textures: list[np.ndarray]
    static_mesh: o3d.geometry.TriangleMesh
    labels_of_geometry: np.ndarray
    people: list[tuple[np.ndarray, np.ndarray]]  # (start, velocity per frame)


def _box(size_xyz, centre, yaw=0.0) -> tuple[o3d.geometry.TriangleMesh, np.ndarray]:
    mesh = o3d.geometry.TriangleMesh.create_box(*size_xyz)
    mesh.translate(-np.asarray(size_xyz) / 2)
    rot = _yaw_matrix(yaw)
    mesh.rotate(rot, center=(0, 0, 0))
    mesh.translate(centre)
    return mesh, rot


def _yaw_matrix(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def build_scene(opts: SyntheticOptions) -> Scene:
    """Lay out facades, ground and objects; deterministic for ``opts.seed``."""
    rng = np.random.default_rng(opts.seed)
    half = opts.size / 2
    wall_h = opts.floors * FACADE_HEIGHT_FLOORS
    ppm = opts.texture_px_per_m
    textures: list[np.ndarray] = []
    materials: dict[int, Material] = {}
    raycaster = o3d.t.geometry.RaycastingScene()
    static = o3d.geometry.TriangleMesh()

    def add(mesh: o3d.geometry.TriangleMesh, material: Material, is_static: bool = True) -> int:
        nonlocal static
        mesh.compute_triangle_normals()
        gid = raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        materials[gid] = material
        if is_static:
            coloured = o3d.geometry.TriangleMesh(mesh)
            rgb = np.array(CITYSCAPES_PALETTE_F[material.label])
            coloured.paint_uniform_color(rgb)
            static += coloured
        return gid

    # Facades: wall k faces the square's centre; its texture runs left to right as seen from inside.
    styles = [_random_style(rng, opts.size) for _ in range(4)]
    if opts.duplicate_facades:
        styles[2], styles[3] = styles[0], styles[1]
    facade_textures: list[int] = []
    for k in range(4):
        if opts.duplicate_facades and k >= 2:
            facade_textures.append(facade_textures[k - 2])
            continue
        textures.append(facade_texture(rng, styles[k], opts.size, wall_h, opts.floors, ppm))
        facade_textures.append(len(textures) - 1)

    kinds = [DISTINGUISHING_KINDS[i % len(DISTINGUISHING_KINDS)] for i in range(opts.distinguishing_objects)]
    if "graffiti" in kinds:  # graffiti only on wall 0: its copy on wall 2 stays clean
        textures.append(graffiti(rng, textures[facade_textures[0]], ppm, wall_h))
        facade_textures[0] = len(textures) - 1

    for k in range(4):
        angle = k * math.pi / 2  # wall 0 at +y, wall 1 at -x, wall 2 at -y, wall 3 at +x
        inward = -np.array([-math.sin(angle), math.cos(angle), 0.0])
        centre = -inward * half
        left_to_right = np.array([math.cos(angle), math.sin(angle), 0.0])  # seen from inside
        origin = centre - left_to_right * half
        mesh, _ = _box((opts.size + 0.6, 0.3, wall_h), centre - inward * 0.15, yaw=angle)
        add(mesh, Material("facade", facade_textures[k], CITYSCAPES_ID["building"], origin=origin,
                           axes=np.stack([left_to_right, inward, [0, 0, 1]]), wall_height=wall_h))

    sidewalk = 2.5
    textures.append(ground_texture(rng, opts.size, sidewalk, max(ppm // 2, 16), opts.duplicate_facades))
    ground_tex = len(textures) - 1
    ground_mesh, _ = _box((opts.size, opts.size, 0.2), (0, 0, -0.1))
    add(ground_mesh, Material("ground", ground_tex, CITYSCAPES_ID["road"]))

    # Parked cars: symmetric pairs when duplicated (the copy is rotated 180 degrees with the square).
    def place_car(pos, yaw, tex):
        body, rot = _box((4.2, 1.8, 0.9), (pos[0], pos[1], 0.75), yaw)
        cabin, _ = _box((2.2, 1.6, 0.6), (pos[0], pos[1], 1.5), yaw)
        for part in (body, cabin):
            add(part, Material("object", tex, CITYSCAPES_ID["car"], origin=np.array(pos + [0.0]),
                               axes=rot.T), is_static=True)

    for i in range(opts.parked_cars):
        tex_rgb = rng.uniform(0.1, 0.9, 3)
        textures.append(object_texture(rng, tex_rgb, stripes=True))
        tex = len(textures) - 1
        along = float(rng.uniform(-half + 4, half - 4))
        side_angle = (i % 2) * math.pi / 2
        pos = _rotate2d([along, half - sidewalk - 1.1], side_angle)
        place_car(pos, side_angle, tex)
        mirrored = _rotate2d(pos, math.pi)
        if opts.duplicate_facades:
            place_car(mirrored, side_angle + math.pi, tex)
        else:
            textures.append(object_texture(rng, rng.uniform(0.1, 0.9, 3), stripes=True))
            other = _rotate2d([float(rng.uniform(-half + 4, half - 4)), half - sidewalk - 1.1],
                              side_angle + math.pi)
            place_car(other, side_angle + math.pi, len(textures) - 1)

    # Distinguishing objects, all in front of wall 0 (the +y side).
    slots = np.linspace(-half + 3, half - 3, max(len(kinds), 1) + 2)[1:-1]
    rng.shuffle(slots)
    for kind, x in zip(kinds, slots):
        if kind == "tree":
            textures.append(object_texture(rng, (0.35, 0.25, 0.15)))
            trunk, rot = _box((0.35, 0.35, 2.6), (x, half - 1.2, 1.3))
            add(trunk, Material("object", len(textures) - 1, CITYSCAPES_ID["vegetation"],
                                origin=np.array([x, half - 1.2, 0.0]), axes=rot.T))
            textures.append(object_texture(rng, (0.2, 0.5, 0.15)))
            crown = o3d.geometry.TriangleMesh.create_sphere(radius=1.5, resolution=12)
            crown.translate((x, half - 1.2, 3.6))
            add(crown, Material("object", len(textures) - 1, CITYSCAPES_ID["vegetation"],
                                origin=np.array([x, half - 1.2, 3.6])))
        elif kind == "sign":
            textures.append(object_texture(rng, rng.uniform(0.4, 1.0, 3), stripes=True))
            sign, rot = _box((2.4, 0.15, 0.8), (x, half - 0.1, 3.0))
            add(sign, Material("object", len(textures) - 1, CITYSCAPES_ID["building"],
                               origin=np.array([x, half, 3.0]), axes=rot.T))
        elif kind == "car":
            textures.append(object_texture(rng, rng.uniform(0.1, 0.9, 3), stripes=True))
            place_car([x, half - sidewalk - 1.1], 0.0, len(textures) - 1)

    labels_of_geometry = np.full(len(materials), CITYSCAPES_ID["sky"], np.int32)
    for gid, m in materials.items():
        labels_of_geometry[gid] = m.label
    people = []
    for _ in range(opts.people):
        start = np.array([float(rng.uniform(-half + 2, half - 2)), half - 1.6 * float(rng.uniform(0.6, 1.0)), 0.0])
        start[:2] = _rotate2d(start[:2].tolist(), float(rng.integers(0, 4)) * math.pi / 2)
        speed = rng.uniform(-0.5, 0.5, 2)
        people.append((start, np.array([speed[0], speed[1], 0.0])))
    return Scene(opts, raycaster, [materials[i] for i in range(len(materials))], textures, static,
                 labels_of_geometry, people)


def _rotate2d(xy, angle: float) -> list[float]:
    c, s = math.cos(angle), math.sin(angle)
    return [c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]]


# --------------------------------------------------------------------------- cameras


@dataclass(frozen=True)
class PinholeCamera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def scaled(self, factor: int) -> "PinholeCamera":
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
    """(R cam_from_world, centre) for each frame: a walk on a ring, looking outward with jitter."""
    rng = np.random.default_rng(opts.seed + 1)
    radius = opts.ring_radius * opts.size
    poses = []
    for i in range(opts.num_images):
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


# --------------------------------------------------------------------------- rendering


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


def _cast_people(scene: Scene, rays: np.ndarray, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Hit distance and index of the walking people at ``frame`` (a small scene built per frame)."""
    if not scene.people:
        return np.full(rays.shape[0], np.inf, np.float32), np.zeros(rays.shape[0], np.int64)
    walkers = o3d.t.geometry.RaycastingScene()
    for start, velocity in scene.people:
        body = o3d.geometry.TriangleMesh.create_cylinder(radius=0.28, height=1.75, resolution=16)
        body.translate(start + velocity * frame + np.array([0, 0, 0.875]))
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


# --------------------------------------------------------------------------- outputs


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
    return [f"frame_{i:04d}.jpg" for i in range(opts.num_images)]


def render_scene(opts: SyntheticOptions, out_dir: Path, progress=None) -> dict:
    """Render every frame and write images/, labels/, gt_sparse/ (text), mesh.ply, scene.json."""
    out_dir = Path(out_dir)
    with atomic_directory(out_dir) as tmp:
        (tmp / "images").mkdir()
        (tmp / "labels").mkdir()
        scene = build_scene(opts)
        cam = camera_intrinsics(opts)
        poses = camera_path(opts)
        names = image_names(opts)
        for i, ((rot, centre), name) in enumerate(zip(poses, names)):
            image, label = render_frame(scene, rot, centre, i, cam)
            write_image(tmp / "images" / name, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), jpeg_quality=92)
            write_image(tmp / "labels" / (Path(name).stem + ".png"), label)
            if progress is not None:
                progress(i + 1, len(names))
        gt = ground_truth_model(cam, poses, names)
        (tmp / "gt_sparse").mkdir()
        gt.write_text(str(tmp / "gt_sparse"))
        o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), scene.static_mesh)
        info = {"options": asdict(opts), "images": names,
                "distinguishing": [DISTINGUISHING_KINDS[i % 4] for i in range(opts.distinguishing_objects)]}
        (tmp / "scene.json").write_text(json.dumps(info, indent=2))
    return info
