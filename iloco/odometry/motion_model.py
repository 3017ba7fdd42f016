"""The RGB-D front end's motion model: constant velocity, and what to believe where a pose
was predicted rather than measured.

Each frame is predicted from the last placed pose at the velocity of the step before
(:func:`predict`; a gyro's rotation, :func:`gyro_rotation`, replaces the predicted turn).
Depth ICP on a plain wall measures only some directions of a pose and keeps the prediction
in the others (:func:`free_directions` finds them from its covariance): a velocity carried on
there was never measured, so it fades toward the slow mean velocity of measured frames (a
walk goes on, its sway averages out; :func:`fade_toward`), and the step out of such a pose
is not velocity in those directions but the correction of the prediction
(:func:`step_velocity`). The maths are pure functions; :class:`MotionModel` holds the state
they run on, so that the front end reads as tracking decisions.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import invert_pose, se3_exp, se3_log, so3_exp
from iloco.odometry.pose_solvers import relative_motion
from iloco.odometry.settings import RgbdVoConfig

FloatArray = NDArray[np.float64]

#: Rotations are judged as the motion of points this far away (m) when deciding which
#: directions of a motion an alignment saw.
ROTATION_SCALE_M = 2.0


def _scale() -> FloatArray:
    """``diag(ROTATION_SCALE_M x3, 1 x3)``: twists ``(omega, v)`` in metres both ways."""
    return np.diag([ROTATION_SCALE_M] * 3 + [1.0] * 3)


# -- pure maths -------------------------------------------------------------------------------


def predict(
    T_prev: FloatArray, xi: FloatArray, dt: float, R_prev_from_cur: FloatArray | None = None
) -> FloatArray:
    """Constant-velocity prediction: ``T_prev exp(xi dt)`` with body-frame velocity ``xi``;
    with a measured rotation ``R_prev_from_cur`` (the gyro's) it replaces the predicted
    rotation, and the translation stays constant velocity's."""
    step = se3_exp(xi * dt)
    if R_prev_from_cur is not None:
        step[:3, :3] = R_prev_from_cur
    return T_prev @ step


def gyro_rotation(
    times: FloatArray,
    rates: FloatArray,
    t0: float,
    t1: float,
    bias: FloatArray | None = None,
    R_cam_from_dev: FloatArray | None = None,
) -> FloatArray:
    """The camera's rotation ``R_cam(t0)_from_cam(t1)`` from gyro samples: a rotation hint
    for :meth:`iloco.odometry.rgbd.RgbdOdometry.process`.

    ``times`` (N,) and ``rates`` (N, 3) rad/s in the device frame, on the frames' clock; each
    rate, less ``bias``, holds from its sample until the next (the last one until ``t1``;
    the one before ``t0`` from ``t0``). ``R_cam_from_dev`` turns the device rotation into
    camera axes (``R_cam R_dev R_cam^T``; identity when None).
    """
    times = np.asarray(times, dtype=float)
    rates = np.asarray(rates, dtype=float).reshape(-1, 3)
    b = np.zeros(3) if bias is None else np.asarray(bias, dtype=float)
    R = np.eye(3)
    ends = np.append(times[1:], np.inf)
    for k in range(len(times)):
        start, end = max(times[k], t0), min(ends[k], t1)
        if end > start:
            R = R @ so3_exp((rates[k] - b) * (end - start))
    if R_cam_from_dev is None:
        return R
    C = np.asarray(R_cam_from_dev, dtype=float)
    return C @ R @ C.T


def free_directions(covariance: FloatArray | None, sigma: float = 0.1) -> FloatArray | None:
    """Projector (6x6, on ``(omega * ROTATION_SCALE_M, v)``) onto the directions an
    alignment left free: those whose standard deviation exceeds ``sigma`` (m). Depth ICP
    reports ``degenerate_sigma`` (1 m) there and millimetres elsewhere, so the split is
    clear. None without a covariance."""
    if covariance is None:
        return None
    D = _scale()
    lam, U = np.linalg.eigh(D @ np.asarray(covariance) @ D)
    free = U[:, lam > sigma**2]
    return free @ free.T


def fade_toward(
    velocity: FloatArray, target: FloatArray, projector: FloatArray, fade: float
) -> FloatArray:
    """``velocity`` (6,) moved the fraction ``fade`` toward ``target`` in the directions of
    ``projector`` (on ``(omega * ROTATION_SCALE_M, v)``, :func:`free_directions`) and
    kept in the others: only what an alignment could not see was guessed."""
    D = _scale()
    step = np.linalg.solve(D, projector @ (D @ (np.asarray(velocity) - target)))
    return np.asarray(velocity, float) - fade * step


def step_velocity(
    T_last: FloatArray,
    T_new: FloatArray,
    dt: float,
    was_free: FloatArray | None,
    target: FloatArray,
) -> FloatArray:
    """Body-frame velocity (6,) of the step from ``T_last`` to ``T_new`` over ``dt``; in the
    directions of ``was_free`` (:func:`free_directions`: those ``T_last`` was predicted in,
    not measured) it is ``target`` instead. A measured pose after a predicted one corrects
    the prediction: a degree of roll it missed, over one frame, is 30 deg/s, which the next
    degenerate frames would carry on."""
    xi = se3_log(invert_pose(T_last) @ T_new) / dt
    if was_free is None:
        return xi
    return fade_toward(xi, target, was_free, 1.0)


def move_free_directions(T: FloatArray, T_target: FloatArray, projector: FloatArray) -> FloatArray:
    """``T`` moved to ``T_target`` in the directions of ``projector``
    (:func:`free_directions`) and kept in the others."""
    delta = se3_log(invert_pose(T) @ T_target)
    D = _scale()
    return T @ se3_exp(np.linalg.solve(D, projector @ (D @ delta)))


def faded_velocity(
    velocity: FloatArray,
    target: FloatArray,
    dt: float,
    lost_for: float | None,
    degenerate: bool,
    free: FloatArray | None,
    config: RgbdVoConfig,
) -> FloatArray:
    """The velocity to predict the next ``dt`` with. While lost (``lost_for`` s) it decays
    toward rest (``lost_velocity_decay``); after a degenerate alignment it fades
    (``degenerate_velocity_decay``) toward ``target`` in the directions that alignment
    left free (``free``; all of them toward rest unless ``degenerate_decay_free_only``)."""
    cfg = config
    if lost_for is not None:
        return velocity * np.exp(-lost_for / cfg.lost_velocity_decay)
    if degenerate and cfg.degenerate_velocity_decay > 0:
        # The last pose came from a degenerate alignment, which kept the prediction in
        # the directions it could not see: that velocity was never measured, so it
        # fades, instead of carrying one bad step on through a whole plain wall.
        fade = 1.0 - np.exp(-dt / cfg.degenerate_velocity_decay)
        if cfg.degenerate_decay_free_only and free is not None:
            # Only in the directions the alignment could not see: the others were
            # measured (e.g. the walk toward a wall).
            return fade_toward(velocity, target, free, fade)
        return velocity * (1.0 - fade)
    return velocity


def mean_velocity_step(mean: FloatArray, xi: FloatArray, dt: float, tau: float) -> FloatArray:
    """The slow mean velocity after a measured step at ``xi`` over ``dt`` (exponential,
    time constant ``tau`` s)."""
    return mean + (1.0 - np.exp(-dt / tau)) * (xi - mean)


def prediction_information(dt: float, speed_sigma: float, rate_sigma: float) -> FloatArray | None:
    """Information (6x6, ``(omega, v)``) of a constant-velocity prediction ``dt`` ahead when
    the velocity may change by ``speed_sigma`` m/s and ``rate_sigma`` rad/s per frame;
    None when either is off (<= 0)."""
    if speed_sigma <= 0 or rate_sigma <= 0:
        return None
    rot = (rate_sigma * dt) ** -2
    trans = (speed_sigma * dt) ** -2
    return np.diag([rot] * 3 + [trans] * 3)


def implausible_step(
    T_last: FloatArray,
    T_new: FloatArray,
    dt: float,
    max_speed: float | None,
    max_angular_rate: float | None,
) -> str:
    """Why a step from ``T_last`` to ``T_new`` in ``dt`` s is too fast to be true, or ""."""
    dist, angle = relative_motion(T_last, T_new)
    if max_speed is not None and dist / dt > max_speed:
        return f"implausible motion ({dist / dt:.1f} m/s)"
    if max_angular_rate is not None and angle / dt > max_angular_rate:
        return f"implausible motion ({angle / dt:.1f} rad/s)"
    return ""


# -- the state they run on --------------------------------------------------------------------


class Prediction(NamedTuple):
    """Where the motion model puts a frame: the pose, the time since the last placed one,
    and the gyro's rotation over it that the pose took (None without hints)."""

    T_world: FloatArray
    dt: float
    hint: FloatArray | None


class MotionModel:
    """The last placed pose, the velocity and its slow mean, and what the last pose left
    unmeasured; rotation hints chained since the last placed pose."""

    def __init__(self, config: RgbdVoConfig) -> None:
        self.config = config
        self.last_t: float | None = None
        self.last_T: FloatArray | None = None
        self.velocity = np.zeros(6)  # body-frame twist (omega, v) per second
        self.mean_velocity = np.zeros(6)  # its slow mean over measured frames
        #: Whether the last pose came from a degenerate alignment, and the projector onto
        #: the directions it left free (:func:`free_directions`).
        self.last_degenerate = False
        self.free_projector: FloatArray | None = None
        #: The rotation hints' product since the last placed frame (camera at ``last_t``
        #: from this camera); None when a frame in between came without one.
        self.hint_R: FloatArray | None = None

    # -- rotation hints

    def take_hint(self, rotation_hint: FloatArray | None) -> None:
        """Chain this frame's hint onto those since the last placed frame (or break it)."""
        if rotation_hint is None or self.hint_R is None:
            self.hint_R = None
            return
        R = np.asarray(rotation_hint, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ValueError(f"rotation_hint must be a finite 3x3 rotation, got {R.shape}")
        self.hint_R = self.hint_R @ R

    def _placed(self) -> None:
        """A pose was placed at ``last_t``: hints start again from it."""
        self.hint_R = np.eye(3)

    # -- placing poses

    def place(self, T_world: FloatArray, t: float) -> None:
        """A pose placed without a measured step (the first keyframe): no velocity."""
        self.last_t, self.last_T = t, T_world.copy()
        self._placed()

    def restart(self, T_world: FloatArray, t: float) -> None:
        """A new map after a loss, at ``T_world``: the velocity starts from rest."""
        self.last_T, self.last_t = T_world.copy(), t
        self._placed()
        self.velocity = np.zeros(6)
        self.mean_velocity = np.zeros(6)

    def refined(self, T_world: FloatArray, t: float) -> None:
        """The pose placed at ``t`` was refined (a keyframe's fused pose): go on from it."""
        if self.last_t == t and self.last_T is not None:
            self.last_T = T_world.copy()

    def update(
        self, T_world: FloatArray, t: float, degenerate: bool, covariance: FloatArray | None
    ) -> None:
        """A measured pose ``T_world`` at ``t`` (``degenerate``: from an alignment that left
        directions free, which ``covariance`` says): the velocity of the step to it."""
        cfg = self.config
        # The directions the last pose was predicted in, not measured (None: it measured all).
        was_free = self.free_projector if self.last_degenerate else None
        self.last_degenerate = degenerate
        self.free_projector = free_directions(covariance) if degenerate else None
        assert self.last_T is not None and self.last_t is not None
        dt = t - self.last_t
        if dt > 1e-6:
            xi = step_velocity(
                self.last_T,
                T_world,
                dt,
                was_free if cfg.correction_not_velocity else None,
                self.velocity_target(),
            )
            self.velocity = xi
            tau = cfg.degenerate_velocity_mean_tau
            if tau > 0 and not self.last_degenerate:
                self.mean_velocity = mean_velocity_step(self.mean_velocity, xi, dt, tau)
        self.last_T, self.last_t = T_world.copy(), t
        self._placed()

    # -- what it predicts

    def velocity_target(self) -> FloatArray:
        """What unmeasured directions of the velocity move at: its slow mean (a walk goes
        on), or rest when ``degenerate_velocity_mean_tau`` turns the mean off."""
        if self.config.degenerate_velocity_mean_tau > 0:
            return self.mean_velocity
        return np.zeros(6)

    def predict(self, t: float, lost_since: float | None) -> Prediction:
        """The pose at ``t`` (:func:`faded_velocity`; the chained hint's rotation when
        there is one)."""
        assert self.last_T is not None and self.last_t is not None
        dt = t - self.last_t
        lost_for = None if lost_since is None else t - lost_since
        velocity = faded_velocity(
            self.velocity,
            self.velocity_target(),
            dt,
            lost_for,
            self.last_degenerate,
            self.free_projector,
            self.config,
        )
        hint = self.hint_R
        return Prediction(predict(self.last_T, velocity, dt, hint), dt, hint)

    def free_at_mean_velocity(
        self,
        T_kf_from_cur: FloatArray,
        covariance: FloatArray | None,
        T_world_from_kf: FloatArray,
        dt: float,
    ) -> FloatArray:
        """A pose ``T_kf_from_cur`` (the first degenerate one after measured frames) moved,
        in the directions its alignment left free, to where the mean velocity would have put
        it: ICP kept the prediction there, which carried the last frame's velocity on, and
        one frame's velocity is noisy (a joint frame 0.5 deg off in roll is 15 deg/s)."""
        P = free_directions(covariance)
        if P is None or self.last_T is None:
            return T_kf_from_cur
        velocity = fade_toward(self.velocity, self.velocity_target(), P, 1.0)
        T_mean = invert_pose(T_world_from_kf) @ predict(self.last_T, velocity, dt)
        return move_free_directions(T_kf_from_cur, T_mean, P)

    def prior_information(self, t: float) -> FloatArray | None:
        """Information (6x6) of the prediction of the pose at ``t``, for the fallback: the
        velocity may change by ``fallback_speed_sigma``/``fallback_rate_sigma`` per frame."""
        cfg = self.config
        if cfg.fallback_speed_sigma <= 0 or cfg.fallback_rate_sigma <= 0:
            return None
        assert self.last_t is not None
        dt = max(t - self.last_t, 1e-3)
        return prediction_information(dt, cfg.fallback_speed_sigma, cfg.fallback_rate_sigma)

    def implausible(self, T_new: FloatArray, t: float, lost_since: float | None) -> str:
        """Why placing ``T_new`` at ``t`` would be too fast (over the time since the last
        placed pose, or since tracking was lost), or ""."""
        cfg = self.config
        assert self.last_T is not None and self.last_t is not None
        dt = max(t - self.last_t, 1.0 / 60.0)
        if lost_since is not None:
            dt = max(dt, t - lost_since)
        return implausible_step(self.last_T, T_new, dt, cfg.max_speed, cfg.max_angular_rate)
