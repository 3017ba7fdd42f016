"""The one configuration tree: YAML reaches every part, a source adjusts it in one step, and a
run's config.yaml runs that run again to the byte, in every mode."""

import tempfile
from pathlib import Path

import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from iloco.cli import app
from iloco.config import SlamConfig, dump_config, for_source, load_config

runner = CliRunner()


def test_yaml_reaches_the_front_ends_nested_settings(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text(
        "vo:\n  orb:\n    n_features: 1500\n  gate_px: 25.0\n"
        "icp:\n  icp:\n    levels: 2\n    iterations: [4, 3]\n"
    )
    config = load_config(path)
    assert config.vo.orb.n_features == 1500 and config.vo.gate_px == 25.0
    assert config.icp.icp.levels == 2 and config.icp.icp.iterations == (4, 3)
    assert config.vo.match == SlamConfig().vo.match  # the rest stays as it was


@pytest.mark.parametrize(
    "text",
    ["vo:\n  orb:\n    n_feature: 10\n", "icp:\n  bogus: 1\n", "imu_odometry:\n  scheme: 3\n"],
)
def test_a_typo_anywhere_in_the_tree_is_an_error(tmp_path, text):
    path = tmp_path / "c.yaml"
    path.write_text(text)
    with pytest.raises((ValidationError, ValueError)):
        load_config(path)


def test_the_source_adjusts_the_tree_once_and_visibly():
    nominal = for_source(SlamConfig(), {"timing": "nominal", "source": "rgbd-folder"})
    assert nominal.vo.max_speed is None and nominal.vo.max_angular_rate is None
    assert nominal.smoother.imu == "iphone" and nominal.time_offset.dejitter == "off"
    app_stamps = for_source(SlamConfig(), {"timing": "send", "source": "simulator"})
    assert app_stamps.smoother.imu == "sim" and app_stamps.time_offset.dejitter == "on"
    assert app_stamps.imu_odometry.corrected_gyro_bias_sigma is not None
    # Idempotent: a run's config.yaml comes through the same step unchanged.
    assert for_source(app_stamps, {"timing": "send", "source": "simulator"}) == app_stamps
    assert load_config_text(dump_config(app_stamps)) == app_stamps


def load_config_text(text: str) -> SlamConfig:
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "c.yaml"
        path.write_text(text)
        return load_config(path)


@pytest.mark.parametrize("mode", ["fused", "vo", "icp", "imu"])
def test_a_runs_config_yaml_runs_it_again_to_the_byte(tmp_path, mode):
    """Seven simulated seconds with the app's stamps (the fused mode fuses from ~4 s on): the
    second run gets only the source and the first run's config.yaml, not its options."""
    first, again = tmp_path / "first", tmp_path / "again"
    args = ["run", "sim:room-loop", "--mode", mode, "-o", "duration=7", "-o", "timing=app"]
    result = runner.invoke(app, [*args, "--out", str(first)])
    assert result.exit_code == 0, result.output
    config = load_config(first / "config.yaml")
    assert config.mode == mode and config.source.spec == "sim:room-loop"
    assert config.source.options["duration"] == 7.0 and config.source.options["seed"] == 0
    result = runner.invoke(
        app, ["run", "sim:room-loop", "--config", str(first / "config.yaml"), "--out", str(again)]
    )
    assert result.exit_code == 0, result.output
    assert (again / "trajectory.tum").read_bytes() == (first / "trajectory.tum").read_bytes()
    assert (again / "config.yaml").read_text() == (first / "config.yaml").read_text()
    if mode == "fused":
        online = "trajectory_online.tum"
        assert (again / online).read_bytes() == (first / online).read_bytes()
