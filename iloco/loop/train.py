"""Training the shipped vocabulary: ORB words from pictures no test scene shows.

Why warped views: words are learnt from the descriptors a camera would see, so each texture
of :data:`~iloco.sim.textures.VOCABULARY_TEXTURES` is seen as a phone sees a wall: a seeded
random perspective view (scale, roll, tilt, position), with a little gain, blur and sensor
noise, at the VO's picture size. The features are the VO's own (its extractor, its default
ORB settings), so the words are those the loop closer will look up. The test textures are
refused: a vocabulary is never evaluated on what it was trained on.

Everything is drawn from ``seed`` (per texture and view), so one seed gives one vocabulary,
bit for bit (the same :attr:`~iloco.loop.vocabulary.Vocabulary.id`).
"""

from __future__ import annotations

import time
import zlib
from functools import lru_cache

import cv2
import numpy as np
from numpy.typing import NDArray

from iloco.loop.vocabulary import DEFAULT_BRANCHING, DEFAULT_LEVELS, Vocabulary
from iloco.odometry.features import OrbExtractor
from iloco.odometry.settings import OrbConfig, RgbdVoConfig
from iloco.sim.textures import TEST_TEXTURES, VOCABULARY_TEXTURES, load_texture

__all__ = [
    "DEFAULT_VIEWS",
    "VIEW_SIZE",
    "random_view",
    "texture_grey",
    "train_default",
    "training_descriptors",
    "view_homography",
    "warp_view",
]

#: Picture size (width, height) of a view: the VO's colour size.
VIEW_SIZE = (640, 360)
#: Views per texture: 23 textures x 60 views = 1380 pictures, 1.37 M descriptors, ~14 per
#: word of a 10^5-word tree (fewer leave the leaves' centres and idf to a handful of samples);
#: 25-55 s to train on this 2-core machine, most of it ORB.
DEFAULT_VIEWS = 60


@lru_cache(maxsize=64)
def texture_grey(name: str) -> NDArray[np.uint8]:
    """The texture as the VO's grey picture (RGB to grey as the front end converts it)."""
    rgb = np.round(np.asarray(load_texture(name)) * 255.0).astype(np.uint8)
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    grey.setflags(write=False)
    return grey


def view_homography(
    texture_shape: tuple[int, int],
    rng: np.random.Generator,
    size: tuple[int, int] = VIEW_SIZE,
    scale: tuple[float, float] = (0.35, 1.0),
    max_roll_deg: float = 40.0,
    tilt: float = 0.12,
) -> NDArray[np.float64]:
    """A random camera's homography from texture pixels to view pixels: a footprint of
    ``scale`` x the texture's width at a random place, rolled, its corners moved by up to
    ``tilt`` x its width (perspective)."""
    th, tw = texture_shape
    w, h = size
    fw = rng.uniform(*scale) * tw
    fh = fw * h / w
    cx = rng.uniform(min(fw / 2, tw / 2), max(tw - fw / 2, tw / 2))
    cy = rng.uniform(min(fh / 2, th / 2), max(th - fh / 2, th / 2))
    roll = np.deg2rad(rng.uniform(-max_roll_deg, max_roll_deg))
    c, s = np.cos(roll), np.sin(roll)
    box = np.array([[-fw, -fh], [fw, -fh], [fw, fh], [-fw, fh]]) / 2
    quad = box @ np.array([[c, s], [-s, c]]) + [cx, cy]
    quad += rng.uniform(-tilt, tilt, (4, 2)) * fw
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    return cv2.getPerspectiveTransform(quad.astype(np.float32), corners).astype(np.float64)


def warp_view(
    grey: NDArray[np.uint8], H: NDArray[np.float64], size: tuple[int, int] = VIEW_SIZE
) -> NDArray[np.uint8]:
    """The view of ``grey`` through ``H``; outside the texture it continues mirrored (a wall
    goes on past the picture's edge; a black border would make corners of its own)."""
    return cv2.warpPerspective(
        grey, H, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
    )


def random_view(
    grey: NDArray[np.uint8], rng: np.random.Generator, size: tuple[int, int] = VIEW_SIZE
) -> NDArray[np.uint8]:
    """A random camera's picture of a texture: perspective view, gain and offset, sometimes
    a slight blur, and sensor noise."""
    view = warp_view(grey, view_homography(grey.shape[:2], rng, size), size).astype(np.float32)
    view = view * rng.uniform(0.75, 1.25) + rng.uniform(-15.0, 15.0)
    if rng.random() < 0.5:
        view = cv2.GaussianBlur(view, (0, 0), rng.uniform(0.3, 1.0))
    view += rng.normal(0.0, 1.5, view.shape).astype(np.float32)
    return np.clip(np.round(view), 0, 255).astype(np.uint8)


def training_descriptors(
    textures: tuple[str, ...] = VOCABULARY_TEXTURES,
    views: int = DEFAULT_VIEWS,
    seed: int = 0,
    orb: OrbConfig | None = None,
) -> list[NDArray[np.uint8]]:
    """ORB descriptors (one array per picture) of ``views`` random views of each texture."""
    leaked = sorted(set(textures) & set(TEST_TEXTURES))
    if leaked:
        raise ValueError(f"never train on the test textures: {leaked}")
    extractor = OrbExtractor(orb or RgbdVoConfig().orb)
    out = []
    for name in textures:
        grey = texture_grey(name)
        for v in range(views):
            rng = np.random.default_rng([seed, zlib.crc32(name.encode()), v])
            out.append(extractor.detect(random_view(grey, rng)).descriptors)
    return out


def train_default(
    seed: int = 0,
    views: int = DEFAULT_VIEWS,
    branching: int = DEFAULT_BRANCHING,
    levels: int = DEFAULT_LEVELS,
    textures: tuple[str, ...] = VOCABULARY_TEXTURES,
) -> tuple[Vocabulary, dict]:
    """The vocabulary ``iloco vocab train`` makes, and what its training took."""
    t0 = time.perf_counter()
    images = training_descriptors(textures, views, seed)
    t1 = time.perf_counter()
    meta = {"textures": list(textures), "views": int(views)}
    vocab = Vocabulary.train(images, branching, levels, seed, meta=meta)
    t2 = time.perf_counter()
    info = {
        "time_s": t2 - t0,
        "features_s": t1 - t0,
        "tree_s": t2 - t1,
        "images": len(images),
        "descriptors": int(sum(len(d) for d in images)),
        "words": vocab.n_words,
        "id": vocab.id,
    }
    return vocab, info
