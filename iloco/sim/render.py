"""Ray casting of box scenes into colour images and LiDAR-like depth maps.

One ray per pixel centre (integer pixel coordinates, OpenCV camera axes) finds the nearest box
face by the slab method. Colour is the face's texture, sampled bilinearly from the mip level
that matches the pixel's footprint (blended between two levels, so that distant walls do not
shimmer), times Lambert shading from point lights plus ambient light. Sensor effects follow
an iPhone: gaussian colour noise, motion blur as the mean of renders at several poses within
the exposure, and a depth map with range-dependent noise, a 5 m range, and no return at
grazing angles or on depth edges.

The kernels are compiled by numba on first use (a few seconds, cached on disk where the
package directory or the user cache is writable).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.sim.scene import Scene
from iloco.sim.textures import TextureAtlas, pack_textures
from iloco.types import Intrinsics

# Fast maths without assuming finite values: the kernels rely on inf and NaN.
_FASTMATH = {"nsz", "arcp", "contract", "afn", "reassoc"}


def _leaf(fn):
    """``numba.njit`` for hot helpers that never allocate: compiled without reference
    counting, whose atomic updates on every array argument took a third of the frame time.
    """
    try:
        return numba.njit(_nrt=False, fastmath=_FASTMATH)(fn)
    except (KeyError, TypeError):  # a numba without that flag: correct, only slower
        return numba.njit(fastmath=_FASTMATH)(fn)


def _jit(fn):
    """``numba.njit``, cached on disk when some cache location is writable."""
    try:
        return numba.njit(cache=True, fastmath=_FASTMATH)(fn)
    except RuntimeError:  # no writable cache location (read-only install)
        return numba.njit(fastmath=_FASTMATH)(fn)


#: Colour sensor noise, standard deviation in [0, 1] units.
COLOUR_NOISE_SIGMA = 2.0 / 255.0
#: Light intensity falls off as 1 / (1 + (d / LIGHT_FALLOFF_M)^2).
LIGHT_FALLOFF_M = 3.0
_EPS = 1e-9
#: Pixels per side of the blocks that share one list of candidate boxes.
TILE = 16
# Standard deviation of the sum of four uniform random bytes.
_BYTE_SUM_STD = float(np.sqrt(4 * (256**2 - 1) / 12))


def default_intrinsics(width: int = 640, height: int = 360) -> Intrinsics:
    """An iPhone-like wide camera (about 65 deg horizontal field of view) at any size."""
    base = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=179.5, width=640, height=360)
    return base if (width, height) == (640, 360) else base.scaled(width, height)


@dataclass(frozen=True)
class LidarModel:
    """What the depth sensor returns: noise, range and where it gives up.

    Noise: gaussian with ``sigma_m + sigma_rel * depth``. No return beyond ``max_range_m``
    (along the ray), at incidence angles above ``max_incidence_deg``, or on pixels whose
    4-neighbours jump by more than ``edge_jump_m + edge_jump_rel * depth`` (mixed pixels).
    Confidence is 2 for a clean return, 1 beyond ``good_range_m``, above
    ``good_incidence_deg`` or next to an edge, 0 where there is no depth.
    """

    sigma_m: float = 0.005
    sigma_rel: float = 0.005
    max_range_m: float = 5.0
    good_range_m: float = 4.0
    max_incidence_deg: float = 78.0
    good_incidence_deg: float = 60.0
    edge_jump_m: float = 0.05
    edge_jump_rel: float = 0.02


@dataclass(frozen=True, eq=False)
class RayHits:
    """Exact geometry seen through pixels: the renderer's ground truth.

    ``z``: depth along the optical axis (m), NaN where nothing is hit. ``distance``: along the
    ray (m). ``cos_incidence``: cosine of the angle between ray and surface normal. ``box``:
    index of the box hit, -1 for none. ``face``: index 0..5 of the box face, -1 for none.
    """

    z: NDArray[np.float64]
    distance: NDArray[np.float64]
    cos_incidence: NDArray[np.float64]
    box: NDArray[np.int64]
    face: NDArray[np.int64]


# --- kernels -----------------------------------------------------------------------------


@_leaf
def _bilinear(texels, offset, h, w, x, y):
    """Bilinear lookup with wrap-around; texel centres sit at integer (x, y).

    ``x`` must lie in [-0.5, w - 0.5) and ``y`` in [-0.5, h - 0.5): one repeat of the texture.
    """
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    i0 = int(x0)
    j0 = int(y0)
    if i0 < 0:
        i0 = w - 1
    if j0 < 0:
        j0 = h - 1
    i1 = i0 + 1
    if i1 == w:
        i1 = 0
    j1 = j0 + 1
    if j1 == h:
        j1 = 0
    a = offset + j0 * w
    b = offset + j1 * w
    w00 = (1.0 - fx) * (1.0 - fy)
    w10 = fx * (1.0 - fy)
    w01 = (1.0 - fx) * fy
    w11 = fx * fy
    r = w00 * texels[a + i0, 0] + w10 * texels[a + i1, 0] + w01 * texels[b + i0, 0]
    r += w11 * texels[b + i1, 0]
    g = w00 * texels[a + i0, 1] + w10 * texels[a + i1, 1] + w01 * texels[b + i0, 1]
    g += w11 * texels[b + i1, 1]
    bl = w00 * texels[a + i0, 2] + w10 * texels[a + i1, 2] + w01 * texels[b + i0, 2]
    bl += w11 * texels[b + i1, 2]
    return r, g, bl


@_leaf
def _trace(lo, hi, inside, near, n, ox, oy, oz, dx, dy, dz):
    """Nearest hit (t > 0) of the ray o + t d among the first n boxes.

    ``near`` holds each box's distance from o, in increasing order (or zeros): once a box
    is farther than the best hit, so are the rest, and the search stops.

    Returns (t, box, axis of the face normal); box is -1 when nothing is hit. (Boxes come
    as contiguous arrays, not index lists: the gather made tracing twice as slow.)
    """
    ix = 1.0 / (dx if abs(dx) > 1e-30 else 1e-30)
    iy = 1.0 / (dy if abs(dy) > 1e-30 else 1e-30)
    iz = 1.0 / (dz if abs(dz) > 1e-30 else 1e-30)
    best = np.inf
    best_box = -1
    best_axis = -1
    inv_norm = 1.0 / np.sqrt(dx * dx + dy * dy + dz * dz)
    for k in range(n):
        if near[k] * inv_norm >= best:
            break
        if ix >= 0.0:
            tnx = (lo[k, 0] - ox) * ix
            tfx = (hi[k, 0] - ox) * ix
        else:
            tnx = (hi[k, 0] - ox) * ix
            tfx = (lo[k, 0] - ox) * ix
        if iy >= 0.0:
            tny = (lo[k, 1] - oy) * iy
            tfy = (hi[k, 1] - oy) * iy
        else:
            tny = (hi[k, 1] - oy) * iy
            tfy = (lo[k, 1] - oy) * iy
        if iz >= 0.0:
            tnz = (lo[k, 2] - oz) * iz
            tfz = (hi[k, 2] - oz) * iz
        else:
            tnz = (hi[k, 2] - oz) * iz
            tfz = (lo[k, 2] - oz) * iz
        tn = tnx
        an = 0
        if tny > tn:
            tn = tny
            an = 1
        if tnz > tn:
            tn = tnz
            an = 2
        tf = tfx
        af = 0
        if tfy < tf:
            tf = tfy
            af = 1
        if tfz < tf:
            tf = tfz
            af = 2
        if tn > tf:
            continue
        if inside[k]:
            if _EPS < tf < best:
                best = tf
                best_box = k
                best_axis = af
        elif _EPS < tn < best:
            best = tn
            best_box = k
            best_axis = an
    return best, best_box, best_axis


@_jit
def _tiles(T, fx, fy, cx, cy, width, height, lo, hi, inside, tlo, thi, tinside, tnear, ids, counts):
    """For each TILE x TILE block of pixels, the boxes that meet its view frustum.

    A conservative test (a box is dropped only when it lies wholly outside one of the five
    planes: the four sides of the block's frustum and the camera plane), so rays only test
    boxes that could be in front of them. Fills, per tile, copies of the boxes kept
    ``tlo``/``thi`` (tiles, N, 3), ``tinside`` (tiles, N), their distances from the camera
    ``tnear`` (tiles, N; nearest first), their indices ``ids`` (tiles, N) and their number
    ``counts`` (tiles,).
    """
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    ox, oy, oz = T[0, 3], T[1, 3], T[2, 3]
    planes = np.empty((5, 3))
    # Distance from the camera to each box (0 for an inside box: it may be hit anywhere).
    dist = np.zeros(lo.shape[0])
    for k in range(lo.shape[0]):
        if not inside[k]:
            ex = max(lo[k, 0] - ox, 0.0, ox - hi[k, 0])
            ey = max(lo[k, 1] - oy, 0.0, oy - hi[k, 1])
            ez = max(lo[k, 2] - oz, 0.0, oz - hi[k, 2])
            dist[k] = np.sqrt(ex * ex + ey * ey + ez * ez)
    order = np.argsort(dist)
    for ty in range(nty):
        b0 = (ty * TILE - 0.5 - cy) / fy
        b1 = (min((ty + 1) * TILE, height) - 0.5 - cy) / fy
        for tx in range(ntx):
            a0 = (tx * TILE - 0.5 - cx) / fx
            a1 = (min((tx + 1) * TILE, width) - 0.5 - cx) / fx
            # Inward normals in the camera frame: x >= a0 z, x <= a1 z, y >= b0 z, ...
            cam = (
                (1.0, 0.0, -a0),
                (-1.0, 0.0, a1),
                (0.0, 1.0, -b0),
                (0.0, -1.0, b1),
                (0.0, 0.0, 1.0),
            )
            for q in range(5):
                nx, ny, nz = cam[q]
                for r in range(3):
                    planes[q, r] = T[r, 0] * nx + T[r, 1] * ny + T[r, 2] * nz
            tile = ty * ntx + tx
            n = 0
            for kk in range(lo.shape[0]):
                k = order[kk]
                keep = True
                for q in range(5):
                    s = 0.0
                    for r in range(3):
                        c = planes[q, r]
                        s += c * (hi[k, r] if c > 0.0 else lo[k, r])
                    s -= planes[q, 0] * ox + planes[q, 1] * oy + planes[q, 2] * oz
                    if s < 0.0:
                        keep = False
                        break
                if keep:
                    for r in range(3):
                        tlo[tile, n, r] = lo[k, r]
                        thi[tile, n, r] = hi[k, r]
                    tinside[tile, n] = inside[k]
                    tnear[tile, n] = dist[k]
                    ids[tile, n] = k
                    n += 1
            counts[tile] = n


@_jit
def _tile_buffers(n_tiles, n_boxes):
    """Empty per-tile box lists for :func:`_tiles`."""
    return (
        np.empty((n_tiles, n_boxes, 3)),
        np.empty((n_tiles, n_boxes, 3)),
        np.empty((n_tiles, n_boxes), np.bool_),
        np.empty((n_tiles, n_boxes)),
        np.empty((n_tiles, n_boxes), np.int64),
        np.empty(n_tiles, np.int64),
    )


@_leaf
def _face_of(axis, d_axis, inside):
    """Face index (-x, +x, -y, +y, -z, +z) hit by a ray with direction component d_axis."""
    if inside:
        return 2 * axis + 1 if d_axis > 0.0 else 2 * axis
    return 2 * axis if d_axis > 0.0 else 2 * axis + 1


@_leaf
def _shade(
    px,
    py,
    pz,
    k,
    axis,
    nsign,
    face,
    ray_len,
    cos_inc,
    fx,
    lo,
    hi,
    ftex,
    fscale,
    texels,
    table,
    nlev,
    lights,
    ambient,
):
    """Lit texture colour at the hit point p on a face of box k with normal nsign * e_axis."""
    # Texture coordinates in metres: u to the viewer's right, v downwards from the top edge.
    if axis == 2:
        um = px - lo[k, 0]
        vm = py - lo[k, 1]
    elif axis == 0:
        um = py - lo[k, 1] if nsign > 0 else hi[k, 1] - py
        vm = hi[k, 2] - pz
    else:
        um = hi[k, 0] - px if nsign > 0 else px - lo[k, 0]
        vm = hi[k, 2] - pz
    tex = ftex[k, face]
    scale = fscale[k, face]
    h0 = table[tex, 0, 1]
    w0 = table[tex, 0, 2]
    # Position within one repeat of the texture, in [0, 1) along its width and height.
    fu = um / scale
    fu -= np.floor(fu)
    fv = vm * w0 / (scale * h0)
    fv -= np.floor(fv)
    # Pixel footprint in level-0 texels: the geometric mean of its ellipse's two axes.
    footprint = ray_len / fx * (w0 / scale) / np.sqrt(max(cos_inc, 0.05))
    # Level l0 = floor(log2(footprint)) and the fraction towards the next level; the
    # fraction is linear within an octave, which is enough for blending and costs no log.
    top = nlev[tex] - 1
    l0 = 0
    frac = 0.0
    if footprint > 1.0:
        while footprint >= 2.0 and l0 < top:
            footprint *= 0.5
            l0 += 1
        frac = footprint - 1.0 if l0 < top else 0.0
    h = table[tex, l0, 1]
    w = table[tex, l0, 2]
    r, g, b = _bilinear(texels, table[tex, l0, 0], h, w, fu * w - 0.5, fv * h - 0.5)
    # Blend with the next level only in the middle of the transition ("brilinear"): half
    # the lookups of trilinear filtering, and no visible steps between levels.
    frac = 2.0 * (frac - 0.25)
    if frac > 0.0 and l0 < top:
        if frac > 1.0:
            frac = 1.0
        h = table[tex, l0 + 1, 1]
        w = table[tex, l0 + 1, 2]
        r1, g1, b1 = _bilinear(texels, table[tex, l0 + 1, 0], h, w, fu * w - 0.5, fv * h - 0.5)
        r += frac * (r1 - r)
        g += frac * (g1 - g)
        b += frac * (b1 - b)
    light = ambient
    for li in range(lights.shape[0]):
        lx = lights[li, 0] - px
        ly = lights[li, 1] - py
        lz = lights[li, 2] - pz
        d2 = lx * lx + ly * ly + lz * lz
        comp = lx if axis == 0 else (ly if axis == 1 else lz)
        c = nsign * comp / np.sqrt(d2 + 1e-12)
        if c > 0.0:
            light += lights[li, 3] * c / (1.0 + d2 * (1.0 / (LIGHT_FALLOFF_M * LIGHT_FALLOFF_M)))
    return r * light, g * light, b * light


@_jit
def _colour_kernel(
    poses,
    fx,
    fy,
    cx,
    cy,
    width,
    height,
    lo,
    hi,
    inside,
    ftex,
    fscale,
    texels,
    table,
    nlev,
    lights,
    ambient,
    out,
):
    """Mean over the poses of the shaded scene, added into out (H, W, 3) float32."""
    n_poses = poses.shape[0]
    wgt = 1.0 / n_poses
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    tlo, thi, tinside, tnear, ids, counts = _tile_buffers(ntx * nty, lo.shape[0])
    for p in range(n_poses):
        T = poses[p]
        ox, oy, oz = T[0, 3], T[1, 3], T[2, 3]
        _tiles(
            T, fx, fy, cx, cy, width, height, lo, hi, inside, tlo, thi, tinside, tnear, ids, counts
        )
        for tile in range(ntx * nty):
            n = counts[tile]
            if n == 0:
                continue
            tile_lo = tlo[tile]
            tile_hi = thi[tile]
            tile_inside = tinside[tile]
            tile_near = tnear[tile]
            v0 = (tile // ntx) * TILE
            u0 = (tile % ntx) * TILE
            for v in range(v0, min(v0 + TILE, height)):
                yc = (v - cy) / fy
                for u in range(u0, min(u0 + TILE, width)):
                    xc = (u - cx) / fx
                    dx = T[0, 0] * xc + T[0, 1] * yc + T[0, 2]
                    dy = T[1, 0] * xc + T[1, 1] * yc + T[1, 2]
                    dz = T[2, 0] * xc + T[2, 1] * yc + T[2, 2]
                    t, m, axis = _trace(
                        tile_lo, tile_hi, tile_inside, tile_near, n, ox, oy, oz, dx, dy, dz
                    )
                    if m < 0:
                        continue
                    k = ids[tile, m]
                    d_axis = dx if axis == 0 else (dy if axis == 1 else dz)
                    nsign = -1.0 if d_axis > 0.0 else 1.0
                    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
                    face = _face_of(axis, d_axis, inside[k])
                    r, g, b = _shade(
                        ox + t * dx,
                        oy + t * dy,
                        oz + t * dz,
                        k,
                        axis,
                        nsign,
                        face,
                        t * norm,
                        abs(d_axis) / norm,
                        fx,
                        lo,
                        hi,
                        ftex,
                        fscale,
                        texels,
                        table,
                        nlev,
                        lights,
                        ambient,
                    )
                    out[v, u, 0] += wgt * r
                    out[v, u, 1] += wgt * g
                    out[v, u, 2] += wgt * b


@_jit
def _to_uint8(image, seed, sigma, out):
    """Clip and round image + sigma * noise to uint8 (no noise when ``seed`` < 0).

    The noise is drawn here, from a xorshift64* stream started at ``seed``: each sample is the
    standardised sum of four random bytes, close to gaussian (Irwin-Hall of order 4, tails cut
    at 2.6 sigma) and several times cheaper than numpy's normals, which took a tenth of the
    frame time.
    """
    img = image.ravel()
    o = out.ravel()
    n = img.shape[0]
    use_noise = seed >= 0
    state = np.uint64(seed) * np.uint64(0x9E3779B97F4A7C15) | np.uint64(1)
    scale = sigma / _BYTE_SUM_STD
    m8 = np.uint64(255)
    q = np.uint64(0)
    for i in range(n):
        val = img[i]
        if use_noise:
            if i % 2 == 0:
                state ^= state >> np.uint64(12)
                state ^= state << np.uint64(25)
                state ^= state >> np.uint64(27)
                q = state * np.uint64(2685821657736338717)
            else:
                q >>= np.uint64(32)
            b = (q & m8) + ((q >> np.uint64(8)) & m8) + ((q >> np.uint64(16)) & m8)
            b += (q >> np.uint64(24)) & m8
            val += scale * (np.float64(b) - 510.0)
        val = val * 255.0 + 0.5
        if val < 0.0:
            val = 0.0
        elif val > 255.0:
            val = 255.0
        o[i] = np.uint8(val)


@_leaf
def _geometry(T, xc, yc, lo, hi, inside, near, n):
    """(z, distance, cos incidence, box, face) of the camera ray (xc, yc, 1) of pose T.

    ``box`` indexes the n boxes passed in.
    """
    dx = T[0, 0] * xc + T[0, 1] * yc + T[0, 2]
    dy = T[1, 0] * xc + T[1, 1] * yc + T[1, 2]
    dz = T[2, 0] * xc + T[2, 1] * yc + T[2, 2]
    t, k, axis = _trace(lo, hi, inside, near, n, T[0, 3], T[1, 3], T[2, 3], dx, dy, dz)
    if k < 0:
        return np.nan, np.nan, np.nan, -1, -1
    d_axis = dx if axis == 0 else (dy if axis == 1 else dz)
    norm = np.sqrt(dx * dx + dy * dy + dz * dz)
    # The camera-frame ray (xc, yc, 1) has unit z, so t is the depth itself.
    return t, t * norm, abs(d_axis) / norm, k, _face_of(axis, d_axis, inside[k])


@_jit
def _cast_kernel(T, fx, fy, cx, cy, us, vs, lo, hi, inside, z, dist, cosi, box, face):
    """Geometry through arbitrary pixels (us, vs), testing every box (the reference)."""
    near = np.zeros(lo.shape[0])
    for i in range(us.shape[0]):
        z[i], dist[i], cosi[i], box[i], face[i] = _geometry(
            T, (us[i] - cx) / fx, (vs[i] - cy) / fy, lo, hi, inside, near, lo.shape[0]
        )


@_jit
def _grid_kernel(T, fx, fy, cx, cy, lo, hi, inside, z, dist, cosi, box, face):
    """Geometry through every pixel centre of an (H, W) image, with per-tile box lists."""
    height, width = z.shape
    ntx = (width + TILE - 1) // TILE
    nty = (height + TILE - 1) // TILE
    tlo, thi, tinside, tnear, ids, counts = _tile_buffers(ntx * nty, lo.shape[0])
    _tiles(T, fx, fy, cx, cy, width, height, lo, hi, inside, tlo, thi, tinside, tnear, ids, counts)
    ox, oy, oz = T[0, 3], T[1, 3], T[2, 3]
    for tile in range(ntx * nty):
        v0 = (tile // ntx) * TILE
        u0 = (tile % ntx) * TILE
        tile_lo = tlo[tile]
        tile_hi = thi[tile]
        tile_inside = tinside[tile]
        tile_near = tnear[tile]
        n = counts[tile]
        for v in range(v0, min(v0 + TILE, height)):
            yc = (v - cy) / fy
            for u in range(u0, min(u0 + TILE, width)):
                xc = (u - cx) / fx
                dx = T[0, 0] * xc + T[0, 1] * yc + T[0, 2]
                dy = T[1, 0] * xc + T[1, 1] * yc + T[1, 2]
                dz = T[2, 0] * xc + T[2, 1] * yc + T[2, 2]
                t, m, axis = _trace(
                    tile_lo, tile_hi, tile_inside, tile_near, n, ox, oy, oz, dx, dy, dz
                )
                if m < 0:
                    z[v, u] = np.nan
                    dist[v, u] = np.nan
                    cosi[v, u] = np.nan
                    box[v, u] = -1
                    face[v, u] = -1
                    continue
                k = ids[tile, m]
                d_axis = dx if axis == 0 else (dy if axis == 1 else dz)
                norm = np.sqrt(dx * dx + dy * dy + dz * dz)
                z[v, u] = t  # the camera ray (xc, yc, 1) has unit z: t is the depth
                dist[v, u] = t * norm
                cosi[v, u] = abs(d_axis) / norm
                box[v, u] = k
                face[v, u] = _face_of(axis, d_axis, inside[k])


# --- public API --------------------------------------------------------------------------


def _poses(poses: ArrayLike) -> NDArray[np.float64]:
    P = np.ascontiguousarray(poses, dtype=np.float64)
    if P.shape == (4, 4):
        P = P[None]
    if P.ndim != 3 or P.shape[1:] != (4, 4) or P.shape[0] < 1:
        raise ValueError(f"need a 4x4 pose or (K, 4, 4) poses, got {P.shape}")
    return P


def _atlas(scene: Scene) -> TextureAtlas:
    return pack_textures(scene.texture_names)


def shade(scene: Scene, intrinsics: Intrinsics, poses_world_from_cam: ArrayLike) -> NDArray:
    """The noise-free image (H, W, 3) float32 in [0, ~1], the mean over the given poses."""
    P = _poses(poses_world_from_cam)
    atlas = _atlas(scene)
    out = np.zeros((intrinsics.height, intrinsics.width, 3), np.float32)
    _colour_kernel(
        P,
        float(intrinsics.fx),
        float(intrinsics.fy),
        float(intrinsics.cx),
        float(intrinsics.cy),
        intrinsics.width,
        intrinsics.height,
        scene.lo,
        scene.hi,
        scene.inside,
        scene.face_texture,
        scene.face_scale,
        atlas.texels,
        atlas.table,
        atlas.levels,
        scene.lights,
        float(scene.ambient),
        out,
    )
    return out


def render_colour(
    scene: Scene,
    intrinsics: Intrinsics,
    poses_world_from_cam: ArrayLike,
    rng: np.random.Generator | None = None,
    noise_sigma: float = COLOUR_NOISE_SIGMA,
) -> NDArray[np.uint8]:
    """The RGB picture (H, W, 3) uint8 of the camera(s) ``T_world_from_cam``.

    Pass one 4x4 pose for a sharp picture, or (K, 4, 4) poses spread over the exposure
    (e.g. 1/60 s) for motion blur: the picture is their mean. Without ``rng`` there is no
    sensor noise, which geometry tests want.
    """
    image = shade(scene, intrinsics, poses_world_from_cam)
    seed = -1
    if rng is not None and noise_sigma > 0:
        seed = int(rng.integers(0, 2**62))
    out = np.empty(image.shape, np.uint8)
    _to_uint8(image, seed, float(noise_sigma), out)
    return out


def _hit_arrays(shape: tuple[int, ...]) -> tuple[NDArray, ...]:
    return (
        np.empty(shape),
        np.empty(shape),
        np.empty(shape),
        np.empty(shape, np.int64),
        np.empty(shape, np.int64),
    )


def raycast(
    scene: Scene,
    intrinsics: Intrinsics,
    T_world_from_cam: ArrayLike,
    u: ArrayLike | None = None,
    v: ArrayLike | None = None,
) -> RayHits:
    """Exact geometry through pixels ``(u, v)`` (any shape, sub-pixel), or the whole image.

    For the whole image the arrays are (H, W); pixel centres are at integer coordinates.
    Sub-pixel rays test every box, the whole image uses the renderer's per-tile box lists:
    comparing the two checks the culling.
    """
    T = _poses(T_world_from_cam)
    if T.shape[0] != 1:
        raise ValueError("raycast takes one pose")
    k = (float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy))
    if u is None and v is None:
        out = _hit_arrays((intrinsics.height, intrinsics.width))
        _grid_kernel(T[0], *k, scene.lo, scene.hi, scene.inside, *out)
        return RayHits(*out)
    if u is None or v is None:
        raise ValueError("give both u and v, or neither")
    u = np.asarray(u, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    shape = np.broadcast_shapes(u.shape, v.shape)
    us = np.ascontiguousarray(np.broadcast_to(u, shape).reshape(-1))
    vs = np.ascontiguousarray(np.broadcast_to(v, shape).reshape(-1))
    out = _hit_arrays(us.shape)
    _cast_kernel(T[0], *k, us, vs, scene.lo, scene.hi, scene.inside, *out)
    return RayHits(*(a.reshape(shape) for a in out))


def _depth_edges(z: NDArray[np.float64], model: LidarModel) -> NDArray[np.bool_]:
    """Pixels whose depth jumps against a 4-neighbour (both sides of the edge)."""
    edge = np.zeros(z.shape, bool)
    with np.errstate(invalid="ignore"):
        for axis in (0, 1):
            a = np.take(z, np.arange(z.shape[axis] - 1), axis=axis)
            b = np.take(z, np.arange(1, z.shape[axis]), axis=axis)
            jump = np.abs(a - b) > model.edge_jump_m + model.edge_jump_rel * np.fmin(a, b)
            if axis == 0:
                edge[:-1] |= jump
                edge[1:] |= jump
            else:
                edge[:, :-1] |= jump
                edge[:, 1:] |= jump
    return edge


def _dilate(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    out = mask.copy()
    out[1:] |= mask[:-1]
    out[:-1] |= mask[1:]
    out2 = out.copy()
    out2[:, 1:] |= out[:, :-1]
    out2[:, :-1] |= out[:, 1:]
    return out2


def render_depth(
    scene: Scene,
    intrinsics: Intrinsics,
    T_world_from_cam: ArrayLike,
    rng: np.random.Generator | None = None,
    model: LidarModel = LidarModel(),  # noqa: B008 - frozen, so a shared default is safe
) -> tuple[NDArray[np.float32], NDArray[np.uint8]]:
    """LiDAR depth (h, w) float32 metres along the optical axis, NaN for no return, and
    its confidence (h, w) uint8 (0 none, 1 doubtful, 2 good).

    Dropouts (range, grazing angle, depth edges) are part of the sensor and happen with or
    without ``rng``; ``rng`` adds the range-dependent noise.
    """
    hits = raycast(scene, intrinsics, T_world_from_cam)
    z = hits.z
    with np.errstate(invalid="ignore"):
        cos_max = np.cos(np.deg2rad(model.max_incidence_deg))
        cos_good = np.cos(np.deg2rad(model.good_incidence_deg))
        edge = _depth_edges(z, model)
        valid = np.isfinite(z) & (hits.distance <= model.max_range_m)
        valid &= hits.cos_incidence >= cos_max
        valid &= ~edge
        good = valid & (hits.distance <= model.good_range_m) & (hits.cos_incidence >= cos_good)
        good &= ~_dilate(edge)
    depth = z.astype(np.float32)
    if rng is not None:
        sigma = model.sigma_m + model.sigma_rel * depth
        depth = depth + (sigma * rng.standard_normal(depth.shape, dtype=np.float32))
    depth[~valid] = np.nan
    confidence = np.where(good, 2, np.where(valid, 1, 0)).astype(np.uint8)
    return depth.astype(np.float32), confidence


def sample_texture(image: ArrayLike, x: float, y: float) -> NDArray[np.float64]:
    """The renderer's bilinear lookup of an (H, W, 3) texture at texel coordinates (x, y).

    Texel centres sit at integer coordinates and the texture repeats; exposed so that tests
    can check the renderer's own lookup.
    """
    img = np.ascontiguousarray(image, dtype=np.float32)
    h, w = img.shape[:2]
    # Into the range _bilinear takes, [-0.5, size - 0.5).
    x = (float(x) + 0.5) % w - 0.5
    y = (float(y) + 0.5) % h - 0.5
    return np.array(_sample(img.reshape(-1, 3), h, w, x, y))


@_jit
def _sample(texels, h, w, x, y):
    return _bilinear(texels, 0, h, w, x, y)
