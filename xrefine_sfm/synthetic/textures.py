"""Surface textures: bundled photographs and procedural patterns, packed into one texture atlas.

Detail is defined in metres (noise cell sizes, tile sizes), so it looks the same on every chart whatever
its texel size; every material adds fine multi-scale noise so SIFT finds thousands of keypoints per view.
Photographs are only those shipped inside the scikit-image wheel (no download), all public domain or CC0.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache

import cv2
import numpy as np

from .. import XRefineError
from .mesh import Mesh, Surface

# scikit-image bundled images used as photographs, with their licence as stated in skimage.data.
PHOTOS: dict[str, str] = {
    "astronaut": "NASA Great Images, public domain",
    "brick": "CC0Textures Bricks25, CC0",
    "camera": "Lav Varshney, CC0",
    "chelsea": "Stefan van der Walt, CC0",
    "coffee": "Rachel Michetti, CC0",
    "coins": "Brooklyn Museum, no known copyright restrictions",
    "grass": "DeviantArt linolafett Grass-01, CC0",
    "gravel": "CC0Textures Gravel04, CC0",
    "hubble_deep_field": "NASA HubbleSite, public domain",
    "rocket": "SpaceX, public domain",
}
PICTURES = ("astronaut", "camera", "chelsea", "coffee", "coins", "hubble_deep_field", "rocket")
GUTTER = 2  # texels of replicated border around each chart, so bilinear lookups never bleed


@dataclass
class Atlas:
    """All chart textures in one image; chart i covers texels [origin_i, origin_i + shape_i)."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    origins: np.ndarray  # (S, 2) int64 chart origins (x, y) in texels, inside the gutter
    texel_sizes: np.ndarray  # (S,) float64 metres per texel


@cache
def load_photo(name: str) -> np.ndarray:
    """A bundled scikit-image photograph as float32 RGB in [0, 1]."""
    import skimage.data

    try:
        image = np.asarray(getattr(skimage.data, name)())
    except Exception as err:  # a missing bundled file would make skimage try a download
        raise XRefineError(f"skimage.data.{name}: cannot load the bundled photograph ({err})") from err
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return image[:, :, :3].astype(np.float32) / 255.0


def build_atlas(mesh: Mesh, texel_sizes: np.ndarray, rng: np.random.Generator) -> Atlas:
    """Generate every surface's texture at its texel size and shelf-pack them into one atlas."""
    charts = [
        make_texture(s.material, rng, _chart_shape(s, t), float(t))
        for s, t in zip(mesh.surfaces, texel_sizes)
    ]
    padded = [cv2.copyMakeBorder(c, GUTTER, GUTTER, GUTTER, GUTTER, cv2.BORDER_REPLICATE) for c in charts]
    total = sum(p.shape[0] * p.shape[1] for p in padded)
    width = max(max(p.shape[1] for p in padded), 2048, int(np.sqrt(total) * 1.05))
    origins = np.zeros((len(padded), 2), np.int64)
    x = y = shelf = 0
    for i in sorted(range(len(padded)), key=lambda i: (-padded[i].shape[0], i)):
        h, w = padded[i].shape[:2]
        if x + w > width:
            x, y, shelf = 0, y + shelf, 0
        origins[i] = (x, y)
        x, shelf = x + w, max(shelf, h)
    image = np.zeros((y + shelf, width, 3), np.uint8)
    for (x, y), p in zip(origins, padded):
        image[y : y + p.shape[0], x : x + p.shape[1]] = p
    return Atlas(image, origins + GUTTER, np.asarray(texel_sizes, np.float64))


def vertex_atlas_coordinates(mesh: Mesh, atlas: Atlas) -> np.ndarray:
    """(V, 2) atlas coordinates (x, y) of every vertex; texel (i, j) has its centre at (i, j)."""
    coords = []
    for i, s in enumerate(mesh.surfaces):
        coords.append(atlas.origins[i] + s.st / atlas.texel_sizes[i] - 0.5)
    return np.concatenate(coords)


def _chart_shape(surface: Surface, texel: float) -> tuple[int, int]:
    return int(np.ceil(surface.size[1] / texel)) + 1, int(np.ceil(surface.size[0] / texel)) + 1


# ----------------------------------------------------------------------------------------------------------
# Materials: each returns (h, w, 3) uint8 RGB; rows follow t (upwards on walls), columns follow s.


def make_texture(material: str, rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """One chart's texture of the named material family."""
    base = MATERIALS[material](rng, shape, texel)
    detail = 1.0 + 0.16 * noise(rng, shape, texel, 2 * texel, 0.02, beta=0.0)
    image = np.clip(base * detail[:, :, None], 0.0, 1.0)
    image = (image * 255.0 + 0.5).astype(np.uint8)
    _draw_marks(image, rng, texel, density=MARK_DENSITY.get(material, 0.0))
    return image


def noise(
    rng: np.random.Generator,
    shape: tuple[int, int],
    texel: float,
    min_cell: float,
    max_cell: float,
    beta: float = 0.7,
    aspect: float = 1.0,
) -> np.ndarray:
    """Zero-mean, unit-variance multi-scale value noise with cells from min_cell to max_cell metres.

    Octave amplitudes grow as cell**beta; `aspect` > 1 stretches the cells along s (wood grain).
    """
    h, w = shape
    total = np.zeros(shape, np.float32)
    cells = [max(min_cell, 2.0 * texel)]
    while cells[-1] * 2.0 <= max_cell:
        cells.append(cells[-1] * 2.0)
    for cell in cells:
        gh = int(np.ceil(h * texel / cell)) + 3
        gw = int(np.ceil(w * texel / (cell * aspect))) + 3
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        up = cv2.resize(
            grid,
            (int(round(gw * cell * aspect / texel)), int(round(gh * cell / texel))),
            interpolation=cv2.INTER_CUBIC,
        )
        oy, ox = rng.integers(0, up.shape[0] - h + 1), rng.integers(0, up.shape[1] - w + 1)
        total += cell**beta * up[oy : oy + h, ox : ox + w]
    return (total - total.mean()) / max(float(total.std()), 1e-12)


def _colour(
    rng: np.random.Generator,
    value: tuple[float, float],
    saturation: tuple[float, float],
    hue: tuple[float, float] = (0.0, 180.0),
) -> np.ndarray:
    """A random RGB colour in [0, 1] from HSV ranges (OpenCV hue scale 0-180)."""
    hsv = np.array(
        [[[rng.uniform(*hue), rng.uniform(*saturation) * 255, rng.uniform(*value) * 255]]], np.uint8
    )
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0].astype(np.float32) / 255.0


def _palette(t: np.ndarray, colours: list[np.ndarray]) -> np.ndarray:
    """Map t in [0, 1] piecewise-linearly through the colours."""
    knots = np.linspace(0.0, 1.0, len(colours))
    return np.stack([np.interp(t, knots, [c[k] for c in colours]).astype(np.float32) for k in range(3)], -1)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def _tiled_photo(
    rng: np.random.Generator, name: str, shape: tuple[int, int], texel: float, tile_m: float
) -> np.ndarray:
    """A photograph tiled across the chart with a physical tile width of tile_m metres."""
    photo = load_photo(name)
    tw = max(4, int(round(tile_m / texel)))
    th = max(4, int(round(tile_m * photo.shape[0] / photo.shape[1] / texel)))
    interp = cv2.INTER_AREA if tw < photo.shape[1] else cv2.INTER_CUBIC
    tile = cv2.resize(photo, (tw, th), interpolation=interp)[::-1]
    reps = (shape[0] // th + 2, shape[1] // tw + 2)
    tiled = np.tile(tile, (reps[0], reps[1], 1))
    oy, ox = rng.integers(0, th), rng.integers(0, tw)
    return np.clip(tiled[oy : oy + shape[0], ox : ox + shape[1]], 0.0, 1.0)


def _paste_pictures(
    rng: np.random.Generator, image: np.ndarray, texel: float, count: int, size_m: tuple[float, float]
) -> None:
    """Paste framed photographs (upright when t points up) at random places, in place."""
    h, w = image.shape[:2]
    for _ in range(count):
        photo = load_photo(PICTURES[rng.integers(len(PICTURES))])
        pw = int(round(rng.uniform(*size_m) / texel))
        ph = int(round(pw * photo.shape[0] / photo.shape[1]))
        frame = max(2, pw // 25)
        if pw + 2 * frame >= w or ph + 2 * frame >= h or pw < 8:
            continue
        y, x = rng.integers(0, h - ph - 2 * frame), rng.integers(0, w - pw - 2 * frame)
        image[y : y + ph + 2 * frame, x : x + pw + 2 * frame] = _colour(rng, (0.05, 0.9), (0.0, 0.5))
        interp = cv2.INTER_AREA if pw < photo.shape[1] else cv2.INTER_CUBIC
        image[y + frame : y + frame + ph, x + frame : x + frame + pw] = cv2.resize(
            photo, (pw, ph), interpolation=interp
        )[::-1]


def _plaster(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Light, faintly mottled wall plaster."""
    base = _colour(rng, (0.55, 0.85), (0.05, 0.3))
    n = noise(rng, shape, texel, 0.01, 0.8)
    return base * (1.0 + 0.22 * n)[:, :, None]


def _paint(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Blotches of three paint colours."""
    t = _sigmoid(1.6 * noise(rng, shape, texel, 0.01, 0.6))
    return _palette(t, [_colour(rng, (0.2, 0.95), (0.1, 0.6)) for _ in range(3)])


def _posters(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Plaster with framed photographs hung on it."""
    image = _plaster(rng, shape, texel)
    area = shape[0] * shape[1] * texel * texel
    _paste_pictures(rng, image, texel, int(rng.poisson(1.2 * area)) + 1, (0.3, 1.1))
    return image


def _pictures(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Paint with small photographs (labels, prints) on it."""
    image = _paint(rng, shape, texel)
    _paste_pictures(rng, image, texel, 1 + int(rng.integers(3)), (0.08, 0.5))
    return image


def _tiles(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """A tiled photograph (bricks or gravel) under a slowly varying tint."""
    name = ("brick", "gravel")[rng.integers(2)]
    photo = _tiled_photo(rng, name, shape, texel, rng.uniform(0.5, 1.5))
    tint = _palette(
        _sigmoid(noise(rng, shape, texel, 0.1, 2.0)), [_colour(rng, (0.6, 1.0), (0.1, 0.5)) for _ in range(2)]
    )
    return photo * tint * 1.3


def _brick(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Brick wall photograph, tiled and tinted."""
    photo = _tiled_photo(rng, "brick", shape, texel, rng.uniform(0.8, 1.6))
    return (
        photo
        * _colour(rng, (0.8, 1.0), (0.1, 0.4))
        * (1.0 + 0.15 * noise(rng, shape, texel, 0.05, 2.0))[..., None]
    )


def _stone(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Stone: gravel photograph over multi-scale coloured noise."""
    photo = _tiled_photo(rng, "gravel", shape, texel, rng.uniform(0.3, 0.9))
    t = _sigmoid(1.5 * noise(rng, shape, texel, 0.01, 0.5))
    colours = [_colour(rng, (0.3, 0.9), (0.0, 0.35)) for _ in range(3)]
    return 0.55 * _palette(t, colours) + 0.6 * photo


def _wood(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Wood grain: stretched noise bent into rings, in browns."""
    grain = noise(rng, shape, texel, 0.004, 0.2, beta=0.4, aspect=8.0)
    rings = np.sin(12.0 * grain + 3.0 * noise(rng, shape, texel, 0.05, 0.4))
    t = np.clip(0.5 + 0.3 * rings + 0.15 * grain, 0.0, 1.0)
    brown = (8.0, 22.0)
    return _palette(
        t, [_colour(rng, (0.25, 0.45), (0.5, 0.8), brown), _colour(rng, (0.55, 0.85), (0.3, 0.6), brown)]
    )


def _ground(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Gravel or grass, tiled, under large-scale colour variation."""
    name = ("gravel", "grass")[rng.integers(2)]
    photo = _tiled_photo(rng, name, shape, texel, rng.uniform(0.6, 1.4))
    t = _sigmoid(2.0 * noise(rng, shape, texel, 0.05, 4.0))
    return photo * _palette(t, [_colour(rng, (0.6, 1.0), (0.1, 0.5)) for _ in range(2)]) * 1.4


def _window(rng: np.random.Generator, shape: tuple[int, int], texel: float) -> np.ndarray:
    """Dark glass reflecting a photograph."""
    photo = load_photo(PICTURES[rng.integers(len(PICTURES))])
    reflection = cv2.resize(photo, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)[::-1]
    return 0.15 + 0.55 * reflection * _colour(rng, (0.6, 1.0), (0.0, 0.3))


MATERIALS = {
    "plaster": _plaster,
    "paint": _paint,
    "posters": _posters,
    "pictures": _pictures,
    "tiles": _tiles,
    "brick": _brick,
    "stone": _stone,
    "wood": _wood,
    "ground": _ground,
    "window": _window,
}
MARK_DENSITY = {"plaster": 12.0, "paint": 20.0, "posters": 6.0, "pictures": 15.0, "wood": 4.0, "stone": 8.0}


def _draw_marks(image: np.ndarray, rng: np.random.Generator, texel: float, density: float) -> None:
    """Anti-aliased dots, rings, bars and strokes (density per m^2 for 6-120 mm marks), for blob and corner
    features. On coarse charts the marks grow to at least two texels and become rarer, covering the same area."""
    h, w = image.shape[:2]
    smallest = max(0.006, 2.0 * texel)
    largest = max(0.12, 20.0 * smallest)
    count = int(rng.poisson(density * h * w * texel * texel * (0.006 / smallest) ** 2))
    shift = 4  # sub-texel positions for cv2 drawing
    scale = 1 << shift
    for _ in range(count):
        colour = tuple(int(c) for c in 0.5 * rng.integers(0, 256, 3) + rng.uniform(0, 128))  # muted
        cx, cy = rng.uniform(0, w) * scale, rng.uniform(0, h) * scale
        size = np.exp(rng.uniform(np.log(smallest), np.log(largest))) / texel * scale
        kind = rng.integers(4)
        if kind == 0:
            cv2.circle(image, (int(cx), int(cy)), max(int(size), scale), colour, -1, cv2.LINE_AA, shift)
        elif kind == 1:
            cv2.circle(
                image,
                (int(cx), int(cy)),
                max(int(size), scale),
                colour,
                max(1, int(size / scale / 4)),
                cv2.LINE_AA,
                shift,
            )
        elif kind == 2:
            half = size * rng.uniform(0.3, 1.0)
            cv2.rectangle(
                image,
                (int(cx - size), int(cy - half)),
                (int(cx + size), int(cy + half)),
                colour,
                -1,
                cv2.LINE_AA,
                shift,
            )
        else:
            angle = rng.uniform(0, np.pi)
            dx, dy = 2 * size * np.cos(angle), 2 * size * np.sin(angle)
            cv2.line(
                image,
                (int(cx - dx), int(cy - dy)),
                (int(cx + dx), int(cy + dy)),
                colour,
                max(1, int(size / scale / 5)),
                cv2.LINE_AA,
                shift,
            )
