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

from iloco.estimates import PoseEstimate
from iloco.geometry import quat_from_rotation
from iloco.types import Trajectory
from iloco.view import FIRST_CAMERA, LoopEvent, SlamView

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


def inlier_pixels(view: SlamView) -> FloatArray | None:
    """The tracked features of the latest frame, (N, 2) pixels of the colour image, or None."""
    return _read(view, "inlier_pixels")


def map_points(view: SlamView, max_points: int = 50_000) -> FloatArray | None:
    """The local map's points in the world of the latest pose, (M, 3), every k-th past
    ``max_points``; None when the estimator has none to show."""
    return _read(view, "map_points", max_points)


def optimised_keyframes(view: SlamView) -> Trajectory | None:
    """The optimised keyframes' camera poses so far (None without a pose graph)."""
    return _read(view, "optimised_keyframes")


def loop_count(view: SlamView) -> int:
    """How many loop closures the estimator holds (0 without any)."""
    counts = _read(view, "counts")
    return int(counts.loops) if counts is not None else 0


def loop_events(view: SlamView, since: int = 0) -> list[LoopEvent]:
    """The loop closures from the ``since``-th on (none when the estimator cannot say)."""
    events = _read(view, "loop_events", since)
    return list(events) if events is not None else []


def keyframe_count(view: SlamView) -> int | None:
    """How many keyframes the estimator made (None when it cannot say)."""
    counts = _read(view, "counts")
    return int(counts.keyframes) if counts is not None else None


def world_frame(view: SlamView) -> str:
    """What the estimator says its world is (the camera's first frame when it does not say)."""
    value = getattr(view, "world_frame", None)
    return str(value) if isinstance(value, str) else FIRST_CAMERA


def _read(view: SlamView, name: str, *args):
    """``view.name(*args)``; None when the read fails (the estimator's trouble is not the
    sink's to raise into the loop)."""
    try:
        return getattr(view, name)(*args)
    except Exception as err:
        log.debug("reading %s.%s failed: %s", type(view).__name__, name, err)
        return None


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


class CorrectionWatch:
    """The loops' ``T_map_from_odom`` (in a fused estimate's info) as it changes: a robot that
    follows the poses sees a loop's jump as a jump, published as its own transform."""

    def __init__(self) -> None:
        self._last: FloatArray | None = None
        self.changes = 0

    def changed(self, est: PoseEstimate) -> FloatArray | None:
        """The new correction when ``est`` carries one that differs from the last (else None)."""
        T = (est.info or {}).get("T_map_from_odom")
        if T is None:
            return None
        T = np.asarray(T, dtype=float)
        if self._last is not None and np.array_equal(T, self._last):
            return None
        if self._last is None and np.allclose(T, np.eye(4)):
            self._last = T
            return None
        self._last = T
        self.changes += 1
        return T
