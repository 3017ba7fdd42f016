"""One place that builds a front end from the configuration tree.

``iloco run --mode vo|icp|imu`` and :class:`iloco.slam.Slam` (whose front end is "vo" or
"icp") both come here, so that a front end is built the same way whoever runs it.
"""

from __future__ import annotations

from iloco.config import SlamConfig
from iloco.odometry.base import Odometry

FRONT_END_KINDS = ("vo", "icp", "imu")


def make_odometry(
    kind: str, config: SlamConfig | None = None, apply: str | None = None
) -> Odometry:
    """The ``kind`` front end with its section of ``config`` (already adjusted to the source:
    :func:`iloco.config.for_source`); ``apply``: when its workers' results are applied
    (the caller's resolution of ``workers.apply: auto``; deterministic when not given)."""
    config = config or SlamConfig()
    if kind == "vo":
        from iloco.odometry.rgbd import RgbdOdometry

        w = config.workers
        worker = {
            "executor": w.local_map,
            "apply": apply or ("deterministic" if w.apply == "auto" else w.apply),
            "delay": w.delay_keyframes,
            "deadline_s": w.deadline_s,
        }
        return RgbdOdometry(config.vo, local_map_worker=worker)
    if kind == "icp":
        from iloco.odometry.icp import DepthIcpOdometry

        return DepthIcpOdometry(config.icp)
    if kind == "imu":
        from iloco.odometry.imu import ImuOdometry

        return ImuOdometry(config.imu_odometry)
    raise ValueError(f"unknown front end {kind!r}; choose one of {', '.join(FRONT_END_KINDS)}")
