"""What every odometry front end offers, so that ``iloco run`` and the back end treat them alike.

A front end consumes the events of a source one at a time and, whenever it has a new pose,
returns a :class:`PoseEstimate`: the camera pose in its world frame, the relative motion it
measured (with a covariance, which the fusion back end turns into a factor), and how sure it
is. It never looks ahead: what it returns is causal.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from iloco.types import Event, Trajectory


class TrackingState(str, Enum):
    """How a front end's latest estimate came about."""

    INITIALISING = "initialising"
    OK = "ok"
    #: Tracking failed for this frame (too few inliers, implausible motion, degenerate
    #: geometry); the pose is a prediction, not a measurement.
    LOST = "lost"
    #: Tracking came back (against the last keyframe) after being lost.
    RECOVERED = "recovered"


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """One causal estimate at time ``t`` (capture time, seconds).

    ``T_world_from_cam``: the camera pose (OpenCV axes) in the front end's world frame.
    ``T_ref_from_cam`` / ``ref_t``: the measured motion from the reference frame (the keyframe
    or previous frame it tracked against, at time ``ref_t``) to this one, and its 6x6
    ``covariance`` in GTSAM's tangent order ``(omega, v)`` (None when not measured).
    ``anchors``: a new keyframe's further measurements, against keyframes before its
    reference (the VO's ``keyframe_anchors``), that its world pose was fused from: a back end
    that takes only ``T_ref_from_cam`` has a chain of keyframes where the front end had more.
    """

    t: float
    T_world_from_cam: NDArray[np.float64]
    state: TrackingState = TrackingState.OK
    ref_t: float | None = None
    T_ref_from_cam: NDArray[np.float64] | None = None
    covariance: NDArray[np.float64] | None = None
    inliers: int = 0
    keyframe: bool = False
    #: Free-form diagnostics (method used, iterations, residuals, why tracking was lost).
    info: dict = field(default_factory=dict)
    anchors: tuple[Measurement, ...] = ()


@dataclass(frozen=True, eq=False)
class Measurement:
    """A measured motion ``T_ref_from_cam`` from the frame at ``ref_t``, with its 6x6
    ``covariance`` (GTSAM's ``(omega, v)``)."""

    ref_t: float
    T_ref_from_cam: NDArray[np.float64]
    covariance: NDArray[np.float64]


@runtime_checkable
class Odometry(Protocol):
    """A causal motion estimator."""

    #: "imu", "vo" or "icp": what ``iloco run --mode`` calls it.
    mode: str

    def process(self, event: Event) -> PoseEstimate | None:
        """Consume one event; return an estimate when this event produced one."""
        ...

    def trajectory(self) -> Trajectory:
        """All estimates so far, as the camera trajectory."""
        ...
