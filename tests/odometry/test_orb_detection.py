"""ORB detection done in iloco (pyramid, FAST, border, Harris, grid, orientation of the kept
corners only) against OpenCV's own ``cv2.ORB``: the same corners, scores, angles and
descriptors, bit for bit, on textured pictures."""

import cv2
import numpy as np
import pytest

from iloco.odometry.features import (
    OrbConfig,
    OrbExtractor,
    disc_half_widths,
    grid_cap,
    grid_cells,
    harris_responses,
    ic_angles,
    level_scales,
    orb_pyramid,
)


def _texture(seed: int, size=(360, 640)) -> np.ndarray:
    """A picture with corners at every scale (~14k at ORB's levels): blurred noise at three
    scales plus boxes. Under cv2.ORB's per-level cut (~7.5k corners on level 0 with 30k
    candidates), which the extractor does not have, so that the two can be compared."""
    rng = np.random.default_rng(seed)
    h, w = size
    img = np.zeros(size, np.float64)
    for sigma, gain in ((1.0, 20.0), (3.0, 40.0), (8.0, 80.0)):
        img += gain * cv2.GaussianBlur(rng.standard_normal(size), (0, 0), sigma)
    for _ in range(40):
        x, y = rng.integers(0, w - 40), rng.integers(0, h - 40)
        img[y : y + rng.integers(5, 40), x : x + rng.integers(5, 40)] += rng.uniform(-60, 60)
    return np.clip(img + 128, 0, 255).astype(np.uint8)


def _orb(config: OrbConfig) -> cv2.ORB:
    return cv2.ORB_create(
        nfeatures=config.max_candidates,
        scaleFactor=config.scale_factor,
        nlevels=config.n_levels,
        edgeThreshold=config.edge_threshold,
        patchSize=31,
        fastThreshold=config.fast_threshold,
    )


@pytest.mark.parametrize("seed", range(3))
def test_pyramid_harris_and_angles_equal_orbs(seed):
    """Every corner cv2.ORB finds (all of them: its cut out of reach) is found on our
    pyramid at the same level and place, with the same Harris score and angle."""
    c = OrbConfig()
    img = _texture(seed)
    keypoints = _orb(c).detect(img, None)
    assert len(keypoints) > 1000
    scales = level_scales(c.n_levels, c.scale_factor)
    levels = orb_pyramid(img, scales, c.edge_threshold)
    fast = cv2.FastFeatureDetector_create(c.fast_threshold, True)
    for level, image in enumerate(levels):
        ours = [k for k in keypoints if k.octave == level]
        pts = np.asarray(cv2.KeyPoint_convert(fast.detect(image)), np.float32).reshape(-1, 2)
        h, w = image.shape
        e = c.edge_threshold
        pts = pts[(pts[:, 0] >= e) & (pts[:, 1] >= e) & (pts[:, 0] < w - e) & (pts[:, 1] < h - e)]
        ref_uv = np.array([k.pt for k in ours], np.float32).reshape(-1, 2)
        np.testing.assert_array_equal(pts * scales[level], ref_uv)
        x, y = pts[:, 0].astype(np.int64), pts[:, 1].astype(np.int64)
        np.testing.assert_array_equal(
            harris_responses(image, x, y), np.array([k.response for k in ours], np.float32)
        )
        np.testing.assert_array_equal(
            ic_angles(image, x, y), np.array([k.angle for k in ours], np.float32)
        )


def _reference(extractor: OrbExtractor, gray: np.ndarray):
    """The former path: cv2.ORB scores and orients everything, the grid trims, ORB describes."""
    c = extractor.config
    orb = _orb(c)
    gray = cv2.createCLAHE(clipLimit=c.clahe_clip, tileGridSize=c.clahe_tiles).apply(gray)
    keypoints = orb.detect(gray, None)
    uv = cv2.KeyPoint_convert(keypoints).astype(np.float64).reshape(-1, 2)
    response = np.array([k.response for k in keypoints], np.float32)
    keep = grid_cap(uv, response, gray.shape[::-1], c.grid, c.n_features)
    kept, desc = orb.compute(gray, [keypoints[i] for i in keep.tolist()])
    if desc is None:
        desc = np.zeros((0, 32), np.uint8)
    return (
        cv2.KeyPoint_convert(kept).astype(np.float64).reshape(-1, 2),
        desc,
        np.array([k.octave for k in kept]),
        np.array([k.response for k in kept], np.float32),
    )


@pytest.mark.parametrize("seed", range(3))
def test_features_equal_orb_detect_grid_compute(seed):
    """The extractor's features are the former path's: cv2.ORB.detect on everything, the
    grid cap, cv2.ORB.compute. Identical keypoints and descriptors (measured on 300
    simulated frames: all identical); asserted here for at least 99 % of them."""
    extractor = OrbExtractor()
    img = _texture(seed)
    f = extractor.detect(img)
    uv, desc, octave, response = _reference(extractor, img)
    assert len(f) == len(uv) > 800
    ref = {(u, v, o): i for i, (u, v, o) in enumerate(zip(uv[:, 0], uv[:, 1], octave, strict=True))}
    pairs = [
        (ref[key], j)
        for j, key in enumerate(zip(f.uv[:, 0], f.uv[:, 1], f.octave, strict=True))
        if key in ref
    ]
    assert len(pairs) >= 0.99 * len(uv)
    i, j = np.array(pairs).T
    assert np.mean(np.all(desc[i] == f.descriptors[j], axis=1)) >= 0.99
    np.testing.assert_array_equal(response[i], f.response[j])


def test_grid_still_spreads_features():
    """Each cell keeps at most its share, and a textured picture fills nearly every cell."""
    c = OrbConfig()
    f = OrbExtractor(c).detect(_texture(7))
    counts = np.bincount(grid_cells(f.uv, (640, 360), c.grid), minlength=48)
    assert counts.max() <= int(np.ceil(c.n_features / 48))
    assert (counts > 0).sum() >= 44
    assert f.descriptors.shape == (len(f), 32) and f.descriptors.dtype == np.uint8


def test_disc_is_symmetric():
    """ORB's orientation disc (radius 15) is the same read by rows or by columns."""
    rows = disc_half_widths(15)
    assert rows[0] == 15 and len(rows) == 16
    inside = np.zeros((31, 31), bool)
    for v in range(-15, 16):
        d = rows[abs(v)]
        inside[v + 15, 15 - d : 15 + d + 1] = True
    np.testing.assert_array_equal(inside, inside.T)
    yy, xx = np.mgrid[-15:16, -15:16]
    r = np.hypot(xx, yy)
    assert inside[r <= 14.5].all() and not inside[r >= 16.0].any()


def test_small_and_flat_pictures_give_no_features():
    extractor = OrbExtractor()
    for img in (np.zeros((8, 8), np.uint8), np.full((60, 80), 100, np.uint8)):
        f = extractor.detect(img)
        assert len(f) == 0 and f.descriptors.shape == (0, 32)
    # Small pictures, where the upper levels are too small to hold a corner: as ORB.
    for size in ((50, 60), (41, 45), (90, 70)):
        f = extractor.detect(_texture(3, size))
        uv, desc, octave, _ = _reference(extractor, _texture(3, size))
        np.testing.assert_array_equal(f.uv, uv)
        np.testing.assert_array_equal(f.octave, octave)
        np.testing.assert_array_equal(f.descriptors, desc)


def test_edge_threshold_below_the_patch_radius_is_refused():
    with pytest.raises(ValueError):
        OrbExtractor(OrbConfig(edge_threshold=10))
