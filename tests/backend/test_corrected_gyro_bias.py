"""The gyro-bias prior of a rate the device already corrects (CoreMotion's rotationRate).

A still start's mean gyro measures, of such a rate, only the mean of its white noise; with
the zero prior the simulator's corrected rate stands for, the start's bias is consistent
(its stated sigma covers its error) and far closer to the truth (zero). With the simulator's
``gyro_residual`` that rate keeps the residual measured on a real phone, which a still
start's mean does measure (the last two tests).
"""

import numpy as np

from iloco.backend.imu_params import IPHONE, SIM_PHONE, SIM_PHONE_RESIDUAL
from iloco.odometry.imu import combine_bias_priors
from iloco.sim.imu import COREMOTION_RESIDUAL, coremotion_rate_residual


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


def test_still_start_on_a_corrected_rate_measures_its_residual():
    """Monte Carlo: 1 s at 100 Hz of the simulator's corrected gyro with ``gyro_residual``:
    white noise plus CoreMotion's residual (offset + Gauss-Markov, ~1.1e-3 rad/s rms over
    the window). The window's mean (Slam's still start: 2 standard errors) finds the
    residual to its white noise's standard error, 3x better than assuming zero;
    SIM_PHONE_RESIDUAL's prior, the residual's own sigma, keeps it within 10 % and
    consistent (normalised squared error <= 1 on average)."""
    nm = COREMOTION_RESIDUAL
    rng = np.random.default_rng(3)
    rate, n, trials = 100.0, 100, 2000
    dt = np.full(n, 1.0 / rate)
    residual = np.array(
        [
            coremotion_rate_residual(
                dt, nm.corrected_rate_offset, nm.corrected_rate_sigma, nm.corrected_rate_tau, rng
            )
            for _ in range(trials)
        ]
    )
    gyro = residual + rng.normal(0.0, SIM_PHONE_RESIDUAL.gyro_noise * np.sqrt(rate), (trials, n, 3))
    truth = residual.mean(axis=1)
    mean = gyro.mean(axis=1)
    sigma = 2.0 * gyro.std(axis=1) / np.sqrt(n)
    m, s = combine_bias_priors(mean, sigma, SIM_PHONE_RESIDUAL.corrected_gyro_bias_sigma)
    rms_zero = np.sqrt(np.mean(truth**2))
    rms_alone = np.sqrt(np.mean((mean - truth) ** 2))
    rms_combined = np.sqrt(np.mean((m - truth) ** 2))
    assert rms_zero > 8e-4  # the residual is there (the old model: zero)
    assert rms_alone < rms_zero / 2.5  # ~3.4e-4 rad/s, the white noise's mean
    assert rms_combined < 1.1 * rms_alone
    assert np.mean(((m - truth) / s) ** 2) <= 1.0
    # A real phone's prior is looser still: the still mean keeps its say.
    m_phone, _ = combine_bias_priors(mean, sigma, IPHONE.corrected_gyro_bias_sigma)
    assert np.sqrt(np.mean((m_phone - mean) ** 2)) < 0.15 * rms_zero  # ~10 % shrunk


def test_corrected_rate_figures_reach_the_preintegration_of_gravity_removed_input_only():
    """SIM_PHONE_RESIDUAL's corrected-rate noise/walk cover CoreMotion's residual (a 1 s
    Gauss-Markov process: over a keyframe interval it moves like a walk of
    sigma * sqrt(2 / tau)); the raw gyro keeps the part's own figures."""
    nm = COREMOTION_RESIDUAL
    noise, walk = SIM_PHONE_RESIDUAL.gyro_figures(gravity_removed=True)
    assert (noise, walk) != (SIM_PHONE_RESIDUAL.gyro_noise, SIM_PHONE_RESIDUAL.gyro_bias_walk)
    equivalent_walk = nm.corrected_rate_sigma * np.sqrt(2.0 / nm.corrected_rate_tau)
    assert walk >= 0.9 * equivalent_walk or noise >= 0.9 * equivalent_walk
    app = SIM_PHONE_RESIDUAL.preintegration(gravity_removed=True)
    np.testing.assert_allclose(np.diag(app.getGyroscopeCovariance()), noise**2)
    np.testing.assert_allclose(np.diag(app.getBiasOmegaCovariance()), walk**2)
    p = SIM_PHONE_RESIDUAL
    raw = p.preintegration(gravity_removed=False)
    np.testing.assert_allclose(np.diag(raw.getGyroscopeCovariance()), p.gyro_noise**2)
    np.testing.assert_allclose(np.diag(raw.getBiasOmegaCovariance()), p.gyro_bias_walk**2)
