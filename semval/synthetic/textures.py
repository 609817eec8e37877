"""Procedural textures of the square: value noise, facades with windows, doors and shop
fronts, graffiti, the ground and object surfaces."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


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
