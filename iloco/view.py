"""What viewers and publishers may read of a running estimator: the read model.

Sinks (:mod:`iloco.sinks`) see a :class:`SlamView`, never the estimator's parts: the world
frame, the map points already in the world the poses are in, the latest frame's tracked
pixels, the optimised keyframes and the counts. Each estimator answers these from what it
knows (:class:`iloco.slam.Slam` knows how its front end's world sits in the fused one), so a
sink needs no knowledge of which estimator runs, and the estimators can change inside
without breaking a viewer. Reads are on the hot loop's thread: ask sparingly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from iloco.types import Trajectory

FloatArray = NDArray[np.float64]
#: The world of an estimator that does not say otherwise.
FIRST_CAMERA = "first camera (OpenCV axes)"


@dataclass(frozen=True)
class ViewCounts:
    """Counters a status line shows: keyframes made so far and loop closures accepted."""

    keyframes: int = 0
    loops: int = 0


@dataclass(frozen=True)
class LoopEvent:
    """A loop closure the estimator accepted: between keyframes ``i`` and ``j`` (their
    indices and capture times)."""

    i: int
    j: int
    t_i: float
    t_j: float


@runtime_checkable
class SlamView(Protocol):
    """The read model of a running estimator (see the module docstring)."""

    @property
    def world_frame(self) -> str:
        """What the world of the poses is (e.g. gravity-aligned z-up)."""
        ...

    def map_points(self, max_points: int = 50_000) -> FloatArray | None:
        """The local map's points (M, 3) in the world of the latest pose, every k-th past
        ``max_points``; None when there are none to show."""
        ...

    def inlier_pixels(self) -> FloatArray | None:
        """The latest frame's tracked features, (N, 2) pixels of its colour image."""
        ...

    def optimised_keyframes(self) -> Trajectory | None:
        """The optimised keyframes' camera poses so far (None without a pose graph)."""
        ...

    def counts(self) -> ViewCounts:
        """Keyframes and loop closures so far."""
        ...

    def loop_events(self, since: int = 0) -> list[LoopEvent]:
        """The loop closures accepted so far, from the ``since``-th on (a sink that has shown
        ``n`` asks for those from ``n``)."""
        ...


class NoView:
    """The read model of an estimator that offers nothing beyond its poses."""

    world_frame = FIRST_CAMERA

    def map_points(self, max_points: int = 50_000) -> FloatArray | None:
        return None

    def inlier_pixels(self) -> FloatArray | None:
        return None

    def optimised_keyframes(self) -> Trajectory | None:
        return None

    def counts(self) -> ViewCounts:
        return ViewCounts()

    def loop_events(self, since: int = 0) -> list[LoopEvent]:
        return []


def thin_points(points: object, max_points: int) -> FloatArray:
    """Finite rows of ``points`` as (M, 3), every k-th past ``max_points``."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) > max_points:
        pts = pts[:: int(np.ceil(len(pts) / max_points))]
    return pts


def as_pixels(pixels: object | None) -> FloatArray | None:
    """``pixels`` as (N, 2) floats (None stays None)."""
    if pixels is None:
        return None
    px = np.asarray(pixels, dtype=float)
    return px.reshape(-1, 2) if px.size else np.zeros((0, 2))
