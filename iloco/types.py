"""The small value types that flow between sources, the Slam object and sinks.

They carry units in their field names' docstrings and check their shapes on creation, so
that a wrongly shaped array fails where it is made, not three modules later.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels of an image of ``width`` x ``height``.

    Pixel centres sit at integer coordinates (OpenCV's convention), so the image spans
    ``[-0.5, width - 0.5]`` in u.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"invalid intrinsics {values}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"invalid image size {self.width}x{self.height}")

    @property
    def matrix(self) -> NDArray[np.float64]:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera seen at another resolution (e.g. colour 1920x1080 -> depth 320x180).

        The image corners, not the first pixel centres, stay fixed, as they do when a sensor
        bins or resizes its picture.
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=int(width),
            height=int(height),
        )


def clean_depth(depth: ArrayLike) -> NDArray[np.float32]:
    """Depth in metres as float32 with every "no depth" value (0, <0, +-inf, NaN) set to NaN."""
    d = np.array(depth, dtype=np.float32, copy=True)
    d[~(np.isfinite(d) & (d > 0.0))] = np.nan
    return d


@dataclass(frozen=True, eq=False)
class RgbdFrame:
    """One camera frame: colour and/or depth captured at time ``t``.

    ``colour`` is (H, W, 3) uint8 RGB or None for depth-only frames; ``depth`` is (h, w) float32
    metres along the optical axis with NaN for "no depth" (see :func:`clean_depth`), or None for
    colour-only frames. ``intrinsics`` describe the colour image (or the depth map where there is
    no colour); depth may have another resolution, see :attr:`depth_intrinsics`.
    ``confidence`` is the LiDAR confidence (h, w) uint8 in {0, 1, 2} where the source has one.
    """

    t: float
    intrinsics: Intrinsics
    colour: NDArray[np.uint8] | None = None
    depth: NDArray[np.float32] | None = None
    confidence: NDArray[np.uint8] | None = None

    def __post_init__(self) -> None:
        if not np.isfinite(self.t):
            raise ValueError(f"frame time {self.t} is not finite")
        if self.colour is None and self.depth is None:
            raise ValueError("a frame needs colour, depth or both")
        if self.colour is not None:
            c = self.colour
            if c.dtype != np.uint8 or c.ndim != 3 or c.shape[2] != 3:
                raise ValueError(f"colour must be (H, W, 3) uint8, got {c.shape} {c.dtype}")
            if (c.shape[1], c.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
                raise ValueError(
                    f"colour is {c.shape[1]}x{c.shape[0]} but intrinsics are for "
                    f"{self.intrinsics.width}x{self.intrinsics.height}"
                )
        if self.depth is not None:
            d = self.depth
            if d.dtype != np.float32 or d.ndim != 2:
                raise ValueError(f"depth must be (h, w) float32 metres, got {d.shape} {d.dtype}")
            if self.colour is None and (d.shape[1], d.shape[0]) != (
                self.intrinsics.width,
                self.intrinsics.height,
            ):
                raise ValueError("a depth-only frame's intrinsics must be the depth map's")
        if self.confidence is not None:
            if self.depth is None or self.confidence.shape != self.depth.shape:
                raise ValueError("confidence must have the depth map's shape")

    @property
    def depth_intrinsics(self) -> Intrinsics:
        """Intrinsics at the depth map's own resolution."""
        if self.depth is None:
            raise ValueError("frame has no depth")
        h, w = self.depth.shape
        if (w, h) == (self.intrinsics.width, self.intrinsics.height):
            return self.intrinsics
        return self.intrinsics.scaled(w, h)


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU reading at time ``t`` in the device (IMU) frame.

    ``gyro``: angular rate, rad/s. ``accel``: specific force in m/s^2 (what an ideal
    accelerometer measures: kinematic acceleration minus gravity, about +9.81 m/s^2 "up" at
    rest) — or, when ``gravity_removed`` is set, the kinematic acceleration itself (the iLoco
    app's ``userAcceleration``, already converted to m/s^2 and Apple's sign undone).
    """

    t: float
    gyro: NDArray[np.float64]
    accel: NDArray[np.float64]
    gravity_removed: bool = False

    def __post_init__(self) -> None:
        for name in ("gyro", "accel"):
            value = np.asarray(getattr(self, name), dtype=np.float64)
            if value.shape != (3,):
                raise ValueError(f"{name} must have 3 components, got shape {value.shape}")
            object.__setattr__(self, name, value)


#: What a source yields, in time order.
Event = ImuSample | RgbdFrame


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Timestamped poses ``T_world_from_body`` (N, 4, 4) with non-decreasing times (N,)."""

    timestamps: NDArray[np.float64]
    poses: NDArray[np.float64]
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        t = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        T = np.asarray(self.poses, dtype=np.float64)
        if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] != t.shape[0]:
            raise ValueError(f"need N timestamps and N 4x4 poses, got {t.shape} and {T.shape}")
        if not np.all(np.isfinite(t)) or not np.all(np.isfinite(T)):
            raise ValueError("trajectory holds non-finite values")
        if np.any(np.diff(t) < 0):
            raise ValueError("trajectory timestamps must be non-decreasing")
        object.__setattr__(self, "timestamps", t)
        object.__setattr__(self, "poses", T)

    def __len__(self) -> int:
        return int(self.timestamps.shape[0])

    @property
    def positions(self) -> NDArray[np.float64]:
        return self.poses[:, :3, 3]

    @property
    def rotations(self) -> NDArray[np.float64]:
        return self.poses[:, :3, :3]

    @property
    def duration(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if len(self) else 0.0

    @property
    def path_length(self) -> float:
        """Distance travelled (m) along the positions."""
        if len(self) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    def select(self, index: ArrayLike) -> Trajectory:
        """A sub-trajectory by index array or boolean mask."""
        idx = np.asarray(index)
        return Trajectory(self.timestamps[idx], self.poses[idx], dict(self.meta))

    def transformed(self, T_new_from_world: ArrayLike, scale: float = 1.0) -> Trajectory:
        """Poses re-expressed in another world frame, positions optionally scaled first."""
        T = np.asarray(T_new_from_world, dtype=float)
        poses = self.poses.copy()
        poses[:, :3, 3] *= scale
        return Trajectory(self.timestamps.copy(), T[None] @ poses, dict(self.meta))
