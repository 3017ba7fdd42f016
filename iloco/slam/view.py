"""The fused SLAM's read model for viewers and publishers (:class:`iloco.view.SlamView`).

The front end keeps its own world (its first camera), which the fused world differs from and
drifts away from. The Slam knows where both put the latest frame, so it moves the front end's
local map into the fused world itself (``T_world_from_fe`` of that frame): the local map sits
around the camera the viewer shows, and no sink needs to know there is a front end inside.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from iloco.backend.pose_graph import PoseGraph
from iloco.geometry import transform_points
from iloco.keyframes import KeyframeStore
from iloco.types import Trajectory
from iloco.view import FloatArray, LoopEvent, ViewCounts, as_pixels, thin_points


class _Fused(Protocol):
    """What the read model reads of the Slam (its public face)."""

    world_frame: str
    front_end: object | None
    graph: PoseGraph
    T_dev_from_cam: FloatArray
    keyframes: KeyframeStore


class SlamReadModel:
    """What sinks may read of a running :class:`~iloco.slam.Slam`."""

    def __init__(self, slam: _Fused) -> None:
        self._slam = slam
        #: ``T_world_from_fe`` of the latest frame (identity while warming up: the poses
        #: emitted then are the front end's own); None when no frame was placed yet.
        self.T_world_from_front: FloatArray | None = None

    def frame_placed(self, T_world_cam: FloatArray, T_front_cam: FloatArray | None) -> None:
        """HOOK (the Slam, per frame): where the fused world and the front end put it."""
        if T_front_cam is None:
            self.T_world_from_front = np.eye(4)
        else:
            self.T_world_from_front = T_world_cam @ np.linalg.inv(T_front_cam)

    @property
    def world_frame(self) -> str:
        return self._slam.world_frame

    def map_points(self, max_points: int = 50_000) -> FloatArray | None:
        front = self._slam.front_end
        points = getattr(front, "map_points_world", None)
        if points is None or self.T_world_from_front is None:
            return None
        pts = thin_points(points(), max_points)
        return transform_points(self.T_world_from_front, pts)

    def inlier_pixels(self) -> FloatArray | None:
        return as_pixels(getattr(self._slam.front_end, "last_inlier_pixels", None))

    def optimised_keyframes(self) -> Trajectory | None:
        graph = self._slam.graph
        if len(graph) == 0:
            return None
        traj = graph.trajectory()
        poses = traj.poses @ np.asarray(self._slam.T_dev_from_cam, dtype=float)
        return Trajectory(traj.timestamps, poses, {"kind": "optimised keyframes", "body": "camera"})

    def counts(self) -> ViewCounts:
        return ViewCounts(
            keyframes=len(self._slam.keyframes), loops=int(self._slam.graph.num_loops)
        )

    def loop_events(self, since: int = 0) -> list[LoopEvent]:
        keyframes = self._slam.keyframes
        return [
            LoopEvent(i, j, keyframes[i].t, keyframes[j].t)
            for i, j in self._slam.graph.loops[since:]
        ]
