"""The gates a verified loop passes before it joins the pose graph, on a hand-made graph: a
straight walk of 20 keyframes, 0.5 m apart, whose odometry is exact."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.backend.pose_graph import PoseGraphTenant
from iloco.config import LoopClosingConfig, SlamConfig, WorkersConfig
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.keyframes import KeyframeStore
from iloco.loop.closer import LoopCloser
from iloco.loop.verify import VerifiedLoop
from iloco.slam.graph_worker import PoseGraphOnWorker
from iloco.slam.loop_closing import LoopClosing
from iloco.workers import BackEndWorker

N = 20


@pytest.fixture
def closing():
    graph = PoseGraphOnWorker(BackEndWorker("pose-graph", PoseGraphTenant, executor="inline"))
    store = KeyframeStore(lambda i: graph.pose(i) if i < len(graph) else None)
    poses = [make_pose(t=[0.5 * k, 0.0, 0.0]) for k in range(N)]
    cov = np.diag([1e-6] * 3 + [1e-5] * 3)
    for k, T in enumerate(poses):
        graph.add_keyframe(k, float(k), T)
        store.add(k, float(k), float(k), T)
        if k:
            graph.add_odometry(k - 1, k, invert_pose(poses[k - 1]) @ T, cov)
    graph.optimise()
    graph.sync()
    config = SlamConfig()
    loops = LoopClosingConfig(executor="inline")
    closer = LoopCloser(store, loops, config.vo, config.icp.icp)
    lc = LoopClosing(
        loops, WorkersConfig(), "deterministic", graph, store, lambda i: poses[i], np.eye(4), closer
    )
    yield lc, poses
    lc.close()
    graph.close()


def _loop(T: np.ndarray, sigma_rot: float = 0.002, sigma_pos: float = 0.005) -> VerifiedLoop:
    cov = np.diag([sigma_rot**2] * 3 + [sigma_pos**2] * 3)
    return VerifiedLoop(N - 1, 2, T, cov, "visual", 80, 0.8, 0.004)


def test_a_loop_that_fits_the_graph_goes_in(closing) -> None:
    lc, poses = closing
    T_true = invert_pose(poses[2]) @ poses[N - 1]
    lc._judge(_loop(T_true @ make_pose(t=[0.02, 0.0, 0.0])))
    assert lc.graph.loops == [(2, N - 1)]
    event = lc.state.records[0].event
    assert lc.state.records[0].accepted and event["chi2"] < 1.0
    assert event["correction_m"] == pytest.approx(0.02, abs=1e-6)


def test_a_loop_a_metre_off_fails_the_chi_square_gate(closing) -> None:
    """The chain's covariance with the drift allowance (0.5 % of 8.5 m of path) is ~4 cm: a
    metre is twenty sigma."""
    lc, poses = closing
    T_true = invert_pose(poses[2]) @ poses[N - 1]
    lc._judge(_loop(T_true @ make_pose(t=[1.0, 0.0, 0.0])))
    assert lc.graph.loops == []
    assert lc.state.rejected == {"chi-square": 1}
    assert lc.report()["rejected"][0]["rejected"] == "chi-square"


def test_a_loop_that_tilts_a_gravity_aligned_world_fails_the_tilt_gate(closing) -> None:
    """5 deg of roll, with a rotation covariance loose enough for the chi-square gate: where
    the IMU sees gravity, the tilt gate refuses it; where it does not, it goes in."""
    lc, poses = closing
    T_true = invert_pose(poses[2]) @ poses[N - 1]
    tilted = T_true @ make_pose(so3_exp([np.radians(5.0), 0.0, 0.0]))
    lc.gravity_aligned = True
    lc._judge(_loop(tilted, sigma_rot=0.2))
    assert lc.graph.loops == [] and lc.state.rejected == {"tilt": 1}
    lc.gravity_aligned = False
    lc._judge(_loop(tilted, sigma_rot=0.2))
    assert lc.graph.loops == [(2, N - 1)]


def test_the_closer_hears_of_a_refused_loop_and_stops_following_its_revisit(closing) -> None:
    """A loop the closer handed out and the chi-square gate refused: the verdict reaches the
    closer (in order, on its worker), which no longer follows that revisit."""
    lc, poses = closing
    wrong = _loop(invert_pose(poses[2]) @ poses[N - 1] @ make_pose(t=[1.0, 0.0, 0.0]))
    lc.closer._hand_out([wrong])
    assert lc.closer.following is wrong
    lc._judge(wrong)
    assert lc.state.rejected == {"chi-square": 1}
    assert lc.closer.following is None
