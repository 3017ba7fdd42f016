"""A tiny session with known outputs for the sink tests: frames, IMU and a fake odometry.

The fake odometry answers what the sinks ask a real :class:`iloco.slam.Slam` (features,
map points, a pose graph with loops), with values the tests can check exactly.
"""

from __future__ import annotations

import numpy as np

from iloco.estimator import FrontEndView
from iloco.geometry import make_pose, so3_exp
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.sinks import Finished, SinkGroup, Update
from iloco.types import ImuSample, Intrinsics, RgbdFrame, Trajectory
from iloco.view import ViewCounts

FRAME_HZ = 10
IMU_PER_FRAME = 5
KEYFRAME_EVERY = 5
LOOP_AT_FRAME = 12
WIDTH, HEIGHT = 160, 120
INTRINSICS = Intrinsics(fx=140.0, fy=140.0, cx=79.5, cy=59.5, width=WIDTH, height=HEIGHT)


def pose_at(t: float) -> np.ndarray:
    """The known camera pose: along a circle of radius 1 m, turning about z."""
    R = so3_exp([0.0, 0.0, 0.5 * t]) @ so3_exp([0.1 * np.sin(t), 0.0, 0.0])
    return make_pose(R, [np.cos(0.5 * t), np.sin(0.5 * t), 0.1 * t])


def features_at(i: int) -> np.ndarray:
    """Frame ``i``'s tracked pixels: 10 + i points on a diagonal."""
    n = 10 + i
    u = np.linspace(5.0, WIDTH - 6.0, n)
    return np.stack([u, u * HEIGHT / WIDTH], axis=1)


def map_at(i: int) -> np.ndarray:
    """The map after frame ``i``: 50 * (keyframes so far) points on a grid."""
    n = 50 * (i // KEYFRAME_EVERY + 1)
    k = np.arange(n, dtype=float)
    return np.stack([np.cos(k), np.sin(k), 0.01 * k], axis=1)


def frame(i: int) -> RgbdFrame:
    rng = np.random.default_rng(i)
    colour = rng.integers(0, 255, (HEIGHT, WIDTH, 3), dtype=np.uint8)
    depth = np.full((HEIGHT // 2, WIDTH // 2), 1.0 + 0.01 * i, dtype=np.float32)
    depth[0, 0] = np.nan
    return RgbdFrame(t=i / FRAME_HZ, intrinsics=INTRINSICS, colour=colour, depth=depth)


def imu(i: int, j: int) -> ImuSample:
    t = i / FRAME_HZ + (j + 1) / (FRAME_HZ * IMU_PER_FRAME)
    return ImuSample(t=t, gyro=np.array([0.1, 0.2, 0.5]) * t, accel=np.array([0.0, 0.0, 9.81]))


class FakeGraph:
    """The pose graph's face: keyframe device poses and a loop count."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.num_loops = 0

    def __len__(self) -> int:
        return len(self.times)

    def trajectory(self) -> Trajectory:
        t = np.array(self.times)
        return Trajectory(t, np.array([pose_at(x) for x in t]).reshape(-1, 4, 4))


class FakeView(FrontEndView):
    """The fake's read model: its graph's keyframes as camera poses, and its loops."""

    def optimised_keyframes(self) -> Trajectory | None:
        graph = self._front.graph
        if len(graph) == 0:
            return None
        traj = graph.trajectory()
        return Trajectory(traj.timestamps, traj.poses @ self._front.T_dev_from_cam)

    def counts(self) -> ViewCounts:
        return ViewCounts(keyframes=len(self._front.graph), loops=self._front.graph.num_loops)


class FakeOdometry:
    """Known outputs: every frame the pose ``pose_at(t)``, keyframes every 5th frame, one loop.

    ``imu_poses``: also an IMU-rate estimate (phase "imu") for each IMU sample.
    """

    mode = "fake"
    world_frame = "gravity-aligned z-up, origin at the first camera"

    def __init__(self, imu_poses: bool = False) -> None:
        self.imu_poses = imu_poses
        self.graph = FakeGraph()
        self.T_dev_from_cam = np.eye(4)
        self.last_inlier_pixels: np.ndarray | None = None
        self._frames = 0
        self.estimates: list[PoseEstimate] = []

    def map_points_world(self) -> np.ndarray:
        return map_at(self._frames - 1)

    def process(self, event) -> PoseEstimate | None:
        if isinstance(event, ImuSample):
            if not self.imu_poses:
                return None
            est = PoseEstimate(event.t, pose_at(event.t), info={"phase": "imu"})
        else:
            i = self._frames
            self._frames += 1
            self.last_inlier_pixels = features_at(i)
            keyframe = i % KEYFRAME_EVERY == 0
            if keyframe:
                self.graph.times.append(event.t)
            if i == LOOP_AT_FRAME:
                self.graph.num_loops += 1
            state = TrackingState.LOST if i == 7 else TrackingState.OK
            est = PoseEstimate(
                event.t,
                pose_at(event.t),
                state=state,
                keyframe=keyframe,
                inliers=10 + i,
                info={"phase": "fused"},
            )
        self.estimates.append(est)
        return est

    def trajectory(self) -> Trajectory:
        frames = [e for e in self.estimates if e.info["phase"] != "imu"]
        return Trajectory(
            np.array([e.t for e in frames]), np.array([e.T_world_from_cam for e in frames])
        )


def events(n_frames: int):
    """Frames at 10 Hz with 5 IMU samples after each, in time order."""
    for i in range(n_frames):
        yield frame(i)
        for j in range(IMU_PER_FRAME):
            yield imu(i, j)


def run_session(sinks, n_frames: int = 20, imu_poses: bool = False, on_update=None):
    """Drive ``sinks`` as the SLAM loop does; returns (odometry, SinkGroup)."""
    odometry = FakeOdometry(imu_poses=imu_poses)
    group = SinkGroup(list(sinks))
    for k, event in enumerate(events(n_frames)):
        est = odometry.process(event)
        group.update(Update(event, est, FakeView(odometry), latency_s=0.004 if est else None))
        if on_update is not None:
            on_update(k, est)
    final = odometry.trajectory()
    group.finish(Finished(online=final, final=final, reference=None, summary={}))
    return odometry, group
