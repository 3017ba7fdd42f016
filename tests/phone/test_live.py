"""The live source: time order across streams, bounded waiting, and a clean end."""

from __future__ import annotations

import threading

import numpy as np

from iloco.phone.live import LiveSession, Reorderer
from iloco.phone.stats import SessionStats, render_status
from iloco.sources import Source
from iloco.types import ImuSample


def imu(t: float) -> ImuSample:
    return ImuSample(t, np.zeros(3), np.zeros(3), True)


def test_reorderer_waits_for_connected_streams_but_not_forever():
    r = Reorderer(window=0.5)
    assert [e.t for e in r.push("imu", imu(1.00))] == [1.0]  # the only stream: no waiting
    r = Reorderer(window=0.5)
    r.expect("video")
    assert r.push("imu", imu(1.0)) == []  # video has connected but sent nothing yet
    assert r.push("imu", imu(1.4)) == []
    assert [e.t for e in r.push("imu", imu(1.6))] == [1.0]  # the window bounds the wait


def test_reorderer_orders_and_drops_late():
    r = Reorderer(window=0.5)
    r.expect("video")
    r.expect("imu")
    out = []
    out += r.push("video", imu(1.00))
    out += r.push("imu", imu(0.95))  # older, but nothing after it was handed out yet
    out += r.push("imu", imu(1.05))
    out += r.push("imu", imu(1.10))
    out += r.push("imu", imu(2.00))  # video stalls: the window lets IMU through
    out += r.push("video", imu(1.02))  # too late: 1.05 is already out
    out += r.flush()
    times = [e.t for e in out]
    assert times == sorted(times)
    assert 1.02 not in times and r.late == 1
    assert times == [0.95, 1.0, 1.05, 1.1, 2.0]


def test_live_session_is_a_source_and_ends():
    live = LiveSession("test", {"source": "iphone-stream-v1"}, window=0.1, maxsize=4)
    assert isinstance(live, Source)
    got = []
    consumer = threading.Thread(target=lambda: got.extend(live.events()))
    consumer.start()
    for k in range(3):
        live.put("imu", imu(k * 0.01))
    live.finish()
    consumer.join(5)
    assert not consumer.is_alive()
    assert [e.t for e in got] == [0.0, 0.01, 0.02]
    assert live.reference() is None and live.metadata["source"] == "iphone-stream-v1"


def test_slow_consumer_drops_instead_of_blocking():
    live = LiveSession("test", {}, window=0.0, maxsize=2)
    for k in range(5):
        live.put("imu", imu(float(k)))
    live.finish()
    assert live.dropped_full == 3
    assert len(list(live.events())) == 2


def test_status_line():
    s = SessionStats()
    for k in range(10):
        s.imu_rate.tick(now=100.0 + k * 0.01)
        s.imu_samples += 1
    s.drop("repeated IMU sample", 2)
    s.decode_errors = 1
    line = render_status("session-x", s, now=100.1)
    assert "IMU 5/s (10)" in line
    assert "repeated IMU sample 2" in line and "1 errors" in line
    assert s.as_dict()["drops"] == {"repeated IMU sample": 2}
