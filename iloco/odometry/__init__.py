"""Odometry front ends: each estimates motion from one kind of sensor, on its own."""

from iloco.odometry.base import Odometry, PoseEstimate, TrackingState

__all__ = ["Odometry", "PoseEstimate", "TrackingState"]
