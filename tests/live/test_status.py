"""The live status: what it counts from the loop's updates, and the plain line it prints."""

from __future__ import annotations

import numpy as np
from rich.console import Console

from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.phone.live import LiveSession
from iloco.realtime.status import LiveStatus
from iloco.sinks import Finished, Update
from iloco.types import ImuSample, Intrinsics, RgbdFrame, Trajectory
from iloco.view import NoView, ViewCounts

K = Intrinsics(8.0, 8.0, 3.5, 2.5, 8, 6)


class FakeSlam(NoView):
    """A read model with three keyframes and one loop so far."""

    def counts(self) -> ViewCounts:
        return ViewCounts(keyframes=3, loops=1)


def frame(t: float) -> RgbdFrame:
    return RgbdFrame(t, K, np.zeros((6, 8, 3), np.uint8), None)


def test_status_counts_states_keyframes_loops_latency_and_drops():
    live = LiveSession("s", {}, window=0.0, max_frames=1)
    for k in range(4):  # nobody reads: three of the four frames are dropped
        live.put("video", frame(k / 30))
    lines: list[str] = []
    status = LiveStatus("session-1", live, say=lines.append, interval=0.0)
    slam = FakeSlam()
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    for k, latency in enumerate((0.010, 0.020, 0.030, 0.200)):
        est = PoseEstimate(k / 30, pose, TrackingState.OK, info={"phase": "fused"})
        status.update(Update(frame(k / 30), est, slam, latency))
    status.update(Update(ImuSample(0.2, np.zeros(3), np.zeros(3), True), None, slam))
    s = status.snapshot()
    assert s["frames"] == 4 and s["imu"] == 1 and s["estimates"] == 4
    assert s["state"] == "ok" and s["phase"] == "fused"
    assert s["keyframes"] == 3 and s["loops"] == 1
    assert s["latency_p50_ms"] == 25.0 and 170 < s["latency_p95_ms"] < 200
    assert s["frames_in"] == 4 and s["frames_dropped"] == 3 and s["drop_percent"] == 75.0
    assert s["position"] == [1.0, 2.0, 3.0]
    line = lines[-1]  # not a terminal: plain lines
    assert "tracking ok (fused)" in line and "keyframes 3, loops 1" in line
    assert "colour dropped 3/4 (75 %)" in line and "latency p50/p95 25/" in line
    status.finish(Finished(None, Trajectory(np.zeros(0), np.zeros((0, 4, 4))), None, {}))
    assert status.finished


def test_status_draws_a_table_on_a_terminal():
    console = Console(force_terminal=True, width=100, record=True)
    status = LiveStatus("session-2", None, console=console).start()
    est = PoseEstimate(0.0, np.eye(4), TrackingState.LOST)
    status.update(Update(frame(0.0), est, NoView(), 0.05))
    status.stop()
    text = console.export_text()
    assert "iloco live: session-2" in text and "lost" in text and "keyframes / loops" in text
