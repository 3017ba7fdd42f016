"""``iloco run --save-map`` / ``--load-map`` end to end on a short simulated session: the map
is written, a second run of the session finds itself in it and reports its poses in the
map's frame, and a corrupt map costs one line and nothing else."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from iloco.cli import app
from iloco.eval.associate import matched_pair
from iloco.maps import MAP_VERSION, read_map
from iloco.trajectory_io import read_tum

runner = CliRunner()
#: Long enough to fuse (a 4 s warm-up) and make keyframes after it, at CI's size and rate.
SESSION = dict(duration=9.0, timing="app", fps=15.0, colour_size=(480, 270), depth_size=(240, 135))


@pytest.fixture(scope="module")
def saved(simulated, tmp_path_factory):
    session = simulated("room-loop", **SESSION)
    folder = tmp_path_factory.mktemp("map")
    path = folder / "room.ilocomap"
    result = runner.invoke(
        app, ["run", str(session), "--out", str(folder / "first"), "--save-map", str(path)]
    )
    assert result.exit_code == 0, result.output
    return session, folder, path


def test_a_run_saves_its_keyframes_as_a_map(saved) -> None:
    _, folder, path = saved
    saved_map = read_map(path)
    run = json.loads((folder / "first" / "run.json").read_text())
    assert run["map"]["keyframes"] == len(saved_map.keyframes) >= 5
    with_features = [k for k in saved_map.keyframes if k.has_features]
    assert len(with_features) >= 2 and saved_map.sessions[0]["in_map_frame"]
    # The saved poses are the run's final ones (the keyframes' optimised poses).
    final = read_tum(folder / "first" / "trajectory.tum")
    kf = saved_map.keyframes[-1]
    nearest = np.argmin(np.abs(final.timestamps - kf.t))
    assert np.linalg.norm(final.poses[nearest, :3, 3] - kf.T_map_from_cam[:3, 3]) < 0.05
    assert saved_map.frame(0).depth is not None


def test_a_second_run_finds_itself_in_the_map_and_reports_its_poses_there(saved) -> None:
    """The same session again (its world would be its own first camera's, which here is the
    map's too): found, and its poses agree with the first run's to a centimetre."""
    session, folder, path = saved
    out = folder / "second"
    result = runner.invoke(app, ["run", str(session), "--out", str(out), "--load-map", str(path)])
    assert result.exit_code == 0, result.output
    assert "in the loaded map: at" in result.output
    found = json.loads((out / "run.json").read_text())["fused"]["saved_map"]
    assert found["found"] and found["found_at"] - 100.0 < 2.0
    first, second = (read_tum(folder / d / "trajectory.tum") for d in ("first", "second"))
    a, b = matched_pair(first, second, 0.005)
    assert np.sqrt(np.mean(np.sum((a.positions - b.positions) ** 2, axis=1))) < 0.01


def _spoilt(path, kind: str, bad) -> None:
    if kind == "truncated":
        bad.write_bytes(path.read_bytes()[:5000])
    elif kind == "random bytes":
        bad.write_bytes(np.random.default_rng(3).integers(0, 255, 20000, np.uint8).tobytes())
    else:  # another version of the format
        with zipfile.ZipFile(path) as src, zipfile.ZipFile(bad, "w") as dst:
            for item in src.infolist():
                raw = src.read(item)
                if item.filename == "header.json":
                    raw = json.dumps({**json.loads(raw), "version": MAP_VERSION + 1}).encode()
                dst.writestr(item, raw)


@pytest.mark.parametrize("kind", ["truncated", "random bytes", "another version"])
def test_each_kind_of_corrupt_map_is_one_line_and_no_map(saved, kind, capsys) -> None:
    from iloco.cli import _read_map_or_none

    _, folder, path = saved
    bad = folder / f"{kind}.ilocomap"
    _spoilt(path, kind, bad)
    assert _read_map_or_none(bad) is None
    said = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(said) == 1 and "map not loaded" in said[0] and "going on without it" in said[0]


def test_a_corrupt_map_costs_one_line_and_the_run_goes_on(saved) -> None:
    session, folder, path = saved
    bad = folder / "cut.ilocomap"
    _spoilt(path, "truncated", bad)
    out = folder / "third"
    result = runner.invoke(app, ["run", str(session), "--out", str(out), "--load-map", str(bad)])
    assert result.exit_code == 0, result.output
    lines = [line for line in result.output.splitlines() if "map not loaded" in line]
    assert len(lines) == 1 and "going on without it" in lines[0]
    run = json.loads((out / "run.json").read_text())
    assert run["fused"]["saved_map"] == {"loaded": False} and (out / "trajectory.tum").exists()
