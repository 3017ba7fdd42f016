"""The IMU-rate live pose: a fused state carried forward by the samples since."""

import numpy as np

from iloco.backend.live import ImuPropagator, strapdown_step
from iloco.geometry import GRAVITY_WORLD, so3_exp
from iloco.odometry.imu import ImuState, imu_step
from iloco.types import ImuSample


def test_step_matches_the_imu_odometry():
    """The hand-written step agrees with the IMU odometry's (rotating scheme): rotation and
    velocity to 1e-12, position to 2e-6 m at 100 Hz (its force term is a half-step simpler)."""
    R = so3_exp([0.3, 0.2, 0.1])
    p, v = np.zeros(3), np.array([1.0, 0.2, 0.0])
    w, f = np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.1, 9.7])
    R1, p1, v1 = strapdown_step(R, p, v, w, f, 0.01, GRAVITY_WORLD)
    ref = imu_step(ImuState(R, p, v), w, f, 0.01, GRAVITY_WORLD)
    np.testing.assert_allclose(R1, ref.R, atol=1e-12)
    np.testing.assert_allclose(v1, ref.v, atol=1e-12)
    np.testing.assert_allclose(p1, ref.p, atol=2e-6)


def test_constant_turn_and_acceleration():
    """Gravity-removed input: a constant rate and a constant world acceleration give the
    closed-form pose at every sample; samples already in at the reset are caught up on."""
    w = np.array([0.0, 0.0, 0.5])
    a_world = np.array([0.2, 0.0, 0.0])
    t = np.arange(0.0, 1.0, 0.01)
    # A sample is the interval's mean force in the turning frame: the mid-interval one.
    samples = [
        ImuSample(float(tk), w, so3_exp(w * (tk + 0.005)).T @ a_world, gravity_removed=True)
        for tk in t
    ]
    prop = ImuPropagator(gravity_removed=True)
    assert prop.add(samples[0]) is None  # no state yet
    v0 = np.array([0.0, 0.5, 0.0])
    prop.reset(0.0, np.eye(4), v0, np.zeros(3), np.zeros(3), samples[0], samples[1:10])
    for k in range(10, len(t)):
        T = prop.add(samples[k])
        tk = t[k]
        np.testing.assert_allclose(T[:3, :3], so3_exp(w * tk), atol=1e-9)
        np.testing.assert_allclose(T[:3, 3], v0 * tk + 0.5 * a_world * tk**2, atol=1e-6)
    assert prop.add(samples[5]) is None  # older than the state


def test_biases_are_removed():
    """A still phone with biased readings stays put once the biases are known."""
    bg, ba = np.array([0.01, -0.02, 0.005]), np.array([0.1, 0.0, -0.05])
    f = -GRAVITY_WORLD + ba
    samples = [ImuSample(0.01 * k, bg, f) for k in range(101)]
    prop = ImuPropagator()
    prop.reset(0.0, np.eye(4), np.zeros(3), bg, ba, samples[0])
    for s in samples[1:]:
        T = prop.add(s)
    np.testing.assert_allclose(T, np.eye(4), atol=1e-12)
