"""The simulator's truth for a dense map: the true surfaces, and the part of them the frames
saw (what "complete" is measured over)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import NDArray

from iloco.eval.mesh import back_project
from iloco.sim.render import render_depth
from iloco.sim.scene import Scene
from iloco.sim.session import SimOptions, options_from_metadata, plan_session
from iloco.types import Intrinsics

FloatArray = NDArray[np.float64]


class SimTruth:
    """A simulated session's scene and depth camera, rebuilt from its metadata."""

    def __init__(self, options: SimOptions) -> None:
        plan = plan_session(options)
        self.scene: Scene = plan.scene
        self.depth_intrinsics: Intrinsics = plan.depth_intrinsics

    @classmethod
    def of(cls, metadata: dict) -> SimTruth | None:
        """The truth of a simulated source's session (None for any other source)."""
        options = options_from_metadata(metadata)
        return None if options is None else cls(options)

    def surface_distance(self, points: FloatArray) -> FloatArray:
        return self.scene.surface_distance(points)

    def visible_surface(
        self, true_poses: Iterable[FloatArray], max_depth_m: float = 4.0, stride: int = 2
    ) -> FloatArray:
        """Points on the true surfaces that the LiDAR returns (noise-free) from these camera
        poses within ``max_depth_m``: the surface a complete map covers."""
        points = []
        for T in true_poses:
            depth, _ = render_depth(self.scene, self.depth_intrinsics, T)
            depth = np.where(depth <= max_depth_m, depth, np.nan)
            points.append(back_project(depth, self.depth_intrinsics, T, stride))
        return np.vstack(points) if points else np.zeros((0, 3))
