"""The pose solvers' compiled kernels against the numpy they replaced, on small cases."""

import numpy as np
import pytest

from iloco.geometry import make_pose, se3_exp, so3_exp
from iloco.odometry.pose_solvers import (
    _horn_rotation,
    _refine_loop,
    _refine_terms,
    _score_hypotheses,
    _solve_damped,
    kabsch,
    ransac_rigid,
)

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 179.5], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("angle", [1e-9, 0.05, 1.0, 3.1])
def test_horn_rotation_equals_kabsch_on_three_points(angle):
    """Minimal samples, noisy and nearly collinear ones included: the quaternion's rotation is
    the SVD's (with its determinant fix) to rounding."""
    rng = np.random.default_rng(7)
    for k in range(200):
        P = rng.normal(size=(3, 3))
        if k % 10 == 0:
            P[2] = P[0] + 0.999 * (P[1] - P[0]) + rng.normal(0, 1e-3, 3)  # nearly collinear
        axis = rng.normal(size=3)
        R_true = so3_exp(axis / np.linalg.norm(axis) * angle)
        Q = P @ R_true.T + rng.normal(size=3) + rng.normal(0, 0.02, (3, 3))
        S = (P - P.mean(0)).T @ (Q - Q.mean(0))
        R = np.empty((3, 3))
        _horn_rotation(S, R)
        np.testing.assert_allclose(R, kabsch(P, Q)[:3, :3], rtol=0, atol=1e-9)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


def test_hypothesis_scores_equal_numpy_kabsch_scores():
    rng = np.random.default_rng(2)
    n = 120
    P = rng.uniform(-2, 2, (n, 3))
    T = make_pose(so3_exp([0.1, -0.3, 0.2]), [0.3, 0.1, -0.2])
    Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.01, (n, 3))
    Q[:30] += rng.normal(0, 0.5, (30, 3))  # outliers
    thr2 = (0.02 + 0.01 * rng.random(n)) ** 2
    idx = rng.integers(0, n, (40, 3))
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 0] != idx[:, 2]) & (idx[:, 1] != idx[:, 2])]
    inl = np.empty((len(idx), n), np.bool_)
    counts = np.empty(len(idx), np.int64)
    _score_hypotheses(P, Q, thr2, idx, inl, counts)
    for k, sample in enumerate(idx):
        Tk = kabsch(P[sample], Q[sample])
        res = P @ Tk[:3, :3].T + Tk[:3, 3] - Q
        expected = np.sum(res * res, axis=1) < thr2
        np.testing.assert_array_equal(inl[k], expected)
        assert counts[k] == expected.sum()
    assert counts.max() >= 60  # a sample of good matches explains most of the 90 good ones


def test_ransac_result_is_a_fixed_point_of_its_refit():
    """The refit loop stops once the inliers repeat: the returned inliers are those of T."""
    rng = np.random.default_rng(5)
    P = rng.uniform(-1, 1, (200, 3))
    T = make_pose(so3_exp([0.2, 0.1, -0.1]), [0.1, 0.0, 0.3])
    Q = P @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 0.005, (200, 3))
    Q[:50] += rng.uniform(-1, 1, (50, 3))
    r = ransac_rigid(P, Q, threshold=0.02)
    assert r is not None
    np.testing.assert_array_equal(r.T, kabsch(P[r.inliers], Q[r.inliers]))
    res = P @ r.T[:3, :3].T + r.T[:3, 3] - Q
    np.testing.assert_array_equal(r.inliers, np.sum(res * res, axis=1) < 0.02**2)
    np.testing.assert_allclose(r.T, T, atol=0.01)


def test_damped_solve_equals_numpy_and_reports_singular():
    rng = np.random.default_rng(1)
    for _ in range(50):
        A = rng.normal(size=(6, 6))
        H = A @ A.T
        g = rng.normal(size=6)
        step = np.empty(6)
        assert _solve_damped(H, 1e-3, g, step)
        expected = np.linalg.solve(H + 1e-3 * np.diag(np.diag(H) + 1e-9), -g)
        np.testing.assert_allclose(step, expected, rtol=1e-9, atol=1e-12)
    assert not _solve_damped(np.zeros((6, 6)), 0.0, np.ones(6), np.empty(6))


def _numpy_refine(T, args, huber, max_iterations):
    """The loop :func:`_refine_loop` replaced: numpy's solve, se3_exp and matrix product."""
    n = len(args[0])
    e_px, r_d, front = np.empty(n), np.empty(n), np.empty(n, np.bool_)
    H, g = np.empty((6, 6)), np.empty(6)

    def evaluate(Tc):
        R, t = Tc[:3, :3].copy(), Tc[:3, 3].copy()
        return _refine_terms(R, t, *args, huber, 0, 0.0, e_px, r_d, front, H, g)

    current = evaluate(T)
    Hc, gc = H.copy(), g.copy()
    iterations, lam = 0, 1e-6
    for iterations in range(1, max_iterations + 1):  # noqa: B007
        step = np.linalg.solve(Hc + lam * np.diag(np.diag(Hc) + 1e-9), -gc)
        T_new = se3_exp(step) @ T
        new = evaluate(T_new)
        if new <= current:
            T, current, Hc, gc = T_new, new, H.copy(), g.copy()
            lam = max(lam / 10.0, 1e-9)
            if np.abs(step).max() < 1e-7:
                break
        else:
            lam *= 10.0
            if lam > 1e4:
                break
    return T, iterations


@pytest.mark.parametrize("max_iterations", [0, 1, 3, 10])
def test_compiled_refinement_loop_equals_the_numpy_loop(max_iterations):
    rng = np.random.default_rng(4)
    n = 80
    uv = rng.uniform([0, 0], [640, 360], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    X = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    T_true = make_pose(so3_exp([0.03, -0.05, 0.02]), [0.05, -0.02, 0.1])
    Pc = X @ T_true[:3, :3].T + T_true[:3, 3]
    x = np.c_[K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2], K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]]
    x += rng.normal(0, 1.0, (n, 2))
    x[:6] += 30.0
    d = Pc[:, 2] + rng.normal(0, 0.02, n)
    d[rng.random(n) < 0.3] = np.nan
    has_d = np.isfinite(d)
    args = (X, x, np.where(has_d, d, 0.0), has_d, np.ones(n), np.full(n, 0.02),
            K[0, 0], K[1, 1], K[0, 2], K[1, 2])  # fmt: skip
    T0 = se3_exp(rng.normal(0, 0.02, 6)) @ T_true
    T_np, it_np = _numpy_refine(T0.copy(), args, 1.345, max_iterations)
    buffers = (np.empty(n), np.empty(n), np.empty(n, np.bool_), np.empty((6, 6)), np.empty(6))
    T_nb, it_nb = _refine_loop(T0.copy(), *args, 1.345, max_iterations, *buffers)
    assert it_nb == it_np
    np.testing.assert_allclose(T_nb, T_np, rtol=0, atol=1e-10)
    if max_iterations >= 3:
        np.testing.assert_allclose(T_nb[:3, 3], T_true[:3, 3], atol=0.01)
