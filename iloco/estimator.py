"""One interface for whatever a run drives: the fused SLAM or one front end alone.

:class:`iloco.run.SlamLoop` (``iloco run``, ``iloco serve``) drives an :class:`Estimator` and
never asks which kind it is: :class:`iloco.slam.Slam` is one, and :class:`FrontEndEstimator`
makes one of a plain front end (``--mode vo|icp|imu``), so that the loop has no branch per
mode and a new estimator needs no change in the loop.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

from iloco.estimates import PoseEstimate
from iloco.types import Event, ImuSample, RgbdFrame, Trajectory
from iloco.view import (
    FIRST_CAMERA,
    FloatArray,
    LoopEvent,
    SlamView,
    ViewCounts,
    as_pixels,
    thin_points,
)


@runtime_checkable
class Estimator(Protocol):
    """What a run drives: events in, estimates out, and its outputs at the end."""

    #: What ``iloco run --mode`` calls it.
    mode: str
    #: What sinks may read of it while it runs.
    view: SlamView

    def process(self, event: Event) -> PoseEstimate | None:
        """Consume one event; an estimate when it made one."""
        ...

    #: Whether :meth:`prepare` may run on several threads at once (a pool of preparers).
    parallel_prepare: bool

    def prepare(self, frame: RgbdFrame) -> None:
        """Make ``frame`` ready ahead on a worker thread (may do nothing)."""
        ...

    def is_step(self, event: Event) -> bool:
        """Whether ``event`` is one of the steps the run counts (timings, tracking states):
        frames, or the IMU samples of an IMU-only estimator."""
        ...

    def finish(self) -> None:
        """The stream has ended: whatever is left to do before the outputs."""
        ...

    def trajectory(self) -> Trajectory:
        """The final camera trajectory."""
        ...

    def online_trajectory(self) -> Trajectory:
        """What was emitted for the frames, causally (the final one for a causal front end);
        asking for it never runs the final pass."""
        ...

    def report(self) -> dict:
        """What it adds to ``run.json``."""
        ...

    def write_outputs(self, folder: Path) -> None:
        """Its own files in the run folder, beside the trajectory and config."""
        ...

    def close(self) -> None:
        """Release what it holds (worker threads, temporary files); after the outputs."""
        ...


class FrontEndView:
    """The read model of a front end alone: its world is its first camera unless it says."""

    def __init__(self, front: object) -> None:
        self._front = front
        stated = getattr(front, "world_frame", None)
        self.world_frame: str = stated if isinstance(stated, str) else FIRST_CAMERA

    def map_points(self, max_points: int = 50_000) -> FloatArray | None:
        points = getattr(self._front, "map_points_world", None)
        return None if points is None else thin_points(points(), max_points)

    def inlier_pixels(self) -> FloatArray | None:
        return as_pixels(getattr(self._front, "last_inlier_pixels", None))

    def optimised_keyframes(self) -> Trajectory | None:
        return None

    def counts(self) -> ViewCounts:
        keyframes = getattr(self._front, "keyframes", None)
        if isinstance(keyframes, list):
            return ViewCounts(keyframes=len(keyframes))
        counts = getattr(self._front, "counts", None)
        return ViewCounts(keyframes=int(counts.get("keyframes", 0)) if counts else 0)

    def loop_events(self, since: int = 0) -> list[LoopEvent]:
        return []  # a front end alone closes no loops


class FrontEndEstimator:
    """A front end (``iloco.odometry``: imu, vo, icp) run alone, as an :class:`Estimator`."""

    def __init__(self, front: object) -> None:
        self.front = front
        self.mode: str = front.mode
        self.view: SlamView = FrontEndView(front)
        self._prepare = getattr(front, "prepare", None)
        self.parallel_prepare = bool(getattr(front, "parallel_prepare", False))
        self._step_type = ImuSample if self.mode == "imu" else RgbdFrame

    def process(self, event: Event) -> PoseEstimate | None:
        return self.front.process(event)

    def prepare(self, frame: RgbdFrame) -> None:
        if self._prepare is not None:
            self._prepare(frame)

    def is_step(self, event: Event) -> bool:
        return isinstance(event, self._step_type)

    def finish(self) -> None:
        finish = getattr(self.front, "finish", None)
        if finish is not None:
            finish()

    def trajectory(self) -> Trajectory:
        return self.front.trajectory()

    def online_trajectory(self) -> Trajectory:
        return self.front.trajectory()

    def report(self) -> dict:
        return front_end_report(self.front)

    def write_outputs(self, folder: Path) -> None:
        pass

    def close(self) -> None:
        close = getattr(self.front, "close", None)
        if close is not None:
            close()


def front_end_report(front: object) -> dict:
    """A front end's own ``report()`` (its part of ``run.json``), or nothing."""
    report = getattr(front, "report", None)
    return {} if report is None else report()


def as_estimator(odometry: object) -> Estimator:
    """``odometry`` as an estimator: itself when it is one (a Slam), else the front end alone."""
    if isinstance(odometry, Estimator):
        return odometry
    return FrontEndEstimator(odometry)
