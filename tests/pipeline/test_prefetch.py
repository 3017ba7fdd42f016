"""Reading and preparing frames ahead on a worker thread: same events, same estimates."""

import threading

import numpy as np
import pytest

from iloco.pipeline import PrefetchStats, PreparedFrames, prefetched
from iloco.recording import SessionReader
from iloco.types import ImuSample, Intrinsics, RgbdFrame

K = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)
#: A small, quick session (rendered once per test run) with the app's stamps.
SESSION = dict(
    duration=4.0,
    fps=15.0,
    colour_size=(320, 180),
    depth_size=(160, 90),
    timing="app",
    stationary=0.5,
    blur_samples=1,
)


def _events(n_frames: int) -> list:
    out = []
    for i in range(n_frames):
        for j in range(3):
            out.append(ImuSample(i + j / 3, np.zeros(3), np.zeros(3)))
        out.append(RgbdFrame(i + 0.9, K, None, np.ones((12, 16), np.float32)))
    return out


@pytest.mark.parametrize(
    "separate_reader, preparers", [(False, 1), (True, 1), (True, 2)], ids=["1", "reader", "pool"]
)
def test_events_in_order_each_frame_prepared_on_the_worker_before_it_is_handed_on(
    separate_reader, preparers
):
    events = _events(20)
    prepared: list[tuple[float, str]] = []

    def prepare(frame):
        prepared.append((frame.t, threading.current_thread().name))

    stats = PrefetchStats()
    out = []
    source = prefetched(
        iter(events),
        prepare,
        frames_ahead=2,
        stats=stats,
        separate_reader=separate_reader,
        preparers=preparers,
    )
    ahead = 2 if preparers == 1 else preparers + 1
    for event in source:
        if isinstance(event, RgbdFrame):
            assert event.t in {t for t, _ in prepared}  # prepared before it came out
            # never more than ``ahead`` frames prepared ahead of the one handed on
            assert sum(t > event.t for t, _ in prepared) <= ahead
        out.append(event)
    assert [id(e) for e in out] == [id(e) for e in events]
    assert sorted(t for t, _ in prepared) == [e.t for e in events if isinstance(e, RgbdFrame)]
    names = {name for _, name in prepared}
    if preparers == 1:
        assert names == {"iloco-prefetch"}
    else:
        assert names <= {f"iloco-prepare_{i}" for i in range(preparers)}
    assert stats.frames == 20


def test_an_error_in_the_worker_is_raised_at_its_place_and_closing_early_stops_it():
    def failing():
        yield from _events(2)
        raise OSError("disk gone")

    seen = []
    with pytest.raises(OSError, match="disk gone"):
        for event in prefetched(failing()):
            seen.append(event)
    assert len(seen) == 8

    it = prefetched(iter(_events(1000)), frames_ahead=1, separate_reader=True)
    next(it)
    it.close()
    assert not any(t.name == "iloco-prefetch" and t.is_alive() for t in threading.enumerate())


def test_prepared_frames_are_taken_once_by_identity_and_stay_bounded():
    frames = [e for e in _events(12) if isinstance(e, RgbdFrame)]
    cache: PreparedFrames[int] = PreparedFrames(size=4)
    for i, f in enumerate(frames[:3]):
        cache.put(f, i)
    assert cache.take(frames[1]) == 1  # the frame before it was never tracked: dropped
    assert len(cache) == 1 and cache.take(frames[0]) is None
    assert cache.take(frames[2]) == 2 and cache.take(frames[2]) is None
    for i, f in enumerate(frames):
        cache.put(f, i)
    assert len(cache) == 4 and cache.take(frames[-1]) == len(frames) - 1
    # Two preparers may finish out of order: a later frame put first is kept.
    cache.put(frames[1], 1)
    cache.put(frames[0], 0)
    assert cache.take(frames[0]) == 0 and cache.take(frames[1]) == 1


def test_an_error_in_a_pool_preparer_is_raised_at_its_frame():
    events = _events(6)

    def prepare(frame):
        if frame.t > 3:
            raise ValueError("bad frame")

    seen = []
    with pytest.raises(ValueError, match="bad frame"):
        for event in prefetched(iter(events), prepare, preparers=2):
            seen.append(event)
    assert [e.t for e in seen if isinstance(e, RgbdFrame)] == [0.9, 1.9, 2.9]


def _run(front, events, preparers: int):
    if not preparers:
        return [front.process(e) for e in events]
    source = prefetched(events, front.prepare, separate_reader=True, preparers=preparers)
    return [front.process(e) for e in source]


@pytest.mark.parametrize("mode", ["fused", "vo", "icp"])
def test_prefetched_run_gives_the_same_estimates(simulated, mode):
    """Each front end serial, with a worker and with a pool of two preparers: the very same
    poses (bit for bit)."""
    from iloco.run import make_front_end

    reader = SessionReader(simulated("room-loop", **SESSION))
    runs = []
    for preparers in (0, 1, 2):
        front = make_front_end(mode, reader.metadata)
        estimates = _run(front, reader.events(), preparers)
        if mode == "fused":
            front.finish()
            traj = front.final_trajectory()
            poses, times = traj.poses, traj.timestamps
        else:
            kept = [e for e in estimates if e is not None]
            poses = np.array([e.T_world_from_cam for e in kept])
            times = np.array([e.t for e in kept])
        runs.append((times, poses))
    (t0, p0), *others = runs
    assert len(t0) > 20
    for t1, p1 in others:
        np.testing.assert_array_equal(t0, t1)
        np.testing.assert_array_equal(p0, p1)


def test_reader_topics_and_reference_without_a_second_pass(simulated):
    reader = SessionReader(simulated("room-loop", **SESSION))
    from_summary = reader.topics()
    reader._summary_counts = lambda: None  # as for a file cut off by a crash: every message
    assert reader.topics() == from_summary
    streamed = SessionReader(reader.path).reference()
    fresh = SessionReader(reader.path)
    for _ in fresh.events():
        pass
    fresh.messages = None  # the reference must now come from the events pass
    cached = fresh.reference()
    np.testing.assert_array_equal(cached.timestamps, streamed.timestamps)
    np.testing.assert_array_equal(cached.poses, streamed.poses)
