"""Surface textures for simulated scenes: real photographs and seeded procedural patterns.

Textures are named, so that a scene says *which* picture covers a face and the renderer
loads it once. Names are ``"photo:<skimage.data name>"`` (photographs that ship inside
scikit-image, no download), ``"<kind>:<k>"`` for procedural patterns (``noise``, ``bricks``,
``wood``, ``tiles``; ``k`` seeds the pattern, so the same name is always the same picture) and
``"plain:<colour>"`` for uniform, featureless surfaces.

Two disjoint sets exist: :data:`TEST_TEXTURES`, which every scene that tests and benchmarks
use, and :data:`VOCABULARY_TEXTURES`, kept apart for training a loop-closure vocabulary, so
that a vocabulary is never evaluated on the pictures it was trained on.

Images are float32 RGB in [0, 1], row 0 at the top, shape (H, W, 3).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

FloatImage = NDArray[np.float32]

#: Largest side (pixels) a photograph keeps; bigger ones are downsampled.
PHOTO_MAX_SIDE = 512
#: Side (pixels) of procedural textures.
PROCEDURAL_SIZE = 256
#: Mip levels kept per texture (level 0 is the full image).
MAX_LEVELS = 8

_PLAIN_COLOURS = {
    "white": (0.86, 0.86, 0.84),
    "grey": (0.55, 0.55, 0.56),
    "beige": (0.80, 0.74, 0.63),
    "ivory": (0.90, 0.88, 0.80),
    "slate": (0.42, 0.45, 0.50),
}

#: Textures of the scenes that tests, benchmarks and evaluations use.
TEST_TEXTURES: tuple[str, ...] = (
    "photo:astronaut",
    "photo:coffee",
    "photo:chelsea",
    "photo:rocket",
    "photo:camera",
    "photo:brick",
    "photo:text",
    "noise:0",
    "noise:1",
    "noise:2",
    "bricks:0",
    "bricks:1",
    "wood:0",
    "wood:1",
    "tiles:0",
    "tiles:1",
    "plain:white",
    "plain:grey",
    "plain:beige",
)

#: Textures reserved for training a loop-closure vocabulary; no test scene uses them.
VOCABULARY_TEXTURES: tuple[str, ...] = (
    "photo:immunohistochemistry",
    "photo:gravel",
    "photo:grass",
    "photo:moon",
    "photo:clock",
    "photo:coins",
    "photo:cell",
    "photo:stereo_motorcycle",
    "photo:colorwheel",
    "photo:retina",
    "photo:hubble_deep_field",
    "photo:page",
    "noise:10",
    "noise:11",
    "noise:12",
    "bricks:10",
    "bricks:11",
    "wood:10",
    "wood:11",
    "tiles:10",
    "tiles:11",
    "plain:ivory",
    "plain:slate",
)

TEXTURE_SETS: dict[str, tuple[str, ...]] = {
    "test": TEST_TEXTURES,
    "vocabulary": VOCABULARY_TEXTURES,
}


def texture_set(name: str) -> tuple[str, ...]:
    """The texture names of the set ``"test"`` or ``"vocabulary"``."""
    try:
        return TEXTURE_SETS[name]
    except KeyError:
        raise ValueError(f"unknown texture set {name!r}; known: {sorted(TEXTURE_SETS)}") from None


@lru_cache(maxsize=64)
def load_texture(name: str) -> FloatImage:
    """The image of the texture ``name`` (read-only, cached: loading photos takes a while)."""
    kind, _, arg = name.partition(":")
    if kind == "photo":
        image = _photo(arg)
    elif kind == "plain":
        if arg not in _PLAIN_COLOURS:
            raise ValueError(f"unknown plain colour {arg!r}; known: {sorted(_PLAIN_COLOURS)}")
        image = np.empty((4, 4, 3), np.float32)
        image[:] = _PLAIN_COLOURS[arg]
    elif kind in _PROCEDURAL:
        try:
            k = int(arg)
        except ValueError:
            raise ValueError(f"procedural texture {name!r} needs an integer seed") from None
        # A stable seed per (kind, k); Python's hash() changes between runs.
        rng = np.random.default_rng([zlib.crc32(kind.encode()), k])
        image = _PROCEDURAL[kind](rng, PROCEDURAL_SIZE)
    else:
        raise ValueError(f"unknown texture {name!r}")
    image = np.ascontiguousarray(np.clip(image, 0.0, 1.0), dtype=np.float32)
    image.setflags(write=False)
    return image


def is_plain(name: str) -> bool:
    """Whether the texture is uniform (carries no visual features)."""
    return name.startswith("plain:")


# --- photographs -------------------------------------------------------------------------


def _photo(name: str) -> FloatImage:
    import skimage.data
    import skimage.transform

    loader = getattr(skimage.data, name, None)
    if loader is None:
        raise ValueError(f"skimage.data has no image {name!r}")
    image = loader()
    if isinstance(image, tuple):  # stereo pairs: take the left view
        image = image[0]
    image = np.asarray(image)
    if image.dtype == bool:
        image = image.astype(np.float32)
    elif image.dtype == np.uint8:
        image = image.astype(np.float32) / 255.0
    else:
        image = image.astype(np.float32)
        image = (image - image.min()) / max(float(np.ptp(image)), 1e-6)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    image = image[:, :, :3]
    side = max(image.shape[:2])
    if side > PHOTO_MAX_SIDE:
        scale = PHOTO_MAX_SIDE / side
        shape = (round(image.shape[0] * scale), round(image.shape[1] * scale), 3)
        image = skimage.transform.resize(image, shape, anti_aliasing=True, preserve_range=True)
    return image.astype(np.float32)


# --- procedural patterns -----------------------------------------------------------------


def _periodic_noise(rng: np.random.Generator, size: int, cells: int) -> NDArray[np.float64]:
    """Smooth value noise that tiles: a random cells x cells grid, smoothstep-interpolated."""
    grid = rng.random((cells, cells))
    x = np.arange(size) * (cells / size)
    i0 = np.floor(x).astype(int)
    f = x - i0
    f = f * f * (3.0 - 2.0 * f)
    i1 = (i0 + 1) % cells
    top = grid[np.ix_(i0, i0)] * (1 - f)[None, :] + grid[np.ix_(i0, i1)] * f[None, :]
    bottom = grid[np.ix_(i1, i0)] * (1 - f)[None, :] + grid[np.ix_(i1, i1)] * f[None, :]
    return top * (1 - f)[:, None] + bottom * f[:, None]


def _fractal(rng: np.random.Generator, size: int, base: int = 4, octaves: int = 5) -> NDArray:
    """Sum of octaves of periodic noise, stretched to [0, 1]."""
    total = np.zeros((size, size))
    for o in range(octaves):
        cells = base * 2**o
        if cells > size:
            break
        total += 0.55**o * _periodic_noise(rng, size, cells)
    return (total - total.min()) / max(float(np.ptp(total)), 1e-9)


def _random_colour(rng: np.random.Generator, lo: float = 0.15, hi: float = 0.9) -> NDArray:
    return rng.uniform(lo, hi, 3)


def _noise(rng: np.random.Generator, size: int) -> FloatImage:
    a, b, c = _random_colour(rng), _random_colour(rng), _random_colour(rng)
    n1 = _fractal(rng, size)[:, :, None]
    n2 = _fractal(rng, size, base=8)[:, :, None]
    return a * (1 - n1) + b * n1 + (c - 0.5) * (n2 - 0.5)


def _bricks(rng: np.random.Generator, size: int) -> FloatImage:
    rows, cols, mortar = 8, 4, 3
    bh, bw = size // rows, size // cols
    y, x = np.mgrid[0:size, 0:size]
    row = y // bh
    xs = (x + (row % 2) * (bw // 2)) % size
    col = xs // bw
    brick_id = row * cols + col
    base = np.array([0.55, 0.25, 0.18]) * rng.uniform(0.7, 1.3, 3)
    tones = rng.uniform(0.7, 1.25, rows * cols)[brick_id]
    grain = _fractal(rng, size, base=16)
    image = base[None, None, :] * (tones * (0.85 + 0.3 * grain))[:, :, None]
    is_mortar = ((y % bh) < mortar) | ((xs % bw) < mortar)
    image[is_mortar] = 0.72 + 0.1 * (grain[is_mortar, None] - 0.5)
    return image


def _wood(rng: np.random.Generator, size: int) -> FloatImage:
    planks = 8
    ph = size // planks
    y, x = np.mgrid[0:size, 0:size]
    plank = y // ph
    warp = _fractal(rng, size, base=4)
    phase = rng.uniform(0, 2 * np.pi, planks)[plank]
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * 3 * (y / size) * planks / 2 + 6.0 * warp + phase)
    light = np.array([0.72, 0.52, 0.32]) * rng.uniform(0.85, 1.15, 3)
    dark = light * 0.55
    tone = rng.uniform(0.8, 1.2, planks)[plank][:, :, None]
    image = (dark * (1 - rings[:, :, None] ** 3) + light * rings[:, :, None] ** 3) * tone
    # Seams between planks, and staggered butt joints along each plank.
    seam = (y % ph) < 2
    joints = ((x + rng.integers(0, size, planks)[plank]) % size) < 2
    image[seam | joints] *= 0.45
    return image


def _tiles(rng: np.random.Generator, size: int) -> FloatImage:
    n, grout = 4, 4
    t = size // n
    y, x = np.mgrid[0:size, 0:size]
    tile_id = (y // t) * n + (x // t)
    base = _random_colour(rng, 0.3, 0.9)
    jitter = rng.uniform(0.8, 1.2, (n * n, 3))[tile_id]
    speckle = _fractal(rng, size, base=32, octaves=3)[:, :, None]
    image = base * jitter * (0.9 + 0.2 * speckle)
    is_grout = ((y % t) < grout) | ((x % t) < grout)
    image[is_grout] = 0.3
    return image


_PROCEDURAL = {"noise": _noise, "bricks": _bricks, "wood": _wood, "tiles": _tiles}


# --- packing for the renderer ------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class TextureAtlas:
    """All mip levels of a scene's textures in one flat buffer, the layout the renderer reads.

    ``texels`` is (P, 3) float32; ``table[i, l] = (offset, height, width)`` locates level ``l``
    of texture ``i`` (levels past ``levels[i] - 1`` repeat the last one).
    """

    names: tuple[str, ...]
    texels: NDArray[np.float32]
    table: NDArray[np.int64]
    levels: NDArray[np.int64]


def mip_levels(image: FloatImage, max_levels: int = MAX_LEVELS) -> list[FloatImage]:
    """The image and its successive 2x2 box-filtered halvings, down to a few pixels."""
    levels = [np.ascontiguousarray(image, dtype=np.float32)]
    while len(levels) < max_levels:
        prev = levels[-1]
        h, w = prev.shape[0] // 2, prev.shape[1] // 2
        if h < 2 or w < 2:
            break
        p = prev[: 2 * h, : 2 * w]
        levels.append(
            (0.25 * (p[0::2, 0::2] + p[1::2, 0::2] + p[0::2, 1::2] + p[1::2, 1::2])).astype(
                np.float32
            )
        )
    return levels


@lru_cache(maxsize=8)
def pack_textures(names: tuple[str, ...]) -> TextureAtlas:
    """The atlas of the textures ``names`` (cached per tuple of names)."""
    table = np.zeros((len(names), MAX_LEVELS, 3), np.int64)
    counts = np.zeros(len(names), np.int64)
    chunks: list[FloatImage] = []
    offset = 0
    for i, name in enumerate(names):
        levels = mip_levels(load_texture(name))
        counts[i] = len(levels)
        for l in range(MAX_LEVELS):
            img = levels[min(l, len(levels) - 1)]
            if l < len(levels):
                table[i, l] = (offset, img.shape[0], img.shape[1])
                chunks.append(img.reshape(-1, 3))
                offset += img.shape[0] * img.shape[1]
            else:
                table[i, l] = table[i, len(levels) - 1]
    texels = np.concatenate(chunks) if chunks else np.zeros((1, 3), np.float32)
    texels.setflags(write=False)
    return TextureAtlas(names=tuple(names), texels=texels, table=table, levels=counts)
