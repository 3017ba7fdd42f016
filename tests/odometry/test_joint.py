"""The joint visual + depth-plane pose solve: known poses from synthetic matches and planes."""

import numpy as np
import pytest

from iloco.geometry import invert_pose, rotation_angle, se3_exp
from iloco.odometry import icp
from iloco.odometry.joint import (
    VisualTerms,
    icp_depth_stages,
    joint_refine,
    plane_depth_terms,
    visual_jacobians,
    visual_residuals,
)
from iloco.types import Intrinsics

K = np.array([[500.0, 0, 320], [0, 500.0, 180], [0, 0, 1]])
# The true pose of the current camera in the reference frame, and a start 2 cm / 1.5 deg off.
T_TRUE = se3_exp(np.array([0.02, -0.05, 0.03, 0.10, -0.04, 0.06]))
T_START = T_TRUE @ se3_exp(np.array([0.015, -0.01, 0.02, 0.015, 0.012, -0.01]))


def _errors(T_est, T_ref=T_TRUE):
    E = invert_pose(T_ref) @ T_est
    return float(np.linalg.norm(E[:3, 3])), float(np.degrees(rotation_angle(E[:3, :3])))


def _matches(points_ref, T_ref_from_cur=T_TRUE, noise_px=0.0, seed=0):
    """Exact (or noisy) pixels of reference-frame points in the current camera."""
    P = points_ref @ invert_pose(T_ref_from_cur)[:3, :3].T + invert_pose(T_ref_from_cur)[:3, 3]
    uv = P[:, :2] / P[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    uv += np.random.default_rng(seed).normal(0, noise_px, uv.shape)
    return uv


def _wall_points(n, z=2.0, seed=1, size=1.5):
    """Points on the wall z = ``z`` of the reference frame (its normal along the view)."""
    xy = np.random.default_rng(seed).uniform(-size, size, (n, 2))
    return np.c_[xy, np.full(n, z)]


def _plane(normal, offset, n=400, seed=2, T_ref_from_cur=T_TRUE):
    """Current-frame points sampled on the reference plane ``normal . q = offset``."""
    normal = np.asarray(normal, float) / np.linalg.norm(normal)
    rng = np.random.default_rng(seed)
    a = np.cross(normal, [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0])
    a /= np.linalg.norm(a)
    c = np.cross(normal, a)
    q = offset * normal + rng.uniform(-1, 1, (n, 1)) * a + rng.uniform(-1, 1, (n, 1)) * c
    T_cur_from_ref = invert_pose(T_ref_from_cur)
    p = q @ T_cur_from_ref[:3, :3].T + T_cur_from_ref[:3, 3]
    return p, np.tile(normal, (n, 1)), np.full(n, offset)


def test_visual_jacobians_match_finite_differences():
    X = _wall_points(5) + [0, 0, 0.3]
    terms = VisualTerms.make(X, _matches(X), K, depths=np.full(5, 2.0))
    r0, d0, _, P = visual_residuals(T_TRUE, terms)
    Ju, Jv, Jd = visual_jacobians(P, K)
    eps = 1e-6
    for j in range(6):
        step = np.zeros(6)
        step[j] = eps
        r1, d1, _, _ = visual_residuals(T_TRUE @ se3_exp(step), terms)
        np.testing.assert_allclose((r1[:, 0] - r0[:, 0]) / eps, Ju[:, j], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose((r1[:, 1] - r0[:, 1]) / eps, Jv[:, j], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose((d1 - d0) / eps * terms.depth_sigma, Jd[:, j], atol=1e-4)


def test_plane_terms_jacobian_matches_finite_differences():
    p, n, d = _plane([0.2, -0.3, -1.0], 2.0, n=20)
    terms = plane_depth_terms(p, n, d, sigma=1.0)
    T = T_START

    def residuals(T):
        return np.einsum("ij,ij->i", n, p @ T[:3, :3].T + T[:3, 3]) - d

    H, b, _, _ = terms(T)
    r0 = residuals(T)
    J = np.stack([(residuals(T @ se3_exp(np.eye(6)[j] * 1e-7)) - r0) / 1e-7 for j in range(6)], 1)
    np.testing.assert_allclose(J.T @ J, H, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(J.T @ r0, b, rtol=1e-4, atol=1e-8)


def test_many_visual_matches_alone_recover_the_pose():
    X = np.r_[_wall_points(60), _wall_points(40, z=3.5, seed=3)]
    terms = VisualTerms.make(X, _matches(X, noise_px=0.3), K, sigma_px=0.3)
    res = joint_refine(T_START, terms, scale_m=2.0)
    dist, ang = _errors(res.T_ref_from_cur)
    assert dist < 0.005 and ang < 0.1, (dist, ang)  # 0.3 px noise on 100 points
    assert res.inliers.all() and not res.degenerate


def test_three_planes_alone_recover_the_pose():
    planes = (([0, 0, -1.0], -2.5), ([1.0, 0, 0], 1.2), ([0, 1.0, 0], 1.0))
    parts = [plane_depth_terms(*_plane(nrm, off, seed=k), sigma=0.001) for k, (nrm, off) in
             enumerate(planes)]  # fmt: skip

    def corner(T):
        eqs = [part(T) for part in parts]
        return sum(q[0] for q in eqs), sum(q[1] for q in eqs), 1200, eqs[0][3]

    res = joint_refine(T_START, None, [(corner, 8)], scale_m=2.0)
    dist, ang = _errors(res.T_ref_from_cur)
    assert dist < 1e-6 and ang < 1e-4, (dist, ang)  # exact planes: exact pose
    assert not res.degenerate


def test_few_matches_and_one_wall_together_fix_what_each_alone_cannot():
    """Two matches (4 equations) leave two directions free; a wall fixes only its normal
    and tilts. Together they fix all six."""
    X = np.array([[-0.4, 0.1, 2.0], [0.5, -0.3, 2.0]])
    visual = VisualTerms.make(X, _matches(X), K)
    wall = plane_depth_terms(*_plane([0, 0, -1.0], -2.0), sigma=0.002)

    only_vision = joint_refine(T_START, visual, scale_m=2.0)
    only_wall = joint_refine(T_START, None, [(wall, 8)], scale_m=2.0)
    both = joint_refine(T_START, visual, [(wall, 8)], scale_m=2.0)
    assert only_vision.degenerate and only_wall.degenerate
    assert _errors(only_wall.T_ref_from_cur)[0] > 0.01  # in-wall offset kept from the start
    dist, ang = _errors(both.T_ref_from_cur)
    assert dist < 1e-5 and ang < 1e-3, (dist, ang)
    assert not both.degenerate and both.inliers.all()
    # The covariance is small in every direction (sigma under 1 cm and 0.5 deg).
    sig = np.sqrt(np.diag(both.covariance))
    assert sig[3:].max() < 0.01 and np.degrees(sig[:3].max()) < 0.5, sig


def test_prior_decides_the_directions_nothing_sees():
    wall = plane_depth_terms(*_plane([0, 0, -1.0], -2.0), sigma=0.002)
    T_prior = T_TRUE @ se3_exp(np.array([0, 0, 0.0, 0.03, 0.0, 0.0]))  # 3 cm along the wall
    prior = (T_prior, np.diag([1e2] * 3 + [1e4] * 3))
    res = joint_refine(T_START, None, [(wall, 8)], prior=prior, scale_m=2.0)
    # In the reference frame: the distance to the wall (z) from the wall, the position along
    # the wall (x, y) from the prior.
    off = res.T_ref_from_cur[:3, 3] - T_TRUE[:3, 3]
    off_prior = T_prior[:3, 3] - T_TRUE[:3, 3]
    assert abs(off[2]) < 1e-4 and np.abs(off[:2] - off_prior[:2]).max() < 2e-3, off
    assert res.degenerate  # the data alone still cannot see x


def test_a_wrong_match_is_outweighed():
    X = _wall_points(12, seed=4)
    uv = _matches(X, noise_px=0.5)
    uv[0] += (40.0, -25.0)  # one wrong match
    visual = VisualTerms.make(X, uv, K, sigma_px=0.5)
    wall = plane_depth_terms(*_plane([0, 0, -1.0], -2.0), sigma=0.002)
    res = joint_refine(T_START, visual, [(wall, 8)], scale_m=2.0)
    dist, ang = _errors(res.T_ref_from_cur)
    assert dist < 0.01 and ang < 0.3, (dist, ang)
    assert not res.inliers[0] and res.inliers[1:].all()


def _wall_depth(T_ref_from_cam, intr: Intrinsics, z_wall=2.0):
    """Depth map of the wall z = z_wall (reference frame) seen from a camera."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    R, t = T_ref_from_cam[:3, :3], T_ref_from_cam[:3, 3]
    d_ref = rays @ R.T
    s = (z_wall - t[2]) / d_ref[..., 2]  # ray length factor to the wall
    return (s * rays[..., 2]).astype(np.float32)


@pytest.mark.parametrize("n_matches", [3, 6])
def test_icp_stages_on_depth_maps_and_a_few_matches(n_matches):
    """Real depth ICP terms (pyramids of two wall depth maps) with a handful of matches."""
    intr = Intrinsics(160.0, 160.0, 159.5, 89.5, 320, 180)
    ref = icp.prepare(_wall_depth(np.eye(4), intr), intr, None, icp.IcpConfig())
    cur = icp.prepare(_wall_depth(T_TRUE, intr), intr, None, icp.IcpConfig())
    X = _wall_points(n_matches, seed=5, size=0.8)
    visual = VisualTerms.make(X, _matches(X, noise_px=0.2), K, sigma_px=0.5)
    res = joint_refine(T_START, visual, icp_depth_stages(ref, cur), scale_m=2.0)
    dist, ang = _errors(res.T_ref_from_cur)
    assert dist < 0.005 and ang < 0.2, (dist, ang)
    assert res.pairs > 1000
    # ICP alone, from the same start, keeps the in-wall error of its start.
    alone = icp.icp_align_pyramids(ref, cur, T_START)
    assert alone.degenerate and _errors(alone.T_ref_from_cur)[0] > 0.01
