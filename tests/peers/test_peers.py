"""The peers of the benchmarks on a short rendered session, and bench/run.py's smoke."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from iloco.peers import PEERS, make_peer
from iloco.peers.odometry import PeerSettings
from iloco.recording import SessionReader

ROOT = Path(__file__).resolve().parents[2]


def _bench_run():
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "bench" / "run.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_run"] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def room(simulated):
    path = simulated("room-loop", duration=10.0)
    return path, SessionReader(path).reference()


#: measured: Open3D RGB-D 6.2 cm, KISS-ICP 4.7 cm, Open3D ICP 10.4 cm (frame to frame, the
#: ICPs slide along the room's walls).
TOLERANCE_M = {"open3d-rgbd": 0.10, "kiss-icp": 0.08, "open3d-icp": 0.16}


@pytest.mark.parametrize("name", sorted(PEERS))
def test_each_peer_follows_the_start_of_the_room(room, name) -> None:
    """From the end of the still start into the walk (1.8 s, 54 frames, 0.28 m): each peer's
    chain ends within a few cm of the truth (:data:`TOLERANCE_M`); chained the wrong way round, or
    in the wrong frame, it would end about twice the walk off. KISS-ICP at 10 cm voxels here
    (8x cheaper than the benchmark's 5 cm, the same ending within 4 cm)."""
    if name == "kiss-icp":
        pytest.importorskip("kiss_icp", reason="the KISS-ICP peer needs iloco[bench]")
    else:
        pytest.importorskip("open3d", reason="the Open3D peers need iloco[dense]")
    path, reference = room
    peer = make_peer(name, PeerSettings(voxel_m=0.1) if name == "kiss-icp" else None)
    start, stop = reference.timestamps[0] + 1.0, reference.timestamps[0] + 2.8
    for event in SessionReader(path).events():
        if event.t > stop:
            break
        if event.t >= start:
            peer.process(event)
    trajectory = peer.trajectory()
    assert len(trajectory.timestamps) == 54
    first = reference.poses[np.searchsorted(reference.timestamps, trajectory.timestamps[0])]
    last = reference.poses[np.searchsorted(reference.timestamps, trajectory.timestamps[-1])]
    truth = (np.linalg.inv(first) @ last)[:3, 3]
    assert np.linalg.norm(truth) > 0.2  # the walk has begun
    error = np.linalg.norm(trajectory.poses[-1][:3, 3] - truth)
    print(f"{name}: {100 * error:.1f} cm off at the end")
    assert error < TOLERANCE_M[name]


def test_unknown_peer_is_named() -> None:
    with pytest.raises(ValueError, match="kiss-icp"):
        make_peer("orb-slam")


def test_bench_row_runs_in_its_own_process_and_is_ranked() -> None:
    """bench/run.py's smoke: one row through its own process, its figures as the table has
    them, and the ratio to the best peer."""
    pytest.importorskip("open3d", reason="the Open3D peer needs iloco[dense]")
    bench = _bench_run()
    quick = bench.Input("smoke", "sim:room-loop", {"duration": 2})
    row = bench._child(quick, "paper", timeout_s=300)
    assert "error" not in row, row
    assert row["frames"] == 60 and row["peak_rss_mb"] > 50
    assert row["cpu_ms_per_frame"]["total"] >= row["cpu_ms_per_frame"]["read"] > 0
    assert row["ate_m"] < 0.05  # the still start and the first steps: a few cm at most
    # The stream's rate leaves out the start and the end, which the whole run's includes.
    assert row["x_real_time_stream"] >= row["x_real_time"] > 0
    peer = dict(row, method="open3d-icp", ate_m=2 * row["ate_m"])
    rows = [row, peer]
    bench.add_ratios(rows)
    assert row["ate_vs_best_peer"] == pytest.approx(0.5, abs=1e-3)
    text = bench.markdown(rows, ["x: absent"], {**bench.machine(), "wall_s": 1.0}, {})
    assert "| paper |" in text and "0.50 (open3d-icp)" in text and "- x: absent" in text


def test_a_row_without_accuracy_says_why_in_the_table() -> None:
    """A trajectory that never moved cannot be aligned: the row keeps its speed and memory
    and says why it has no ATE, instead of failing."""
    bench = _bench_run()
    row = {
        "input": "x", "method": "paper", "frames": 5, "x_real_time": 1.0,
        "x_real_time_stream": 2.0, "peak_rss_mb": 300.0,
        "cpu_ms_per_frame": {"total": 3.0, "read": 1.0, "estimator": 2.0},
        "why_no_accuracy": "alignment is degenerate",
    }  # fmt: skip
    text = bench.markdown([row], [], {**bench.machine(), "wall_s": 1.0}, {})
    assert "| paper (no ATE: alignment is degenerate) | – |" in text
    assert "| 1.00 / 2.00 |" in text


def test_bench_skips_what_a_source_cannot_feed() -> None:
    bench = _bench_run()
    depth_only = {"depth", "imu"}
    assert bench.takes("kiss-icp", depth_only) and bench.takes("fused", depth_only)
    assert not bench.takes("paper", depth_only) and not bench.takes("open3d-rgbd", depth_only)
    assert not bench.takes("icp", {"imu"}) and bench.takes("imu", {"imu"})


def test_bench_help_runs() -> None:
    done = subprocess.run(
        [sys.executable, str(ROOT / "bench" / "run.py"), "--help"], capture_output=True, text=True
    )
    assert done.returncode == 0 and "--quick" in done.stdout
    json.dumps(_bench_run().METHODS)  # the table's methods are plain data
