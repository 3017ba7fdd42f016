"""A new keyframe starts from its measured pose, so the robust kernel weighs the measurement
by how far it is from the estimate, not from the IMU's prediction a second ahead."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.backend.imu_params import EUROC_IN_FLIGHT
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.types import ImuSample

GRAVITY = 9.81


def _still_start(initial_from_relative: bool, kernel: str | None = "cauchy") -> np.ndarray:
    """A still device whose start velocity is believed 0.2 m/s (sigma 0.3): the IMU alone
    predicts it 0.2 m away one second later; vision measures no motion (1 mm, 1 mrad).
    Returns the new keyframe's position (m) as the first update leaves it."""
    sm = VisualInertialSmoother(
        EUROC_IN_FLIGHT, kernel=kernel, initial_from_relative=initial_from_relative
    )
    sm.initialise(0.0, np.eye(4), v_world=[0.2, 0.0, 0.0], sigma_velocity=0.3)
    for k in range(1, 201):
        sm.add_imu(ImuSample(k / 200.0, np.zeros(3), np.array([0.0, 0.0, GRAVITY])))
    cov = pose_covariance(1e-3, 1e-3)
    state = sm.add_keyframe(1.0, (np.eye(4), cov))
    return state.T_world_from_dev[:3, 3]


def test_a_new_keyframe_follows_its_measurement_not_the_imu_guess() -> None:
    """The truth is the origin. Started from the measurement, the first estimate is on it
    (measured: 0.002 mm); started from the IMU's guess (200 sigma off: Cauchy weight 4e-4)
    the measurement hardly pulls, and the estimate is 4.6 mm (4.6 sigma) off."""
    assert np.linalg.norm(_still_start(True)) < 5e-4
    assert np.linalg.norm(_still_start(False)) > 2e-3


@pytest.mark.parametrize("initial_from_relative", [True, False])
def test_without_a_kernel_the_first_guess_does_not_matter(initial_from_relative) -> None:
    """A Gaussian factor's weight does not depend on the linearisation point: both guesses
    give the same least-squares answer, the measurement's pose to its sigma."""
    assert np.linalg.norm(_still_start(initial_from_relative, kernel=None)) < 2e-3
