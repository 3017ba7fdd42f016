"""The dense map on a real recording: the 3D Scanner head walk has no IMU, so its run is the
VO alone and keeps no keyframes; ``--mesh`` then fuses the source's frames along the run's
trajectory, and the mesh agrees with the phone's own depth."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from iloco.optional import MissingPart, require

try:  # the dense extra (Open3D) and its system libraries; without them, say what mends it
    require("dense", "the dense map's tests")
except MissingPart as err:
    pytest.skip(str(err), allow_module_level=True)

from iloco.cli import app

runner = CliRunner()


def test_a_run_without_keyframes_meshes_the_frames_along_its_trajectory(shared_data, tmp_path):
    source = shared_data("iphone-3dscanner-head")
    result = runner.invoke(app, ["run", str(source), "--out", str(tmp_path), "--mesh"])
    assert result.exit_code == 0, result.output
    dense = json.loads((tmp_path / "run.json").read_text())["dense"]
    assert dense["from"].startswith("the run's trajectory") and dense["fused"] >= 15
    assert (tmp_path / "mesh.ply").is_file() and dense["triangles"] > 50_000
    # Measured 1.38 cm (ARKit's poses give 1.73 cm): LiDAR noise and the VO's drift.
    assert dense["depth_agreement"]["median_m"] < 0.025
