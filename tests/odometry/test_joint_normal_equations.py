"""The compiled visual normal equations against their definition from the residuals and
Jacobians (points behind the camera, missing depths, Huber and given weights)."""

import numpy as np
import pytest

from iloco.geometry import se3_exp
from iloco.odometry.joint import (
    VisualTerms,
    visual_jacobians,
    visual_normal_equations,
    visual_residuals,
)

K = np.array([[500.0, 0, 320], [0, 480.0, 180], [0, 0, 1]])


def _reference(T, terms, huber, weights=None):
    """H, b and the error magnitudes written out from the residuals and Jacobians."""
    r_px, r_d, front, P = visual_residuals(T, terms)
    e_px = np.where(front, np.hypot(r_px[:, 0], r_px[:, 1]), np.inf)
    e_d = np.abs(r_d)
    has_d = np.isfinite(terms.depths) & front

    def huber_w(e):
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-12))

    w_px = (huber_w(e_px) if weights is None else weights) * front
    w_d = (huber_w(e_d) if weights is None else weights) * has_d
    Ju, Jv, Jd = visual_jacobians(np.where(front[:, None], P, [0.0, 0.0, 1.0]), terms.K)
    H, b = np.zeros((6, 6)), np.zeros(6)
    for i in range(len(P)):
        rows = (
            (Ju[i] / terms.sigma_px[i], r_px[i, 0] if front[i] else 0.0, w_px[i]),
            (Jv[i] / terms.sigma_px[i], r_px[i, 1] if front[i] else 0.0, w_px[i]),
            (Jd[i] / terms.depth_sigma[i], r_d[i], w_d[i]),
        )
        for j, r, w in rows:
            H += w * np.outer(j, j)
            b += w * j * r
    return H, b, e_px, np.where(has_d, e_d, np.inf)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("given_weights", [False, True])
def test_compiled_normal_equations_equal_their_definition(seed, given_weights):
    rng = np.random.default_rng(seed)
    n = 120
    X = rng.normal(0, 1, (n, 3)) + [0, 0, 3]
    X[:8, 2] = -1.0  # behind the camera
    pixels = rng.uniform(0, 640, (n, 2)) * [1, 0.56]
    depths = np.where(rng.random(n) < 0.6, rng.uniform(1, 5, n), np.nan)
    terms = VisualTerms.make(
        X, pixels, K, rng.uniform(0.5, 2, n), depths, rng.uniform(0.01, 0.05, n)
    )
    T = se3_exp(rng.normal(0, 0.1, 6))
    weights = (rng.random(n) < 0.7).astype(float) if given_weights else None
    H, b, e_px, e_d = visual_normal_equations(T, terms, 2.0, weights)
    H0, b0, e_px0, e_d0 = _reference(T, terms, 2.0, weights)
    scale = np.abs(H0).max()
    np.testing.assert_allclose(H, H0, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(b, b0, rtol=0, atol=1e-12 * np.abs(b0).max())
    np.testing.assert_array_equal(np.isinf(e_px), np.isinf(e_px0))
    np.testing.assert_allclose(e_px[np.isfinite(e_px0)], e_px0[np.isfinite(e_px0)], rtol=1e-12)
    np.testing.assert_array_equal(np.isinf(e_d), np.isinf(e_d0))
    np.testing.assert_allclose(e_d[np.isfinite(e_d0)], e_d0[np.isfinite(e_d0)], rtol=1e-12)
    assert np.isinf(e_px[:8]).all()  # behind the camera: no error, no weight
