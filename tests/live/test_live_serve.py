"""End to end over loopback: emulated phone -> live server + SLAM -> trajectory and outputs.

The live path must do what ``iloco run`` does on the same session: its ATE within 20 % of
the offline run's on the recording the server made (same bytes, same metadata), although it
drops colour frames while the SLAM is behind.
"""

from __future__ import annotations

import json

from live_helpers import (
    SIM,
    events_between,
    server_config,
    slam_config,
    stream_in_background,
)

from iloco.optional import MissingPart, require
from iloco.realtime.runner import LiveRunner
from iloco.recording import SessionReader
from iloco.run import run_source

try:  # the dense map where its extra is installed (the live session then writes mesh.ply)
    require("dense")
    DENSE = True
except MissingPart:
    DENSE = False

OUTPUTS = {
    "trajectory.tum",
    "trajectory.kitti",
    "trajectory_online.tum",
    "reference.tum",
    "metrics.json",
    "eval.png",
    "run.json",
    "timings.json",
    "config.yaml",
}


def test_live_slam_over_loopback_matches_the_offline_run(simulated, tmp_path):
    truth = SessionReader(simulated("room-loop", **SIM))
    reference = truth.reference()
    runner = LiveRunner(
        server_config(tmp_path / "sessions"), "fused", slam_config(), reference=reference,
        mesh=DENSE,
    )  # fmt: skip
    estimates = []
    with runner:
        # Half the app's pace: how many frames a live run keeps follows the host's speed (on
        # the shared 2-core machines 30-95 % at full pace), and this test is of the wiring and
        # of the accuracy that follows, not of speed (bench/bench_latency.py measures that).
        phone, emulator, errors = stream_in_background(
            runner.video_port, runner.imu_port, events_between(truth), speed=0.5
        )
        results = runner.run(sessions=1, on_estimate=estimates.append, timeout=45)
        phone.join(45)
    assert not errors
    (result,) = results
    assert result.error is None and result.run is not None
    folder = result.out_dir
    assert folder == result.recording.parent
    assert OUTPUTS <= {p.name for p in folder.iterdir()}

    # The recording holds everything that was sent, whatever the SLAM dropped.
    counts = SessionReader(result.recording).topics()
    sent = emulator.stats
    assert counts["/camera/h264"] == sent.frames == 180
    assert counts["/imu/device_motion"] == sent.imu
    summary = json.loads((folder / "run.json").read_text())
    live = summary["live"]
    assert summary["events"]["imu"] == sent.imu  # every IMU sample reached the SLAM
    # Frames the SLAM had no time for were dropped (and so were the few decoded too late
    # for the reordering window): every one is counted.
    assert live["frames_in"] == sent.frames
    late = live["dropped_out_of_order"]
    assert summary["events"]["frames"] + live["frames_dropped"] + late == sent.frames
    assert summary["fused"]["keyframes"] > 0 and summary["fused"]["init"]  # it fused live
    # Live, the pose graph's solutions were applied as soon as they came (and counted).
    graph_worker = summary["fused"]["workers"]["pose_graph"]
    assert graph_worker["apply"] == "asap" and graph_worker["executor"] == "process"
    assert graph_worker["results"] >= 1 and graph_worker["late"] <= graph_worker["results"]
    assert summary["latency_ms"]["frame"]["count"] > 0
    phases = {e.info.get("phase") for e in estimates}
    assert phases - {"warmup"}, phases  # poses came out of the fusion while streaming
    if DENSE:  # the session's dense map, and iloco mesh on its folder (from its recording)
        from typer.testing import CliRunner

        from iloco.cli import app

        assert summary["dense"]["triangles"] > 1000 and (folder / "mesh.ply").is_file()
        remeshed = CliRunner().invoke(app, ["mesh", str(folder), "--out", str(tmp_path / "m.ply")])
        assert remeshed.exit_code == 0, remeshed.output
        assert "frames fused" in remeshed.output

    offline = run_source(
        SessionReader(result.recording),
        "fused",
        tmp_path / "offline",
        reference=reference,
        config=slam_config(),
    )
    live_ate = result.run.evaluation.as_dict()["ate"]["rmse"]
    offline_ate = offline.evaluation.as_dict()["ate"]["rmse"]
    print(f"ATE live {live_ate:.4f} m, offline {offline_ate:.4f} m, dropped {live}")
    assert result.run.evaluation.as_dict()["matched"] >= 0.3 * sent.frames
    assert live_ate <= 1.2 * offline_ate
