"""IMU odometry: strapdown integration of gyro and accelerometer, nothing else.

**Interval convention** (the simulator's, :mod:`iloco.sim.imu`): sample ``k`` stamped ``t_k``
holds the *mean* rate and specific force over ``[t_k, t_{k+1}]``. So a sample is integrated
when the next one arrives, and the estimate it gives is the state at ``t_{k+1}``. Within an
interval the rotation turns at the constant rate (``R(s) = R_k Exp(w s)``, the exact SO(3)
exponential) and the body-frame force is constant ("rotating" scheme)::

    v' = v + g dt + R J(phi) f dt
    p' = p + v dt + g dt^2 / 2 + R B(phi) f dt^2,   phi = w dt,
    B(phi) = int_0^1 (1 - x) Exp(x phi) dx = I/2 + c1 [phi]x + c2 [phi]x^2

with ``J`` the left Jacobian of SO(3). ``scheme="euler"`` holds ``R`` at ``R_k`` for the force
(``J = I``, ``B = I/2``), as GTSAM's preintegration does.

**Inputs.** Raw samples (``gravity_removed=False``: specific force with gravity): the world is
gravity-aligned, z up, origin at the first camera position; the attitude and the gyro bias come
from the first ``init_seconds`` while the phone is still (if it is not, the mean force still
gives the tilt, the gyro bias is left at 0, and ``info["init"]`` says ``"moving"``); at rest
the force's excess over standard gravity is taken as the accelerometer's bias along "up". The
heading is free: the first camera's optical axis is turned to point along world +x. Gravity-removed
samples (the iLoco app's ``userAcceleration``, bias-corrected ``rotationRate``): gravity is not
observable, so the world is the **first camera's frame** and no gravity is applied; the
estimates' info and the trajectory's metadata say so.

**Output**: one :class:`PoseEstimate` per accepted IMU sample (after the first), the camera pose
``T_world_from_cam = T_world_from_dev @ T_dev_from_cam`` with ``R_CAM_FROM_DEV`` and no lever
arm. Repeated (same stamp) and out-of-order samples are dropped and gaps (intervals over
``gap_factor`` x the typical one) are integrated through with the last sample held; all are
counted in :attr:`ImuOdometry.counts`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import (
    GRAVITY_WORLD,
    IMU_SCHEMES,
    R_CAM_FROM_DEV,
    STANDARD_GRAVITY,
    interval_coefficients,
    invert_pose,
    make_pose,
    project_to_so3,
    so3_exp,
)
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.odometry.settings import ImuOdometryConfig
from iloco.types import Event, ImuSample, Trajectory

FloatArray = NDArray[np.float64]
SCHEMES = IMU_SCHEMES
#: T_dev_from_cam of an iPhone (rotation only: the centimetre lever arm is neglected).
T_DEV_FROM_CAM = make_pose(R_CAM_FROM_DEV.T)


def still_gyro_mean(
    gyro: ArrayLike, factor: float = 1.0, floor: float = 0.0
) -> tuple[FloatArray, FloatArray]:
    """A still window's mean gyro (the bias it measures) and how well it knows it, per axis:
    ``factor`` standard errors of the mean (the samples' SD over sqrt(count)), at least
    ``floor``."""
    g = np.asarray(gyro, dtype=float)
    if g.ndim != 2 or g.shape[1] != 3 or g.shape[0] < 1:
        raise ValueError(f"need (N, 3) gyro samples, got {g.shape}")
    sigma = factor * g.std(axis=0) / np.sqrt(g.shape[0])
    return g.mean(axis=0), np.maximum(sigma, floor)


def combine_bias_priors(
    mean: FloatArray, sigma: FloatArray, prior_sigma: float
) -> tuple[FloatArray, FloatArray]:
    """A measured gyro bias (per-axis ``mean`` +- ``sigma``) and a prior of zero +-
    ``prior_sigma``, information-weighted: the bias of a rate the device already corrects.

    Without it a still start's mean of CoreMotion's ``rotationRate`` (its white noise only)
    becomes the bias (simulator room-loop, app stamps: 3e-4 rad/s about the vertical, fused
    yaw 0.79 deg at 60 s against the gyro alone's 0.57).
    """
    m = np.asarray(mean, dtype=float)
    s2 = np.asarray(sigma, dtype=float) ** 2
    p2 = float(prior_sigma) ** 2
    return m * p2 / (p2 + s2), np.sqrt(s2 * p2 / (s2 + p2))


@dataclass(frozen=True)
class ImuState:
    """Device attitude ``R`` (world from device), position ``p`` and velocity ``v`` (world)."""

    R: FloatArray
    p: FloatArray
    v: FloatArray

    @property
    def T_world_from_dev(self) -> FloatArray:
        return make_pose(self.R, self.p)

    @property
    def T_world_from_cam(self) -> FloatArray:
        return self.T_world_from_dev @ T_DEV_FROM_CAM


def imu_step(
    state: ImuState,
    gyro: ArrayLike,
    accel: ArrayLike,
    dt: float,
    gravity: ArrayLike = GRAVITY_WORLD,
    scheme: str = "rotating",
) -> ImuState:
    """The state ``dt`` later, with ``gyro`` (rad/s) and ``accel`` (m/s^2, body frame) the
    interval's mean rate and force. Pass ``gravity=0`` for gravity-removed acceleration."""
    w = np.asarray(gyro, dtype=float)
    f = np.asarray(accel, dtype=float)
    g = np.asarray(gravity, dtype=float)
    phi = w * dt
    J, B = interval_coefficients(phi, scheme)
    R = state.R
    v = state.v + g * dt + R @ (J @ f) * dt
    p = state.p + state.v * dt + 0.5 * g * dt * dt + R @ (B @ f) * (dt * dt)
    return ImuState(R @ so3_exp(phi), p, v)


def integrate(
    t: ArrayLike,
    gyro: ArrayLike,
    accel: ArrayLike,
    initial: ImuState,
    gravity: ArrayLike = GRAVITY_WORLD,
    scheme: str = "rotating",
) -> list[ImuState]:
    """States at each of the times ``t`` (N), from N - 1 (or more) interval samples."""
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    if gyro.shape[0] < t.shape[0] - 1 or accel.shape[0] < t.shape[0] - 1:
        raise ValueError("need at least len(t) - 1 samples")
    states = [initial]
    for k in range(t.shape[0] - 1):
        states.append(imu_step(states[-1], gyro[k], accel[k], t[k + 1] - t[k], gravity, scheme))
    return states


def gravity_aligned_attitude(
    specific_force_dev: ArrayLike, R_cam_from_dev: ArrayLike = R_CAM_FROM_DEV
) -> FloatArray:
    """``R_world_from_dev`` of a phone at rest measuring ``specific_force_dev`` (m/s^2).

    At rest the force points up (world +z). The heading is unobservable: it is chosen so that
    the camera's optical axis points along world +x (or, if the camera looks straight up or
    down, so that its x axis does).
    """
    up = np.asarray(specific_force_dev, dtype=float)
    norm = np.linalg.norm(up)
    if not np.isfinite(norm) or norm < 1e-6:
        raise ValueError("no specific force to find gravity from")
    up = up / norm
    Rcd = np.asarray(R_cam_from_dev, dtype=float)
    fwd = None
    for axis in (Rcd[2], Rcd[0]):  # camera z, then camera x, in device coordinates
        h = axis - (axis @ up) * up
        if np.linalg.norm(h) > 0.1:
            fwd = h / np.linalg.norm(h)
            break
    left = np.cross(up, fwd)
    # Rows: the device-frame coordinates of world x (forward), y (left), z (up).
    return project_to_so3(np.stack([fwd, left, up]))


@dataclass
class _Init:
    samples: list[ImuSample] = field(default_factory=list)


class ImuOdometry:
    """Strapdown IMU odometry (``mode = "imu"``); see the module docstring for conventions.

    ``initial``: a known start state (device at the first sample's time) and ``gravity_removed``
    tell it not to initialise from the data (tests, or a back end's estimate); otherwise the
    first ``init_seconds`` are buffered, the start found, and the buffered samples integrated
    at once (their estimates go to :meth:`trajectory`; :meth:`process` returns the latest).
    """

    mode = "imu"

    def __init__(
        self,
        config: ImuOdometryConfig | None = None,
        initial: ImuState | None = None,
        gravity_removed: bool | None = None,
    ) -> None:
        self.config = config or ImuOdometryConfig()
        self.counts = {"samples": 0, "used": 0, "duplicates": 0, "out_of_order": 0}
        self.counts.update(gaps=0, stream_breaks=0, ignored_events=0)
        self._gyro_bias = np.asarray(self.config.gyro_bias, dtype=float)
        self._accel_bias = np.asarray(self.config.accel_bias, dtype=float)
        self._state: ImuState | None = initial
        self._gravity_removed = gravity_removed
        self._init = _Init() if initial is None else None
        self._last: ImuSample | None = None
        self._recent_dt: deque[float] = deque(maxlen=50)
        self._typical_dt = 0.0
        self.init_info: dict = {"init": "given"} if initial is not None else {}
        self._times: list[float] = []
        self._poses: list[FloatArray] = []
        self.estimates: list[PoseEstimate] = []

    @property
    def world_frame(self) -> str:
        if self._gravity_removed:
            return "first camera (OpenCV axes): gravity-removed input, gravity not observable"
        return "gravity z-up, origin at the first camera, heading: first optical axis along +x"

    @property
    def gravity(self) -> FloatArray:
        return np.zeros(3) if self._gravity_removed else GRAVITY_WORLD

    @property
    def state(self) -> ImuState | None:
        """The latest state (device frame), None before initialisation."""
        return self._state

    # --- sample screening -------------------------------------------------------------------

    def _accept(self, s: ImuSample) -> bool:
        last = self._last
        if last is None:
            return True
        if s.t == last.t:
            # (The iLoco app's resends of one sample under new stamps are dropped by the
            # server; values alone cannot tell them, a phone at rest repeats them too.)
            self.counts["duplicates"] += 1
            return False
        if s.t < last.t:
            self.counts["out_of_order"] += 1
            return False
        return True

    def process(self, event: Event) -> PoseEstimate | None:
        """Integrate one IMU sample; frames give None."""
        if not isinstance(event, ImuSample):
            self.counts["ignored_events"] += 1
            return None
        self.counts["samples"] += 1
        if not (np.all(np.isfinite(event.gyro)) and np.all(np.isfinite(event.accel))):
            self.counts["ignored_events"] += 1
            return None
        if not self._accept(event):
            return None
        if self._gravity_removed is None:
            self._gravity_removed = bool(event.gravity_removed)
        if self._init is not None:
            self._init.samples.append(event)
            self._last = event
            if event.t - self._init.samples[0].t < self.config.init_seconds:
                return None
            return self._initialise()
        return self._advance(event)

    def _advance(self, s: ImuSample) -> PoseEstimate | None:
        """Integrate the held sample over ``[last.t, s.t]``; ``s`` becomes the held one."""
        last = self._last
        self._last = s
        if last is None:
            self._emit(s.t, self._state, {"first": True})
            return self.estimates[-1]
        dt = s.t - last.t
        info: dict = {}
        if len(self._recent_dt) < 5 or self.counts["used"] % 25 == 0:
            self._typical_dt = float(np.median(self._recent_dt)) if self._recent_dt else dt
        typical = self._typical_dt
        if dt > self.config.max_interval:
            self.counts["stream_breaks"] += 1
            info["stream_break_s"] = dt
            self._emit(s.t, self._state, info, TrackingState.LOST)
            return self.estimates[-1]
        if len(self._recent_dt) >= 5 and dt > self.config.gap_factor * typical:
            self.counts["gaps"] += 1
            info["gap_s"] = dt
        else:
            self._recent_dt.append(dt)
        gyro = last.gyro - self._gyro_bias
        accel = last.accel - self._accel_bias
        self._state = imu_step(self._state, gyro, accel, dt, self.gravity, self.config.scheme)
        self.counts["used"] += 1
        return self._emit(s.t, self._state, info)

    # --- initialisation -------------------------------------------------------------------

    def _initialise(self) -> PoseEstimate | None:
        cfg = self.config
        samples = self._init.samples
        self._init = None
        gyro = np.array([s.gyro for s in samples])
        accel = np.array([s.accel for s in samples])
        still = bool(
            np.all(gyro.std(axis=0) < cfg.still_gyro_std)
            and np.linalg.norm(accel, axis=1).std() < cfg.still_accel_std
        )
        info = {"init": "still" if still else "moving", "init_samples": len(samples)}
        if still:
            bias, error = still_gyro_mean(gyro)
            prior = cfg.corrected_gyro_bias_sigma
            if self._gravity_removed and prior is not None:
                bias, _ = combine_bias_priors(bias, error, prior)
            self._gyro_bias = self._gyro_bias + bias
        if self._gravity_removed:
            R0 = R_CAM_FROM_DEV.T  # T_world_from_cam0 = I: the world is the first camera
        else:
            f = accel.mean(axis=0) - self._accel_bias
            R0 = gravity_aligned_attitude(f)
            info["gravity_norm"] = float(np.linalg.norm(f))
            if still:
                # At rest the force's excess over standard gravity is the one observable part
                # of the accelerometer bias (along "up"); the tilt absorbs the rest.
                norm = np.linalg.norm(f)
                self._accel_bias = self._accel_bias + (norm - STANDARD_GRAVITY) * f / norm
        info["accel_bias"] = self._accel_bias.tolist()
        info["gyro_bias"] = self._gyro_bias.tolist()
        # Origin at the first camera position (the lever arm is neglected: the device's).
        self._state = ImuState(R0, np.zeros(3), np.zeros(3))
        self.init_info = info
        self._last = None
        out = None
        for s in samples:
            out = self._advance(s) or out
        return out

    def _emit(
        self, t: float, state: ImuState, info: dict, st: TrackingState = TrackingState.OK
    ) -> PoseEstimate:
        T = state.T_world_from_cam
        info = {"world_frame": self.world_frame, **info}
        if len(self.estimates) == 0:
            st = TrackingState.INITIALISING
            info.update(self.init_info)
        ref_t = self._times[-1] if self._times else None
        T_ref = None
        if self._poses:
            T_ref = invert_pose(self._poses[-1]) @ T
        est = PoseEstimate(t, T, st, ref_t=ref_t, T_ref_from_cam=T_ref, info=info)
        self._times.append(t)
        self._poses.append(T)
        self.estimates.append(est)
        return est

    def trajectory(self) -> Trajectory:
        """Camera poses at every integrated IMU sample time."""
        poses = np.array(self._poses) if self._poses else np.zeros((0, 4, 4))
        meta = {
            "mode": self.mode,
            "world_frame": self.world_frame,
            "gravity_removed": bool(self._gravity_removed),
            "counts": dict(self.counts),
            **self.init_info,
        }
        return Trajectory(np.array(self._times), poses, meta)
