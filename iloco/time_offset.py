"""The camera-IMU time offset, from how fast the camera turns and how fast the gyro says it does.

The iLoco app stamps video when it sends it, tens of milliseconds after capture, and the IMU
when its timer fires; no calibration tells by how much. The magnitude of the angular rate does
not depend on the frame it is expressed in, so the visual front end's rotation between
consecutive frames and the gyro's integral over the same interval agree without any
extrinsics, once the frame stamps are moved back by the right offset ``d``::

    capture time on the IMU clock = frame stamp - d

:func:`estimate_time_offset` scores every ``d`` on a fine grid (1 ms by default) by the
normalised cross-correlation of the two rate-magnitude series, the visual one at each frame
interval ``[t_a, t_b]`` and the gyro's over ``[t_a - d, t_b - d]`` (integrated exactly under
the IMU interval convention: a sample holds the mean rate until the next one), and refines
the best grid point with a parabola. Frame intervals the front end did not track are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import rotation_angle

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TimeOffsetEstimate:
    """``offset_s``: frame stamp minus capture time on the IMU clock; ``score``: the peak's
    correlation (1 = identical shapes); ``ok``: the peak is trustworthy (enough motion, a
    clear maximum inside the search range)."""

    offset_s: float
    score: float
    ok: bool
    pairs: int
    rate_std: float
    reason: str = ""

    def as_dict(self) -> dict:
        return {
            "offset_s": self.offset_s,
            "score": self.score,
            "ok": self.ok,
            "pairs": self.pairs,
            "rate_std_rad_s": self.rate_std,
            "reason": self.reason,
        }


def gyro_integral(imu_t: ArrayLike, gyro: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """Knots and the cumulative integral ``G(t) = int w dt`` (piecewise linear) of the gyro."""
    t = np.asarray(imu_t, dtype=float)
    w = np.asarray(gyro, dtype=float)
    dt = np.diff(t)
    G = np.vstack([np.zeros((1, 3)), np.cumsum(w[:-1] * dt[:, None], axis=0)])
    return t, G


def _interp3(t: FloatArray, G: FloatArray, q: FloatArray) -> FloatArray:
    return np.stack([np.interp(q, t, G[:, k]) for k in range(3)], axis=-1)


def visual_rates(
    frame_t: ArrayLike, R_world_from_cam: ArrayLike, valid: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(interval starts, ends, rotation-rate magnitudes in rad/s) between consecutive frames."""
    t = np.asarray(frame_t, dtype=float)
    R = np.asarray(R_world_from_cam, dtype=float)
    ok = np.ones(len(t), bool) if valid is None else np.asarray(valid, bool)
    rel = np.einsum("nji,njk->nik", R[:-1], R[1:])  # R_a^T R_b
    angle = rotation_angle(rel)
    dt = np.diff(t)
    keep = ok[:-1] & ok[1:] & (dt > 1e-4)
    return t[:-1][keep], t[1:][keep], angle[keep] / dt[keep]


def estimate_time_offset(
    frame_t: ArrayLike,
    R_world_from_cam: ArrayLike,
    imu_t: ArrayLike,
    gyro: ArrayLike,
    valid: ArrayLike | None = None,
    search: tuple[float, float] = (-0.1, 0.3),
    step: float = 1e-3,
    gyro_bias: ArrayLike = (0.0, 0.0, 0.0),
    min_rate_std: float = 0.05,
    min_score: float = 0.5,
) -> TimeOffsetEstimate:
    """The offset ``d`` (s) that best lines the visual rotation rate up with the gyro's.

    ``frame_t`` are the frame stamps, ``R_world_from_cam`` the front end's rotations there,
    ``valid`` which of them were tracked; ``imu_t``/``gyro`` the IMU samples (rad/s).
    """
    a, b, vis = visual_rates(frame_t, R_world_from_cam, valid)
    t, G = gyro_integral(imu_t, np.asarray(gyro, float) - np.asarray(gyro_bias, float))
    offsets = np.arange(search[0], search[1] + 0.5 * step, step)
    if len(vis) < 10 or len(t) < 10:
        return TimeOffsetEstimate(0.0, 0.0, False, len(vis), 0.0, "too little data")
    # Only intervals the IMU covers at every candidate offset.
    inside = (a - offsets[-1] >= t[0]) & (b - offsets[0] <= t[-1])
    a, b, vis = a[inside], b[inside], vis[inside]
    rate_std = float(np.std(vis)) if len(vis) else 0.0
    if len(vis) < 10:
        return TimeOffsetEstimate(0.0, 0.0, False, len(vis), rate_std, "too little overlap")
    dt = (b - a)[None, :]
    qa = a[None, :] - offsets[:, None]
    qb = b[None, :] - offsets[:, None]
    delta = _interp3(t, G, qb.ravel()) - _interp3(t, G, qa.ravel())
    gyr = np.linalg.norm(delta, axis=1).reshape(qa.shape) / dt
    v = (vis - vis.mean()) / (vis.std() + 1e-12)
    g = gyr - gyr.mean(axis=1, keepdims=True)
    g /= g.std(axis=1, keepdims=True) + 1e-12
    score = (g * v[None, :]).mean(axis=1)
    k = int(np.argmax(score))
    best = float(offsets[k])
    if 0 < k < len(offsets) - 1:
        s0, s1, s2 = score[k - 1], score[k], score[k + 1]
        denom = s0 - 2 * s1 + s2
        if denom < 0:
            best += step * float(np.clip(0.5 * (s0 - s2) / denom, -0.5, 0.5))
    reason = ""
    if rate_std < min_rate_std:
        reason = f"too little rotation (rate std {rate_std:.3f} rad/s)"
    elif score[k] < min_score:
        reason = f"weak correlation ({score[k]:.2f})"
    elif k in (0, len(offsets) - 1):
        reason = "peak at the edge of the search range"
    return TimeOffsetEstimate(best, float(score[k]), not reason, len(vis), rate_std, reason)
