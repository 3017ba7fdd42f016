"""The gyro-bias prior of a rate the device already corrects (CoreMotion's rotationRate).

A still start's mean gyro measures, of such a rate, only the mean of its white noise; with
the zero prior the simulator's corrected rate stands for, the start's bias is consistent
(its stated sigma covers its error) and far closer to the truth (zero).
"""

import numpy as np

from iloco.backend.imu_params import IPHONE, SIM_PHONE
from iloco.slam import combine_bias_priors


def test_combination_is_the_information_weighted_mean():
    mean, sigma = np.array([3e-4, -1e-4, 0.0]), np.array([6e-4, 6e-4, 6e-4])
    m, s = combine_bias_priors(mean, sigma, 6e-4)
    np.testing.assert_allclose(m, mean / 2)  # equal information: halfway
    np.testing.assert_allclose(s, sigma / np.sqrt(2))
    m_loose, s_loose = combine_bias_priors(mean, sigma, 10.0)  # no prior to speak of
    np.testing.assert_allclose(m_loose, mean, rtol=1e-6)
    np.testing.assert_allclose(s_loose, sigma, rtol=1e-6)


def test_still_start_on_a_corrected_rate_is_consistent_and_closer():
    """Monte Carlo: 1 s at 100 Hz of the simulator's corrected gyro (white noise, no bias).
    The window's mean alone (Slam's still start: 2 standard errors) is off by its standard
    error; combined with SIM_PHONE's zero prior the error is 30x smaller and within the
    stated sigma (normalised squared error <= 1 on average, chi-square of 1 dof)."""
    rng = np.random.default_rng(3)
    rate, n, trials = 100.0, 100, 2000
    per_sample = SIM_PHONE.gyro_noise * np.sqrt(rate)
    gyro = rng.normal(0.0, per_sample, (trials, n, 3))
    mean = gyro.mean(axis=1)
    sigma = 2.0 * gyro.std(axis=1) / np.sqrt(n)
    m, s = combine_bias_priors(mean, sigma, SIM_PHONE.corrected_gyro_bias_sigma)
    rms_alone = np.sqrt(np.mean(mean**2))
    rms_combined = np.sqrt(np.mean(m**2))
    assert rms_alone > 2.5e-4  # ~3.4e-4 rad/s: 1 deg of yaw a minute
    assert rms_combined < rms_alone / 30
    assert np.mean((m / s) ** 2) <= 1.0
    # A real phone's prior is loose: the still mean keeps its say.
    m_phone, _ = combine_bias_priors(mean, sigma, IPHONE.corrected_gyro_bias_sigma)
    assert np.sqrt(np.mean((m_phone - mean) ** 2)) < 0.15 * rms_alone  # ~10 % shrunk
