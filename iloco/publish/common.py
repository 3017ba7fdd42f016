"""What the live outputs share: throttling, pose fields, and careful reads of the running SLAM.

The sinks read the running estimator (a front end or :class:`iloco.slam.Slam`) only through
the guarded helpers here, because the estimator is the hot loop's and its internals move:
a missing attribute or a failing read gives None, never an exception into the loop. None of
these helpers changes the estimator's state (``Slam.final_trajectory`` does: it ends the run,
so it is never called while a run goes on).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose, quat_from_rotation, transform_points
from iloco.odometry.base import PoseEstimate
from iloco.types import Trajectory

log = logging.getLogger("iloco")

FloatArray = NDArray[np.float64]


class Throttle:
    """At most one "go" per ``period_s`` of capture time (deterministic in replays and tests).

    Capture time, not wall time: live it is the same thing, and a replay faster than real time
    then sends what a live run would have sent.
    """

    def __init__(self, period_s: float) -> None:
        self.period_s = float(period_s)
        self._last: float | None = None

    def ready(self, t: float) -> bool:
        """True (and the period restarts) when ``period_s`` has passed since the last go."""
        if self._last is not None and t - self._last < self.period_s and t >= self._last:
            return False
        self._last = t
        return True


class LatestWorker:
    """One background thread for the heavy, skippable work (JPEG encoding, depth conversion).

    Jobs come in named slots; a slot holds only its latest job, so when the worker falls
    behind, older pictures are dropped (counted in ``dropped``) and the hot loop never waits.
    OpenCV's encoder releases the GIL, so the encoding runs beside the SLAM on another core.
    """

    def __init__(self, name: str = "iloco-sink-worker") -> None:
        self._cv = threading.Condition()
        self._jobs: dict[str, Callable[[], None]] = {}
        self._closed = False
        self.done = 0
        self.dropped = 0
        self.failed = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, slot: str, job: Callable[[], None]) -> None:
        with self._cv:
            if self._closed:
                return
            if self._jobs.pop(slot, None) is not None:
                self.dropped += 1
            self._jobs[slot] = job
            self._cv.notify()

    def close(self, timeout_s: float = 5.0) -> None:
        """Run what is pending, then stop."""
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout_s)

    def _run(self) -> None:
        while True:
            with self._cv:
                while not self._jobs and not self._closed:
                    self._cv.wait()
                if not self._jobs:
                    return
                slot = next(iter(self._jobs))
                job = self._jobs.pop(slot)
            try:
                job()
                self.done += 1
            except Exception as err:  # a failed picture is skipped, not fatal
                self.failed += 1
                log.debug("background %s job failed: %s", slot, err)


_last_pose: tuple[object, tuple[list[float], list[float]]] | None = None


def pose_fields(T: FloatArray) -> tuple[list[float], list[float]]:
    """Position and quaternion ``(x, y, z, w)`` of a 4x4 pose, as plain lists (do not mutate).

    The last answer is kept (holding its array, so identity is safe): several sinks asking
    about the same estimate pay for one conversion.
    """
    global _last_pose
    if _last_pose is not None and _last_pose[0] is T:
        return _last_pose[1]
    M = np.asarray(T, dtype=float)
    fields = (M[:3, 3].tolist(), quat_from_rotation(M[:3, :3]).tolist())
    _last_pose = (T, fields)
    return fields


def estimate_phase(estimate: PoseEstimate) -> str:
    """Which stage made the pose: "warmup", "fused", "imu" (IMU-rate prediction) or "vo"."""
    return str(estimate.info.get("phase", "vo"))


def front_end(odometry: object) -> object:
    """The visual front end inside a :class:`~iloco.slam.Slam`, else the odometry itself."""
    front = getattr(odometry, "_front", None)
    return front if front is not None else odometry


def _call(obj: object, name: str) -> object | None:
    attr = getattr(obj, name, None)
    if attr is None:
        return None
    try:
        return attr() if callable(attr) else attr
    except Exception as err:  # the estimator's trouble is not the sink's to raise
        log.debug("reading %s.%s failed: %s", type(obj).__name__, name, err)
        return None


def inlier_pixels(odometry: object) -> FloatArray | None:
    """The tracked features of the latest frame, (N, 2) pixels of the colour image, or None."""
    px = _call(front_end(odometry), "last_inlier_pixels")
    if px is None:
        return None
    px = np.asarray(px, dtype=float)
    return px.reshape(-1, 2) if px.size else np.zeros((0, 2))


def map_points(
    odometry: object,
    estimate: PoseEstimate | None = None,
    frame_t: float | None = None,
    max_points: int = 50_000,
) -> FloatArray | None:
    """The front end's map points in the estimator's world, (M, 3), every k-th past ``max_points``.

    Inside a :class:`~iloco.slam.Slam` the front end keeps its own world (its first camera),
    which the fused world differs from and drifts away from; the points are moved by
    ``T_world_from_cam @ inv(T_fe_world_from_cam)`` of the latest frame (the Slam's estimate
    and the front end's own pose of that frame, stamped ``frame_t``), so that the local map
    sits around the camera the viewer shows. Without a matching front-end pose: None.
    """
    front = front_end(odometry)
    pts = _call(front, "map_points_world")
    if pts is None:
        return None
    pts = np.asarray(pts, dtype=float).reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if len(pts) > max_points:
        pts = pts[:: int(np.ceil(len(pts) / max_points))]
    if front is odometry or estimate is None or estimate.info.get("phase") == "warmup":
        return pts  # the estimator's own world (the Slam's warm-up poses are the front end's)
    T_fe = _front_pose(front, frame_t)
    if T_fe is None:
        return None
    T = np.asarray(estimate.T_world_from_cam, dtype=float) @ invert_pose(T_fe)
    return transform_points(T, pts)


def _front_pose(front: object, frame_t: float | None) -> FloatArray | None:
    """The front end's own pose of the frame stamped ``frame_t`` (its latest one)."""
    if frame_t is None:
        return None
    traj = _call(front, "trajectory")
    if not isinstance(traj, Trajectory) or len(traj) == 0:
        return None
    if abs(float(traj.timestamps[-1]) - float(frame_t)) > 1e-6:
        return None  # the front end made no pose of this frame
    return traj.poses[-1]


def optimised_keyframes(odometry: object) -> Trajectory | None:
    """The pose graph's keyframe camera poses so far, without disturbing the run.

    A :class:`~iloco.slam.Slam` keeps its optimised keyframes in ``graph`` (device poses);
    ``T_dev_from_cam`` turns them into camera poses. Front ends without a graph give None.
    """
    graph = getattr(odometry, "graph", None)
    T_dev_from_cam = getattr(odometry, "T_dev_from_cam", None)
    if graph is None or T_dev_from_cam is None or not hasattr(graph, "trajectory"):
        return None
    try:
        if len(graph) == 0:
            return None
        traj = graph.trajectory()
    except Exception as err:
        log.debug("reading the pose graph failed: %s", err)
        return None
    poses = traj.poses @ np.asarray(T_dev_from_cam, dtype=float)
    return Trajectory(traj.timestamps, poses, {"kind": "optimised keyframes", "body": "camera"})


def loop_count(odometry: object) -> int:
    """How many loop closures the pose graph holds (0 without one)."""
    graph = getattr(odometry, "graph", None)
    n = getattr(graph, "num_loops", 0) if graph is not None else 0
    try:
        return int(n)
    except (TypeError, ValueError):
        return 0


def world_frame(odometry: object) -> str:
    """What the estimator says its world is (the camera's first frame when it does not say)."""
    value = getattr(odometry, "world_frame", None)
    return str(value) if isinstance(value, str) else "first camera (OpenCV axes)"


def decimate(n: int, max_count: int) -> NDArray[np.int64]:
    """Indices of at most ``max_count`` evenly spread items of ``n``, the last always kept."""
    if n <= max_count:
        return np.arange(n)
    idx = np.linspace(0, n - 1, max_count).round().astype(np.int64)
    return np.unique(idx)


def jpeg(image: NDArray[np.uint8], max_width: int, quality: int) -> tuple[bytes, float]:
    """An RGB image as JPEG bytes, shrunk to at most ``max_width`` pixels wide; and the scale.

    OpenCV's encoder (already a dependency), as it is the cheapest on the hot loop.
    """
    import cv2

    h, w = image.shape[:2]
    scale = min(1.0, max_width / w) if max_width > 0 else 1.0
    if scale < 1.0:
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        scale = size[0] / w
    ok, buf = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes(), scale
