"""The dense map: TSDF fusion of the LiDAR depth (and colour) of posed frames.

The engine is Open3D's tensor ``VoxelBlockGrid`` on the CPU (the ``dense`` extra): sparse
blocks of voxels allocated where depth lands, so memory grows with the surface seen, not with
the room's volume. Depth is masked by the LiDAR confidence and a range before it is fused; the
colour, where a frame has it, is fused with its own intrinsics (the phone's depth is registered
to its colour camera, so one pose serves both).

A fused volume cannot be moved once built, and a loop moves the keyframes' poses. So the map
keeps the frames it fused and their keys (:class:`DenseMap`), and :meth:`DenseMap.refuse`
builds a new volume from the poses of now; :class:`iloco.mapping.follower.DenseFollower`
decides when (the graph moved by more than a fraction of a voxel).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.config import DenseMapConfig
from iloco.optional import require
from iloco.types import Intrinsics, RgbdFrame

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Mesh:
    """A triangle mesh in plain arrays (what the exports, the viewer and the checks take).

    ``vertices`` (N, 3) float64 metres; ``triangles`` (M, 3) int64 vertex indices;
    ``colours`` (N, 3) uint8 RGB or None; ``normals`` (N, 3) or None.
    """

    vertices: FloatArray
    triangles: NDArray[np.int64]
    colours: NDArray[np.uint8] | None = None
    normals: FloatArray | None = None

    def __len__(self) -> int:
        return len(self.triangles)

    def transformed(self, T: FloatArray) -> Mesh:
        """The mesh moved by the rigid transform ``T`` (4x4)."""
        R, t = np.asarray(T)[:3, :3], np.asarray(T)[:3, 3]
        normals = None if self.normals is None else self.normals @ R.T
        return Mesh(self.vertices @ R.T + t, self.triangles, self.colours, normals)

    def extent(self) -> tuple[FloatArray, FloatArray]:
        """The axis-aligned bounds (lo, hi) of its vertices."""
        if not len(self.vertices):
            return np.zeros(3), np.zeros(3)
        return self.vertices.min(axis=0), self.vertices.max(axis=0)

    def box_size(self, up) -> tuple[float, float, float]:
        """Its size along the horizontal plane's two principal directions and along ``up``
        (a bounding box that fits a room however it lies in the world's axes)."""
        up_v = np.asarray(up, dtype=float) / np.linalg.norm(up)
        if not len(self.vertices):
            return 0.0, 0.0, 0.0
        flat = self.vertices - np.outer(self.vertices @ up_v, up_v)
        centred = (flat - flat.mean(axis=0))[:: max(1, len(flat) // 20000)]
        _, _, axes = np.linalg.svd(centred, full_matrices=False)
        a, b, h = (float(np.ptp(self.vertices @ d)) for d in (axes[0], axes[1], up_v))
        return a, b, h

    def area(self) -> float:
        """Surface area (m^2)."""
        return float(self.triangle_areas().sum())

    def triangle_areas(self) -> FloatArray:
        v = self.vertices[self.triangles]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def sample(self, n: int, seed: int = 0) -> FloatArray:
        """``n`` points spread uniformly over its surface (by area)."""
        if not len(self.triangles):
            return np.zeros((0, 3))
        rng = np.random.default_rng(seed)
        v = self.vertices[self.triangles]
        areas = self.triangle_areas()
        which = rng.choice(len(areas), size=n, p=areas / areas.sum())
        r1, r2 = np.sqrt(rng.random(n)), rng.random(n)
        a, b, c = v[which, 0], v[which, 1], v[which, 2]
        return (1 - r1)[:, None] * a + (r1 * (1 - r2))[:, None] * b + (r1 * r2)[:, None] * c


def fusable_depth(frame: RgbdFrame, config: DenseMapConfig) -> NDArray[np.float32]:
    """The frame's depth as fused: NaN, out-of-range and low-confidence pixels set to 0 (the
    engine's "no depth")."""
    if frame.depth is None:
        raise ValueError("a frame without depth cannot be fused")
    d = np.asarray(frame.depth, dtype=np.float32)
    keep = np.isfinite(d) & (d >= config.min_depth_m) & (d <= config.max_depth_m)
    if frame.confidence is not None:
        keep &= frame.confidence >= config.min_confidence
    return np.where(keep, d, 0.0).astype(np.float32)


def _threshold(config: DenseMapConfig) -> float:
    """The engine keeps voxels whose weight is above its threshold: ``min_weight``
    observations (whole numbers) are kept with half an observation below it."""
    return max(0.0, config.min_weight - 0.5)


def max_shift(old: dict[int, FloatArray], new: dict[int, FloatArray]) -> float:
    """The largest move (m) of a camera, or of a point 2 m in front of it (so that a turn
    counts as well), between the poses ``old`` and ``new`` of the keys both hold."""
    worst = 0.0
    ahead = np.array([0.0, 0.0, 2.0, 1.0])
    for key, T_old in old.items():
        T_new = new.get(key)
        if T_new is None:
            continue
        worst = max(
            worst,
            float(np.linalg.norm(T_new[:3, 3] - T_old[:3, 3])),
            float(np.linalg.norm((T_new @ ahead - T_old @ ahead)[:3])),
        )
    return worst


def _o3d():
    return require("dense", "the dense map")


class TsdfVolume:
    """One TSDF volume in world coordinates: fuse posed frames, extract the surface."""

    def __init__(self, config: DenseMapConfig | None = None) -> None:
        self.config = config or DenseMapConfig()
        o3d = _o3d()
        self._o3d = o3d
        o3c = o3d.core
        self._device = o3c.Device("CPU:0")
        c = self.config
        names, dtypes, channels = ["tsdf", "weight"], [o3c.float32, o3c.float32], [1, 1]
        if c.colour:
            names.append("color")
            dtypes.append(o3c.float32)
            channels.append(3)
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            attr_names=tuple(names),
            attr_dtypes=tuple(dtypes),
            attr_channels=tuple(channels),
            voxel_size=c.voxel_m,
            block_resolution=c.block_resolution,
            block_count=4096,  # grows as needed
            device=self._device,
        )
        self.frames = 0

    def _tensor(self, array: np.ndarray):
        return self._o3d.core.Tensor(np.ascontiguousarray(array), device=self._device)

    def _intrinsic(self, K: Intrinsics):
        return self._o3d.core.Tensor(K.matrix, dtype=self._o3d.core.float64)

    def integrate(self, frame: RgbdFrame, T_world_from_cam: FloatArray) -> None:
        """Fuse one frame's depth (and colour) seen from ``T_world_from_cam``."""
        c = self.config
        o3d = self._o3d
        usable = fusable_depth(frame, c)
        if not usable.any():  # nothing to fuse (the engine would raise on it)
            return
        depth = o3d.t.geometry.Image(self._tensor(usable))
        K_depth = self._intrinsic(frame.depth_intrinsics)
        extrinsic = self._o3d.core.Tensor(np.linalg.inv(np.asarray(T_world_from_cam, float)))
        trunc = c.truncation_voxels  # the engine takes it in voxels
        blocks = self._grid.compute_unique_block_coordinates(
            depth, K_depth, extrinsic, 1.0, c.max_depth_m, trunc
        )
        if c.colour:
            if frame.colour is not None:
                colour = frame.colour.astype(np.float32) / 255.0
                K_colour = self._intrinsic(frame.intrinsics)
            else:  # grey where a frame has no colour, so that one grid holds both
                colour = np.full((*frame.depth.shape, 3), 0.6, np.float32)
                K_colour = K_depth
            image = o3d.t.geometry.Image(self._tensor(colour))
            self._grid.integrate(
                blocks, depth, image, K_depth, K_colour, extrinsic, 1.0, c.max_depth_m, trunc
            )
        else:
            self._grid.integrate(blocks, depth, K_depth, extrinsic, 1.0, c.max_depth_m, trunc)
        self.frames += 1

    @property
    def blocks(self) -> int:
        """Voxel blocks allocated."""
        return int(self._grid.hashmap().size())

    def memory_bytes(self) -> int:
        """Memory of the allocated blocks' voxels (the engine's hash map comes on top)."""
        c = self.config
        per_voxel = 4 * (2 + (3 if c.colour else 0))
        return self.blocks * c.block_resolution**3 * per_voxel

    def mesh(self) -> Mesh:
        """The surface (marching cubes over the voxels seen ``min_weight`` times)."""
        if self.frames == 0:
            return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64))
        m = self._grid.extract_triangle_mesh(weight_threshold=_threshold(self.config))
        vertices = m.vertex.positions.numpy().astype(float)
        triangles = m.triangle.indices.numpy().astype(np.int64)
        colours = None
        if "colors" in m.vertex and self.config.colour:
            colours = np.clip(m.vertex.colors.numpy() * 255.0 + 0.5, 0, 255).astype(np.uint8)
        normals = m.vertex.normals.numpy().astype(float) if "normals" in m.vertex else None
        return Mesh(vertices, triangles, colours, normals)


class DenseMap:
    """A TSDF volume and the poses its frames were fused with, under their keys (a keyframe's
    index), so that it can be fused again from new poses after a loop (:meth:`refuse`):
    re-integration, whose cost grows with the frames (``bench/bench_dense.py`` says how
    much). The frames themselves are not held here (the keyframe store keeps them on disk)."""

    def __init__(self, config: DenseMapConfig | None = None) -> None:
        self.config = config or DenseMapConfig()
        self.volume = TsdfVolume(self.config)
        #: Each fused frame's pose as fused (what a refusion compares with).
        self.poses: dict[int, FloatArray] = {}
        self.refusions = 0

    def __len__(self) -> int:
        return len(self.poses)

    def add(self, key: int, frame: RgbdFrame, T_world_from_cam: FloatArray) -> None:
        """Fuse ``frame`` (a frame without depth adds nothing) under ``key``."""
        if frame.depth is None:
            return
        T = np.array(T_world_from_cam, dtype=float)
        self.volume.integrate(frame, T)
        self.poses[key] = T

    def max_shift(self, poses: dict[int, FloatArray]) -> float:
        """The largest move of a fused frame between its pose as fused and ``poses``
        (:func:`max_shift`)."""
        return max_shift(self.poses, poses)

    def refuse(self, poses: dict[int, FloatArray], frame_of: Callable[[int], RgbdFrame]) -> None:
        """Build the volume again from every fused frame (``frame_of(key)`` reads it again),
        each at its pose in ``poses`` (its old one where ``poses`` does not name it)."""
        volume = TsdfVolume(self.config)
        new_poses: dict[int, FloatArray] = {}
        for key, T_old in self.poses.items():
            T = np.array(poses.get(key, T_old), dtype=float)
            volume.integrate(frame_of(key), T)
            new_poses[key] = T
        self.volume, self.poses = volume, new_poses
        self.refusions += 1

    def mesh(self) -> Mesh:
        return self.volume.mesh()
