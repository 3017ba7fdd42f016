"""Keyframes placed from more than one keyframe: pose fusion, the bundle adjustment (solver
on synthetic scenes, with relative-pose priors and covariances), the local map (association
across the map, merging, culling, its window), and anchored keyframes in the RGB-D VO on a
simulated room loop against ground truth."""

from dataclasses import replace

import numpy as np
import pytest

from iloco.geometry import invert_pose, make_pose, se3_exp, se3_log, so3_exp
from iloco.odometry.bundle import PosePrior, bundle_adjust
from iloco.odometry.local_map import LocalMap
from iloco.odometry.settings import LocalMapConfig
from iloco.types import Intrinsics

K = Intrinsics(500.0, 500.0, 320.0, 180.0, 640, 360)


def _scene(n_kf=4, n_pt=300, seed=0):
    """Cameras walking sideways along x, looking along +z at points 1.5-4 m away."""
    rng = np.random.default_rng(seed)
    poses = np.array(
        [make_pose(so3_exp([0.0, 0.02 * k, 0.0]), [0.08 * k, 0.01 * k, 0.0]) for k in range(n_kf)]
    )
    X = np.c_[rng.uniform(-2, 2.3, n_pt), rng.uniform(-1.2, 1.2, n_pt), rng.uniform(1.5, 4, n_pt)]
    return poses, X


def _observe(poses, X, rng=None, px_noise=0.0, depth_noise=0.0):
    kf, pt, uv, depth = [], [], [], []
    for k, T in enumerate(poses):
        Pc = (X - T[:3, 3]) @ T[:3, :3]
        u = K.fx * Pc[:, 0] / Pc[:, 2] + K.cx
        v = K.fy * Pc[:, 1] / Pc[:, 2] + K.cy
        ok = (u > 0) & (u < K.width) & (v > 0) & (v < K.height)
        idx = np.flatnonzero(ok)
        kf.append(np.full(len(idx), k))
        pt.append(idx)
        obs = np.c_[u[idx], v[idx]]
        z = Pc[idx, 2].copy()
        if rng is not None:
            obs = obs + px_noise * rng.standard_normal(obs.shape)
            z = z + depth_noise * rng.standard_normal(z.shape)
        uv.append(obs)
        depth.append(z)
    return (np.concatenate(a) for a in (kf, pt, uv, depth))


def _pose_error(A, B):
    E = invert_pose(A) @ B
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(se3_log(E)[:3]))


def test_bundle_adjustment_recovers_perturbed_poses_and_points_exactly():
    poses, X = _scene()
    kf, pt, uv, depth = _observe(poses, X)
    depth[::2] = np.nan  # half the observations without depth: reprojection alone
    rng = np.random.default_rng(2)
    start = poses.copy()
    for k in range(1, len(poses)):
        xi = np.r_[0.01 * rng.standard_normal(3), 0.02 * rng.standard_normal(3)]
        start[k] = poses[k] @ se3_exp(xi)
    X0 = X + 0.02 * rng.standard_normal(X.shape)
    fixed = np.array([True, False, False, False])
    res = bundle_adjust(
        start, fixed, X0, kf, pt, uv, depth, np.ones(len(kf)), np.full(len(kf), 0.01),
        np.tile([K.fx, K.fy, K.cx, K.cy], (len(poses), 1)), iterations=15,
    )  # fmt: skip
    assert res.final_cost < 1e-6 * res.initial_cost
    np.testing.assert_array_equal(res.poses[0], start[0])  # the fixed one stays
    for k in range(1, len(poses)):
        dt, dr = _pose_error(poses[k], res.poses[k])
        assert dt < 1e-5 and dr < 1e-6, (k, dt, dr)
    # Points seen once without depth lie anywhere on their ray; the others are fixed.
    seen = np.bincount(pt, minlength=len(X))
    with_depth = np.bincount(pt, weights=np.isfinite(depth), minlength=len(X))
    determined = (seen >= 2) | (with_depth > 0)
    assert determined.sum() > 200
    np.testing.assert_allclose(res.points[determined], X[determined], atol=1e-4)


def test_bundle_adjustment_shrugs_off_outliers_and_beats_a_single_view():
    """With noise and 5 % gross outliers, the refined last pose is better than the start and
    within 2 mm / 0.05 deg of the truth (1 px, 1 cm noise; its start was 2 cm off)."""
    poses, X = _scene(n_kf=5, n_pt=400, seed=3)
    rng = np.random.default_rng(4)
    kf, pt, uv, depth = _observe(poses, X, rng, px_noise=1.0, depth_noise=0.01)
    bad = rng.random(len(kf)) < 0.05
    uv[bad] += rng.uniform(-40, 40, (int(bad.sum()), 2))
    start = poses.copy()
    start[-1] = poses[-1] @ se3_exp([0.005, -0.004, 0.003, 0.02, -0.01, 0.01])
    X0 = X + 0.01 * rng.standard_normal(X.shape)
    fixed = np.array([True, True, False, False, False])
    res = bundle_adjust(
        start, fixed, X0, kf, pt, uv, depth, np.ones(len(kf)), np.full(len(kf), 0.01),
        np.tile([K.fx, K.fy, K.cx, K.cy], (len(poses), 1)), huber=2.0, iterations=10,
    )  # fmt: skip
    dt, dr = _pose_error(poses[-1], res.poses[-1])
    assert dt < 0.002 and np.degrees(dr) < 0.05, (dt, np.degrees(dr))
    assert (res.chi_px[bad] > 4).mean() > 0.8  # the outliers stand out after refinement


def _features(T, X, desc, rng, px_noise=0.5, depth_noise=0.01):
    Pc = (X - T[:3, 3]) @ T[:3, :3]
    u = K.fx * Pc[:, 0] / Pc[:, 2] + K.cx
    v = K.fy * Pc[:, 1] / Pc[:, 2] + K.cy
    idx = np.flatnonzero((u > 5) & (u < K.width - 5) & (v > 5) & (v < K.height - 5))
    uv = np.c_[u[idx], v[idx]] + px_noise * rng.standard_normal((len(idx), 2))
    z = Pc[idx, 2] + depth_noise * rng.standard_normal(len(idx))
    return uv, desc[idx], np.zeros(len(idx), np.int32), z


def _map_add(lm, k, T, X, desc, rng, guess=None, **kw):
    """Keyframe ``k`` seen from the true pose ``T``, placed at ``guess`` (default: ``T``)."""
    uv, d, octave, z = _features(T, X, desc, rng, **kw)
    return lm.add_keyframe(float(k), T if guess is None else guess, K, uv, d, octave, z)


def test_local_map_cuts_the_error_a_new_keyframe_brings():
    """Keyframes placed with a 4 mm error each (as one-frame tracking does) come out of the
    window closer to the truth: the keyframes they share landmarks with hold them."""
    poses, X = _scene(n_kf=8, n_pt=600, seed=5)
    rng = np.random.default_rng(6)
    desc = rng.integers(0, 256, (len(X), 32), dtype=np.uint8)
    lm = LocalMap(LocalMapConfig(window=5))
    before, after = [], []
    for k, T in enumerate(poses):
        guess = T.copy()
        if k > 0:
            noise = np.r_[0.0015 * rng.standard_normal(3), 0.004 * rng.standard_normal(3)]
            guess = T @ se3_exp(noise)
        update = _map_add(lm, k, T, X, desc, rng, guess)
        if k > 0:
            before.append(_pose_error(T, guess)[0])
            after.append(_pose_error(T, update.T_world_from_cam)[0])
            assert update.matched > 100
            assert update.window <= 5
    assert np.mean(after) < 0.5 * np.mean(before), (np.mean(before), np.mean(after))


def test_local_map_reset_starts_afresh():
    poses, X = _scene(n_kf=2, seed=7)
    rng = np.random.default_rng(8)
    desc = rng.integers(0, 256, (len(X), 32), dtype=np.uint8)
    lm = LocalMap()
    _map_add(lm, 0, poses[0], X, desc, rng)
    assert len(lm.landmarks) > 100
    lm.reset()
    update = _map_add(lm, 1, poses[1], X, desc, rng)
    assert len(lm) == 1 and update.matched == 0
    np.testing.assert_array_equal(update.T_world_from_cam, poses[1])


def test_a_keyframe_that_comes_back_is_held_by_the_first_ones_landmarks():
    """The camera walks 0.5 m away and back with 1.5 mm (and 0.3 mrad) of drift per keyframe,
    as one-frame tracking drifts; the keyframes on the way back match the landmarks the way
    out made (association over the whole map, not only the last keyframes), and the last
    one's error is a fraction of the drift."""
    rng = np.random.default_rng(11)
    n = 12
    out = [make_pose(so3_exp([0, 0, 0]), [0.1 * k, 0, 0]) for k in range(n // 2)]
    poses = out + out[::-1]
    X = np.c_[rng.uniform(-2, 2.6, 3000), rng.uniform(-1.2, 1.2, 3000), rng.uniform(1.5, 4, 3000)]
    desc = rng.integers(0, 256, (len(X), 32), dtype=np.uint8)
    lm = LocalMap(LocalMapConfig(window=4, fixed=4))
    drift = np.eye(4)
    for k, T in enumerate(poses):
        if k > 0:
            drift = drift @ se3_exp(np.r_[0.0003 * rng.standard_normal(3), [0.0015, 0.0005, 0]])
        update = _map_add(lm, k, T, X, desc, rng, drift @ T)
    last_error = _pose_error(poses[-1], update.T_world_from_cam)[0]
    drifted = _pose_error(poses[-1], drift @ poses[-1])[0]
    assert drifted > 0.012
    assert update.fixed > 0 and update.matched > 200
    assert last_error < 0.25 * drifted, (drifted, last_error)


def test_landmarks_made_twice_are_merged():
    """A keyframe placed 20 cm off matches nothing and makes its own copy of every point;
    the next, placed right, sees both copies at once and merges them."""
    poses, X = _scene(n_kf=3, n_pt=400, seed=12)
    rng = np.random.default_rng(13)
    desc = rng.integers(0, 256, (len(X), 32), dtype=np.uint8)
    lm = LocalMap()
    _map_add(lm, 0, poses[0], X, desc, rng)
    n0 = len(lm.landmarks)
    off = poses[1] @ se3_exp([0, 0, 0, 0.2, 0, 0])
    dup = _map_add(lm, 1, poses[1], X, desc, rng, off)
    assert dup.matched == 0 and dup.created > 0.8 * n0
    # The copies sit 20 cm off in the world: bring them back as the truth would have them,
    # so that both copies project onto the same features of the next keyframe.
    kf1 = lm._keyframes[1.0]
    ids = kf1.landmark[kf1.landmark >= 0]
    lm._X[ids] = lm._X[ids] + (poses[1][:3, 3] - off[:3, 3])
    merged = _map_add(lm, 2, poses[2], X, desc, rng)
    assert merged.merged > 0.5 * dup.created, (merged.merged, dup.created)
    assert len(lm.landmarks) <= n0 + dup.created - merged.merged + merged.created


def test_points_never_found_again_are_culled_and_redundant_keyframes_leave():
    """Points whose descriptors changed (never matched again) go after five looks; keyframes
    standing where others stand, whose landmarks all are seen by three more, leave the map."""
    poses, X = _scene(n_kf=2, n_pt=300, seed=14)
    rng = np.random.default_rng(15)
    desc = rng.integers(0, 256, (len(X), 32), dtype=np.uint8)
    lm = LocalMap()
    _map_add(lm, 0, poses[0], X, desc, rng)
    first = len(lm.landmarks)
    other = rng.integers(0, 256, desc.shape, dtype=np.uint8)  # the same points, unrecognisable
    culled = sum(_map_add(lm, k, poses[0], X, other, rng).culled_points for k in range(1, 6))
    assert culled >= 0.9 * first, (culled, first)
    lm = LocalMap()
    culled_kf = sum(_map_add(lm, k, poses[0], X, desc, rng).culled_keyframes for k in range(8))
    assert culled_kf >= 2 and len(lm) == 8 - culled_kf


# -- bundle adjustment with relative-pose priors -------------------------------------------


def test_a_prior_alone_places_the_free_pose_where_it_says_with_its_covariance():
    """No observations: the free pose goes exactly where the prior from the fixed one puts
    it, and its covariance is the prior's."""
    T0 = make_pose(so3_exp([0.1, 0.2, -0.1]), [1.0, 0.5, 0.2])
    T01 = make_pose(so3_exp([0.0, 0.05, 0.0]), [0.2, 0.0, 0.05])
    cov = np.diag([1e-6] * 3 + [4e-6] * 3)
    start = np.array([T0, T0 @ T01 @ se3_exp([0.01, 0, 0, 0.03, -0.02, 0])])
    res = bundle_adjust(
        start, np.array([True, False]), np.zeros((0, 3)), np.zeros(0, int), np.zeros(0, int),
        np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0), np.tile([K.fx, K.fy, K.cx,
        K.cy], (2, 1)), priors=[PosePrior(0, 1, T01, np.linalg.inv(cov))], iterations=10,
        covariances=True,
    )  # fmt: skip
    dt, dr = _pose_error(T0 @ T01, res.poses[1])
    assert dt < 1e-7 and dr < 1e-8
    np.testing.assert_allclose(res.covariances[1], cov, rtol=1e-3, atol=1e-12)
    assert np.all(res.covariances[0] == 0)


def test_priors_hold_what_the_points_leave_loose():
    """Points seen without depth by two close cameras leave the second one's distance along
    the baseline loose (scale); a relative prior fixes it: the error drops tenfold."""
    poses, X = _scene(n_kf=2, n_pt=200, seed=16)
    rng = np.random.default_rng(17)
    kf, pt, uv, depth = _observe(poses, X, rng, px_noise=1.0)
    depth[:] = np.nan
    start = poses.copy()
    start[1] = poses[1] @ se3_exp([0, 0, 0, 0.03, 0, 0])
    X0 = X * 1.1
    args = (
        start, np.array([True, False]), X0, kf, pt, uv, depth, np.ones(len(kf)),
        np.full(len(kf), 0.01), np.tile([K.fx, K.fy, K.cx, K.cy], (2, 1)),
    )  # fmt: skip
    loose = bundle_adjust(*args, iterations=10)
    T01 = invert_pose(poses[0]) @ poses[1]
    prior = PosePrior(0, 1, T01, np.linalg.inv(np.diag([1e-6] * 3 + [1e-6] * 3)))
    held = bundle_adjust(*args, iterations=10, priors=[prior])
    e_loose = _pose_error(poses[1], loose.poses[1])[0]
    e_held = _pose_error(poses[1], held.poses[1])[0]
    assert e_held < 0.1 * e_loose and e_held < 0.002, (e_loose, e_held)


# -- fusing a keyframe's pose from several anchors ---------------------------------------


def test_fuse_poses_weighs_by_information_and_gates_outliers():
    from iloco.odometry.pose_solvers import fuse_poses

    truth = make_pose(so3_exp([0.1, -0.2, 0.05]), [1.0, 2.0, 0.5])
    tight, loose = np.diag([4e-6] * 6), np.diag([1e-4] * 6)  # 2 mm and 1 cm sigmas
    a = truth @ se3_exp([0, 0, 0, 0.004, 0, 0])  # 4 mm off, trusted
    b = truth @ se3_exp([0, 0, 0, -0.004, 0, 0])  # 4 mm the other way, trusted as much
    fused, used = fuse_poses(a, [(a, tight), (b, tight)])
    assert used.all()
    assert _pose_error(truth, fused)[0] < 1e-6  # equal weights: the middle
    # A loose measurement barely moves a tight one: weights 25 : 1.
    fused, _ = fuse_poses(a, [(a, tight), (b, loose)])
    np.testing.assert_allclose((invert_pose(a) @ fused)[0, 3], -0.008 / 26, atol=1e-6)
    # One 10 cm away from the first (chi2 ~ 1250) is left out.
    far = truth @ se3_exp([0, 0, 0, 0, 0.1, 0])
    fused, used = fuse_poses(a, [(a, tight), (far, tight), (b, tight)])
    assert used.tolist() == [True, False, True]
    assert _pose_error(truth, fused)[0] < 1e-6


# -- anchored keyframes in the RGB-D VO ----------------------------------------------------


@pytest.fixture(scope="module")
def room_loop(simulated_frames):
    # The same session as tests/odometry/test_rgbd_vo.py: rendered once per test run.
    return simulated_frames("room-loop", duration=10.0)


def test_anchored_keyframes_keep_the_room_loop_accurate(room_loop):
    """10 s of the simulated room loop, each new keyframe also tracked against the one before
    the previous one: ATE <= 0.6 cm, drift <= 2.5 % per 0.5 m (measured 0.42 cm, 1.84 %;
    the plain chain 0.45 cm, 1.80 %: 10 s has too few keyframes for the chain's random walk
    to show, the 60 s gain is in bench/bench_vo.py)."""
    from iloco.odometry.rgbd import RgbdOdometry

    frames, reference = room_loop
    vo = RgbdOdometry()
    anchored = 0
    for f in frames:
        vo.process(f)
        anchored += "anchor" in vo.timings
    from iloco.eval import evaluate, relative_errors

    ev = evaluate(reference, vo.trajectory())
    ate = float(np.sqrt(np.mean(ev.ate_translation**2)))
    drift = relative_errors(ev.reference, ev.aligned, 0.5, "m").drift_percent
    assert ate <= 0.006, ate
    assert drift <= 2.5, drift
    assert anchored >= len(vo.keyframes) // 2  # most keyframes were anchored
    assert len(vo._anchors) <= vo.config.keyframe_anchors


def test_keyframe_estimates_carry_their_anchor_measurements(room_loop):
    """A new keyframe's estimate hands the back end what its pose was fused from: the
    measurement against the keyframe before its reference, as accurate as the reference's
    own (1 cm, 0.5 deg against the truth; measured ~2 mm, 0.1 deg) and with a covariance."""
    from iloco.odometry.rgbd import RgbdOdometry

    frames, reference = room_loop
    truth = {round(t, 6): T for t, T in zip(reference.timestamps, reference.poses, strict=True)}
    vo = RgbdOdometry()
    estimates = [vo.process(f) for f in frames]
    keyframe_t = [e.t for e in estimates if e.keyframe]
    with_anchors = [e for e in estimates if e.anchors]
    assert all(e.keyframe for e in with_anchors)
    assert len(with_anchors) >= len(keyframe_t) // 2
    for e in with_anchors:
        (a,) = e.anchors  # keyframe_anchors = 1
        assert a.ref_t in keyframe_t and a.ref_t < e.ref_t < e.t
        true_rel = invert_pose(truth[round(a.ref_t, 6)]) @ truth[round(e.t, 6)]
        trans, rot = _pose_error(true_rel, a.T_ref_from_cam)
        assert trans < 0.01 and rot < np.radians(0.5), (e.t, trans, np.degrees(rot))
        assert a.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(a.covariance) > 0)


def test_anchors_are_forgotten_after_a_loss(room_loop):
    """Lost long enough to start a new map: its first keyframe's pose is a guess, so the
    keyframes before the loss are no anchors for the ones after it."""
    from iloco.odometry import TrackingState
    from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig
    from iloco.types import RgbdFrame

    frames, _ = room_loop
    vo = RgbdOdometry(replace(RgbdVoConfig(), reinit_after=0.05), fallback=None)
    for f in frames[:90]:
        vo.process(f)
    assert len(vo._anchors) == vo.config.keyframe_anchors
    # Frames from another part of the loop, right after: nothing matches, then a new map.
    t = frames[89].t
    states = []
    for f in frames[290:296]:
        t += 1 / 30
        est = vo.process(RgbdFrame(t, f.intrinsics, f.colour, f.depth, f.confidence))
        states.append(est.state)
        if est.info.get("reinitialised"):
            assert vo._anchors == []
            break
    assert TrackingState.LOST in states and est.info.get("reinitialised"), states


def test_the_vo_takes_its_local_maps_refinements_and_hands_on_true_measurements(room_loop):
    """10 s of the room loop with the local map on (on this thread, two keyframes late):
    every keyframe went through it, the refinements it handed out measure keyframes against
    earlier ones as the truth has them (1 cm, 0.5 deg; measured ~3 mm), and the VO with them
    is as accurate as without (ATE within 10 % + 1 mm of off's)."""
    from iloco.eval import evaluate
    from iloco.odometry.rgbd import RgbdOdometry, RgbdVoConfig

    frames, reference = room_loop
    truth = {round(t, 6): T for t, T in zip(reference.timestamps, reference.poses, strict=True)}
    ates = {}
    for on in (True, False):
        vo = RgbdOdometry(replace(RgbdVoConfig(), local_ba=on))
        measurements = []
        for f in frames:
            est = vo.process(f)
            if est is not None:
                measurements += est.map_measurements
        vo.finish()
        ates[on] = float(
            np.sqrt(np.mean(evaluate(reference, vo.trajectory()).ate_translation ** 2))
        )
        if on:
            stats = vo.local_mapping.stats()
            assert stats["keyframes"] >= len(vo.keyframes) - 1 and stats["mean_matched"] > 100
            assert len(measurements) >= len(vo.keyframes) // 2
            for m in measurements:
                true_rel = invert_pose(truth[round(m.ref_t, 6)]) @ truth[round(m.t, 6)]
                trans, rot = _pose_error(true_rel, m.T_ref_from_cam)
                assert trans < 0.01 and rot < np.radians(0.5), (m.t, trans, np.degrees(rot))
                assert np.all(np.linalg.eigvalsh(m.covariance) > 0)
            assert len(vo.map_points_world()) > 100  # the viewer's points: the refined ones
        vo.close()
    assert ates[True] <= 1.1 * ates[False] + 0.001, ates


def test_the_compiled_normal_equations_are_the_residuals_derivatives():
    """One observation's blocks from the compiled kernel against finite differences of its
    residual (pixels, depth) in the pose (right perturbation) and the point."""
    from iloco.odometry.bundle_kernels import normal_equations_kernel

    T = make_pose(so3_exp([0.1, -0.2, 0.05]), [0.3, -0.1, 0.2])
    X = np.array([[0.5, 0.2, 2.5]])
    uv, depth, w = np.array([[330.0, 175.0]]), np.array([2.3]), np.array([2.0, 5.0])
    Kv = np.array([[K.fx, K.fy, K.cx, K.cy]])

    def residual(T_, X_):
        Pc = T_[:3, :3].T @ (X_ - T_[:3, 3])
        return np.r_[K.fx * Pc[0] / Pc[2] + K.cx - uv[0, 0], K.fy * Pc[1] / Pc[2] + K.cy - uv[0, 1],
                     Pc[2] - depth[0]]  # fmt: skip

    r0 = residual(T, X[0])
    eps = 1e-6
    Jc = np.stack([(residual(T @ se3_exp(eps * e), X[0]) - r0) / eps for e in np.eye(6)], 1)
    Jp = np.stack([(residual(T, X[0] + eps * e) - r0) / eps for e in np.eye(3)], 1)
    W = np.diag([w[0], w[0], w[1]])
    Hpp, bp, Hcc, bc, Hcp = normal_equations_kernel(
        T[None, :3, :3].copy(), T[None, :3, 3].copy(), X, np.array([0]), np.array([0]), uv,
        depth, np.array([True]), w[:1], w[1:], Kv, np.array([0]),
    )  # fmt: skip
    for got, want in (
        (Hcc[0], Jc.T @ W @ Jc), (Hpp[0], Jp.T @ W @ Jp), (Hcp[0], Jc.T @ W @ Jp),
        (bc[0], Jc.T @ W @ r0), (bp[0], Jp.T @ W @ r0),
    ):  # fmt: skip
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6 * np.abs(want).max())


def test_culling_a_run_of_keyframes_keeps_one_prior_per_pair_composed_exactly():
    """Each keyframe measured from the two before it (as the tracker's anchors do); culling
    every keyframe between the first and the last in a row leaves one prior between them,
    the composition of the chain, where keeping every path doubled them with each cull."""
    from iloco.geometry import make_pose, so3_exp
    from iloco.odometry.local_map import _bridge

    rng = np.random.default_rng(3)
    n = 14
    poses = [make_pose(so3_exp(rng.normal(0, 0.2, 3)), rng.normal(0, 1.0, 3)) for _ in range(n)]
    priors = []
    for j in range(1, n):
        for i in (j - 2, j - 1):
            if i >= 0:
                cov = np.diag(rng.uniform(1e-6, 1e-4, 6)) * (j - i)
                priors.append((float(i), float(j), np.linalg.inv(poses[i]) @ poses[j], cov))
    for t in range(1, n - 1):
        priors = _bridge(priors, float(t))
        # Two priors into each keyframe after the culled ones, one into the next: no growth.
        assert len(priors) <= 2 * (n - 1 - t), (t, len(priors))
    (prior,) = [p for p in priors if p[:2] == (0.0, float(n - 1))]
    np.testing.assert_allclose(prior[2], np.linalg.inv(poses[0]) @ poses[-1], atol=1e-9)
    assert np.all(np.linalg.eigvalsh(prior[3]) > 0)
