"""The frames' estimates as kept for the two trajectories (camera poses, capture times on the
IMU clock).

- **Online** (:meth:`FrameLog.online_trajectory`): the frames' estimates as emitted. The
  warm-up's front-end poses are re-expressed once in the fused world and re-stamped with the
  offset at the start: one rigid transform and one time shift, so their motion is what was
  emitted.
- **Final** (:meth:`FrameLog.final_trajectory`): every fused frame, moved with its keyframe by
  the pose graph's correction (``graph pose @ inv(the smoother's pose when the keyframe was
  new)``) and stamped with the final offset.

IMU-rate estimates are only emitted, never part of either.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.backend.pose_graph import PoseGraph
from iloco.geometry import invert_pose
from iloco.odometry.base import PoseEstimate
from iloco.slam.keyframe_fusion import Keyframe
from iloco.slam.records import FrameRecord
from iloco.types import Trajectory

FloatArray = NDArray[np.float64]


@dataclass
class Fused:
    stamp: float  # the frame's (de-jittered) stamp: the final offset moves it to capture time
    keyframe: int  # the latest smoother keyframe at or before this frame
    T_world_cam: FloatArray


def world_frame(gravity_removed: bool, fusing: bool) -> str:
    """What the world of the poses is: gravity-aligned once fusing raw IMU, else the first
    camera's (the front end's world, or gravity-removed input's)."""
    if gravity_removed or not fusing:
        return "first camera (OpenCV axes): gravity-removed IMU, gravity not observable"
    return "gravity-aligned z-up, origin at the first camera, its optical axis along +x"


def trajectory_meta(
    mode: str, kind: str, world_frame: str, gravity_removed: bool, offset: float | None
) -> dict:
    return {
        "mode": mode,
        "kind": kind,
        "body": "camera (OpenCV axes)",
        "clock": "capture time on the IMU clock",
        "world_frame": world_frame,
        "gravity_removed": bool(gravity_removed),
        "time_offset_s": offset,
    }


class FrameLog:
    """Every frame's estimate, made here: ``online`` as emitted, ``fused`` for the final pass."""

    def __init__(self) -> None:
        self.online: list[tuple[float, FloatArray, str]] = []  # t, T_world_cam, phase
        self.fused: list[Fused] = []
        #: The loops' correction of the emitted poses (device-world on the left): the smoother's
        #: world moved into the pose graph's (identity until a loop moves the graph).
        self.T_map_from_odom: FloatArray = np.eye(4)

    def emitted(self, t: float, T_world_cam: FloatArray, phase: str) -> None:
        """An estimate emitted for a frame (``phase``: "warmup" or "fused")."""
        self.online.append((t, T_world_cam, phase))

    def warmup(self, rec: FrameRecord, t: float) -> PoseEstimate:
        """A warm-up frame's estimate: the front end's pose, at ``t``; emitted."""
        est = rec.estimate
        self.emitted(t, est.T_world_from_cam, "warmup")
        info = {"phase": "warmup", "front_end_state": est.state.value}
        return PoseEstimate(t, est.T_world_from_cam, est.state, keyframe=est.keyframe, info=info)

    def fused_frame(
        self,
        rec: FrameRecord,
        t: float,
        T_world_cam: FloatArray,
        keyframe: int,
        pose_from: str,
        is_keyframe: bool,
        replay: bool = False,
    ) -> PoseEstimate:
        """A fused frame's estimate at ``t``, carried by smoother keyframe ``keyframe``
        (``pose_from``: "fused" or "imu prediction"); emitted unless ``replay`` (the warm-up's
        frames, whose front-end poses were emitted)."""
        self.fused.append(Fused(rec.capture, keyframe, T_world_cam))
        T_map_cam = self.T_map_from_odom @ T_world_cam
        if not replay:
            self.emitted(t, T_map_cam, "fused")
        state = rec.estimate.state
        info = {"phase": "fused", "pose_from": pose_from, "front_end_state": state.value}
        info["T_map_from_odom"] = self.T_map_from_odom
        return PoseEstimate(t, T_map_cam, state, keyframe=is_keyframe, info=info)

    def online_trajectory(
        self, T_world_from_fe: FloatArray, start_s: float | None, fixed_s: float, meta: dict
    ) -> Trajectory:
        """The emitted estimates; the warm-up's, stamped with the fixed offset ``fixed_s``,
        moved by ``T_world_from_fe`` and re-stamped with the start's ``start_s`` (if any)."""
        meta["time_offset_note"] = "each frame stamped with the offset in use when it came"
        if not self.online:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)), meta)
        shift = 0.0 if start_s is None else start_s - fixed_s
        times, poses = [], []
        for t, T, phase in self.online:
            if phase == "warmup":
                times.append(t - shift)
                poses.append(T_world_from_fe @ T)
            else:
                times.append(t)
                poses.append(T)
        order = np.argsort(times, kind="stable")
        return Trajectory(np.array(times)[order], np.array(poses)[order], meta)

    def final_trajectory(
        self, keyframes: Sequence[Keyframe], graph: PoseGraph, offset_s: float, meta: dict
    ) -> Trajectory:
        """Every fused frame moved with its keyframe by the pose graph, at ``stamp - offset_s``."""
        corrections = {}
        for kf in keyframes:
            corrections[kf.index] = graph.pose(kf.index) @ invert_pose(kf.T_world_dev_online)
        times = np.array([f.stamp for f in self.fused]) - offset_s
        poses = np.array([corrections[f.keyframe] @ f.T_world_cam for f in self.fused])
        order = np.argsort(times, kind="stable")
        return Trajectory(times[order], poses[order], meta)
