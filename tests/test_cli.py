"""The command line: every command has help with examples; eval and demo do their job."""

import json
import subprocess
import sys

import numpy as np
import pytest
from synthetic_trajectories import drifting_odometry, walk_loop
from typer.testing import CliRunner

from iloco.cli import app
from iloco.trajectory_io import write_kitti, write_tum

runner = CliRunner()
COMMANDS = ["eval", "info", "convert", "simulate", "run", "compare", "serve", "demo"]


def test_top_level_help_lists_every_command():
    out = subprocess.run(
        [sys.executable, "-m", "iloco", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for name in COMMANDS:
        assert name in out


@pytest.mark.parametrize("name", [*COMMANDS, "phone replay"])
def test_every_command_has_help_with_examples(name):
    result = runner.invoke(app, [*name.split(), "--help"], terminal_width=120)
    assert result.exit_code == 0
    assert "Examples" in result.output and f"iloco {name}" in result.output


def test_eval_prints_tables_and_writes_json_and_plot(tmp_path):
    truth = walk_loop(duration=30.0)
    est = drifting_odometry(truth, seed=1)
    write_tum(tmp_path / "ref.tum", truth)
    write_tum(tmp_path / "est.tum", est)
    result = runner.invoke(
        app,
        [
            "eval",
            str(tmp_path / "ref.tum"),
            str(tmp_path / "est.tum"),
            "--align",
            "sim3",
            "--json",
            str(tmp_path / "m.json"),
            "--plot",
            str(tmp_path / "p.png"),
        ],
        terminal_width=150,
    )
    assert result.exit_code == 0, result.output
    assert "ATE (m)" in result.output and "error over time" in result.output
    metrics = json.loads((tmp_path / "m.json").read_text())
    assert metrics["align"] == "sim3" and metrics["matched"] == len(truth)
    assert 0 < metrics["ate"]["rmse"] < 0.1
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_eval_reads_kitti_against_tum(tmp_path):
    truth = walk_loop(duration=5.0, rate=10.0)
    truth = type(truth)(np.arange(len(truth), dtype=float), truth.poses)  # KITTI: index times
    write_tum(tmp_path / "ref.tum", truth)
    write_kitti(tmp_path / "est.txt", truth)
    result = runner.invoke(
        app,
        [
            "eval",
            str(tmp_path / "ref.tum"),
            str(tmp_path / "est.txt"),
            "--json",
            str(tmp_path / "m.json"),
            "--rpe-unit",
            "frames",
        ],
    )
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "m.json").read_text())["ate"]["max"] < 1e-6


def test_eval_reports_a_bad_file_with_its_line_and_exits_nonzero(tmp_path):
    (tmp_path / "ref.tum").write_text("0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n2 0 0")
    write_tum(tmp_path / "est.tum", walk_loop(duration=2.0))
    result = runner.invoke(app, ["eval", str(tmp_path / "ref.tum"), str(tmp_path / "est.tum")])
    assert result.exit_code == 2
    assert "ref.tum:3" in result.output and "truncated" in result.output


def test_eval_refuses_an_unknown_alignment(tmp_path):
    write_tum(tmp_path / "a.tum", walk_loop(duration=2.0))
    result = runner.invoke(
        app, ["eval", str(tmp_path / "a.tum"), str(tmp_path / "a.tum"), "--align", "affine"]
    )
    assert result.exit_code == 2 and "se3, sim3, none" in result.output


def test_demo_runs_the_live_phone_path_and_scores_it(tmp_path, monkeypatch):
    """`iloco demo`, shortened: render (into an empty cache), stream live, SLAM, score."""
    monkeypatch.setenv("ILOCO_CACHE_DIR", str(tmp_path / "cache"))
    out = tmp_path / "demo"
    result = runner.invoke(app, ["demo", "--out", str(out), "--duration", "6"], terminal_width=150)
    assert result.exit_code == 0, result.output
    text = " ".join(result.output.split())
    assert "loopback TCP" in text and "live fused SLAM" in text  # it says plainly what it does
    # Every picture and IMU sample the emulator sent reached the server's recording.
    assert "sent 180 pictures and 600 IMU samples; the server recorded 180 and 600" in text
    assert "all 600 IMU samples" in text  # the SLAM saw every IMU sample (frames may drop)
    assert "tracking ok" in text  # the live status, as plain lines (not a terminal)
    (folder,) = (out / "sessions").glob("session-*")
    assert (folder / "session.mcap").exists() and (folder / "trajectory.tum").exists()
    metrics = json.loads((folder / "metrics.json").read_text())
    assert metrics["matched"] >= 40
    assert metrics["ate"]["rmse"] < 0.05  # 6 s in a textured room
    assert "outputs in" in text and "ATE RMSE" in text  # where they are, and the accuracy
    assert "report:" + str(folder / "report.html") in "".join(text.split())  # (wrapped)
    assert (folder / "report.html").exists()
