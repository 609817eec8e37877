"""The square's options and geometry: facades (copied across the square with
``duplicate_facades``), ground, parked cars, people and distinguishing objects, each with
its material and Cityscapes trainId."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d

from semval.classes import CITYSCAPES_ID, CITYSCAPES_PALETTE
from semval.config import options_from_config
from semval.synthetic.textures import _random_style, facade_texture, graffiti, ground_texture, object_texture

CITYSCAPES_PALETTE_F = CITYSCAPES_PALETTE.astype(np.float64) / 255.0  # mesh vertex colours


DISTINGUISHING_KINDS = ("tree", "sign", "car", "graffiti")


FACADE_HEIGHT_FLOORS = 3.2  # metres per storey


@dataclass(frozen=True)
class SyntheticOptions:
    """Parameters of the synthetic square (config key ``synthetic:``; defaults in the schema)."""

    size: float  # side of the square, metres
    floors: int
    duplicate_facades: bool | str  # True | False | "pair" (only facades 0 and 2 copied)
    distinguishing_objects: int
    num_images: int
    width: int
    height: int
    fov_degrees: float
    ring_radius: float  # camera ring radius as a fraction of the square's size
    path_degrees: float  # how much of the ring the camera walks; over 360: several loops
    parked_cars: int  # per side pair (placed 180-degree symmetric when duplicated)
    people: int
    people_turn_back: bool  # walkers reflect off the square's edges instead of leaving it
    unordered: bool  # image names shuffled: a photo collection without capture order
    layout: str  # square (the ring of four facades) | street (a straight row of houses, walked sideways)
    street_houses: int  # street: houses in the row, each size / street_houses wide ...
    street_styles: int  # ... in this many facade styles repeated along the row (copies of each other)
    street_distance: float  # street: metres from the camera's walk to the facades
    seed: int
    supersample: int
    texture_px_per_m: int

    @classmethod
    def from_config(cls, cfg: dict | None = None) -> SyntheticOptions:
        """From the scene's ``synthetic:`` block; keys it does not set take the schema's defaults."""
        return options_from_config(cls, "synthetic", cfg)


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

    kinds = [DISTINGUISHING_KINDS[i % len(DISTINGUISHING_KINDS)] for i in range(opts.distinguishing_objects)]
    if opts.layout == "street":
        front = _street_facades(opts, rng, textures, add, wall_h, ppm)
        _ground(opts, rng, textures, add, ppm)
        _distinguishing_objects(kinds, front, half, rng, textures, add,
                                lambda pos, yaw, tex: _place_car(add, pos, yaw, tex))
        return _finish(opts, rng, raycaster, materials, textures, static, front)

    _square_facades(opts, rng, textures, add, "graffiti" in kinds)
    sidewalk = _ground(opts, rng, textures, add, ppm)

    def place_car(pos, yaw, tex):
        _place_car(add, pos, yaw, tex)

    _parked_cars(opts, rng, textures, place_car, half - sidewalk - 1.1)
    _distinguishing_objects(kinds, half, half, rng, textures, add, place_car)
    return _finish(opts, rng, raycaster, materials, textures, static, half)


def _square_facades(opts: SyntheticOptions, rng, textures: list, add, graffiti_on_wall_0: bool) -> None:
    """The square's four walls, wall k facing the centre, its texture running left to right as
    seen from inside; with duplicate_facades walls 2 (and 3) copy walls 0 (and 1)."""
    half, wall_h, ppm = opts.size / 2, opts.floors * FACADE_HEIGHT_FLOORS, opts.texture_px_per_m
    styles = [_random_style(rng, opts.size) for _ in range(4)]
    copied = {2, 3} if opts.duplicate_facades is True else {2} if opts.duplicate_facades == "pair" else set()
    for k in copied:
        styles[k] = styles[k - 2]
    facade_textures: list[int] = []
    for k in range(4):
        if k in copied:
            facade_textures.append(facade_textures[k - 2])
            continue
        textures.append(facade_texture(rng, styles[k], opts.size, wall_h, opts.floors, ppm))
        facade_textures.append(len(textures) - 1)
    if graffiti_on_wall_0:  # graffiti only on wall 0: its copy on wall 2 stays clean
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


def _parked_cars(opts: SyntheticOptions, rng, textures: list, place_car, kerb: float) -> None:
    """Cars parked ``kerb`` from the centre along walls 0 and 1 and opposite them: symmetric
    pairs when the facades are duplicated (the copy rotated 180 degrees with the square)."""
    half = opts.size / 2
    for i in range(opts.parked_cars):
        tex_rgb = rng.uniform(0.1, 0.9, 3)
        textures.append(object_texture(rng, tex_rgb, stripes=True))
        tex = len(textures) - 1
        along = float(rng.uniform(-half + 4, half - 4))
        side_angle = (i % 2) * math.pi / 2
        pos = _rotate2d([along, kerb], side_angle)
        place_car(pos, side_angle, tex)
        mirrored = _rotate2d(pos, math.pi)
        if opts.duplicate_facades:
            place_car(mirrored, side_angle + math.pi, tex)
        else:
            textures.append(object_texture(rng, rng.uniform(0.1, 0.9, 3), stripes=True))
            other = _rotate2d([float(rng.uniform(-half + 4, half - 4)), kerb], side_angle + math.pi)
            place_car(other, side_angle + math.pi, len(textures) - 1)


def _place_car(add, pos, yaw, tex) -> None:
    body, rot = _box((4.2, 1.8, 0.9), (pos[0], pos[1], 0.75), yaw)
    cabin, _ = _box((2.2, 1.6, 0.6), (pos[0], pos[1], 1.5), yaw)
    for part in (body, cabin):
        add(part, Material("object", tex, CITYSCAPES_ID["car"], origin=np.array(pos + [0.0]), axes=rot.T),
            is_static=True)


def _ground(opts: SyntheticOptions, rng, textures: list, add, ppm: int) -> float:
    """The ground square (asphalt, paved sidewalks along the edges); returns the sidewalk width."""
    sidewalk = 2.5
    textures.append(ground_texture(rng, opts.size, sidewalk, max(ppm // 2, 16), opts.duplicate_facades))
    ground_mesh, _ = _box((opts.size, opts.size, 0.2), (0, 0, -0.1))
    add(ground_mesh, Material("ground", len(textures) - 1, CITYSCAPES_ID["road"]))
    return sidewalk


def _street_facades(opts: SyntheticOptions, rng, textures: list, add, wall_h: float, ppm: int) -> float:
    """A straight row of ``street_houses`` houses along x at y = ``street_distance``, facing the
    walk, in ``street_styles`` facade styles repeated along the row: house k is a copy of house
    k - street_styles (duplicate_facades false: every house its own). Returns the facades' y."""
    width = opts.size / opts.street_houses
    kinds = opts.street_styles if opts.duplicate_facades else opts.street_houses
    styles = [_random_style(rng, width) for _ in range(kinds)]
    style_textures = []
    for style in styles:
        textures.append(facade_texture(rng, style, width, wall_h, opts.floors, ppm))
        style_textures.append(len(textures) - 1)
    along, inward = np.array([1.0, 0.0, 0.0]), np.array([0.0, -1.0, 0.0])
    front = opts.street_distance
    for k in range(opts.street_houses):
        centre = np.array([-opts.size / 2 + (k + 0.5) * width, front, 0.0])
        mesh, _ = _box((width, 0.3, wall_h), centre - inward * 0.15)
        add(mesh, Material("facade", style_textures[k % kinds], CITYSCAPES_ID["building"],
                           origin=centre - along * width / 2, axes=np.stack([along, inward, [0, 0, 1]]),
                           wall_height=wall_h))
    return front


def _distinguishing_objects(kinds: list[str], front: float, half: float, rng, textures: list, add, place_car) -> None:
    """Distinguishing objects spread along the facade at y = ``front`` (the square's wall 0)."""
    slots = np.linspace(-half + 3, half - 3, max(len(kinds), 1) + 2)[1:-1]
    rng.shuffle(slots)
    for kind, x in zip(kinds, slots):
        if kind == "tree":
            textures.append(object_texture(rng, (0.35, 0.25, 0.15)))
            trunk, rot = _box((0.35, 0.35, 2.6), (x, front - 1.2, 1.3))
            add(trunk, Material("object", len(textures) - 1, CITYSCAPES_ID["vegetation"],
                                origin=np.array([x, front - 1.2, 0.0]), axes=rot.T))
            textures.append(object_texture(rng, (0.2, 0.5, 0.15)))
            crown = o3d.geometry.TriangleMesh.create_sphere(radius=1.5, resolution=12)
            crown.translate((x, front - 1.2, 3.6))
            add(crown, Material("object", len(textures) - 1, CITYSCAPES_ID["vegetation"],
                                origin=np.array([x, front - 1.2, 3.6])))
        elif kind == "sign":
            textures.append(object_texture(rng, rng.uniform(0.4, 1.0, 3), stripes=True))
            sign, rot = _box((2.4, 0.15, 0.8), (x, front - 0.1, 3.0))
            add(sign, Material("object", len(textures) - 1, CITYSCAPES_ID["building"],
                               origin=np.array([x, front, 3.0]), axes=rot.T))
        elif kind == "car":
            textures.append(object_texture(rng, rng.uniform(0.1, 0.9, 3), stripes=True))
            place_car([x, front - 2.5 - 1.1], 0.0, len(textures) - 1)


def _finish(opts: SyntheticOptions, rng, raycaster, materials: dict, textures: list, static, front: float) -> Scene:
    """The scene from its geometry: each geometry's label, and the walking people (in front of
    the facade at ``front``; on a square, turned to one of its four sides)."""
    labels_of_geometry = np.full(len(materials), CITYSCAPES_ID["sky"], np.int32)
    for gid, m in materials.items():
        labels_of_geometry[gid] = m.label
    people = []
    half = opts.size / 2
    for _ in range(opts.people):
        start = np.array([float(rng.uniform(-half + 2, half - 2)), front - 1.6 * float(rng.uniform(0.6, 1.0)), 0.0])
        if opts.layout == "square":
            start[:2] = _rotate2d(start[:2].tolist(), float(rng.integers(0, 4)) * math.pi / 2)
        speed = rng.uniform(-0.5, 0.5, 2)
        people.append((start, np.array([speed[0], speed[1], 0.0])))
    return Scene(opts, raycaster, [materials[i] for i in range(len(materials))], textures, static,
                 labels_of_geometry, people)


def _rotate2d(xy, angle: float) -> list[float]:
    c, s = math.cos(angle), math.sin(angle)
    return [c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]]
