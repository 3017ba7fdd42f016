"""Frames into the smoother (a recording stand-in here): which frames become keyframes, what
measures each, and the pose of the frames between them."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.backend.smoother import KeyframeState
from iloco.config import SmootherConfig
from iloco.estimates import Measurement
from iloco.geometry import invert_pose, make_pose
from iloco.odometry.base import PoseEstimate, TrackingState
from iloco.slam.keyframe_fusion import KeyframeFusion
from iloco.slam.records import FrameRecord
from iloco.slam.stats import Stats
from iloco.types import ImuSample

T_DEV_FROM_CAM = make_pose(np.eye(3), np.array([0.0, 0.01, 0.0]))
COV = np.diag([1e-6] * 3 + [1e-5] * 3)


def _moved(x: float) -> np.ndarray:
    return make_pose(np.eye(3), np.array([x, 0.0, 0.0]))


class _Smoother:
    """Keyframe ``k`` at ``T_world_from_dev`` = x of ``10 k``; records what it is given."""

    def __init__(self, lag: float = 3.0) -> None:
        self.imu: list[float] = []
        self.added: list[tuple] = []
        self.lag = lag
        self.times = {0: 0.0}
        self.fail = False
        self.gravity_removed = False

    def _state(self, k: int) -> KeyframeState:
        zero = np.zeros(3)
        return KeyframeState(k, self.times[k], _moved(10.0 * k), zero, zero, zero)

    def add_imu(self, sample: ImuSample) -> None:
        self.imu.append(sample.t)

    def add_keyframe(self, t, relative=None, ref_t=None, more=()):
        if self.fail:
            raise ValueError("no IMU")
        k = len(self.times)
        self.times[k] = t
        self.added.append((t, relative, ref_t, list(more)))
        return self._state(k)

    def window(self) -> list[int]:
        last = max(self.times.values())
        return sorted(k for k, t in self.times.items() if t >= last - self.lag)

    def state(self) -> KeyframeState:
        return self._state(len(self.times) - 1)

    def predict(self, t):
        return _moved(-1.0), np.zeros(3)


def _rec(t, x=0.0, state=TrackingState.OK, keyframe=False, ref_t=None, anchors=()):
    T_ref = None if ref_t is None else _moved(0.5)
    est = PoseEstimate(t, _moved(x), state, ref_t, T_ref, COV, keyframe=keyframe, anchors=anchors)
    return FrameRecord(t, est, t)


def _fusion(vo: bool = True, **settings):
    sm = _Smoother()
    first = _rec(0.0, keyframe=True)
    stats = Stats()
    fusion = KeyframeFusion(SmootherConfig(**settings), T_DEV_FROM_CAM, stats)
    assert not fusion.started
    fusion.attach(sm, first, 0.0, sm._state(0).T_world_from_dev, vo)
    assert fusion.started and fusion.latest.index == 0
    return fusion, sm, stats


def test_keyframes_are_the_front_ends_and_one_per_interval():
    fusion, sm, stats = _fusion(vo=True, vo_keyframe_interval_s=1.0)
    assert fusion.keyframe_interval() == 1.0 and stats.keyframes == 1
    fusion.imu_queue.extend(ImuSample(k / 100, np.zeros(3), np.zeros(3)) for k in range(300))
    assert fusion.add_frame(_rec(0.5), 0.5) is None  # not due, not a front-end keyframe
    assert sm.imu[-1] == 0.5 and len(fusion.imu_queue) == 300 - 51  # the IMU up to the frame
    state = fusion.add_frame(_rec(0.6, keyframe=True), 0.6)
    assert state.index == 1 and fusion.latest.t == 0.6
    assert fusion.add_frame(_rec(0.6005, keyframe=True), 0.6005) is None  # too close
    assert fusion.add_frame(_rec(1.49), 1.49) is None
    assert fusion.add_frame(_rec(1.51), 1.51).index == 2  # 0.9 s after: due
    assert [k.index for k in fusion.keyframes] == [0, 1, 2] and stats.keyframes == 3
    assert _fusion(vo=False, keyframe_interval_s=0.1)[0].keyframe_interval() == 0.1


def test_a_keyframe_is_measured_directly_composed_or_by_the_imu_alone():
    fusion, sm, stats = _fusion(vo=True, vo_anchors=True)
    s = fusion.config
    floor = np.diag([s.vo_min_sigma_rotation**2] * 3 + [s.vo_min_sigma_translation**2] * 3)
    floored = s.covariance_scale * COV + floor
    np.testing.assert_array_equal(fusion.floored(COV), floored)
    assert fusion.floored(None) is None
    # Its reference is keyframe 0 (stamp 0.0): the front end's own measurement.
    fusion.add_frame(_rec(1.0, x=2.0, keyframe=True, ref_t=0.0), 1.0)
    t, relative, ref_t, more = sm.added[-1]
    assert ref_t == 0.0 and more == []
    np.testing.assert_array_equal(relative[0], _moved(0.5))
    np.testing.assert_array_equal(relative[1], floored)
    # An anchor on keyframe 0 beside a reference on keyframe 1: a factor of its own.
    anchor = Measurement(0.0, _moved(3.0), COV)
    fusion.add_frame(_rec(2.0, x=3.0, keyframe=True, ref_t=1.0, anchors=(anchor,)), 2.0)
    _, relative, ref_t, more = sm.added[-1]
    assert ref_t == 1.0 and len(more) == 1 and more[0][0] == 0.0
    # A reference the smoother never had: the front end's poses since the last keyframe.
    fusion.add_frame(_rec(3.0, x=4.5, keyframe=True, ref_t=2.7), 3.0)
    _, relative, ref_t, _ = sm.added[-1]
    assert ref_t is None
    np.testing.assert_array_equal(relative[0], invert_pose(_moved(3.0)) @ _moved(4.5))
    np.testing.assert_array_equal(relative[1], floored + floored)
    # Lost: the IMU alone.
    fusion.add_frame(_rec(4.0, keyframe=True, state=TrackingState.LOST), 4.0)
    assert sm.added[-1][1] is None
    counts = stats.counts()["relative_factors"]
    assert counts == {"direct": 2, "composed": 1, "imu_only": 1, "anchors": 1}


def test_a_reference_about_to_leave_the_window_is_not_used():
    fusion, sm, _ = _fusion(vo=True, lag_s=3.0)
    fusion.add_frame(_rec(2.85, keyframe=True, ref_t=0.0), 2.85)  # 2.85 > lag - 0.2 after
    assert sm.added[-1][2] is None


def test_no_imu_up_to_the_frame_makes_no_keyframe():
    fusion, sm, stats = _fusion()
    sm.fail = True
    assert fusion.add_frame(_rec(1.0, keyframe=True), 1.0) is None
    assert len(fusion.keyframes) == 1 and stats.keyframes == 1


def test_frames_between_keyframes_follow_the_front_end_or_the_imu():
    fusion, sm, _ = _fusion()
    state = fusion.add_frame(_rec(1.0, x=2.0, keyframe=True), 1.0)
    T, source = fusion.pose(_rec(1.0, x=2.0), 1.0, state)
    np.testing.assert_array_equal(T, _moved(10.0) @ T_DEV_FROM_CAM)
    assert source == "fused"
    T, source = fusion.pose(_rec(1.1, x=2.25), 1.1, None)
    np.testing.assert_allclose(T, _moved(10.0) @ T_DEV_FROM_CAM @ _moved(0.25))
    assert source == "fused"
    T, source = fusion.pose(_rec(1.2, state=TrackingState.LOST), 1.2, None)
    np.testing.assert_array_equal(T, _moved(-1.0) @ T_DEV_FROM_CAM)
    assert source == "imu prediction"


@pytest.mark.parametrize("lag", [1.0, 3.0])
def test_only_the_lags_keyframes_are_looked_up_by_stamp(lag):
    fusion, sm, _ = _fusion(vo=False, lag_s=lag, keyframe_interval_s=0.1)
    for k in range(1, 101):
        fusion.add_frame(_rec(0.1 * k), 0.1 * k)
    assert len(fusion.keyframes) == 101
    stamps = sorted(fusion.kf_by_stamp)
    assert stamps[-1] == pytest.approx(10.0)
    assert stamps[0] >= 10.0 - lag - 1.0 - 1e-9 and stamps[0] < 10.0 - lag - 0.8
