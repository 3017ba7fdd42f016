"""The back end: GTSAM fusion of IMU and front-end relative poses.

* :mod:`iloco.backend.imu_params`: IMU noise figures (EuRoC, simulator, iPhone) for GTSAM.
* :mod:`iloco.backend.smoother`: the local visual-inertial fixed-lag smoother.
* :mod:`iloco.backend.pose_graph`: the global keyframe pose graph (iSAM2) with loop closures.
* :mod:`iloco.backend.replay`: relative poses from a ground truth, replayed with an IMU.
"""

from iloco.backend.imu_params import (
    EUROC_ADIS16448,
    EUROC_IN_FLIGHT,
    IPHONE,
    SIM_PHONE,
    ImuParams,
)
from iloco.backend.pose_graph import PoseGraph
from iloco.backend.smoother import KeyframeState, VisualInertialSmoother, pose_covariance

__all__ = [
    "EUROC_ADIS16448",
    "EUROC_IN_FLIGHT",
    "IPHONE",
    "SIM_PHONE",
    "ImuParams",
    "KeyframeState",
    "PoseGraph",
    "VisualInertialSmoother",
    "pose_covariance",
]
