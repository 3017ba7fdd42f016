"""``iloco run --mode fused`` on real data: a Stray Scanner session (LiDAR depth, iPhone IMU)."""

import json

from typer.testing import CliRunner

from iloco.cli import app
from iloco.run import run_source
from iloco.sources.registry import open_source
from iloco.trajectory_io import read_tum

runner = CliRunner()


def test_fused_icp_and_imu_on_real_stray_data(shared_data, tmp_path):
    """A moving start, no colour: ICP + IMU. ICP alone scores 6.35 cm against ARKit; fused
    measured 5.31 cm (time offset -2.9 ms: Stray stamps at capture)."""
    src = open_source(shared_data("iphone-stray-16s"))
    result = run_source(src, "fused", tmp_path)
    fused = result.summary["fused"]
    assert fused["init"]["start"] == "moving"
    assert abs(fused["time_offset_applied_s"]) < 0.01
    assert "gravity-aligned" in fused["world_frame"]
    ate = result.evaluation.as_dict()["ate"]["rmse"]
    assert ate < 0.053  # measured 4.98 cm (keyframes at 10 Hz); ICP alone gets 6.35
    for name in ("trajectory.tum", "trajectory_online.tum", "timings.json", "config.yaml"):
        assert (tmp_path / name).exists(), name
    online = read_tum(tmp_path / "trajectory_online.tum")
    assert len(online) >= 0.9 * len(result.trajectory)
    timings = json.loads((tmp_path / "timings.json").read_text())
    assert {"front_end_ms", "smoother_ms", "total_ms"} <= set(timings["stages_ms"])
    assert len(timings["per_frame"]) == result.summary["events"]["frames"]


def test_run_defaults_to_fused_and_config_dump():
    help_text = runner.invoke(app, ["run", "--help"], terminal_width=150).output
    assert "fused" in help_text
    result = runner.invoke(app, ["config", "dump"])
    assert result.exit_code == 0
    assert "keyframe_interval_s" in result.output and "time_offset" in result.output


def test_vo_mode_turns_speed_checks_off_for_invented_frame_times() -> None:
    """A folder of numbered images gets nominal stamps (i / 30 s): ``iloco run --mode vo``
    and the Slam's front end must not judge its wide steps by them (Kinect: 21 m/s)."""
    from iloco.run import make_front_end

    nominal = make_front_end("vo", {"timing": "nominal"})
    assert nominal.config.max_speed is None and nominal.config.max_angular_rate is None
    captured = make_front_end("vo", {"timing": "capture"})
    assert captured.config.max_speed is not None and captured.config.max_angular_rate is not None


def test_a_run_records_the_source_it_read_however_it_was_started(simulated, tmp_path):
    """``iloco compare`` and code call run_source without the CLI's bookkeeping: the
    config.yaml still names the source that ran (and its options), not the config's."""
    from iloco.config import SlamConfig, SourceConfig, load_config

    path = simulated("room-loop", duration=3.0, fps=15.0, colour_size=(320, 180))
    src = open_source(path)
    assert src.opened_as == (str(path), {})
    stale = SlamConfig(source=SourceConfig(spec="sim:elsewhere", options={"seed": 7}))
    run_source(src, "imu", tmp_path, config=stale)
    recorded = load_config(tmp_path / "config.yaml").source
    assert recorded.spec == str(path) and recorded.options == {}
