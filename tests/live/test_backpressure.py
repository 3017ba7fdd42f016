"""Back-pressure of the live source: colour frames dropped (oldest first), never IMU."""

from __future__ import annotations

import threading

import numpy as np

from iloco.phone.live import LiveSession
from iloco.types import ImuSample, Intrinsics, RgbdFrame

K = Intrinsics(8.0, 8.0, 3.5, 2.5, 8, 6)


def imu(t: float) -> ImuSample:
    return ImuSample(t, np.zeros(3), np.zeros(3), True)


def frame(t: float) -> RgbdFrame:
    return RgbdFrame(t, K, np.zeros((6, 8, 3), np.uint8), np.ones((6, 8), np.float32))


def feed(live: LiveSession, seconds: float) -> tuple[list[float], list[float]]:
    """100 Hz IMU and 30 Hz frames, in arrival order as the server hands them over."""
    imu_t = [round(k * 0.01, 4) for k in range(int(seconds * 100))]
    frame_t = [round(k / 30, 4) for k in range(int(seconds * 30))]
    events = sorted([(t, 0) for t in imu_t] + [(t, 1) for t in frame_t])
    for t, kind in events:
        if kind:
            live.put("video", frame(t))
        else:
            live.put("imu", imu(t))
    return imu_t, frame_t


def test_a_consumer_that_never_reads_keeps_every_imu_sample_and_the_newest_frame():
    live = LiveSession("t", {}, window=0.0, max_frames=1)
    imu_t, frame_t = feed(live, 2.0)
    live.finish()
    got = list(live.events())
    times = [e.t for e in got]
    assert times == sorted(times)  # time order kept across the drops
    assert [e.t for e in got if isinstance(e, ImuSample)] == imu_t  # no IMU lost
    frames = [e.t for e in got if isinstance(e, RgbdFrame)]
    assert frames == [frame_t[-1]]  # the freshest picture waits, the older ones went
    assert live.dropped_frames == len(frame_t) - 1 and live.dropped_full == 0
    assert live.frames_in == len(frame_t) and live.imu_in == len(imu_t)


def test_a_slow_consumer_sees_all_imu_in_order_and_a_share_of_the_frames():
    live = LiveSession("t", {}, window=0.0, max_frames=2)
    got: list = []
    gate = threading.Event()

    def consume() -> None:
        for e in live.events(poll=0.01):
            got.append(e)
            if isinstance(e, RgbdFrame):
                gate.wait(0.002)  # a frame costs the consumer time; IMU does not

    thread = threading.Thread(target=consume)
    thread.start()
    try:
        imu_t, frame_t = feed(live, 3.0)
    finally:
        live.finish()  # never leave the consumer waiting
    thread.join(10)
    assert not thread.is_alive()
    assert [e.t for e in got if isinstance(e, ImuSample)] == imu_t
    times = [e.t for e in got]
    assert times == sorted(times)
    frames = [e.t for e in got if isinstance(e, RgbdFrame)]
    assert len(frames) + live.dropped_frames == len(frame_t)
    assert set(frames) <= set(frame_t)


def test_the_queue_is_bounded_even_for_a_stalled_consumer():
    live = LiveSession("t", {}, window=0.0, maxsize=50, max_frames=1)
    imu_t, frame_t = feed(live, 2.0)  # 200 IMU + 60 frames into room for 50
    assert live.waiting == 50
    assert live.dropped_full + live.dropped_frames + 50 == len(imu_t) + len(frame_t)
    live.finish()
    got = list(live.events())
    assert len(got) == 50
    # waiting frames made room first: at most one is left, and the IMU kept is the oldest
    assert sum(isinstance(e, RgbdFrame) for e in got) <= 1
    kept = [e.t for e in got if isinstance(e, ImuSample)]
    assert kept == imu_t[: len(kept)]


def test_latency_is_measured_from_the_first_packet():
    live = LiveSession("t", {}, window=0.0)
    live.arrived(1.0, at=5.0)
    live.arrived(1.0, at=6.0)  # a later slice of the same picture
    live.put("video", frame(1.0))
    live.put("imu", imu(1.01))
    live.finish()
    (f, at_f), (i, at_i) = list(live.timed_events())
    assert f.t == 1.0 and at_f == 5.0
    assert i.t == 1.01 and at_i > 6.0  # IMU: its arrival is when it was put
