"""The compiled SE(3) kernels agree with :mod:`iloco.geometry` at every angle range."""

from __future__ import annotations

import numpy as np
import pytest

from iloco.geometry import se3_exp, se3_log, so3_log
from iloco.odometry.lie_kernels import (
    compose_kernel,
    se3_exp_kernel,
    se3_log_kernel,
    so3_log_kernel,
    solve_small_kernel,
)

# Rotation angles from the Taylor ranges (below 1e-5 and 1e-2) through the closed forms to
# the symmetric-part branch near pi.
ANGLES = [0.0, 3e-7, 4e-6, 2e-3, 9e-3, 0.3, 1.5, 3.0, np.pi - 1e-4]


def _tangent(rng: np.random.Generator, angle: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return np.concatenate([axis / np.linalg.norm(axis) * angle, rng.normal(size=3)])


@pytest.mark.parametrize("angle", ANGLES)
def test_exp_and_log_equal_geometry(angle: float) -> None:
    rng = np.random.default_rng(int(angle * 1e6) % 1000)
    for _ in range(5):
        xi = _tangent(rng, angle)
        T = se3_exp(xi)
        np.testing.assert_allclose(se3_exp_kernel(xi), T, rtol=0, atol=1e-14)
        np.testing.assert_allclose(se3_log_kernel(T), se3_log(T), rtol=0, atol=1e-12)
        np.testing.assert_allclose(so3_log_kernel(T[:3, :3]), so3_log(T[:3, :3]), atol=1e-12)
        np.testing.assert_allclose(se3_log_kernel(se3_exp_kernel(xi)), xi, atol=1e-8)


def test_compose_equals_the_matrix_product() -> None:
    A = se3_exp(np.array([0.3, -0.2, 0.9, 1.0, -2.0, 0.5]))
    B = se3_exp(np.array([-1.1, 0.4, 0.2, 0.3, 0.1, -0.7]))
    np.testing.assert_allclose(compose_kernel(A, B), A @ B, rtol=0, atol=1e-15)


def test_small_solve_equals_numpy_and_reports_a_singular_system() -> None:
    rng = np.random.default_rng(4)
    for n in (1, 3, 6):
        A = rng.normal(size=(n, n)) + n * np.eye(n)
        r = rng.normal(size=n)
        x = np.empty(n)
        assert solve_small_kernel(A, r, x)
        np.testing.assert_allclose(x, np.linalg.solve(A, r), rtol=1e-12, atol=1e-12)
    singular = np.array([[1.0, 2.0], [2.0, 4.0]])
    assert not solve_small_kernel(singular, np.ones(2), np.empty(2))
