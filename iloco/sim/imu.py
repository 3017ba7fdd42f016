"""Simulated iPhone IMU (CoreMotion semantics) and the iLoco app's stream timing.

**Interval convention.** Sample ``k`` is stamped at the start ``t_k`` of the interval
``[t_k, t_{k+1}]`` and holds that interval's *mean* rate and specific force, not the value at
``t_k``; the last sample's interval ends at :attr:`ImuRecord.t_end`. Noise-free samples are
chosen so that :func:`integrate_imu` reproduces the path exactly at every ``t_k``:

* rotation: ``R_{k+1} = R_k Exp(w_k dt_k)``, with ``w_k = Log(R_k^T R_{k+1}) / dt_k``;
* within the interval the rotation is ``R_k Exp(w_k s)`` and the body-frame specific force
  ``f_k`` is constant, so (``phi = w_k dt``, ``J`` the left Jacobian of SO(3), ``g`` the world
  gravity ``(0, 0, -9.80665)``)::

      v_{k+1} = v_k + g dt + R_k J(phi) f_k dt
      p_{k+1} = p_k + v_k dt + g dt^2 / 2 + R_k B(phi) f_k dt^2,
      B(phi) = int_0^1 (1 - x) Exp(x phi) dx = I/2 + c1 [phi]x + c2 [phi]x^2,
      c1 = (th - sin th) / th^3, c2 = (th^2/2 - 1 + cos th) / th^4, th = |phi|;

  ``f_k = J(phi)^-1 R_k^T ((v_{k+1} - v_k) / dt - g)`` makes the velocity exact; the position
  then agrees to O(dt^2) per walk (micrometres over minutes), not per step.
* ``scheme="euler"`` (what GTSAM's preintegration does) holds the rotation at ``R_k`` for
  the force: ``J`` and ``B`` become ``I`` and ``I/2``. Synthesize and integrate with the same
  scheme; the two differ by ~``|w| dt |f| / 2`` in the force (0.05 m/s^2 at 1 rad/s).

**CoreMotion values** (device frame, :mod:`iloco.sim.motion`): ``raw_accel_g = -f / 9.80665``
(face up at rest reads (0, 0, -1); upright in portrait ~(0, -1, 0)); ``gravity_g`` is the
interval's gravity direction in g, ``J^-1 R_k^T g / 9.80665`` (unit norm to ~1e-6);
``user_accel_g = raw_accel_g - gravity_g`` exactly, so that the kinematic acceleration is
``a = -9.80665 user_accel_g`` and integrates (with ``gravity_removed``) as exactly as the raw
values. ``raw_gyro`` carries bias and white noise; ``user_accel_g`` keeps the accelerometer's
bias and noise, as Apple's does.

**CoreMotion's rotationRate** (``rotation_rate``) is ``raw_gyro - gyro_bias``: by default
the bias is removed exactly (white noise stays). With :data:`COREMOTION_RESIDUAL` as the noise
model (the session option ``gyro_residual``) it keeps a *residual*
(:func:`coremotion_rate_residual`), per axis, drawn from the seed: a constant offset
(``ImuNoise.corrected_rate_offset``, 5e-4 rad/s) and a first-order Gauss-Markov process
(stationary sigma ``corrected_rate_sigma`` 1.2e-3 rad/s, correlation time
``corrected_rate_tau`` 1 s). Its figures come from the ios_logger recording
``iphone-arkit-imu-44s`` (42 s of hand motion, |w| 0.42 rad/s on average), rotationRate against
ARKit's poses (60 Hz, per-interval mean rates, clock offset fitted: -2 ms):

* CoreMotion's correction ``raw - rotationRate`` is one constant over the whole recording
  ((-8.3, -1.5, 16.5) mrad/s, every 5 s mean within 0.3 mrad/s of it); the raw gyro's own
  error against ARKit moves by 2-5 mrad/s in that time, so the corrected rate keeps an error.
* The residual against ARKit, per 5 s window: 1.6-2.8 mrad/s rms per axis (1.1-2.0 with a
  fitted scale factor and misalignment removed); over the whole run (0.5, 0.0, -1.3) mrad/s.
  Its 1 s means decorrelate within a few seconds (autocorrelation 0.1-0.4 at 1 s, ~0 at 5-10 s);
  Allan deviation ~2 mrad/s at 1 s, 0.7-1.2 at 2-5 s.
* Integrating rotationRate alone, the rotation error over a window of T s (rms over start
  times, deg): 0.24 / 0.43 / 0.86 / 1.00 / 0.99 / 1.24 / 1.14 at T = 1 / 2 / 5 / 10 / 20 / 30 /
  40 s (0.21 / 0.36 / 0.70 / 0.82 / 0.85 / 1.13 / 1.11 with ARKit's 0.5 deg axis misalignment
  fitted out; ``bench/bench_coremotion_residual.py``), tilt as large as yaw (ARKit anchors
  its tilt on gravity, so the error is the rate's, not only ARKit's). The simulator's old white
  noise alone gives 0.04 ... 0.12 deg; this model on ARKit's own motion 0.11 / 0.20 / 0.38 /
  0.58 / 0.95 / 1.20 / 1.52 deg (12 draws), and the session's fused estimate tracks part of it
  (its gyro bias vs the residual's 10 s mean: correlation 0.4-0.7, error 0.8-1.1 mrad/s).
* A scale factor of -1.0 / -1.3 / -1.0 % per axis and 0.5 deg of axis misalignment against
  ARKit's camera fit too; they are not separable from ARKit's own calibration in one
  recording and are not simulated. The real error growth flattens after 10 s faster than any
  stationary process does (ARKit's local jitter, or scale errors that cancel over back-and-forth
  turns), so the model is a little pessimistic past 30 s and a little optimistic below 5 s.

Not the default: the acceptance figures of the fusion were set on the exact correction, and
with the residual the room-loop's fused ATE (60 s, app stamps, seeds 0-4) is 1.26 / 0.80 /
0.80 / 0.87 / 1.06 cm against the VO's 1.57 / 1.20 / 1.65 / 1.77 / 2.46 (0.81 / 0.66 / 0.74 /
0.76 / 0.53 without; ``bench/bench_fusion_seeds.py --gyro-residual``);
``bench/bench_coremotion_residual.py`` measures the real recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import (
    GRAVITY_WORLD,
    IMU_SCHEMES,
    STANDARD_GRAVITY,
    interval_coefficients,
    so3_exp,
    so3_log,
)
from iloco.sim.motion import Motion
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]
SCHEMES = IMU_SCHEMES


@dataclass(frozen=True)
class ImuNoise:
    """Phone-grade IMU: twice the noise of EuRoC's ADIS16448 (continuous-time densities)."""

    gyro_noise: float = 3.4e-4  #: rad/s/sqrt(Hz)
    gyro_bias_walk: float = 3.9e-5  #: rad/s^2/sqrt(Hz)
    accel_noise: float = 4.0e-3  #: m/s^2/sqrt(Hz)
    accel_bias_walk: float = 6.0e-3  #: m/s^3/sqrt(Hz)
    gyro_bias_max: float = 0.02  #: rad/s, norm of the initial bias (drawn in [0.3, 1] x this)
    accel_bias_max: float = 0.1  #: m/s^2, likewise
    #: CoreMotion's rotationRate residual (module docstring; 0: the bias removed exactly):
    #: constant offset, rad/s per axis;
    corrected_rate_offset: float = 0.0
    #: its Gauss-Markov part, stationary sigma (rad/s per axis) and correlation time (s).
    corrected_rate_sigma: float = 0.0
    corrected_rate_tau: float = 1.0

    @property
    def corrected_rate_bias_sigma(self) -> float:
        """Per-axis sigma of the residual at any instant (offset and Gauss-Markov), rad/s."""
        return float(np.hypot(self.corrected_rate_offset, self.corrected_rate_sigma))


#: The phone with CoreMotion's residual in its corrected rate, as measured on a real recording
#: (module docstring).
COREMOTION_RESIDUAL = ImuNoise(corrected_rate_offset=5e-4, corrected_rate_sigma=1.2e-3)


@dataclass(frozen=True, eq=False)
class ImuRecord:
    """Simulated IMU samples (N) and the ground truth at the N + 1 interval bounds.

    Sample arrays are (N, 3) in device axes; see the module docstring for their meaning.
    ``accel_bias`` is added to the specific force (m/s^2) before the conversion to g;
    ``gyro_bias`` is added to the rate; ``rotation_rate_residual`` is what CoreMotion's
    ``rotation_rate`` keeps of it (``rotation_rate = raw_gyro - gyro_bias + residual``).
    Truth ``R_world_from_dev`` (N+1, 3, 3), ``p_world_dev`` and ``v_world_dev`` (N+1, 3) are
    at :attr:`knots`.
    """

    t: FloatArray
    t_end: float
    raw_accel_g: FloatArray
    raw_gyro: FloatArray
    rotation_rate: FloatArray
    gravity_g: FloatArray
    user_accel_g: FloatArray
    gyro_bias: FloatArray
    accel_bias: FloatArray
    ideal_gyro: FloatArray
    ideal_specific_force: FloatArray
    R_world_from_dev: FloatArray
    p_world_dev: FloatArray
    v_world_dev: FloatArray
    scheme: str = "rotating"
    rotation_rate_residual: FloatArray | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def knots(self) -> FloatArray:
        """Interval bounds (N + 1,): the sample times followed by ``t_end``."""
        return np.append(self.t, self.t_end)

    @property
    def specific_force(self) -> FloatArray:
        """Measured specific force (m/s^2), the raw accelerometer with Apple's sign undone."""
        return -STANDARD_GRAVITY * self.raw_accel_g

    @property
    def user_accel(self) -> FloatArray:
        """Kinematic acceleration (m/s^2) in device axes from ``userAcceleration``."""
        return -STANDARD_GRAVITY * self.user_accel_g


def integrate_imu(
    t: ArrayLike,
    gyro: ArrayLike,
    accel: ArrayLike,
    R0: ArrayLike,
    p0: ArrayLike,
    v0: ArrayLike,
    gravity_removed: bool = False,
    scheme: str = "rotating",
    gravity: ArrayLike = GRAVITY_WORLD,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Reference strapdown: (R_world_from_dev, p, v) at each of the times ``t``.

    ``gyro`` (rad/s) and ``accel`` (N, 3) follow the interval convention of this module:
    sample k holds over ``[t[k], t[k+1]]``. ``accel`` is the specific force (m/s^2), or the
    kinematic body-frame acceleration when ``gravity_removed``. Pass ``t`` with N + 1 entries
    (e.g. :attr:`ImuRecord.knots`) to use every sample; with N entries the last sample is
    unused. Returns arrays of ``len(t)`` states, the first being ``(R0, p0, v0)``.
    """
    t = np.asarray(t, dtype=float)
    gyro = np.asarray(gyro, dtype=float)
    accel = np.asarray(accel, dtype=float)
    g = np.zeros(3) if gravity_removed else np.asarray(gravity, dtype=float)
    n = t.shape[0]
    if gyro.shape[0] < n - 1 or accel.shape[0] < n - 1:
        raise ValueError("need at least len(t) - 1 samples")
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    v = np.empty((n, 3))
    R[0], p[0], v[0] = R0, p0, v0
    for k in range(n - 1):
        dt = t[k + 1] - t[k]
        phi = gyro[k] * dt
        A, B = interval_coefficients(phi, scheme)
        v[k + 1] = v[k] + g * dt + R[k] @ (A @ accel[k]) * dt
        p[k + 1] = p[k] + v[k] * dt + 0.5 * g * dt * dt + R[k] @ (B @ accel[k]) * dt * dt
        R[k + 1] = R[k] @ so3_exp(phi)
    return R, p, v


def _unit_vectors(rng: np.random.Generator, n: int) -> FloatArray:
    x = rng.standard_normal((n, 3))
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def coremotion_rate_residual(
    dt: ArrayLike, offset: float, sigma: float, tau: float, rng: np.random.Generator
) -> FloatArray:
    """Error left in a bias-corrected rate, per interval (N, 3): offset + Gauss-Markov, rad/s.

    ``offset`` is the sigma of a per-axis constant; the Gauss-Markov part starts stationary
    (sigma ``sigma``) and is exact for any interval lengths ``dt`` (N,):
    ``x_{k+1} = a_k x_k + sqrt(1 - a_k^2) sigma e_k``, ``a_k = exp(-dt_k / tau)``. The value
    of interval k is the process at its start.
    """
    dt = np.asarray(dt, dtype=float)
    if not (tau > 0 and sigma >= 0 and offset >= 0):
        raise ValueError(f"need tau > 0, sigma >= 0, offset >= 0; got {tau}, {sigma}, {offset}")
    n = dt.shape[0]
    c = rng.standard_normal(3) * offset
    e = rng.standard_normal((n, 3))
    a = np.exp(-dt / tau)
    b = np.sqrt(1.0 - a * a) * sigma
    x = np.empty((n, 3))
    if n:
        x[0] = sigma * e[0]
    for k in range(1, n):
        x[k] = a[k - 1] * x[k - 1] + b[k - 1] * e[k]
    return c + x


def sample_times(
    t0: float, t1: float, rate: float = 100.0, jitter: float = 2e-4, seed: int = 0
) -> FloatArray:
    """IMU sample stamps on [t0, t1]: a ``rate`` Hz grid with gaussian ``jitter`` (s).

    The jitter is clipped to 30 % of a period so the stamps stay increasing.
    """
    n = int(round((t1 - t0) * rate))
    rng = np.random.default_rng([int(seed), 0x4A4954])
    dt = 1.0 / rate
    j = np.clip(jitter * rng.standard_normal(n + 1), -0.3 * dt, 0.3 * dt) if jitter > 0 else 0.0
    return t0 + dt * np.arange(n + 1) + j


def synthesize_imu(
    motion: Motion,
    t0: float,
    t1: float,
    rate: float = 100.0,
    seed: int = 0,
    noise: bool = True,
    noise_model: ImuNoise | None = None,
    time_jitter: float = 2e-4,
    scheme: str = "rotating",
) -> ImuRecord:
    """IMU samples of ``motion`` from ``t0`` to ``t1`` at ``rate`` Hz, deterministic in seed.

    With ``noise=False`` the samples are ideal (no bias, no noise) but the stamps are the
    same jittered ones as with noise, so the two can be compared sample by sample.
    """
    if scheme not in SCHEMES:
        raise ValueError(f"scheme must be one of {SCHEMES}, not {scheme!r}")
    nm = noise_model or ImuNoise()
    knots = sample_times(t0, t1, rate, time_jitter, seed)
    n = knots.shape[0] - 1
    if n < 1:
        raise ValueError("the interval holds no IMU sample")
    T = motion.pose_dev(knots)
    R, p = T[:, :3, :3], T[:, :3, 3]
    v = motion.velocity(knots, "dev")
    dt = np.diff(knots)
    w = np.empty((n, 3))
    f = np.empty((n, 3))
    grav = np.empty((n, 3))
    acc_mean = (v[1:] - v[:-1]) / dt[:, None]
    for k in range(n):
        phi = so3_log(R[k].T @ R[k + 1])
        w[k] = phi / dt[k]
        # Solve with the integrator's own matrix, so that integration undoes it to round-off.
        A = interval_coefficients(phi, scheme)[0]
        f[k] = np.linalg.solve(A, R[k].T @ (acc_mean[k] - GRAVITY_WORLD))
        grav[k] = np.linalg.solve(A, R[k].T @ GRAVITY_WORLD) / STANDARD_GRAVITY

    rng = np.random.default_rng([int(seed), 0x494D55])
    bg0 = _unit_vectors(rng, 1)[0] * nm.gyro_bias_max * rng.uniform(0.3, 1.0)
    ba0 = _unit_vectors(rng, 1)[0] * nm.accel_bias_max * rng.uniform(0.3, 1.0)
    walk_g = rng.standard_normal((n, 3)) * (nm.gyro_bias_walk * np.sqrt(dt))[:, None]
    walk_a = rng.standard_normal((n, 3)) * (nm.accel_bias_walk * np.sqrt(dt))[:, None]
    white_g = rng.standard_normal((n, 3)) * (nm.gyro_noise / np.sqrt(dt))[:, None]
    white_a = rng.standard_normal((n, 3)) * (nm.accel_noise / np.sqrt(dt))[:, None]
    # Its own stream, so that the raw draws are the same with the residual or without.
    residual = coremotion_rate_residual(
        dt,
        nm.corrected_rate_offset,
        nm.corrected_rate_sigma,
        nm.corrected_rate_tau,
        np.random.default_rng([int(seed), 0x434D52]),
    )
    if noise:
        # The bias of interval k is the walk's value at its start.
        bg = bg0 + np.vstack([np.zeros(3), np.cumsum(walk_g, axis=0)[:-1]])
        ba = ba0 + np.vstack([np.zeros(3), np.cumsum(walk_a, axis=0)[:-1]])
    else:
        bg = np.zeros((n, 3))
        ba = np.zeros((n, 3))
        white_g = np.zeros((n, 3))
        white_a = np.zeros((n, 3))
        residual = np.zeros((n, 3))
    raw_gyro = w + bg + white_g
    raw_accel_g = -(f + ba + white_a) / STANDARD_GRAVITY
    return ImuRecord(
        t=knots[:-1].copy(),
        t_end=float(knots[-1]),
        raw_accel_g=raw_accel_g,
        raw_gyro=raw_gyro,
        rotation_rate=raw_gyro - bg + residual,
        gravity_g=grav,
        user_accel_g=raw_accel_g - grav,
        gyro_bias=bg,
        accel_bias=ba,
        ideal_gyro=w,
        ideal_specific_force=f,
        R_world_from_dev=R,
        p_world_dev=p,
        v_world_dev=v,
        scheme=scheme,
        rotation_rate_residual=residual,
    )


def to_imu_samples(
    record: ImuRecord, kind: str = "raw", stamps: ArrayLike | None = None
) -> list[ImuSample]:
    """The record as :class:`ImuSample` s, stamped ``stamps`` (default: capture times).

    ``kind="raw"``: raw gyro and specific force (m/s^2), ``gravity_removed=False``;
    ``kind="app"``: what the iLoco app sends, ``rotationRate`` and ``userAcceleration``
    converted to kinematic acceleration ``-9.80665 * userAcceleration``,
    ``gravity_removed=True``.
    """
    t = record.t if stamps is None else np.asarray(stamps, dtype=float)
    if t.shape[0] != len(record):
        raise ValueError("need one stamp per sample")
    if kind == "raw":
        gyro, accel, removed = record.raw_gyro, record.specific_force, False
    elif kind == "app":
        gyro, accel, removed = record.rotation_rate, record.user_accel, True
    else:
        raise ValueError(f"kind must be 'raw' or 'app', not {kind!r}")
    return [
        ImuSample(float(t[k]), gyro[k], accel[k], gravity_removed=removed)
        for k in range(t.shape[0])
    ]


# --- the iLoco app's send-time stamps -------------------------------------------------------
@dataclass(frozen=True)
class StreamTiming:
    """How late the app stamps its packets (``CACurrentMediaTime()`` at send time).

    Video: encoder latency ``video_latency`` +- ``video_jitter`` (gaussian), clipped to
    ``video_range``. IMU: a ``imu_period`` timer sends the latest sample, so 0 .. one period
    late, plus the timer's own small delay (exponential, mean ``timer_delay``).
    """

    video_latency: float = 0.030
    video_jitter: float = 0.004
    video_range: tuple[float, float] = (0.020, 0.040)
    imu_period: float = 0.01
    timer_delay: float = 5e-4

    @property
    def nominal_offset(self) -> float:
        """Expected (video lateness - IMU lateness), s."""
        return self.video_latency - (0.5 * self.imu_period + self.timer_delay)


def frame_times(t0: float, t1: float, fps: float = 30.0) -> FloatArray:
    """Capture times of video frames on [t0, t1) at ``fps``."""
    return t0 + np.arange(int(math.ceil((t1 - t0) * fps - 1e-9))) / fps


def video_send_times(
    capture_t: ArrayLike, seed: int = 0, timing: StreamTiming | None = None
) -> FloatArray:
    """Send stamps of video frames captured at ``capture_t``: 20-40 ms late, in order."""
    tm = timing or StreamTiming()
    c = np.asarray(capture_t, dtype=float)
    rng = np.random.default_rng([int(seed), 0x564944])
    lat = np.clip(
        tm.video_latency + tm.video_jitter * rng.standard_normal(c.shape), *tm.video_range
    )
    return np.maximum.accumulate(c + lat)


def imu_send_schedule(
    capture_t: ArrayLike, seed: int = 0, timing: StreamTiming | None = None
) -> tuple[FloatArray, NDArray[np.int64]]:
    """(send stamps, index of the sample each packet carries) of the app's IMU timer.

    Each tick sends the latest sample captured by then, so a sample may be sent twice or
    not at all, as with the real app.
    """
    tm = timing or StreamTiming()
    c = np.asarray(capture_t, dtype=float)
    rng = np.random.default_rng([int(seed), 0x544D52])
    first = c[0] + rng.uniform(0.0, tm.imu_period)
    n = int(math.floor((c[-1] - first) / tm.imu_period)) + 1
    delay = np.minimum(rng.exponential(tm.timer_delay, n), 8.0 * tm.timer_delay)
    ticks = first + tm.imu_period * np.arange(n) + delay
    idx = np.searchsorted(c, ticks, side="right") - 1
    return ticks, idx.astype(np.int64)


@dataclass(frozen=True, eq=False)
class AppStamps:
    """Send stamps of a simulated session and the mean offset the metadata states.

    ``mean_offset`` (s) = mean video lateness - mean IMU lateness: video send stamps minus
    this are, on average, on the same footing as the IMU send stamps.
    """

    video_capture_t: FloatArray
    video_send_t: FloatArray
    imu_send_t: FloatArray
    imu_index: NDArray[np.int64]
    mean_offset: float


def app_stamps(
    video_capture_t: ArrayLike,
    imu_capture_t: ArrayLike,
    seed: int = 0,
    timing: StreamTiming | None = None,
) -> AppStamps:
    """Send stamps for both streams of a session, and their mean offset."""
    vc = np.asarray(video_capture_t, dtype=float)
    ic = np.asarray(imu_capture_t, dtype=float)
    vs = video_send_times(vc, seed, timing)
    isend, idx = imu_send_schedule(ic, seed, timing)
    offset = float(np.mean(vs - vc) - np.mean(isend - ic[idx]))
    return AppStamps(vc, vs, isend, idx, offset)
