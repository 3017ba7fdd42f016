"""The depth pyramid's row-at-a-time kernels against plain per-pixel loops.

The compiled kernels in :mod:`iloco.odometry.normals` sum a whole row per window offset
(so that the compiler vectorises them); a pixel's terms must still be added in the order of
a loop over its window, so the outputs are to be bit-identical to the straightforward
per-pixel loops below (numpy float32 scalars, the same arithmetic as the kernels).
"""

from __future__ import annotations

import numpy as np
import pytest

from iloco.odometry import normals
from iloco.types import Intrinsics


def _smooth_reference(depth, weight, radius, rel_tol, abs_tol):
    h, w = depth.shape
    inv2s2 = 1.0 / (2.0 * (0.5 * radius + 0.5) ** 2)
    out = np.empty_like(depth)
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            if not (weight[v, u] > 0.0):
                out[v, u] = z
                continue
            tol = abs_tol + rel_tol * float(z)
            sz = sw = 0.0
            for dv in range(-radius, radius + 1):
                for du in range(-radius, radius + 1):
                    vv, uu = v + dv, u + du
                    if not (0 <= vv < h and 0 <= uu < w):
                        continue
                    zn = depth[vv, uu]
                    if weight[vv, uu] > 0.0 and float(abs(zn - z)) <= tol:
                        g = float(np.exp(-(du * du + dv * dv) * inv2s2))
                        sz += g * float(zn)
                        sw += g
            out[v, u] = sz / sw
    return out


def _vertex_normal_reference(depth, weight, fx, fy, cx, cy, max_jump_rel, r):
    h, w = depth.shape
    V = np.empty((h, w, 3), np.float32)
    for v in range(h):
        for u in range(w):
            z = float(depth[v, u])
            V[v, u] = ((u - cx) / fx * z, (v - cy) / fy * z, z)
    N = np.zeros((h, w, 3), np.float32)
    W = np.zeros((h, w), np.float32)
    for v in range(r, h - r):
        for u in range(r, w - r):
            z = depth[v, u]
            if not (weight[v, u] > 0.0):
                continue
            jump = max_jump_rel * float(z)
            if any(
                not (weight[v + dv, u + du] > 0.0) or float(abs(depth[v + dv, u + du] - z)) > jump
                for dv, du in ((0, -1), (0, 1), (-1, 0), (1, 0))
            ):
                continue
            far = jump * r
            a = [0.0, 0.0, 0.0]
            b = [0.0, 0.0, 0.0]
            na = nb = 0
            for k in range(-r, r + 1):
                for (p0, p1), acc in (
                    (((v + k, u - r), (v + k, u + r)), a),
                    (((v - r, u + k), (v + r, u + k)), b),
                ):
                    if (
                        weight[p0] > 0.0
                        and weight[p1] > 0.0
                        and float(abs(depth[p0] - z)) <= far
                        and float(abs(depth[p1] - z)) <= far
                    ):
                        for c in range(3):
                            acc[c] += float(V[p1][c] - V[p0][c])
                        if acc is a:
                            na += 1
                        else:
                            nb += 1
            if na <= r or nb <= r:
                continue
            n = np.cross(a, b)
            norm = float(np.sqrt(n[0] * n[0] + n[1] * n[1] + n[2] * n[2]))
            if norm <= 0.0:
                continue
            if n[0] * float(V[v, u, 0]) + n[1] * float(V[v, u, 1]) + n[2] * float(z) > 0.0:
                norm = -norm
            N[v, u] = n / norm
            W[v, u] = weight[v, u]
    return V, N, W


def _scene(seed: int, h: int = 13, w: int = 17):
    """A tilted plane with LiDAR-like noise, a nearer box (depth edges), holes and NaN."""
    rng = np.random.default_rng(seed)
    vv, uu = np.mgrid[0:h, 0:w]
    depth = 1.5 + 0.02 * uu + 0.01 * vv + rng.normal(0.0, 0.005, (h, w))
    depth[3:8, 5:10] = 0.9 + rng.normal(0.0, 0.004, (5, 5))
    depth[rng.random((h, w)) < 0.05] = np.nan
    depth = depth.astype(np.float32)
    conf = rng.choice(np.array([0, 1, 2], np.uint8), size=(h, w), p=[0.05, 0.15, 0.8])
    return depth, normals.depth_weights(depth, conf)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("radius", [1, 2, 3])
def test_smooth_matches_per_pixel_loop(seed: int, radius: int) -> None:
    depth, weight = _scene(seed)
    out = np.empty_like(depth)
    normals._smooth(depth, weight, radius, 0.03, 0.01, out)
    ref = _smooth_reference(depth, weight, radius, 0.03, 0.01)
    assert np.array_equal(out, ref, equal_nan=True)
    # It did smooth (the noise of the plane is averaged), and kept the box's edge.
    assert not np.array_equal(out, depth, equal_nan=True)
    assert np.nanmax(out[3:8, 5:10]) < 1.0


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("radius", [1, 2, 3])
def test_vertex_normal_matches_per_pixel_loop(seed: int, radius: int) -> None:
    depth, weight = _scene(seed)
    h, w = depth.shape
    k = (60.0, 58.0, (w - 1) / 2, (h - 1) / 2)
    V = np.empty((h, w, 3), np.float32)
    N = np.empty((h, w, 3), np.float32)
    W = np.empty((h, w), np.float32)
    normals._vertex_normal(depth, weight, *k, 0.1, radius, V, N, W)
    V_ref, N_ref, W_ref = _vertex_normal_reference(depth, weight, *k, 0.1, radius)
    assert np.array_equal(V, V_ref, equal_nan=True)
    assert np.array_equal(N, N_ref)
    assert np.array_equal(W, W_ref)
    assert np.count_nonzero(W) > 0  # some normals were made


def test_pyramid_normals_of_a_plane() -> None:
    """Ground truth: the normals of a noiseless tilted plane, at every level. Unsmoothed they
    are exact; smoothed, the median still is (at the image border the truncated window
    biases the depth on a slope: a few degrees there, as before the row-wise kernels)."""
    h, w = 48, 64
    K = Intrinsics(50.0, 50.0, (w - 1) / 2, (h - 1) / 2, w, h)
    n = np.array([0.2, -0.3, -1.0])
    n /= np.linalg.norm(n)
    d0 = -2.0  # plane n . p = d0
    vv, uu = np.mgrid[0:h, 0:w]
    rays = np.stack([(uu - K.cx) / K.fx, (vv - K.cy) / K.fy, np.ones((h, w))], -1)
    depth = (d0 / (rays @ n)).astype(np.float32)
    for smooth_radius, stat, tol_deg in ((0, np.max, 0.05), (2, np.median, 0.05)):
        pyr = normals.build_pyramid(depth, K, smooth_radius=smooth_radius, normal_radius=2)
        for level in pyr.levels:
            valid = level.W > 0
            assert valid.mean() > 0.7
            err = np.degrees(np.arccos(np.clip(level.N[valid] @ n, -1.0, 1.0)))
            assert stat(err) < tol_deg


def test_kernels_on_maps_narrower_than_the_window() -> None:
    """No normal where the window does not fit; the points are still made."""
    depth = np.full((3, 4), 1.0, np.float32)
    weight = np.ones((3, 4), np.float32)
    V = np.empty((3, 4, 3), np.float32)
    N = np.empty((3, 4, 3), np.float32)
    W = np.empty((3, 4), np.float32)
    normals._vertex_normal(depth, weight, 10.0, 10.0, 1.5, 1.0, 0.1, 2, V, N, W)
    assert np.all(W == 0) and np.all(N == 0)
    assert np.allclose(V[..., 2], 1.0)
