"""`iloco info` tells what a recording holds, as a table and as JSON."""

import json

from test_session_file import write_session  # a sibling test module
from typer.testing import CliRunner

from iloco.cli import app
from iloco.recording.info import summarise_session

runner = CliRunner()


def test_info_counts_rates_and_resolutions(tmp_path):
    path = tmp_path / "s.mcap"
    write_session(path, frames=30, fps=10.0)
    summary = summarise_session(path)
    assert summary["duration_s"] == 2.99 and not summary["truncated"]
    depth = summary["streams"]["depth"]
    assert depth["count"] == 30 and abs(depth["rate_hz"] - 10.0) < 1e-6
    assert depth["resolution"] == [160, 90] and depth["encoding"] == "32FC1"
    assert summary["streams"]["colour (H.264)"]["resolution"] == [320, 180]
    assert (
        summary["streams"]["IMU raw"]["count"] == 300 and summary["streams"]["IMU raw"]["gaps"] == 0
    )
    assert summary["reference_trajectory"] is True
    result = runner.invoke(app, ["info", str(path), "--json"])
    assert result.exit_code == 0 and json.loads(result.output)["streams"]["depth"]["count"] == 30
    table = runner.invoke(app, ["info", str(tmp_path)], terminal_width=140)
    assert table.exit_code == 0 and "reference trajectory: yes" in table.output


def test_info_reports_a_cut_file_and_a_gap(tmp_path):
    path = tmp_path / "s.mcap"
    write_session(path, frames=30)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    summary = summarise_session(cut)
    assert summary["truncated"] and summary["streams"]["IMU raw"]["count"] < 300
    result = runner.invoke(app, ["info", str(cut)], terminal_width=140)
    assert result.exit_code == 0 and "cut off" in result.output


def test_info_on_garbage_is_a_clear_error(tmp_path):
    (tmp_path / "x.mcap").write_bytes(b"garbage")
    result = runner.invoke(app, ["info", str(tmp_path / "x.mcap")])
    assert result.exit_code == 2 and "not an MCAP file" in result.output
