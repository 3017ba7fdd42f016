"""The global pose graph: loops pull drift back (closed form), wrong loops bend nothing."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.backend.imu_params import SIM_PHONE
from iloco.backend.pose_graph import PoseGraph
from iloco.backend.smoother import VisualInertialSmoother, pose_covariance
from iloco.geometry import invert_pose, make_pose, so3_exp
from iloco.sim.imu import synthesize_imu, to_imu_samples
from iloco.sim.motion import make_motion

N = 10
SIGMA_ODO = 0.01
SIGMA_LOOP = 0.005
DRIFT = 0.01  # m of x added to every odometry step


def _out_and_back(drift: float, remove_chi2: float | None = 20.1) -> tuple[PoseGraph, np.ndarray]:
    """5 m out along x and 5 m back, identity rotations; measured steps drift by ``drift``."""
    steps = np.array([1.0] * (N // 2) + [-1.0] * (N // 2))
    measured = steps + drift
    graph = PoseGraph(remove_chi2=remove_chi2)
    x = np.concatenate([[0.0], np.cumsum(measured)])
    for k in range(N + 1):
        graph.add_keyframe(k, float(k), make_pose(t=[x[k], 0.0, 0.0]))
    cov = pose_covariance(1e-5, SIGMA_ODO)
    for k in range(N):
        graph.add_odometry(k, k + 1, make_pose(t=[measured[k], 0.0, 0.0]), cov)
    graph.optimise()
    return graph, measured


def test_one_loop_pulls_the_end_back_as_least_squares_says() -> None:
    graph, measured = _out_and_back(DRIFT)
    before = graph.trajectory().positions[:, 0]
    assert before[-1] == pytest.approx(N * DRIFT, abs=1e-9)
    graph.add_loop(N, 0, np.eye(4), pose_covariance(1e-5, SIGMA_LOOP), kernel=None)
    graph.optimise()
    x = graph.trajectory().positions[:, 0]
    # Closed form: the misclosure d splits between the chain (N sigma_o^2) and the loop.
    d = N * DRIFT
    end = d * SIGMA_LOOP**2 / (N * SIGMA_ODO**2 + SIGMA_LOOP**2)
    correction = (end - d) / N  # each step takes an equal share
    expected = np.concatenate([[0.0], np.cumsum(measured + correction)])
    np.testing.assert_allclose(x, expected, atol=1e-6)
    assert abs(x[-1]) < 0.1 * d
    np.testing.assert_allclose(graph.trajectory().positions[:, 1:], 0.0, atol=1e-9)


def test_a_wrong_loop_with_a_robust_kernel_bends_nothing_much() -> None:
    graph, _ = _out_and_back(0.0)
    before = graph.trajectory().positions
    wrong = make_pose(t=[2.0, 0.5, 0.0])
    graph.add_loop(N, 0, wrong, pose_covariance(1e-3, SIGMA_LOOP))  # Cauchy by default
    graph.optimise()
    moved = np.linalg.norm(graph.trajectory().positions - before, axis=1)
    assert moved.max() < 0.01
    plain, _ = _out_and_back(0.0, remove_chi2=None)
    plain.add_loop(N, 0, wrong, pose_covariance(1e-3, SIGMA_LOOP), kernel=None)
    plain.optimise()
    bent = np.linalg.norm(plain.trajectory().positions - before, axis=1)
    assert bent.max() > 0.5  # the same loop without the kernel (nor removal) folds the path


def test_a_loop_the_optimisation_disagrees_with_is_removed_again() -> None:
    """Without a kernel a wrong loop folds the path; its residual stays far above three
    sigma, so it comes out again and the path is as before; a true loop stays."""
    graph, _ = _out_and_back(0.0)
    before = graph.trajectory().positions
    wrong = make_pose(t=[2.0, 0.5, 0.0])
    graph.add_loop(N, 0, wrong, pose_covariance(1e-3, SIGMA_LOOP), kernel=None)
    graph.optimise()
    assert [(i, j) for i, j, _ in graph.removed_loops] == [(N, 0)]
    assert graph.removed_loops[0][2] > 20.1
    moved = np.linalg.norm(graph.trajectory().positions - before, axis=1)
    assert moved.max() < 1e-6
    kept, _ = _out_and_back(DRIFT)
    kept.add_loop(N, 0, np.eye(4), pose_covariance(1e-5, SIGMA_LOOP), kernel=None)
    kept.optimise()
    assert kept.removed_loops == []
    assert abs(kept.trajectory().positions[-1, 0]) < 0.1 * N * DRIFT


def test_keyframes_wait_for_a_factor_and_errors_are_clear() -> None:
    graph = PoseGraph()
    graph.add_keyframe(0, 0.0, np.eye(4))
    graph.add_keyframe(1, 0.1, make_pose(t=[1.0, 0.0, 0.0]))
    graph.optimise()  # keyframe 1 has no factor yet: it waits, with its guess
    np.testing.assert_allclose(graph.pose(1)[:3, 3], [1.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        graph.add_keyframe(1, 0.2, np.eye(4))
    with pytest.raises(KeyError):
        graph.add_odometry(1, 7, np.eye(4), np.eye(6))
    graph.add_odometry(0, 1, make_pose(t=[0.5, 0.0, 0.0]), pose_covariance(1e-3, 1e-2))
    graph.optimise()
    np.testing.assert_allclose(graph.pose(1)[:3, 3], [0.5, 0.0, 0.0], atol=1e-6)
    assert graph.marginal_covariance(1).shape == (6, 6)
    traj = graph.trajectory()
    assert len(traj) == 2 and np.all(np.diff(traj.timestamps) > 0)


def test_smoother_odometry_builds_the_graph_of_every_keyframe() -> None:
    """Noise-free walk: the smoother's relative estimates chain to the truth in the graph."""
    motion = make_motion("room-loop", duration=12.0, seed=2)
    rec = synthesize_imu(motion, 0.0, 12.0, rate=100.0, seed=2, noise=False)
    knots = rec.knots
    T_wd = np.tile(np.eye(4), (knots.shape[0], 1, 1))
    T_wd[:, :3, :3], T_wd[:, :3, 3] = rec.R_world_from_dev, rec.p_world_dev
    T_dc = invert_pose(motion.T_cam_from_dev)
    T_wc = T_wd @ T_dc
    sm = VisualInertialSmoother(SIM_PHONE, T_dev_from_cam=T_dc, lag=1.0)
    graph = PoseGraph()
    state = sm.initialise(knots[0], T_wd[0], rec.v_world_dev[0])
    graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
    samples = to_imu_samples(rec, "raw")
    n, kf = 0, np.arange(0, len(rec) + 1, 10)
    for a, b in zip(kf[:-1], kf[1:], strict=True):
        while n < len(samples) and samples[n].t < knots[b] - 1e-9:
            sm.add_imu(samples[n])
            n += 1
        rel = invert_pose(T_wc[a]) @ T_wc[b]
        state = sm.add_keyframe(knots[b], (rel, pose_covariance(1e-4, 1e-4)))
        graph.add_keyframe(state.index, state.t, state.T_world_from_dev)
        T_ij, cov = sm.relative(state.index - 1, state.index)
        graph.add_odometry(state.index - 1, state.index, T_ij, cov)
        graph.optimise(iterations=1)
    traj = graph.trajectory()
    assert len(traj) == len(kf) > len(sm.window())  # the graph keeps what the smoother forgot
    err = np.linalg.norm(traj.positions - T_wd[kf][:, :3, 3], axis=1)
    assert err.max() < 1e-3


def test_a_free_edge_lets_one_loop_move_the_whole_stretch_after_it() -> None:
    """A kidnap: the odometry into keyframe 10 is free (1 rad, 10 m) and its guess is 2.5 m
    and 90 deg off; one loop from keyframe 14 to keyframe 4 (the truth: the same place)
    moves keyframes 10-19 rigidly onto the truth, and the graph's tight priors beside the
    free edge leave it solvable (a Cholesky factorisation found it indeterminate)."""
    graph = PoseGraph()
    tight = pose_covariance(1e-3, 1e-3)
    truth = [make_pose(t=[float(k % 10), 0.0, 0.0]) for k in range(20)]  # two passes
    kidnap = make_pose(so3_exp([0.0, 0.0, np.pi / 2]), [1.5, 2.0, 0.0])
    guess = truth[:10] + [kidnap @ T for T in truth[10:]]  # the stretch after: rigidly off
    for k, T in enumerate(guess):
        graph.add_keyframe(k, float(k), T)
    for k in range(19):
        cov = pose_covariance(1.0, 10.0) if k + 1 == 10 else tight
        graph.add_odometry(k, k + 1, invert_pose(guess[k]) @ guess[k + 1], cov)
    graph.optimise()
    graph.add_loop(4, 14, invert_pose(truth[4]) @ truth[14], pose_covariance(0.01, 0.01), None)
    graph.optimise(iterations=5)
    moved = graph.trajectory().poses
    for k in range(20):
        assert np.linalg.norm(moved[k, :3, 3] - truth[k][:3, 3]) < 0.01, k
