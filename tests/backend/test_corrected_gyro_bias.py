"""The gyro-bias prior of a rate the device already corrects (CoreMotion's rotationRate).

A still start's mean gyro measures, of such a rate, only the mean of its white noise; with
the zero prior the simulator's corrected rate stands for, the start's bias is consistent
(its stated sigma covers its error) and far closer to the truth (zero). With the simulator's
``gyro_residual`` that rate keeps the residual measured on a real phone, which a still
start's mean does measure (the last two tests).
"""

from dataclasses import replace

import numpy as np
import pytest

from iloco.backend.imu_params import (
    IPHONE,
    SIM_PHONE,
    SIM_PHONE_RESIDUAL,
    gauss_markov_node_sigma,
)
from iloco.backend.replay import noisy_relative_poses, replay
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose
from iloco.odometry.imu import combine_bias_priors, still_gyro_mean
from iloco.sim.imu import (
    COREMOTION_RESIDUAL,
    coremotion_rate_residual,
    synthesize_imu,
    to_imu_samples,
)
from iloco.sim.motion import make_motion


def test_combination_is_the_information_weighted_mean():
    mean, sigma = np.array([3e-4, -1e-4, 0.0]), np.array([6e-4, 6e-4, 6e-4])
    m, s = combine_bias_priors(mean, sigma, 6e-4)
    np.testing.assert_allclose(m, mean / 2)  # equal information: halfway
    np.testing.assert_allclose(s, sigma / np.sqrt(2))
    m_loose, s_loose = combine_bias_priors(mean, sigma, 10.0)  # no prior to speak of
    np.testing.assert_allclose(m_loose, mean, rtol=1e-6)
    np.testing.assert_allclose(s_loose, sigma, rtol=1e-6)


def test_still_mean_and_its_standard_error():
    """400 samples of SD 2e-3 about a bias: the mean's standard error is 1e-4; Slam's still
    start states twice that, and never less than its floor."""
    rng = np.random.default_rng(5)
    bias = np.array([1e-3, -2e-3, 5e-4])
    gyro = bias + rng.normal(0.0, 2e-3, (400, 3))
    mean, sigma = still_gyro_mean(gyro)
    np.testing.assert_allclose(sigma, 1e-4, rtol=0.1)
    assert np.all(np.abs(mean - bias) < 4 * sigma)
    _, doubled = still_gyro_mean(gyro, factor=2.0)
    np.testing.assert_allclose(doubled, 2 * sigma)
    _, floored = still_gyro_mean(gyro, factor=2.0, floor=1e-3)
    np.testing.assert_allclose(floored, 1e-3)
    with pytest.raises(ValueError):
        still_gyro_mean(np.zeros((5, 2)))


def test_still_start_on_a_corrected_rate_is_consistent_and_closer():
    """Monte Carlo: 1 s at 100 Hz of the simulator's corrected gyro (white noise, no bias).
    The window's mean alone (Slam's still start: 2 standard errors) is off by its standard
    error; combined with SIM_PHONE's zero prior the error is 30x smaller and within the
    stated sigma (normalised squared error <= 1 on average, chi-square of 1 dof)."""
    rng = np.random.default_rng(3)
    rate, n, trials = 100.0, 100, 2000
    per_sample = SIM_PHONE.gyro_noise * np.sqrt(rate)
    gyro = rng.normal(0.0, per_sample, (trials, n, 3))
    mean, sigma = np.array([still_gyro_mean(g, factor=2.0) for g in gyro]).transpose(1, 0, 2)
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


def _ar1_precision(sigma: float, a: float, n: int) -> np.ndarray:
    """The inverse covariance of n samples of a stationary AR(1) process."""
    idx = np.arange(n)
    return np.linalg.inv(sigma**2 * a ** np.abs(idx[:, None] - idx[None, :]))


def test_walk_plus_node_priors_is_the_gauss_markov_process():
    """A chain of between factors of the process's walk variance, each node after the first
    given ``gauss_markov_node_sigma`` (the first: ``sigma sqrt(1 + a)``, what is left of the
    stationary prior once the first transition is split), has the process's own precision,
    but for the newest node, which is left looser (never tighter)."""
    sigma, tau, dt, n = 1.3e-3, 1.0, 0.4, 8
    a = np.exp(-dt / tau)
    walk_var = sigma**2 * (1 - a * a) / a
    node = gauss_markov_node_sigma(sigma, tau, dt)
    chain = np.zeros((n, n))
    chain[0, 0] = 1.0 / (sigma**2 * (1 + a))
    for k in range(1, n):
        chain[k - 1 : k + 1, k - 1 : k + 1] += np.array([[1, -1], [-1, 1]]) / walk_var
        chain[k, k] += 1.0 / node**2
    exact = _ar1_precision(sigma, a, n)
    tol = 1e-9 * exact.max()
    np.testing.assert_allclose(chain[:-1, :-1], exact[:-1, :-1], atol=tol)
    np.testing.assert_allclose(chain[-1, :-1], exact[-1, :-1], atol=tol)
    assert chain[-1, -1] < exact[-1, -1]
    # Over short spans the walk is the density sigma * sqrt(2 / tau) that the params carry
    # for the simulator's Gauss-Markov part.
    gm, short = COREMOTION_RESIDUAL.corrected_rate_sigma, 0.05
    a_short = np.exp(-short / tau)
    assert np.sqrt(gm**2 * (1 - a_short**2) / a_short / short) == pytest.approx(
        SIM_PHONE_RESIDUAL.corrected_gyro_bias_walk, rel=0.05
    )
    # Far apart, nodes are independent draws of the process: the prior is its sigma.
    assert gauss_markov_node_sigma(sigma, tau, 50.0) == pytest.approx(sigma)
    with pytest.raises(ValueError):
        gauss_markov_node_sigma(sigma, tau, 0.0)


def test_node_priors_reach_gravity_removed_input_with_a_correlation_time_only():
    assert SIM_PHONE_RESIDUAL.gyro_bias_node_sigma(0.4, gravity_removed=True) == pytest.approx(
        gauss_markov_node_sigma(SIM_PHONE_RESIDUAL.corrected_gyro_bias_sigma, 1.0, 0.4)
    )
    assert SIM_PHONE_RESIDUAL.gyro_bias_node_sigma(0.4, gravity_removed=False) is None
    assert SIM_PHONE.gyro_bias_node_sigma(0.4, gravity_removed=True) is None
    # A real phone's corrected rate keeps the residual measured on one: the same process.
    assert IPHONE.gyro_bias_node_sigma(0.4, gravity_removed=True) == pytest.approx(
        gauss_markov_node_sigma(IPHONE.corrected_gyro_bias_sigma, 1.0, 0.4)
    )
    assert IPHONE.gyro_figures(gravity_removed=True)[1] == SIM_PHONE_RESIDUAL.gyro_figures(True)[1]


@pytest.mark.parametrize("seed", [0, 1])
def test_gauss_markov_bias_follows_coremotions_residual_closer_than_a_walk(seed: int):
    """30 s of the simulator's room loop with CoreMotion's residual in the corrected rate,
    relative poses at 2.5 Hz with independent noise (0.1 deg, 3 mm, a VO's): with the node
    priors the smoother's gyro bias follows the residual (its mean over each keyframe
    interval) at least 25 % closer than with the walk alone (measured: 1.0-1.2 against
    1.7-1.9 mrad/s rms over 4 seeds of 40 s), and stays within 2 sigma of zero where the walk
    wanders to 3.5-5 sigma."""
    duration, every = 30.0, 40
    motion = make_motion("room-loop", duration=duration, seed=seed)
    rec = synthesize_imu(
        motion, 0.0, duration, rate=100.0, seed=seed, noise_model=COREMOTION_RESIDUAL
    )
    T_wd = np.tile(np.eye(4), (len(rec.knots), 1, 1))
    T_wd[:, :3, :3], T_wd[:, :3, 3] = rec.R_world_from_dev, rec.p_world_dev
    T_dev_from_cam = invert_pose(motion.T_cam_from_dev)
    kf = np.arange(0, len(rec) + 1, every)
    sr, st = np.deg2rad(0.1), 0.003
    relatives = list(noisy_relative_poses((T_wd @ T_dev_from_cam)[kf], sr, st, "relative", seed))
    samples = to_imu_samples(rec, "app")
    # B(k) holds over the interval from keyframe k (the last keyframe's: the one before).
    starts = np.minimum(kf, kf[-2])
    truth = np.array([rec.rotation_rate_residual[a : a + every].mean(axis=0) for a in starts])
    sigma = SIM_PHONE_RESIDUAL.corrected_gyro_bias_sigma
    errors, largest = {}, {}
    for name, params in (
        ("gauss-markov", SIM_PHONE_RESIDUAL),
        ("walk", replace(SIM_PHONE_RESIDUAL, corrected_gyro_tau=None)),
    ):
        sm = VisualInertialSmoother(params, gravity_removed=True, T_dev_from_cam=T_dev_from_cam)
        states = [sm.initialise(rec.knots[0], T_wd[0], rec.v_world_dev[0], sigma_bias_gyro=sigma)]
        states += replay(sm, samples, rec.knots[kf], relatives, pose_covariance(sr, st)).states
        bias = np.stack([s.bias_gyro for s in states])
        errors[name] = np.sqrt(np.mean((bias - truth) ** 2))
        largest[name] = np.abs(bias).max()
    assert errors["gauss-markov"] < 0.75 * errors["walk"]
    assert largest["gauss-markov"] < 2.0 * sigma < largest["walk"]
