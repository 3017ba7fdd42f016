"""The smoother's keyframes as pose-graph odometry: late, each pose read once (so that the chain
composes to the readings), the covariance from when the keyframe was new."""

from __future__ import annotations

import numpy as np

from iloco.backend.pose_graph import PoseGraph
from iloco.config import PoseGraphConfig
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.slam.graph_feed import GraphFeed
from iloco.slam.keyframe_fusion import Keyframe


def _pose(k: int, moved: float = 0.0) -> np.ndarray:
    return make_pose(so3_exp(np.array([0.0, 0.0, 0.1 * k])), np.array([k + moved, 0.0, 0.0]))


class _Smoother:
    """Keyframes in the window (the last ``lag`` of them) at ``_pose(k, moved)``; every
    reading after the first moves them by ``drift`` (as smoothing does)."""

    def __init__(self, lag: int = 4) -> None:
        self.lag = lag
        self.count = 0
        self.moved = 0.0

    def window(self) -> list[int]:
        return list(range(max(0, self.count - self.lag), self.count))

    def estimate(self, k: int):
        class State:
            T_world_from_dev = _pose(k, self.moved)

        return State

    def relative(self, i: int, j: int):
        return invert_pose(_pose(i)) @ _pose(j), np.eye(6) * (1e-6 * j)


class _Graph(PoseGraph):
    def __init__(self) -> None:
        super().__init__()
        self.odometry: list[tuple[int, int, np.ndarray, np.ndarray]] = []
        self.optimised = 0

    def add_odometry(self, i, j, T_i_from_j, covariance) -> None:
        self.odometry.append((i, j, T_i_from_j, covariance))
        super().add_odometry(i, j, T_i_from_j, covariance)

    def optimise(self, iterations: int = 3) -> None:
        self.optimised += 1
        super().optimise(iterations)


def _feed(n: int, delay: float = 2.5, every: int = 3, lag: int = 4):
    """``n`` keyframes 1 s apart, added one by one as Slam adds them."""
    sm, graph, keyframes = _Smoother(lag), _Graph(), []
    feed = GraphFeed(graph, sm, keyframes, PoseGraphConfig(delay_s=delay, optimise_every=every))
    for k in range(n):
        sm.count = k + 1
        keyframes.append(Keyframe(k, float(k), float(k), np.eye(4), None, _pose(k, 0.5)))
        graph.add_keyframe(k, float(k), _pose(k))
        if k > 0:
            feed.keyframe_added(k)
        sm.moved += 0.01  # the smoother moves what it still holds
    return feed, sm, graph, keyframes


def test_odometry_comes_delay_s_late_and_composes_to_the_first_readings():
    feed, sm, graph, _ = _feed(8, delay=2.5)
    # Keyframe 7 at 7 s: up to keyframe 4 (<= 4.5 s) is old enough.
    assert [(i, j) for i, j, _, _ in graph.odometry] == [(0, 1), (1, 2), (2, 3), (3, 4)]
    # Each keyframe's pose is read once, when it became old enough (keyframe j as keyframe
    # j + 3 came, the smoother having moved it by then); keyframe 0 had left the window.
    for i, j, T_ij, _ in graph.odometry:
        read_i = _pose(i, 0.01 * (i + 3)) if i > 0 else _pose(0, 0.5)
        read_j = _pose(j, 0.01 * (j + 3))
        np.testing.assert_allclose(T_ij, invert_pose(read_i) @ read_j, atol=1e-12)
    # The covariance is the smoother's when j was new.
    for _, j, _, cov in graph.odometry:
        np.testing.assert_array_equal(cov, np.eye(6) * (1e-6 * j))


def test_the_graph_is_optimised_every_few_keyframes_and_everything_flushed_at_the_end():
    feed, sm, graph, keyframes = _feed(8, delay=2.5, every=3)
    assert graph.optimised == 1  # at keyframe 6 (every third)
    feed.flush(final=True)
    assert [j for _, j, _, _ in graph.odometry] == list(range(1, 8))
    assert graph.optimised == 2
    # Keyframes that left the window are read as the smoother had them when they were new.
    feed, sm, graph, keyframes = _feed(6, delay=100.0, lag=2)
    feed.flush(final=True)
    i, j, T_ij, _ = graph.odometry[0]
    np.testing.assert_allclose(T_ij, invert_pose(_pose(0, 0.5)) @ _pose(1, 0.5), atol=1e-12)


def test_without_the_smoothers_covariance_the_odometry_is_loose():
    feed, sm, graph, keyframes = _feed(3, delay=0.0)
    sm.count = 4
    keyframes.append(Keyframe(3, 3.0, 3.0, np.eye(4), None, _pose(3)))
    graph.add_keyframe(3, 3.0, _pose(3))
    sm.lag = 1  # keyframe 2 has left the window: no covariance between 2 and 3
    feed.keyframe_added(3)
    np.testing.assert_array_equal(graph.odometry[-1][3], np.diag([1e-4] * 3 + [1e-3] * 3))


def test_constraints_wait_until_the_odometry_reaches_both_keyframes():
    """A constraint between two keyframes newer than the odometry would join only them: an
    island iSAM2 cannot place (the long walk failed so). It waits, and then pulls its
    keyframe toward what it measured."""
    T_67 = invert_pose(_pose(6)) @ _pose(7) @ make_pose(None, [0.0, 0.002, 0.0])
    moved = []
    for constrained in (False, True):
        feed, sm, graph, _ = _feed(8, delay=2.5)  # odometry up to keyframe 4
        if constrained:
            feed.add_constraint(6, 7, T_67, np.eye(6) * 1e-6)
            feed.add_constraint(2, 3, invert_pose(_pose(2)) @ _pose(3), np.eye(6) * 1e-6)
            assert graph.num_constraints == 1  # 2-3 joins the graph now, 6-7 waits
            graph.optimise()
        feed.flush(final=True)
        assert graph.num_constraints == (2 if constrained else 0)
        graph.optimise()
        T = invert_pose(graph.pose(6)) @ graph.pose(7)
        moved.append(np.linalg.norm(T[:3, 3] - T_67[:3, 3]))
    assert moved[1] < 0.7 * moved[0], moved
