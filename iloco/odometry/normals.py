"""Depth maps as what ICP matches: per-level vertex maps, normals and weights (a pyramid).

A LiDAR depth map is turned once per frame into a coarse-to-fine pyramid. Each level holds
the camera-frame point of every pixel, its surface normal (cross product of the central
differences of its neighbours, oriented toward the camera), and a weight from the sensor's
confidence (0 where the pixel is not to be used). Coarser levels average 2x2 blocks of the
nearest surface only, so that a block straddling a depth edge does not invent a point
floating between foreground and background.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from iloco.odometry.settings import DEFAULT_CONFIDENCE_WEIGHTS
from iloco.types import Intrinsics

FloatArray = NDArray[np.float32]

#: Weight of each LiDAR confidence value (0 none, 1 doubtful, 2 good).


def jit_cached(fn):
    """``numba.njit``, cached on disk when some cache location is writable (the odometry's
    kernels share it). Without the GIL (``nogil``), so that a frame prepared on a worker
    thread (:func:`iloco.pipeline.prefetched`) runs beside the tracking of the one before."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache location (read-only install)
        return numba.njit(nogil=True)(fn)


@dataclass(frozen=True, eq=False)
class DepthLevel:
    """One pyramid level: points ``V`` and normals ``N`` (h, w, 3) in the camera frame, and
    weights ``W`` (h, w), 0 where there is no usable point or normal."""

    V: FloatArray
    N: FloatArray
    W: FloatArray
    intrinsics: Intrinsics

    @property
    def valid(self) -> NDArray[np.bool_]:
        return self.W > 0.0


@dataclass(frozen=True, eq=False)
class DepthPyramid:
    """A depth map prepared for ICP, finest level first."""

    levels: tuple[DepthLevel, ...]

    @property
    def finest(self) -> DepthLevel:
        return self.levels[0]


@jit_cached
def _downsample(depth, weight, rel_tol, abs_tol, out_d, out_w):
    h, w = out_d.shape
    for v in range(h):
        for u in range(w):
            zmin = np.inf
            for dv in range(2):
                for du in range(2):
                    z = depth[2 * v + dv, 2 * u + du]
                    if weight[2 * v + dv, 2 * u + du] > 0.0 and z < zmin:
                        zmin = z
            if zmin == np.inf:
                out_d[v, u] = np.nan
                out_w[v, u] = 0.0
                continue
            tol = abs_tol + rel_tol * zmin
            sz = 0.0
            sw = 0.0
            n = 0
            for dv in range(2):
                for du in range(2):
                    z = depth[2 * v + dv, 2 * u + du]
                    wt = weight[2 * v + dv, 2 * u + du]
                    if wt > 0.0 and z - zmin <= tol:
                        sz += z
                        sw += wt
                        n += 1
            out_d[v, u] = sz / n
            out_w[v, u] = sw / n


@jit_cached
def _smooth(depth, weight, radius, rel_tol, abs_tol, out):
    """Edge-preserving mean: neighbours within a gaussian window and within a depth
    tolerance of the centre pixel (a cheap bilateral filter that never blends surfaces).

    Row at a time: for each window offset the whole row's sums take one term (a loop the
    compiler vectorises), in the same order per pixel as a loop over the window would."""
    h, w = depth.shape
    inv2s2 = 1.0 / (2.0 * (0.5 * radius + 0.5) ** 2)
    side = 2 * radius + 1
    g = np.empty((side, side))
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            g[dv + radius, du + radius] = np.exp(-(du * du + dv * dv) * inv2s2)
    sz = np.empty(w)
    sw = np.empty(w)
    tol = np.empty(w)
    for v in range(h):
        zc = depth[v]
        for u in range(w):
            tol[u] = abs_tol + rel_tol * zc[u]
            sz[u] = 0.0
            sw[u] = 0.0
        for dv in range(-radius, radius + 1):
            vv = v + dv
            if vv < 0 or vv >= h:
                continue
            for du in range(-radius, radius + 1):
                # Pixels u in [u0, u1) have their neighbour u + du inside the row.
                u0 = max(0, -du)
                u1 = min(w, w - du)
                _smooth_term(
                    sz[u0:u1], sw[u0:u1], zc[u0:u1], tol[u0:u1],
                    depth[vv, u0 + du : u1 + du], weight[vv, u0 + du : u1 + du],
                    g[dv + radius, du + radius],
                )  # fmt: skip
        wc = weight[v]
        o = out[v]
        for u in range(w):
            o[u] = sz[u] / sw[u] if wc[u] > 0.0 else zc[u]


@jit_cached
def _smooth_term(sz, sw, zc, tol, zn, wn, gk):
    """One window offset's term of :func:`_smooth` along a row (slices from index 0, so
    that the compiler knows no index wraps around)."""
    for u in range(sz.shape[0]):
        z = zn[u]
        m = (wn[u] > 0.0) & (abs(z - zc[u]) <= tol[u])
        sz[u] += gk * z if m else 0.0
        sw[u] += gk if m else 0.0


@jit_cached
def _vertex_normal(depth, weight, fx, fy, cx, cy, max_jump_rel, radius, V, N, W):
    """Points, and normals as the cross product of the two tangents averaged over a
    (2r+1)^2 window (a plane fit's worth of noise reduction at the cost of a few reads).

    Row at a time, as :func:`_smooth`: each of the window's 2(2r+1) tangent pairs is added
    to a whole row's sums by short loops the compiler vectorises (per pixel, in the order
    of a loop over the window: the same numbers as a pixel-by-pixel loop, 2x faster)."""
    h, w = depth.shape
    # The points' x and y also as planes of their own (contiguous rows for the tangents),
    # and the depth as +inf where the weight is 0 (never within a tolerance of a depth).
    X = np.empty((h, w), np.float32)
    Y = np.empty((h, w), np.float32)
    Z = np.empty((h, w), np.float32)
    for v in range(h):
        for u in range(w):
            z = depth[v, u]
            x = np.float32((u - cx) / fx * z)
            y = np.float32((v - cy) / fy * z)
            X[v, u] = x
            Y[v, u] = y
            Z[v, u] = z if weight[v, u] > 0.0 else np.inf
            V[v, u, 0] = x
            V[v, u, 1] = y
            V[v, u, 2] = z
            W[v, u] = 0.0
            N[v, u, 0] = 0.0
            N[v, u, 1] = 0.0
            N[v, u, 2] = 0.0
    r = radius
    m = w - 2 * r  # pixels u in [r, w - r): index i = u - r in the row buffers
    if m <= 0:
        return
    ok = np.empty(m, np.bool_)
    far = np.empty(m)
    mask = np.empty(m, np.bool_)
    ax, ay, az = np.empty(m), np.empty(m), np.empty(m)
    bx, by, bz = np.empty(m), np.empty(m), np.empty(m)
    na = np.empty(m, np.int64)
    nb = np.empty(m, np.int64)
    for v in range(r, h - r):
        zc = depth[v, r : w - r]
        # No normal across a depth edge: the four neighbours must continue the surface.
        if not _continues(
            ok, far, zc, weight[v, r : w - r], max_jump_rel, r,
            depth[v, r - 1 : w - r - 1], weight[v, r - 1 : w - r - 1],
            depth[v, r + 1 : w - r + 1], weight[v, r + 1 : w - r + 1],
            depth[v - 1, r : w - r], weight[v - 1, r : w - r],
            depth[v + 1, r : w - r], weight[v + 1, r : w - r],
        ):  # fmt: skip
            continue
        for a in (ax, ay, az, bx, by, bz):
            a[:] = 0.0
        na[:] = 0
        nb[:] = 0
        for k in range(-r, r + 1):
            # Tangent along u from row v + k (pixels u - r and u + r) ...
            vk = v + k
            _tangent_term(
                ax, ay, az, na, mask, zc, far, Z[vk, :m], Z[vk, 2 * r :],
                X[vk, :m], X[vk, 2 * r :], Y[vk, :m], Y[vk, 2 * r :],
            )  # fmt: skip
            # ... and along v from column u + k (rows v - r and v + r).
            c0, c1 = r + k, w - r + k
            _tangent_term(
                bx, by, bz, nb, mask, zc, far, Z[v - r, c0:c1], Z[v + r, c0:c1],
                X[v - r, c0:c1], X[v + r, c0:c1], Y[v - r, c0:c1], Y[v + r, c0:c1],
            )  # fmt: skip
        for i in range(m):
            if not ok[i] or na[i] <= r or nb[i] <= r:
                continue
            u = i + r
            nx = ay[i] * bz[i] - az[i] * by[i]
            ny = az[i] * bx[i] - ax[i] * bz[i]
            nz = ax[i] * by[i] - ay[i] * bx[i]
            norm = np.sqrt(nx * nx + ny * ny + nz * nz)
            if norm <= 0.0:
                continue
            # Toward the camera: n . p < 0.
            if nx * V[v, u, 0] + ny * V[v, u, 1] + nz * zc[i] > 0.0:
                norm = -norm
            N[v, u, 0] = nx / norm
            N[v, u, 1] = ny / norm
            N[v, u, 2] = nz / norm
            W[v, u] = weight[v, u]


@jit_cached
def _continues(ok, far, zc, wc, max_jump_rel, r, z_l, w_l, z_r, w_r, z_u, w_u, z_d, w_d):
    """Which pixels of a row (``zc``, ``wc``) have all four neighbours (left, right, up,
    down) on their surface; their tangents' depth bound ``far``. Whether any has."""
    any_ok = False
    for i in range(ok.shape[0]):
        z = zc[i]
        jump = max_jump_rel * z
        o = (
            (wc[i] > 0.0)
            & (w_l[i] > 0.0) & (abs(z_l[i] - z) <= jump)
            & (w_r[i] > 0.0) & (abs(z_r[i] - z) <= jump)
            & (w_u[i] > 0.0) & (abs(z_u[i] - z) <= jump)
            & (w_d[i] > 0.0) & (abs(z_d[i] - z) <= jump)
        )  # fmt: skip
        ok[i] = o
        any_ok |= o
        far[i] = jump * r
    return any_ok


@jit_cached
def _tangent_term(sx, sy, sz, n, mask, zc, far, z0, z1, x0, x1, y0, y1):
    """Add one tangent pair (point 1 - point 0) to a row's sums where both points are
    valid (depth not +inf) and near the centre's depth. One short loop per array: with
    all of them in one loop the compiler's overlap checks keep it scalar."""
    for i in range(mask.shape[0]):
        z = zc[i]
        mask[i] = (abs(z0[i] - z) <= far[i]) & (abs(z1[i] - z) <= far[i])
    _add_masked_difference(sx, mask, x0, x1)
    _add_masked_difference(sy, mask, y0, y1)
    _add_masked_difference(sz, mask, z0, z1)
    for i in range(mask.shape[0]):
        n[i] += mask[i]


@jit_cached
def _add_masked_difference(acc, mask, a0, a1):
    for i in range(acc.shape[0]):
        acc[i] += (a1[i] - a0[i]) if mask[i] else 0.0


@jit_cached
def _erode_edges(W, radius):
    """Zero the weight within ``radius`` pixels of any pixel without a normal: points next
    to occluding edges and holes match the wrong surface after a small motion."""
    h, w = W.shape
    edge = np.zeros((h, w), np.bool_)
    for v in range(h):
        for u in range(w):
            if W[v, u] <= 0.0:
                edge[v, u] = True
    for v in range(h):
        for u in range(w):
            if W[v, u] <= 0.0:
                continue
            for dv in range(-radius, radius + 1):
                vv = v + dv
                if vv < 0 or vv >= h:
                    continue
                hit = False
                for du in range(-radius, radius + 1):
                    uu = u + du
                    if 0 <= uu < w and edge[vv, uu]:
                        hit = True
                        break
                if hit:
                    W[v, u] = 0.0
                    break


def depth_weights(
    depth: NDArray[np.floating],
    confidence: NDArray[np.uint8] | None = None,
    confidence_weights: tuple[float, float, float] = DEFAULT_CONFIDENCE_WEIGHTS,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
) -> FloatArray:
    """Per-pixel weight: the confidence's weight, 0 outside ``[min_depth, max_depth]``."""
    d = np.asarray(depth, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        w = ((d >= min_depth) & (d <= max_depth)).astype(np.float32)
    if confidence is not None:
        lut = np.asarray(confidence_weights, dtype=np.float32)
        w *= lut[np.clip(confidence, 0, len(lut) - 1)]
    return w


def vertex_normal_map(
    depth: NDArray[np.floating], weight: NDArray[np.floating], intrinsics: Intrinsics, **kw
) -> DepthLevel:
    """Points, normals and weights of one depth map; pixels without a clean normal get 0.

    A normal needs its four neighbours within ``max_jump_rel`` x depth (default 0.1), so
    that no normal is taken across a depth edge; its tangents are averaged over
    ``normal_radius`` pixels (default 1: central differences).
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    wt = np.ascontiguousarray(weight, dtype=np.float32)
    h, w = d.shape
    if (w, h) != (intrinsics.width, intrinsics.height):
        raise ValueError(
            f"depth is {w}x{h}, intrinsics are for {intrinsics.width}x{intrinsics.height}"
        )
    V = np.empty((h, w, 3), np.float32)
    N = np.empty((h, w, 3), np.float32)
    W = np.empty((h, w), np.float32)
    k = intrinsics
    jump = float(kw.get("max_jump_rel", 0.1))
    radius = max(1, int(kw.get("normal_radius", 1)))
    _vertex_normal(d, wt, k.fx, k.fy, k.cx, k.cy, jump, radius, V, N, W)
    return DepthLevel(V, N, W, intrinsics)


def build_pyramid(
    depth: NDArray[np.floating],
    intrinsics: Intrinsics,
    confidence: NDArray[np.uint8] | None = None,
    levels: int = 3,
    confidence_weights: tuple[float, float, float] = DEFAULT_CONFIDENCE_WEIGHTS,
    min_depth: float = 0.1,
    max_depth: float = 6.0,
    max_jump_rel: float = 0.1,
    smooth_radius: int = 2,
    smooth_rel_tol: float = 0.03,
    edge_radius: int = 0,
    normal_radius: int = 2,
    decimate: int = 0,
) -> DepthPyramid:
    """The ICP pyramid of a depth map (metres, NaN for none), finest level first.

    The depth is first smoothed within ``smooth_radius`` pixels among neighbours closer than
    ``smooth_rel_tol`` x depth (+1 cm): LiDAR noise of a centimetre over a pixel spacing of
    a centimetre would otherwise make the normals useless. Pixels within ``edge_radius``
    (halved per level) of a depth edge or hole keep their point but get no weight. Normals
    average their tangents over ``normal_radius`` pixels (halved per level, at least 1).
    ``decimate`` 2x2-bins the map that many times before the finest level (binning averages
    the noise away and quarters the work: 60 Hz LiDAR at 256x192 has more pixels than ICP needs).
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    wt = depth_weights(d, confidence, confidence_weights, min_depth, max_depth)
    k = intrinsics
    for _ in range(decimate):
        d, wt, k = _bin(d, wt, k)
    if smooth_radius > 0:
        smoothed = np.empty_like(d)
        _smooth(d, wt, int(smooth_radius), float(smooth_rel_tol), 0.01, smoothed)
        d = smoothed
    out = []
    for level in range(levels):
        lv = vertex_normal_map(
            d, wt, k, max_jump_rel=max_jump_rel * 2**level, normal_radius=normal_radius >> level
        )
        r = edge_radius >> level
        if r > 0:
            _erode_edges(lv.W, r)
        out.append(lv)
        if level == levels - 1:
            break
        if d.shape[0] < 16 or d.shape[1] < 16:
            break
        d, wt, k = _bin(d, wt, k)
    return DepthPyramid(tuple(out))


def _bin(d: FloatArray, wt: FloatArray, k: Intrinsics) -> tuple[FloatArray, FloatArray, Intrinsics]:
    """The depth map 2x2-binned (nearest surface only), its weights and intrinsics."""
    h, w = d.shape[0] // 2, d.shape[1] // 2
    d2 = np.empty((h, w), np.float32)
    w2 = np.empty((h, w), np.float32)
    _downsample(d, wt, 0.03, 0.02, d2, w2)
    # Coarse pixel u is the mean of fine pixels 2u and 2u + 1: u' = (u - 0.5) / 2.
    return d2, w2, Intrinsics(k.fx / 2, k.fy / 2, (k.cx - 0.5) / 2, (k.cy - 0.5) / 2, w, h)
