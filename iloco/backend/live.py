"""The live pose at IMU rate: the latest fused state, carried forward by the samples since.

The smoother updates once per frame, and frames arrive tens of milliseconds after the IMU
(the app stamps video late); between two updates a viewer or controller still wants a pose
now. :class:`ImuPropagator` keeps a strapdown state (the IMU odometry's step, with the
smoother's biases) started from the latest fused frame and advanced by every sample as it
arrives: ~30 microseconds of numpy per sample, no graph update. The next fused frame
replaces the state, so the drift of the prediction never outlives one frame interval.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.geometry import GRAVITY_WORLD, make_pose
from iloco.types import ImuSample

FloatArray = NDArray[np.float64]
_EYE = np.eye(3)


def strapdown_step(
    R: FloatArray,
    p: FloatArray,
    v: FloatArray,
    w: FloatArray,
    f: FloatArray,
    dt: float,
    gravity: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(R, p, v)`` ``dt`` later under the interval's mean rate ``w`` and force ``f``.

    The force is taken through SO(3)'s left Jacobian of ``w dt`` (its mean direction over
    the turning interval), as the smoother does. Written out for 3-vectors: the general
    geometry helpers cost ~50 us a call, this whole step ~15 us.
    """
    phi = w * dt
    th2 = float(phi @ phi)
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    K2 = np.outer(phi, phi) - th2 * _EYE
    if th2 < 1e-8:
        a, b, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0, 1.0 / 6.0 - th2 / 120.0
    else:
        th = np.sqrt(th2)
        s, co = np.sin(th), np.cos(th)
        a, b, c = s / th, (1.0 - co) / th2, (th - s) / (th2 * th)
    acc = R @ ((_EYE + b * K + c * K2) @ f) + gravity
    p_new = p + v * dt + 0.5 * acc * dt * dt
    return R @ (_EYE + a * K + b * K2), p_new, v + acc * dt


class ImuPropagator:
    """A pose at every IMU sample from a fused state and the samples after it.

    ``gravity_removed``: the samples carry kinematic acceleration (world without gravity).
    """

    def __init__(self, gravity_removed: bool = False) -> None:
        self.gravity = np.zeros(3) if gravity_removed else GRAVITY_WORLD.copy()
        self._state: tuple[FloatArray, FloatArray, FloatArray] | None = None
        self._t: float | None = None
        self._held: ImuSample | None = None  # the sample whose interval is open at ``_t``
        self._bias_gyro = np.zeros(3)
        self._bias_accel = np.zeros(3)

    @property
    def ready(self) -> bool:
        return self._state is not None

    def reset(
        self,
        t: float,
        T_world_from_dev: ArrayLike,
        v_world: ArrayLike,
        bias_gyro: ArrayLike,
        bias_accel: ArrayLike,
        held: ImuSample | None,
        since: Iterable[ImuSample] = (),
    ) -> None:
        """Start again from a fused state at ``t``; ``held``: the last sample at or before
        ``t`` (it holds until the next one), ``since``: samples after ``t`` already in."""
        T = np.asarray(T_world_from_dev, dtype=float)
        self._state = (T[:3, :3].copy(), T[:3, 3].copy(), np.asarray(v_world, dtype=float))
        self._t = float(t)
        self._held = held
        self._bias_gyro = np.asarray(bias_gyro, dtype=float)
        self._bias_accel = np.asarray(bias_accel, dtype=float)
        for sample in since:
            self.add(sample)

    def add(self, sample: ImuSample) -> FloatArray | None:
        """Advance to ``sample.t``; the predicted ``T_world_from_dev`` there (None before the
        first reset, or for a sample not after the state's time)."""
        if self._state is None or self._t is None or sample.t <= self._t:
            return None
        if self._held is not None:
            self._state = strapdown_step(
                *self._state,
                self._held.gyro - self._bias_gyro,
                self._held.accel - self._bias_accel,
                sample.t - self._t,
                self.gravity,
            )
        self._t = float(sample.t)
        self._held = sample
        return self.pose()

    def pose(self) -> FloatArray:
        """The current predicted ``T_world_from_dev``."""
        if self._state is None:
            raise RuntimeError("the propagator has no state yet")
        return make_pose(self._state[0], self._state[1])
