"""What an estimator hands out: a pose with how it came about, and a new keyframe's snapshot.

These are the outputs every estimator (front end or :class:`iloco.slam.Slam`) shares with
whatever watches it (sinks, the keyframe store, other programs), so they live outside
:mod:`iloco.odometry`: a viewer needs the types, not the estimators.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

from iloco.types import Intrinsics, RgbdFrame


class TrackingState(str, Enum):
    """How a front end's latest estimate came about."""

    INITIALISING = "initialising"
    OK = "ok"
    #: Tracking failed for this frame (too few inliers, implausible motion, degenerate
    #: geometry); the pose is a prediction, not a measurement.
    LOST = "lost"
    #: Tracking came back (against the last keyframe) after being lost.
    RECOVERED = "recovered"
    #: After a loss re-tracking could not bridge, a loop found the map again: from this
    #: estimate on the poses are in the map's frame (:mod:`iloco.slam.relocalisation`).
    RELOCALISED = "relocalised"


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
    #: A new keyframe's own record (front ends that make keyframes), for the keyframe store.
    snapshot: KeyframeSnapshot | None = None
    #: Earlier keyframes measured again by the local map's adjustment (the VO's local BA),
    #: handed out with the estimate that applied them.
    map_measurements: tuple[MapMeasurement, ...] = ()


@dataclass(frozen=True, eq=False)
class Measurement:
    """A measured motion ``T_ref_from_cam`` from the frame at ``ref_t``, with its 6x6
    ``covariance`` (GTSAM's ``(omega, v)``)."""

    ref_t: float
    T_ref_from_cam: NDArray[np.float64]
    covariance: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class MapMeasurement:
    """The local map's measurement of the keyframe at ``t``: ``T_ref_from_cam`` from the
    keyframe at ``ref_t`` (both refined in one bundle adjustment), its 6x6 ``covariance``."""

    t: float
    ref_t: float
    T_ref_from_cam: NDArray[np.float64]
    covariance: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class KeyframeSnapshot:
    """A front end's new keyframe as it hands it out: copies, never its own working state.

    ``t``: the frame's stamp as it came; ``T_world_from_cam``: the front end's pose of it, in
    the front end's world; ``frame``: its pictures (the keyframe store decides where they
    live); ``keypoints`` (N, 2) in the pixels of the working picture (intrinsics ``K``),
    ``descriptors`` (N, 32) ORB, ``points_cam`` (N, 3) in the camera frame (NaN where no
    depth); all empty for a front end without features (depth ICP).
    """

    t: float
    T_world_from_cam: NDArray[np.float64]
    frame: RgbdFrame
    K: Intrinsics | None = None
    keypoints: NDArray[np.float32] = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    descriptors: NDArray[np.uint8] = field(default_factory=lambda: np.zeros((0, 32), np.uint8))
    points_cam: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 3)))
