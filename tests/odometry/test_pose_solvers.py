"""The pose solvers on small synthetic cases whose answer is known."""

import numpy as np
import pytest

from iloco.geometry import invert_pose, make_pose, rotation_angle, se3_exp, so3_exp
from iloco.odometry.pose_solvers import (
    kabsch,
    pnp_ransac,
    pose_covariance,
    ransac_rigid,
    refine_pose,
    reprojection_errors,
)

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 179.5], [0.0, 0.0, 1.0]])
T_TRUE = make_pose(so3_exp([0.05, -0.1, 0.03]), [0.12, -0.04, 0.2])


def _pose_error(A, B):
    D = invert_pose(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(np.degrees(rotation_angle(D[:3, :3])))


def _scene(n, rng):
    """Points 1-4 m in front of a camera, and the same points in a moved camera."""
    uv = rng.uniform([0, 0], [640, 360], (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    ref = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z]
    return ref


def _project(T, X):
    Pc = X @ T[:3, :3].T + T[:3, 3]
    return np.c_[K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2], K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]]


def test_kabsch_recovers_a_rigid_transform_from_noisy_points():
    rng = np.random.default_rng(1)
    src = rng.uniform(-1, 1, (200, 3))
    dst = src @ T_TRUE[:3, :3].T + T_TRUE[:3, 3] + rng.normal(0, 0.002, (200, 3))
    T = kabsch(src, dst)
    dt, dr = _pose_error(T, T_TRUE)
    assert dt < 1e-3 and dr < 0.05
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


def test_kabsch_is_exact_without_noise_and_never_reflects():
    rng = np.random.default_rng(2)
    src = rng.uniform(-1, 1, (4, 3))
    dst = src @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]
    assert np.allclose(kabsch(src, dst), T_TRUE, atol=1e-10)
    # A mirrored set has no rotation that fits: the result must still be a rotation.
    T = kabsch(src, src * [1, 1, -1])
    assert np.isclose(np.linalg.det(T[:3, :3]), 1.0)


def test_ransac_rejects_outliers():
    rng = np.random.default_rng(3)
    src = rng.uniform(-2, 2, (150, 3))
    dst = src @ T_TRUE[:3, :3].T + T_TRUE[:3, 3] + rng.normal(0, 0.003, (150, 3))
    bad = rng.random(150) < 0.4
    dst[bad] += rng.uniform(-1, 1, (bad.sum(), 3))
    result = ransac_rigid(src, dst, threshold=0.02, rng=np.random.default_rng(0))
    assert result is not None
    dt, dr = _pose_error(result.T, T_TRUE)
    assert dt < 3e-3 and dr < 0.1
    truly_good = ~bad | (
        np.linalg.norm(dst - (src @ T_TRUE[:3, :3].T + T_TRUE[:3, 3]), axis=1) < 0.02
    )
    assert np.mean(result.inliers == truly_good) > 0.97
    # Plain Kabsch on the same data is pulled far off by the outliers.
    assert _pose_error(kabsch(src, dst), T_TRUE)[0] > 10 * dt


def test_ransac_needs_three_matches():
    assert ransac_rigid(np.zeros((2, 3)), np.zeros((2, 3))) is None


def test_pnp_on_synthetic_projections_with_outliers():
    rng = np.random.default_rng(4)
    X = _scene(120, rng)
    uv = _project(T_TRUE, X) + rng.normal(0, 0.5, (120, 2))
    bad = rng.random(120) < 0.3
    uv[bad] = rng.uniform([0, 0], [640, 360], (bad.sum(), 2))
    result = pnp_ransac(X, uv, K, threshold_px=2.0)
    assert result is not None
    dt, dr = _pose_error(result.T, T_TRUE)
    assert dt < 0.02 and dr < 0.5
    assert result.inliers[~bad].mean() > 0.9 and result.inliers[bad].mean() < 0.1


def test_refinement_reduces_reprojection_error_and_finds_the_pose():
    rng = np.random.default_rng(5)
    X = _scene(200, rng)
    uv = _project(T_TRUE, X) + rng.normal(0, 0.5, (200, 2))
    uv[:10] += 40.0  # outliers the Huber loss must shrug off
    start = se3_exp([0.01, -0.01, 0.005, 0.03, 0.02, -0.02]) @ T_TRUE
    ref = refine_pose(start, X, uv, K, sigma_px=0.5, huber=2.0)
    before = np.median(reprojection_errors(start, X, uv, K))
    after = np.median(reprojection_errors(ref.T_cam_from_ref, X, uv, K))
    assert after < 0.25 * before
    assert ref.final_rms_px < ref.initial_rms_px
    dt, dr = _pose_error(ref.T_cam_from_ref, T_TRUE)
    assert dt < 0.01 and dr < 0.1
    assert not ref.inliers[:10].any() and ref.inliers[10:].mean() > 0.95


def test_depth_residuals_pin_the_translation():
    """Measured depths in the moved camera make a short baseline's translation sharper."""
    rng = np.random.default_rng(6)
    X = _scene(150, rng)
    T = make_pose(so3_exp([0.01, 0.02, 0.0]), [0.02, 0.0, 0.05])
    uv = _project(T, X) + rng.normal(0, 1.0, (150, 2))
    z = (X @ T[:3, :3].T + T[:3, 3])[:, 2] + rng.normal(0, 0.005, 150)
    without = refine_pose(np.eye(4), X, uv, K, huber=3.0)
    with_depth = refine_pose(np.eye(4), X, uv, K, depths=z, depth_sigma=0.005, huber=3.0)
    assert _pose_error(with_depth.T_cam_from_ref, T)[0] < 0.005
    assert np.trace(with_depth.covariance[3:, 3:]) < np.trace(without.covariance[3:, 3:])


def test_covariance_is_symmetric_psd_and_shrinks_with_more_points():
    rng = np.random.default_rng(7)
    traces = []
    for n in (30, 300):
        X = _scene(n, rng)
        uv = _project(T_TRUE, X) + rng.normal(0, 1.0, (n, 2))
        cov = refine_pose(T_TRUE, X, uv, K).covariance
        assert cov.shape == (6, 6)
        assert np.allclose(cov, cov.T)
        assert np.linalg.eigvalsh(cov).min() > 0
        traces.append(np.trace(cov))
    assert traces[1] < 0.3 * traces[0]


def test_covariance_matches_the_scatter_of_estimates():
    """The reported sigma is the spread the estimate really has (within a factor 1.5)."""
    rng = np.random.default_rng(8)
    X = _scene(100, rng)
    clean = _project(T_TRUE, X)
    errors, covs = [], []
    for _ in range(60):
        uv = clean + rng.normal(0, 1.0, clean.shape)
        ref = refine_pose(T_TRUE, X, uv, K, sigma_px=1.0, huber=10.0)
        D = ref.T_cam_from_ref @ invert_pose(T_TRUE)  # left perturbation, as documented
        errors.append(np.r_[np.array([D[2, 1], D[0, 2], D[1, 0]]), D[:3, 3]])
        covs.append(ref.covariance)
    empirical = np.cov(np.array(errors).T)
    reported = np.mean(covs, axis=0)
    ratio = np.sqrt(np.diag(empirical) / np.diag(reported))
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_pose_covariance_of_a_rank_deficient_information_is_finite():
    H = np.diag([1e4, 1e4, 1e4, 1e4, 1e4, 0.0])
    cov = pose_covariance(H)
    assert np.all(np.isfinite(cov)) and np.linalg.eigvalsh(cov).min() > 0
    assert cov[5, 5] > 1e3 * cov[0, 0]


@pytest.mark.parametrize("n", [2])
def test_refinement_needs_points(n):
    with pytest.raises(ValueError):
        refine_pose(np.eye(4), np.ones((n, 3)), np.ones((n, 2)), K)


def test_pose_chi2_ignores_directions_one_estimate_cannot_see():
    from iloco.geometry import se3_exp
    from iloco.odometry.pose_solvers import pose_chi2

    T = se3_exp(np.array([0.1, -0.2, 0.05, 0.3, 0.1, 2.0]))
    sharp = np.eye(6) * 1e-4  # 1 cm, 0.01 rad
    off_x = T @ se3_exp(np.array([0, 0, 0, 0.05, 0, 0]))  # 5 cm along x
    # 5 cm apart with 1 cm sigma each: 0.05^2 / (2 * 1e-4).
    assert np.isclose(pose_chi2(off_x, sharp, T, sharp), 12.5)
    assert pose_chi2(T, sharp, T, sharp) < 1e-12
    blind_x = sharp.copy()
    blind_x[3, 3] = 1.0  # one estimate cannot see x (a plain wall)
    assert pose_chi2(off_x, sharp, T, blind_x) < 0.01
    assert np.isinf(pose_chi2(T, np.zeros((6, 6)), T, np.zeros((6, 6))))


@pytest.mark.parametrize("mode", [0, 1])
def test_compiled_normal_equations_match_the_written_out_jacobians(mode):
    """The refinement's one-pass kernel against J^T W J / J^T W r from :func:`_jacobians`,
    with Huber weights (mode 0) and with 0/1 inlier weights (mode 1), outliers, points
    without depth and one behind the camera included."""
    from iloco.odometry.pose_solvers import _jacobians, _refine_terms

    rng = np.random.default_rng(3)
    n = 60
    X = _scene(n, rng)
    X[0, 2] = -1.0  # behind the camera
    T = se3_exp(rng.normal(0, 0.02, 6)) @ T_TRUE
    Pc = X @ T[:3, :3].T + T[:3, 3]
    x = np.c_[K[0, 0] * Pc[:, 0] / Pc[:, 2] + K[0, 2], K[1, 1] * Pc[:, 1] / Pc[:, 2] + K[1, 2]]
    x += rng.normal(0, 1.5, (n, 2))
    x[1:8] += 40.0  # outliers
    d = Pc[:, 2] + rng.normal(0, 0.03, n)
    d[rng.random(n) < 0.3] = np.nan
    has_d = np.isfinite(d)
    psig = 1.2 ** rng.integers(0, 3, n).astype(float)
    dsig = np.full(n, 0.02)
    huber, chi = 2.0, 3.0
    e_px, r_d, front = np.empty(n), np.empty(n), np.empty(n, bool)
    H, g = np.empty((6, 6)), np.empty(6)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    args = (T[:3, :3].copy(), T[:3, 3].copy(), X, x, np.where(has_d, d, 0.0), has_d, psig, dsig)
    cost = _refine_terms(*args, fx, fy, cx, cy, huber, mode, chi, e_px, r_d, front, H, g)

    ok = Pc[:, 2] > 1e-6
    z = np.where(ok, Pc[:, 2], 1.0)
    ru = (fx * Pc[:, 0] / z + cx - x[:, 0]) / psig
    rv = (fy * Pc[:, 1] / z + cy - x[:, 1]) / psig
    rd = np.where(has_d, (Pc[:, 2] - np.where(has_d, d, 0.0)) / dsig, 0.0)
    e = np.hypot(ru, rv)
    np.testing.assert_allclose(e_px, e)
    np.testing.assert_array_equal(front, ok)
    if mode == 0:
        w = np.where(e <= huber, 1.0, huber / e) * ok
        wd = np.where(np.abs(rd) <= huber, 1.0, huber / np.maximum(np.abs(rd), 1e-12))
        wd = wd * (has_d & ok)
    else:
        w = ((e < chi) & ok).astype(float)
        wd = ((w > 0) & has_d & (np.abs(rd) < chi)).astype(float)
    Ju, Jv, Jd = _jacobians(np.where(ok[:, None], Pc, [0.0, 0.0, 1.0]), fx, fy)
    J = np.concatenate([Ju / psig[:, None], Jv / psig[:, None], Jd / dsig[:, None]])
    W = np.concatenate([w, w, wd])
    r = np.concatenate([ru, rv, rd])
    np.testing.assert_allclose(H, (J * W[:, None]).T @ J, rtol=1e-10, atol=1e-6)
    np.testing.assert_allclose(g, (J * W[:, None]).T @ r, rtol=1e-10, atol=1e-6)

    def rho(a):
        return np.where(a <= huber, 0.5 * a * a, huber * (a - 0.5 * huber)).sum()

    assert cost == pytest.approx(rho(np.where(ok, e, 1e3)) + rho(np.abs(rd[has_d & ok])))
