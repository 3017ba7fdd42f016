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
from iloco.config import SlamConfig
from iloco.estimator import FrontEndView
from iloco.geometry import invert_pose, transform_points
from iloco.keyframes import KeyframeStore
from iloco.types import Trajectory
from iloco.view import FloatArray, LoopEvent, ViewCounts


class _Fused(Protocol):
    """What the read model reads of the Slam (its public face)."""

    world_frame: str
    front_end: object | None
    graph: PoseGraph
    T_dev_from_cam: FloatArray
    keyframes: KeyframeStore
    config: SlamConfig


class SlamReadModel:
    """What sinks may read of a running :class:`~iloco.slam.Slam`."""

    def __init__(self, slam: _Fused) -> None:
        self._slam = slam
        self._front: FrontEndView | None = None
        #: The latest frame's pose in the fused world and in the front end's (None while
        #: warming up: the poses emitted then are the front end's own); unset before one.
        self._placed: tuple[FloatArray, FloatArray | None] | None = None

    def frame_placed(self, T_world_cam: FloatArray, T_front_cam: FloatArray | None) -> None:
        """HOOK (the Slam, per frame): where the fused world and the front end put it. Kept
        as given: the alignment is worked out only when a sink asks for the map."""
        self._placed = (T_world_cam, T_front_cam)

    @property
    def T_world_from_front(self) -> FloatArray | None:
        """``T_world_from_fe`` of the latest frame (identity while warming up)."""
        if self._placed is None:
            return None
        T_world_cam, T_front_cam = self._placed
        return np.eye(4) if T_front_cam is None else T_world_cam @ invert_pose(T_front_cam)

    def _front_view(self) -> FrontEndView | None:
        """The front end's own read model (its map in its own world, its pixels)."""
        if self._front is None and self._slam.front_end is not None:  # chosen at the 1st frame
            self._front = FrontEndView(self._slam.front_end)
        return self._front

    @property
    def world_frame(self) -> str:
        return self._slam.world_frame

    def follow_dense_map(self, on_update):
        """Start the live dense map of the session's keyframes, at the run's live settings
        (:class:`iloco.mapping.keyframe_map.DenseFollower`: ``on_update(mesh, cost)`` from
        its thread; the caller closes it)."""
        from iloco.mapping.keyframe_map import DenseFollower, live_config

        slam, store = self._slam, self._slam.keyframes

        def pose_of(index: int) -> FloatArray:  # in a saved map's frame once found in one
            T = getattr(slam, "T_map_from_session", None)
            return store.pose(index) if T is None else T @ store.pose(index)

        config = live_config(slam.config.dense)
        return DenseFollower(store, config, on_update, pose_of=pose_of)

    def map_points(self, max_points: int = 50_000) -> FloatArray | None:
        front, T = self._front_view(), self.T_world_from_front
        pts = None if front is None or T is None else front.map_points(max_points)
        return None if pts is None else transform_points(T, pts)

    def inlier_pixels(self) -> FloatArray | None:
        front = self._front_view()
        return None if front is None else front.inlier_pixels()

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
