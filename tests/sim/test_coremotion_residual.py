"""CoreMotion's bias-corrected rotationRate keeps a residual error, as a real iPhone's does:
the simulator's ``gyro_residual`` option (on by default; off: the bias removed exactly).

Figures (iloco.sim.imu's docstring): measured on the ios_logger recording against ARKit, a
constant of ~5e-4 rad/s and a Gauss-Markov part of ~1.2e-3 rad/s with ~1 s correlation per
axis; integrating rotationRate alone for 10 s is ~0.8 deg off there (0.6 deg in the model),
where white noise alone (the simulator's old model) gives ~0.1 deg.
"""

import numpy as np
import pytest

from iloco.backend.imu_params import SIM_PHONE, SIM_PHONE_RESIDUAL
from iloco.geometry import rotation_angle
from iloco.sim.imu import (
    COREMOTION_RESIDUAL,
    coremotion_rate_residual,
    integrate_imu,
    synthesize_imu,
)
from iloco.sim.motion import make_motion


def _autocorr(x: np.ndarray, lag: int) -> float:
    x = x - x.mean(axis=0)
    return float(np.sum(x[:-lag] * x[lag:]) / np.sum(x * x))


def test_gauss_markov_part_has_its_sigma_and_correlation_time():
    rng = np.random.default_rng(0)
    dt = np.full(200_000, 0.01)  # 2000 s: ~1000 correlation times per axis
    x = coremotion_rate_residual(dt, 0.0, 1.2e-3, 1.0, rng)
    assert np.std(x) == pytest.approx(1.2e-3, rel=0.05)
    assert _autocorr(x, 100) == pytest.approx(np.exp(-1.0), abs=0.05)  # lag = tau
    assert abs(_autocorr(x, 500)) < 0.05  # lag = 5 tau: e^-5 ~ 0.007


def test_offset_is_constant_with_its_sigma():
    dt = np.full(50, 0.01)
    offsets = np.array(
        [coremotion_rate_residual(dt, 5e-4, 0.0, 1.0, np.random.default_rng(s)) for s in range(400)]
    )
    assert np.ptp(offsets, axis=1).max() == 0.0  # one value per axis and draw
    assert np.std(offsets[:, 0, :]) == pytest.approx(5e-4, rel=0.1)


def test_uneven_intervals_keep_the_process_stationary():
    rng = np.random.default_rng(1)
    dt = rng.uniform(0.002, 0.05, 100_000)
    x = coremotion_rate_residual(dt, 0.0, 2e-3, 0.5, rng)
    assert np.std(x) == pytest.approx(2e-3, rel=0.05)
    with pytest.raises(ValueError):
        coremotion_rate_residual(dt, 0.0, 2e-3, 0.0, rng)


@pytest.fixture(scope="module")
def sessions():
    m = make_motion("room-loop", 62.0, seed=2)
    return [synthesize_imu(m, 0.0, 60.0, seed=s, noise_model=COREMOTION_RESIDUAL) for s in range(4)]


def test_rotation_rate_carries_the_stated_residual(sessions):
    nm = COREMOTION_RESIDUAL
    for rec in sessions:
        res = rec.rotation_rate - (rec.raw_gyro - rec.gyro_bias)
        np.testing.assert_allclose(res, rec.rotation_rate_residual, atol=1e-15)
    res = np.concatenate(
        [r.rotation_rate_residual - r.rotation_rate_residual.mean(0) for r in sessions]
    )
    # The Gauss-Markov part (each session's constant taken out; 60 s = 60 tau per axis).
    assert np.std(res) == pytest.approx(nm.corrected_rate_sigma, rel=0.15)
    lag1s = np.mean([_autocorr(r.rotation_rate_residual, 100) for r in sessions])
    assert 0.2 < lag1s < 0.55  # e^-1 = 0.37 at 1 s, as the real rate's 1 s means (0.1-0.4)


def test_integrated_rotation_rate_drifts_as_a_real_phone_not_as_white_noise(sessions):
    """Rotation error of rotationRate alone over 10 s windows: real 0.74-0.82 deg rms
    (ios_logger vs ARKit), the model ~0.6; the old white-noise-only model gave ~0.1 deg."""
    errs = []
    for rec in sessions:
        k = rec.knots
        for start in range(0, 5000, 500):  # 10 s windows, 5 s apart
            stop = start + 1000
            R, _, _ = integrate_imu(
                k[start : stop + 1],
                rec.rotation_rate[start:stop],
                rec.user_accel[start:stop],
                rec.R_world_from_dev[start],
                rec.p_world_dev[start],
                rec.v_world_dev[start],
                gravity_removed=True,
            )
            errs.append(rotation_angle(R[-1].T @ rec.R_world_from_dev[stop]))
    rms = np.rad2deg(np.sqrt(np.mean(np.square(errs))))
    assert 0.3 < rms < 1.2


def test_smoother_prior_is_what_the_simulator_draws():
    assert SIM_PHONE_RESIDUAL.corrected_gyro_bias_sigma == pytest.approx(
        COREMOTION_RESIDUAL.corrected_rate_bias_sigma, rel=0.02
    )
    assert SIM_PHONE.corrected_gyro_bias_sigma < 1e-4  # the default: an exact correction


def test_the_default_draws_no_residual_and_the_same_raw_samples():
    m = make_motion("room-loop", 12.0, seed=2)
    exact = synthesize_imu(m, 0.0, 10.0, seed=5)
    kept = synthesize_imu(m, 0.0, 10.0, seed=5, noise_model=COREMOTION_RESIDUAL)
    np.testing.assert_array_equal(exact.rotation_rate, exact.raw_gyro - exact.gyro_bias)
    np.testing.assert_array_equal(kept.raw_gyro, exact.raw_gyro)
    assert np.abs(kept.rotation_rate - exact.rotation_rate).max() > 1e-4


def test_a_session_with_the_residual_says_so_and_gets_its_imu_figures():
    from iloco.backend.imu_params import imu_params_for
    from iloco.sim.session import SimOptions
    from iloco.sources.sim import cache_key

    plain = SimOptions(duration=30.0, timing="app", gyro_residual=False)
    residual = SimOptions(duration=30.0, timing="app")
    assert residual.gyro_residual  # the realistic phone is the default
    assert cache_key(plain) != cache_key(residual)
    # Sessions cached before the option existed (all exact) keep their key.
    assert '"gyro_residual"' not in cache_key(plain)
    meta = {"source": "simulator", "coremotion_rate_residual": {"sigma_rad_s": 1.2e-3}}
    assert imu_params_for("auto", meta) is SIM_PHONE_RESIDUAL
    assert imu_params_for("auto", {"source": "simulator"}) is SIM_PHONE


def test_the_option_from_the_command_line_is_a_clear_yes_or_no():
    from iloco.sources.base import SourceError
    from iloco.sources.sim import open_simulated

    with pytest.raises(SourceError, match="gyro_residual must be true or false"):
        open_simulated("room-loop", duration=1.0, gyro_residual="maybe")


def test_simulate_and_info_say_which_gyro_model_a_session_used(tmp_path):
    from typer.testing import CliRunner

    from iloco.cli import app
    from iloco.recording import SessionReader

    runner = CliRunner()
    small = ["--duration", "0.5", "--size", "160x90", "--depth-size", "80x45"]
    for flag, model in (([], "coremotion-residual"), (["--exact-gyro"], "exact-correction")):
        out = tmp_path / f"{model}.mcap"
        result = runner.invoke(app, ["simulate", "room-loop", *small, *flag, "--out", str(out)])
        assert result.exit_code == 0, result.output
        meta = SessionReader(out).metadata
        assert meta["gyro_model"] == model
        assert ("coremotion_rate_residual" in meta) == (model == "coremotion-residual")
        info = runner.invoke(app, ["info", str(out)], terminal_width=200)
        assert f"gyro_model={model}" in info.output
