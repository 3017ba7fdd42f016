"""Where fusion starts: gravity, the world's axes, the first velocity and the gyro bias.

A pure function of the warm-up (:func:`start_state`), so that it can be checked against a
closed form on a made-up start. The smoother starts at the first tracked frame with IMU
before it:

- **Attitude** from the front end's rotations and the accelerometer: gravity in the front
  end's world is ``mean(a_vis) - mean(R f)`` over the first ``gravity_window_s`` (still or
  moving, the same formula: ``a_vis`` from the change of the velocities fitted at both ends of
  the window). The world is gravity-aligned z-up, its origin at the first fused camera and
  that camera's optical axis along +x.
- **Velocity** from a line fitted to the front end's first ``velocity_window_s`` of positions.
- **Gyro bias** from the first ``gravity_window_s`` when the phone is still (its gyro's SD
  below ``still_gyro_std``), with a prior as tight as that mean is: about the vertical
  nothing else measures the bias but vision, whose heading wanders.

Gravity-removed input (the iLoco app's ``userAcceleration``) has no gravity to find: the world
is the first camera's frame, and the gyro bias (CoreMotion's rate comes with its bias
removed) has a prior at zero, combined with a still start's mean.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.config import InitConfig
from iloco.geometry import make_pose, project_to_so3
from iloco.odometry.imu import combine_bias_priors, still_gyro_mean
from iloco.slam.records import TRACKED, FrameRecord
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]


@dataclass
class Start:
    """How fusion starts: at ``frames[first]``, time ``t0`` on the IMU clock.

    ``T_world_from_fe``: the front end's world in the fused one; ``T_world_from_dev`` the
    first device pose, ``velocity`` its velocity (world); ``bias_gyro`` and its prior's
    ``sigma_bias_gyro``, ``sigma_velocity``; ``still``: a still start; ``imu_from``: the
    first IMU sample to integrate (the last at or before ``t0``); ``info`` for the summary;
    ``gravity_removed``: the input's (the smoother then runs with gravity 0).
    """

    first: int
    t0: float
    T_world_from_fe: FloatArray
    T_world_from_dev: FloatArray
    velocity: FloatArray
    bias_gyro: FloatArray
    sigma_bias_gyro: FloatArray | float
    sigma_velocity: float
    still: bool
    imu_from: int
    info: dict
    gravity_removed: bool


def fit_velocity(t: FloatArray, p: FloatArray) -> FloatArray:
    """Slope of a least-squares line through positions ``p`` (N, 3) at times ``t``."""
    if len(t) < 2 or np.ptp(t) <= 0:
        return np.zeros(3)
    A = np.stack([np.ones_like(t), t - t[0]], axis=1)
    coef, *_ = np.linalg.lstsq(A, p, rcond=None)
    return coef[1]


def slerp_rotations(t_knots: FloatArray, R: FloatArray, t_query: FloatArray) -> FloatArray:
    """Rotations ``R`` (N, 3, 3) at ``t_knots`` interpolated at ``t_query`` (clamped)."""
    from scipy.spatial.transform import Rotation, Slerp

    q = np.clip(t_query, t_knots[0], t_knots[-1])
    return Slerp(t_knots, Rotation.from_matrix(R))(q).as_matrix()


def still_window(
    imu: Sequence[ImuSample], init: InitConfig
) -> tuple[FloatArray, FloatArray] | None:
    """The mean gyro over the first ``gravity_window_s`` if the phone was still then, and
    how well that mean knows the bias: ``still_bias_sigma_factor`` x its standard error
    (the samples' SD over sqrt(count); the factor covers tremor that is not white)."""
    t0 = imu[0].t
    gyro = np.array([s.gyro for s in imu if s.t <= t0 + init.gravity_window_s])
    if len(gyro) < 10 or np.any(gyro.std(axis=0) >= init.still_gyro_std):
        return None
    return still_gyro_mean(gyro, init.still_bias_sigma_factor, init.min_sigma_bias_gyro)


def start_state(
    frames: Sequence[FrameRecord],
    imu: Sequence[ImuSample],
    offset_s: float,
    T_cam_from_dev: FloatArray,
    gravity_removed: bool,
    init: InitConfig,
    *,
    corrected_gyro_bias_sigma: float,
    sigma_bias_gyro: float,
) -> Start | None:
    """The start from the warm-up's ``frames`` (capture times on the camera clock, on the
    grid) and ``imu`` (in time order, at least one), frames moved by ``offset_s``; None when
    no tracked frame has IMU before it. ``corrected_gyro_bias_sigma``: the prior of a rate
    the device corrects (gravity-removed input); ``sigma_bias_gyro``: the prior of a moving
    start."""
    d = offset_s
    imu_t = np.array([s.t for s in imu])
    # The first tracked frame with IMU before it starts fusion.
    start = None
    for k, rec in enumerate(frames):
        if rec.estimate.state in TRACKED and rec.capture - d >= imu_t[0]:
            start = k
            break
    if start is None:
        return None
    frames = frames[start:]
    t_c = np.array([r.capture - d for r in frames])
    T_fe = np.array([r.estimate.T_world_from_cam for r in frames])
    ok = np.array([r.estimate.state in TRACKED for r in frames])
    t0 = t_c[0]
    R_fe_dev = T_fe[:, :3, :3] @ T_cam_from_dev[:3, :3]

    still = still_window(imu, init)
    is_still = still is not None
    gyro_bias = None if still is None else still[0]
    if gravity_removed:
        # CoreMotion's rotationRate comes with its bias removed: a prior at zero.
        prior = corrected_gyro_bias_sigma
        if still is None:
            still = (np.zeros(3), np.full(3, max(prior, 1e-9)))
        else:
            still = combine_bias_priors(still[0], still[1], prior)
        gyro_bias = still[0]
    info: dict = {"start": "still" if is_still else "moving", "t0": float(t0)}
    # Velocity in the front end's world: a line through its first positions.
    win_v = ok & (t_c <= t0 + init.velocity_window_s)
    v_fe = fit_velocity(t_c[win_v], T_fe[win_v, :3, 3])
    if gravity_removed:
        R_world_from_fe = np.eye(3)
    else:
        # Gravity in the front end's world: mean(a) - mean(R f) over the window.
        win = ok & (t_c <= t0 + init.gravity_window_s)
        tw, Tw = t_c[win], T_fe[win]
        in_win = (imu_t >= tw[0]) & (imu_t <= tw[-1])
        f = np.array([s.accel for s in imu])[in_win]
        R_s = slerp_rotations(tw, R_fe_dev[win], imu_t[in_win])
        mean_Rf = np.einsum("nij,nj->i", R_s, f) / max(len(f), 1)
        h = min(0.2, 0.3 * np.ptp(tw))
        v_a = fit_velocity(tw[tw <= tw[0] + h], Tw[tw <= tw[0] + h, :3, 3])
        v_b = fit_velocity(tw[tw >= tw[-1] - h], Tw[tw >= tw[-1] - h, :3, 3])
        span = max(np.ptp(tw) - h, 1e-3)
        mean_a = (v_b - v_a) / span
        g_fe = mean_a - mean_Rf
        up = -g_fe / np.linalg.norm(g_fe)
        fwd = T_fe[0, :3, :3] @ np.array([0.0, 0.0, 1.0])  # first camera's optical axis
        fwd = fwd - (fwd @ up) * up
        if np.linalg.norm(fwd) < 0.1:
            fwd = T_fe[0, :3, :3] @ np.array([1.0, 0.0, 0.0])
            fwd = fwd - (fwd @ up) * up
        fwd /= np.linalg.norm(fwd)
        R_world_from_fe = project_to_so3(np.stack([fwd, np.cross(up, fwd), up]))
        info["gravity_norm"] = float(np.linalg.norm(g_fe))
    T_world_from_fe = make_pose(R_world_from_fe)
    # Origin at the first fused camera.
    T_world_from_fe[:3, 3] = -R_world_from_fe @ T_fe[0, :3, 3]
    T_world_dev0 = T_world_from_fe @ T_fe[0] @ T_cam_from_dev
    v0 = R_world_from_fe @ v_fe
    bias = np.zeros(3) if gyro_bias is None else gyro_bias
    info["v0"] = v0.tolist()
    info["gyro_bias"] = bias.tolist()
    # The IMU from the last sample at or before t0 on.
    imu_from = max(int(np.searchsorted(imu_t, t0, side="right")) - 1, 0)
    return Start(
        first=start,
        t0=t0,
        T_world_from_fe=T_world_from_fe,
        T_world_from_dev=T_world_dev0,
        velocity=v0,
        bias_gyro=bias,
        # A still start knows the gyro bias to the mean's error (about the vertical
        # nothing else does: without it, vision's slow heading errors become a bias).
        sigma_bias_gyro=sigma_bias_gyro if still is None else still[1],
        sigma_velocity=0.05 if is_still else 0.2,
        still=is_still,
        imu_from=imu_from,
        info=info,
        gravity_removed=bool(gravity_removed),
    )
