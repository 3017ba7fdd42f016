"""``iloco compare``: imu, vo and fused on one simulated session, and the Figure-6 table."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from iloco.cli import app
from iloco.eval import evaluate
from iloco.eval.drift import DEFAULT_TIMES
from iloco.recording import SessionReader
from iloco.run import up_axis
from iloco.trajectory_io import read_tum

runner = CliRunner()

#: A small, short session: 10.6 s (so the 10 s row exists), 15 fps, quarter-size pictures.
SESSION = dict(duration=10.6, fps=15.0, colour_size=(320, 180), depth_size=(160, 90))


@pytest.fixture(scope="module")
def compared(simulated, tmp_path_factory):
    path = simulated("room-loop", **SESSION)
    out = tmp_path_factory.mktemp("compare")
    result = runner.invoke(app, ["compare", str(path), "--out", str(out)], terminal_width=150)
    assert result.exit_code == 0, result.output
    return path, out, result.output


def test_compare_writes_every_file(compared):
    _, out, output = compared
    for mode in ("imu", "vo", "fused"):
        for name in ("trajectory.tum", "reference.tum", "metrics.json", "run.json"):
            assert (out / mode / name).exists(), f"{mode}/{name}"
    png = (out / "trajectories.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000
    markdown = (out / "figure6.md").read_text()
    for mode in ("imu", "vo", "fused"):
        assert f"### {mode}" in markdown
        assert f"Figure 6, {mode}" in output
    assert "ATE RMSE" in output


def test_figure6_has_one_row_per_time_with_one_run(compared):
    _, out, _ = compared
    figure6 = json.loads((out / "figure6.json").read_text())
    assert figure6["times"] == list(DEFAULT_TIMES)
    assert set(figure6["modes"]) == {"imu", "vo", "fused"}
    for mode, table in figure6["modes"].items():
        assert table["runs"] == [mode] and table["align_seconds"] == 2.0
        rows = table["rows"]
        assert [r["time"] for r in rows] == list(DEFAULT_TIMES)
        # 10 s is within the 10.6 s session, 20..60 s are past its end.
        assert rows[0]["runs"] == 1 and rows[0]["translation_sd"] == 0.0
        assert rows[0]["translation_mean"] >= 0 and rows[0]["yaw_sd_deg"] == 0.0
        for row in rows[1:]:
            assert row["runs"] == 0 and row["translation_mean"] is None
    markdown = (out / "figure6.md").read_text()
    assert markdown.count("| 10 | 1 | ") == 3
    assert markdown.count("| 60 | 0 | | |") == 3


def test_compare_json_matches_evaluate_and_imu_drifts_most(compared):
    path, out, _ = compared
    summary = json.loads((out / "compare.json").read_text())
    up = up_axis(SessionReader(path).metadata)
    assert summary["up"] == list(up)
    for mode in ("imu", "vo", "fused"):
        s = summary["modes"][mode]
        ev = evaluate(
            read_tum(out / mode / "reference.tum"), read_tum(out / mode / "trajectory.tum"), up=up
        )
        expected = float(np.sqrt(np.mean(ev.ate_translation**2)))
        assert s["ate_rmse_m"] == pytest.approx(expected, rel=1e-3, abs=1e-5)
        assert sum(s["tracking_states"].values()) > 0
    figure6 = json.loads((out / "figure6.json").read_text())["modes"]
    at10 = {mode: figure6[mode]["rows"][0]["translation_mean"] for mode in figure6}
    assert at10["imu"] > at10["vo"]
    assert summary["modes"]["imu"]["ate_rmse_m"] > summary["modes"]["vo"]["ate_rmse_m"]


def test_compare_rejects_unknown_mode(tmp_path):
    result = runner.invoke(
        app, ["compare", "sim:room-loop", "--modes", "imu,warp", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2
    assert "--modes" in result.output


@pytest.fixture(scope="module")
def compared_runs(simulated, tmp_path_factory):
    """Two runs (seeds 0 and 1 of one session), imu and vo: one Figure-6 table over both."""
    paths = [simulated("room-loop", **SESSION), simulated("room-loop", seed=1, **SESSION)]
    out = tmp_path_factory.mktemp("compare-runs")
    args = ["compare", *map(str, paths), "--modes", "imu,vo", "--out", str(out)]
    result = runner.invoke(app, args, terminal_width=150)
    assert result.exit_code == 0, result.output
    return paths, out, result.output


def test_figure6_over_runs_is_the_mean_and_sd_of_each_runs_row(compared_runs):
    paths, out, output = compared_runs
    names = [f"{k + 1}-{p.stem}" for k, p in enumerate(paths)]
    figure6 = json.loads((out / "figure6.json").read_text())
    per_run = [json.loads((out / n / "figure6.json").read_text())["modes"] for n in names]
    for mode in ("imu", "vo"):
        table = figure6["modes"][mode]
        assert table["runs"] == names
        row = table["rows"][0]  # 10 s
        values = [r[mode]["rows"][0] for r in per_run]
        trans = [v["translation_mean"] for v in values]
        yaw = [v["yaw_mean_deg"] for v in values]
        assert row["runs"] == 2
        assert row["translation_mean"] == pytest.approx(np.mean(trans), rel=1e-12)
        assert row["translation_sd"] == pytest.approx(np.std(trans, ddof=1), rel=1e-12)
        assert row["yaw_mean_deg"] == pytest.approx(np.mean(yaw), rel=1e-12)
        assert row["yaw_sd_deg"] == pytest.approx(np.std(yaw, ddof=1), rel=1e-12)
        assert row["translation_sd"] > 0  # two seeds do not drift alike
        assert all(r["runs"] == 0 for r in table["rows"][1:])
    order = figure6["order"]
    assert order[0]["time"] == 10.0 and order[0]["translation"] == ["vo", "imu"]
    assert order[1]["translation"] == [] and order[1]["yaw"] == []
    assert "| 10 | vo < imu |" in (out / "figure6.md").read_text()
    summary = json.loads((out / "compare.json").read_text())
    for mode in ("imu", "vo"):
        runs = [summary["runs"][n]["modes"][mode]["ate_rmse_m"] for n in names]
        assert summary["ate_rmse_m"][mode]["mean"] == pytest.approx(np.mean(runs))
        assert summary["ate_rmse_m"][mode]["runs"] == dict(zip(names, runs, strict=True))
    assert "Figure 6, vo over 2 runs" in output


def test_compare_seeds_only_for_simulated_sources(simulated, tmp_path):
    path = simulated("room-loop", **SESSION)
    result = runner.invoke(app, ["compare", str(path), "--seeds", "0,1", "--out", str(tmp_path)])
    assert result.exit_code == 2
    assert "--seeds is for simulated sources" in result.output
    result = runner.invoke(
        app, ["compare", "sim:room-loop", "--seeds", "0,x", "--out", str(tmp_path)]
    )
    assert result.exit_code == 2 and "integers" in result.output


def test_report_of_a_several_run_comparison_names_a_run_folder(compared_runs):
    from iloco.report import NotARunFolder, load_folder

    paths, out, _ = compared_runs
    with pytest.raises(NotARunFolder, match="several runs") as err:
        load_folder(out)
    assert str(out / f"1-{paths[0].stem}") in str(err.value)
    assert load_folder(out / f"1-{paths[0].stem}").kind == "compare"


def test_compare_seeds_runs_each_seed_of_a_simulated_source(tmp_path):
    """`--seeds` simulates the scenario once per seed (into the cache) and names each run's
    folder after its seed; different seeds draw different noise, so the runs differ."""
    out = tmp_path / "seeds"
    args = ["compare", "sim:room-loop", "-o", "duration=2.5", "-o", "fps=10"]
    args += ["--seeds", "3,4", "--modes", "imu", "--out", str(out)]
    result = runner.invoke(app, args, terminal_width=150)
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "compare.json").read_text())
    assert list(summary["runs"]) == ["room-loop-seed3", "room-loop-seed4"]
    ate = summary["ate_rmse_m"]["imu"]["runs"]
    assert ate["room-loop-seed3"] != ate["room-loop-seed4"]
    for name in ate:
        assert (out / name / "imu" / "trajectory.tum").exists()


def _table(translation: list[float], yaw: list[float], times=(10.0, 20.0, 30.0)):
    from iloco.eval.drift import DriftRow, DriftTable

    rows = [DriftRow(t, 1, x, 0.0, y, 0.0) for t, x, y in zip(times, translation, yaw, strict=True)]
    return DriftTable(rows, 2.0, ["run"])


def test_figure6_clauses_hold_where_the_order_and_ratios_say_so():
    from iloco.compare import figure6_clauses

    tables = {
        "imu": _table([0.3, 0.6, 0.9], [0.1, 0.2, 0.3]),
        "vo": _table([0.02, 0.04, 0.06], [0.5, 0.9, 1.2]),
        "fused": _table([0.01, 0.02, 0.03], [0.2, 0.1, 0.2]),  # yaw not lowest at 10 s only
    }
    ate = {"vo": {"s0": 0.10, "s1": 0.20}, "fused": {"s0": 0.05, "s1": 0.12}}
    clauses = {c["clause"].split(":")[0]: c for c in figure6_clauses(tables, ate)}
    assert clauses["translation"]["holds"] and clauses["yaw"]["holds"]
    assert clauses["ATE"]["holds"]
    # The mean of the runs' ratios (0.5 and 0.6), not the ratio of the means (0.57).
    assert clauses["ATE"]["mean_ratio"] == pytest.approx(0.55)
    assert clauses["ATE"]["ratios"] == pytest.approx({"s0": 0.5, "s1": 0.6})


def test_figure6_clauses_say_where_they_fail():
    from iloco.compare import figure6_clauses

    tables = {
        "imu": _table([0.3, 0.6, 0.01], [0.1, 0.05, 0.3]),  # lowest at 30 s, yaw lowest at 20 s
        "vo": _table([0.02, 0.04, 0.06], [0.5, 0.9, 1.2]),
        "fused": _table([0.01, 0.02, 0.03], [0.2, 0.1, 0.2]),
    }
    ate = {"vo": {"s0": 0.10, "s1": 0.10}, "fused": {"s0": 0.04, "s1": 0.09}}
    clauses = {c["clause"].split(":")[0]: c for c in figure6_clauses(tables, ate)}
    assert not clauses["translation"]["holds"]
    assert clauses["translation"]["detail"] == "not at 30 s"
    assert not clauses["yaw"]["holds"] and clauses["yaw"]["detail"] == "not at 20 s"
    # The mean (0.65x) and one run (0.9x) are both too high.
    assert not clauses["ATE"]["holds"]
    assert clauses["ATE"]["detail"] == "mean 0.65x, highest 0.90x (s1)"


def test_compare_states_which_figure6_clauses_hold(compared):
    _, out, output = compared
    summary = json.loads((out / "compare.json").read_text())
    clauses = summary["figure6_clauses"]
    assert [c["clause"].split(":")[0] for c in clauses] == ["translation", "yaw", "ATE"]
    ate = {m: summary["modes"][m]["ate_rmse_m"] for m in ("vo", "fused")}
    assert clauses[2]["mean_ratio"] == pytest.approx(ate["fused"] / ate["vo"])  # one run
    assert "### the Figure-6 clauses" in (out / "figure6.md").read_text()
    assert json.loads((out / "figure6.json").read_text())["clauses"] == clauses
    for c in clauses:
        assert c["clause"] in output
