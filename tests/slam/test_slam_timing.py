"""Frame times on the IMU clock: when the warm-up may end, the offset fusion starts with, its
refinements in bounded steps, and the frames' de-jittered stamps."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.config import TimeOffsetConfig
from iloco.odometry.base import PoseEstimate
from iloco.slam.records import FrameRecord
from iloco.slam.timing import FrameTiming
from iloco.time_offset import TimeOffsetEstimate


class _Tracker:
    """Answers ``estimate`` with the offsets it is given (ok when finite), recording bounds."""

    def __init__(self, *offsets: float) -> None:
        self.offsets = list(offsets)
        self.bounds: list[float | None] = []

    def estimate(self, max_sigma_s: float | None = None) -> TimeOffsetEstimate:
        self.bounds.append(max_sigma_s)
        d = self.offsets.pop(0) if len(self.offsets) > 1 else self.offsets[0]
        ok = bool(np.isfinite(d))
        return TimeOffsetEstimate(d if ok else 0.0, 1.0, ok, 100, 1.0)


def _frames(*stamps: float) -> list[FrameRecord]:
    return [FrameRecord(s, PoseEstimate(s, np.eye(4))) for s in stamps]


def _auto(tracker: _Tracker, **settings) -> FrameTiming:
    timing = FrameTiming(TimeOffsetConfig(mode="auto", **settings), np.eye(3), 1.0)
    timing.tracker = tracker
    return timing


def test_fixed_offset_waits_the_gravity_window():
    timing = FrameTiming(TimeOffsetConfig(mode="fixed", fixed_s=0.03), np.eye(3), 1.0)
    assert timing.tracker is None
    assert timing.hint_offset() == 0.03
    assert not timing.ready(10.9, 10.0) and timing.ready(11.0, 10.0)
    assert timing.start(_frames(10.0, 11.0)) == 0.03 == timing.offset_start_s == timing.offset_s
    timing.refine(50.0)
    timing.finish()
    assert timing.offset_s == 0.03 and timing.history == [] and timing.refined is None
    summary = timing.summary()
    assert summary["time_offset"] is None and summary["time_offset_applied_s"] == 0.03


def test_the_start_waits_for_a_good_estimate_tried_every_quarter_second():
    tracker = _Tracker(np.nan, 0.025)
    timing = _auto(tracker, window_s=4.0, max_wait_s=6.0)
    assert not timing.ready(3.9, 0.0) and tracker.bounds == []  # not yet tried
    assert not timing.ready(4.0, 0.0)  # tried: not good enough
    assert not timing.ready(4.2, 0.0) and len(tracker.bounds) == 1  # too soon to try again
    assert timing.hint_offset() == timing.config.fixed_s  # no usable estimate yet
    assert timing.ready(4.25, 0.0) and timing.start_estimate.offset_s == 0.025
    assert timing.hint_offset() == 0.025
    assert timing.start(_frames(4.25)) == 0.025 and len(tracker.bounds) == 2  # the good one, kept
    assert _auto(_Tracker(np.nan), max_wait_s=6.0).ready(6.0, 0.0)  # waited long enough


def test_without_a_good_estimate_the_start_takes_the_best_guess_else_the_fixed_offset():
    tracker = _Tracker(np.nan, 0.02)
    timing = _auto(tracker, fixed_s=0.01, window_s=4.0)
    assert not timing.ready(4.0, 0.0)
    assert timing.start(_frames(6.0)) == 0.02 and tracker.bounds == [None, np.inf]
    timing = _auto(_Tracker(np.nan), fixed_s=0.01)
    assert timing.start(_frames(5.0)) == 0.01 and not timing.start_estimate.ok


def test_refinements_come_every_second_in_bounded_steps():
    tracker = _Tracker(0.020, 0.030, 0.030, 0.0301, 0.0301, 0.040)
    timing = _auto(tracker, refine_every_s=1.0, refine_max_step_s=0.005)
    assert timing.start(_frames(10.0)) == 0.020
    timing.refine(10.5)  # too soon
    assert len(tracker.bounds) == 1
    for stamp in (11.0, 12.0, 13.0):
        timing.refine(stamp)
    assert timing.offset_s == pytest.approx(0.030)  # two steps of 5 ms, then 0.1 ms: held
    assert [s for s, _ in timing.history] == [11.0, 12.0]
    timing.refine(14.0)  # still under the threshold
    assert timing.offset_s == pytest.approx(0.030) and len(timing.history) == 2
    assert timing.offset_start_s == 0.020
    timing.finish()  # the session's estimate, as it is
    assert timing.offset_s == 0.040 and timing.refined.offset_s == 0.040
    assert tracker.bounds[1:] == [timing.config.refine_max_sigma_s] * 5
    assert timing.summary()["time_offset_changes"] == [list(h) for h in timing.history]


def test_dejitter_puts_stamps_and_earlier_frames_on_the_grid():
    rng = np.random.default_rng(1)
    timing = FrameTiming(TimeOffsetConfig(mode="fixed", dejitter="on"), np.eye(3), 1.0)
    grid = 100.0 + np.arange(120) / 30.0
    stamps = grid + 0.03 + rng.uniform(0.0, 0.008, grid.size)
    captures = [timing.capture(s) for s in stamps]
    np.testing.assert_array_equal(captures[:59], stamps[:59])  # the clock's warm-up
    steps = np.diff(captures[80:])
    np.testing.assert_allclose(steps, 1 / 30.0, atol=2e-4)  # the jitter is gone
    records = _frames(*stamps[:5])
    timing.start(records)  # the warm-up's first frames, put on the grid
    on_grid = np.array([r.capture for r in records])
    np.testing.assert_allclose(np.diff(on_grid), 1 / 30.0, atol=2e-4)
    assert np.max(np.abs(on_grid - stamps[:5])) > 1e-3
    off = FrameTiming(TimeOffsetConfig(mode="fixed", dejitter="off"), np.eye(3), 1.0)
    assert off.clock is None and off.capture(1.2345) == 1.2345
    records = [FrameRecord(1.0, PoseEstimate(1.0, np.eye(4)), 1.5)]
    off.regrid(records)
    assert records[0].capture == 1.5  # no grid: left as it is
