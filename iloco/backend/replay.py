"""Relative poses made from a ground truth, replayed with an IMU through the smoother.

The back end's checks (EuRoC's real IMU, long simulated walks) all feed the smoother the same
way: IMU samples up to each keyframe, then a relative pose from the truth with some noise. The
noise comes in two kinds, which bound the gyro bias very differently:

* ``"relative"``: each relative pose gets its own independent noise, as a visual odometry's
  frame-to-frame errors, which accumulate. About an axis that gravity does not see (the
  vertical) the gyro bias is then known from the rotations alone, to
  ``sigma / sqrt(dt T)`` after ``T`` seconds of keyframes ``dt`` apart (Cramer-Rao:
  :func:`yaw_bias_bound`).
* ``"absolute"``: each *pose* gets independent noise and the relative poses are taken between
  the noisy poses (a noisy tracker of the truth, as a motion-capture system): consecutive
  errors cancel, the rotation over ``T`` is off by only ``sqrt(2) sigma``, and the bound falls
  as ``1 / T``.
* ``"none"``: the truth itself (the claimed covariance still weighs it).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.backend.smoother import KeyframeState, VisualInertialSmoother
from iloco.geometry import invert_pose, rotation_from_quat, se3_exp
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]
NOISE_KINDS = ("relative", "absolute", "none")


def noisy_relative_poses(
    T_world_from_body: ArrayLike,
    sigma_rotation: float,
    sigma_translation: float,
    noise: str = "relative",
    seed: int = 0,
) -> FloatArray:
    """(N-1, 4, 4) ``T_{k}_from_{k+1}`` between N poses, with noise of ``noise``'s kind.

    Per-axis sigmas in radians and metres, as right perturbations ``(omega, v)``.
    """
    T = np.asarray(T_world_from_body, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or T.shape[0] < 2:
        raise ValueError(f"need (N>=2, 4, 4) poses, got {T.shape}")
    if noise not in NOISE_KINDS:
        raise ValueError(f"noise must be one of {NOISE_KINDS}, not {noise!r}")
    rng = np.random.default_rng(seed)
    sigmas = np.array([sigma_rotation] * 3 + [sigma_translation] * 3, dtype=float)
    n = T.shape[0]
    draws = rng.normal(0.0, 1.0, (n, 6)) * sigmas
    if noise == "absolute":
        T = np.stack([T[k] @ se3_exp(draws[k]) for k in range(n)])
    Z = invert_pose(T[:-1]) @ T[1:]
    if noise == "relative":
        Z = np.stack([Z[k] @ se3_exp(draws[k + 1]) for k in range(n - 1)])
    return Z


def yaw_bias_bound(sigma_rotation: float, dt: float, seconds: ArrayLike) -> FloatArray:
    """Cramer-Rao sigma of a gyro bias seen only through independent relative rotations.

    N = T / dt rotations of sigma each measure ``bias * dt``: variance ``sigma^2 / (N dt^2)``.
    """
    return sigma_rotation / np.sqrt(dt * np.asarray(seconds, dtype=float))


@dataclass(frozen=True, eq=False)
class Replay:
    """What one replay gave: the state after each keyframe and the seconds each update took."""

    states: list[KeyframeState]
    update_s: FloatArray


def replay(
    smoother: VisualInertialSmoother,
    samples: Sequence[ImuSample],
    times: ArrayLike,
    relatives: Sequence[ArrayLike | None],
    covariance: ArrayLike,
    on_keyframe: Callable[[KeyframeState], None] | None = None,
) -> Replay:
    """Keyframes at ``times[1:]`` into an initialised smoother, with the IMU up to each.

    ``relatives[k]`` is the relative pose from keyframe k to k+1 (None: IMU alone);
    ``on_keyframe`` sees each new state (a pose graph built beside it, say).
    """
    t = np.asarray(times, dtype=float)
    if len(relatives) != t.shape[0] - 1:
        raise ValueError(f"{t.shape[0]} keyframe times need {t.shape[0] - 1} relative poses")
    states, update_s = [], []
    n = 0
    for k, Z in enumerate(relatives):
        t_b = t[k + 1]
        while n < len(samples) and samples[n].t < t_b - 1e-6:
            smoother.add_imu(samples[n])
            n += 1
        t0 = time.perf_counter()
        state = smoother.add_keyframe(t_b, None if Z is None else (Z, covariance))
        update_s.append(time.perf_counter() - t0)
        states.append(state)
        if on_keyframe is not None:
            on_keyframe(state)
    return Replay(states, np.asarray(update_s))


@dataclass(frozen=True, eq=False)
class EurocState:
    """``groundtruth_state.csv``: ETH's estimate of the body (= IMU) state at 200 Hz or less."""

    t: FloatArray
    T_world_from_body: FloatArray
    v_world: FloatArray
    bias_gyro: FloatArray
    bias_accel: FloatArray


def read_euroc_state(path: str | Path) -> EurocState:
    """Columns: t [ns], p, q (w x y z), v, gyro bias, accel bias (all in the IMU frame)."""
    s = np.loadtxt(path, delimiter=",", comments="#", ndmin=2)
    if s.shape[1] != 17:
        raise ValueError(f"{path}: expected 17 columns, found {s.shape[1]}")
    T = np.tile(np.eye(4), (s.shape[0], 1, 1))
    T[:, :3, :3] = rotation_from_quat(np.column_stack([s[:, 5:8], s[:, 4]]))
    T[:, :3, 3] = s[:, 1:4]
    return EurocState(s[:, 0] * 1e-9, T, s[:, 8:11], s[:, 11:14], s[:, 14:17])
