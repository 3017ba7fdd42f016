"""What every odometry front end offers, so that ``iloco run`` and the back end treat them alike.

A front end consumes the events of a source one at a time and, whenever it has a new pose,
returns a :class:`PoseEstimate`: the camera pose in its world frame, the relative motion it
measured (with a covariance, which the fusion back end turns into a factor), and how sure it
is. It never looks ahead: what it returns is causal.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from iloco.estimates import KeyframeSnapshot, Measurement, PoseEstimate, TrackingState
from iloco.types import Event, Trajectory

#: The estimates' types live in :mod:`iloco.estimates` (sinks use them too); front ends
#: import them from here.
__all__ = ["KeyframeSnapshot", "Measurement", "Odometry", "PoseEstimate", "TrackingState"]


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
