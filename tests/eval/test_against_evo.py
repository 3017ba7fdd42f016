"""Our ATE and RPE agree with evo (a test-only dependency; GPL, never imported by iloco)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iloco.eval import align_trajectory, matched_pair, relative_errors
from iloco.eval.ate import absolute_errors
from iloco.eval.stats import error_stats
from iloco.geometry import se3_exp
from iloco.types import Trajectory

evo_traj = pytest.importorskip("evo.core.trajectory", reason="evo is in the test extras")
from evo.core import metrics as evo_metrics  # noqa: E402
from evo.core import sync as evo_sync  # noqa: E402

TOL = 1e-6


def make_pair(seed: int, scale: float = 1.0):
    """A smooth reference, and an estimate with drift, noise, a time offset, dropped stamps,
    another rate, a different world frame and (optionally) a scale error."""
    rng = np.random.default_rng(seed)
    n = 400
    t_ref = 100.0 + np.arange(n) / 30.0
    s = np.linspace(0, 4 * np.pi, n)
    ref = np.tile(np.eye(4), (n, 1, 1))
    ref[:, :3, 3] = np.stack([2 * np.cos(s), 1.5 * np.sin(s), 0.1 * np.sin(3 * s)], 1)
    ref[:, :3, :3] = Rotation.from_euler(
        "zyx", np.stack([s, 0.1 * np.sin(2 * s), 0.05 * s], 1)
    ).as_matrix()
    # The estimate: noisy, drifting copy, at jittered stamps, some missing, in another frame.
    keep = np.sort(rng.choice(n, size=int(0.8 * n), replace=False))
    est = ref[keep].copy()
    walk = np.cumsum(rng.normal(0, 0.003, (len(keep), 6)), axis=0)
    for k in range(len(keep)):
        est[k] = est[k] @ se3_exp(walk[k] + rng.normal(0, 0.002, 6))
    est[:, :3, 3] *= scale
    T_other = se3_exp([0.3, -0.2, 1.0, 5.0, -3.0, 0.5])
    est = T_other[None] @ est
    t_est = t_ref[keep] + rng.uniform(-0.004, 0.004, len(keep))
    # Extra estimate stamps far from any reference stamp: must not be associated.
    extra_t = t_ref[:-1][rng.choice(n - 1, 10, replace=False)] + 1 / 60.0
    t_all = np.concatenate([t_est, extra_t])
    est_all = np.concatenate([est, np.tile(est[:1], (10, 1, 1))])
    order = np.argsort(t_all, kind="stable")
    return Trajectory(t_ref, ref), Trajectory(t_all[order], est_all[order])


def to_evo(traj: Trajectory):
    q = Rotation.from_matrix(traj.rotations).as_quat()[:, [3, 0, 1, 2]]  # evo wants w first
    return evo_traj.PoseTrajectory3D(traj.positions.copy(), q, traj.timestamps.copy())


def evo_aligned(ref: Trajectory, est: Trajectory, align: str):
    r, e = evo_sync.associate_trajectories(to_evo(ref), to_evo(est), max_diff=0.01)
    if align != "none":
        e.align(r, correct_scale=align == "sim3")
    return r, e


def ours_aligned(ref: Trajectory, est: Trajectory, align: str):
    r, e = matched_pair(ref, est, max_diff=0.01)
    return r, align_trajectory(r, e, align).apply(e)


def assert_stats_equal(ours, theirs: dict):
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        assert getattr(ours, key) == pytest.approx(theirs[key], abs=TOL), key


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize(
    "align, scale", [("se3", 1.0), ("sim3", 0.8), ("none", 1.0), ("sim3", 1.0)]
)
def test_ate_agrees_with_evo(seed, align, scale):
    ref, est = make_pair(seed, scale)
    r_evo, e_evo = evo_aligned(ref, est, align)
    r, e = ours_aligned(ref, est, align)
    assert len(r) == r_evo.num_poses
    assert np.allclose(r.timestamps, r_evo.timestamps, atol=0)
    trans, rot = absolute_errors(r, e)
    for relation, ours in [
        (evo_metrics.PoseRelation.translation_part, trans),
        (evo_metrics.PoseRelation.rotation_angle_deg, rot),
    ]:
        ape = evo_metrics.APE(relation)
        ape.process_data((r_evo, e_evo))
        assert_stats_equal(error_stats(ours), ape.get_all_statistics())


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("align, scale", [("se3", 1.0), ("sim3", 1.25), ("none", 1.0)])
@pytest.mark.parametrize(
    "delta, unit, all_pairs",
    [
        (1, "frames", True),
        (7, "frames", False),
        (10, "frames", True),
        (0.5, "m", True),
        (1.0, "m", False),
    ],
)
def test_rpe_agrees_with_evo(seed, align, scale, delta, unit, all_pairs):
    ref, est = make_pair(seed, scale)
    r_evo, e_evo = evo_aligned(ref, est, align)
    r, e = ours_aligned(ref, est, align)
    ours = relative_errors(r, e, delta, unit, all_pairs=all_pairs)
    evo_unit = evo_metrics.Unit.frames if unit == "frames" else evo_metrics.Unit.meters
    for relation, values in [
        (evo_metrics.PoseRelation.translation_part, ours.translation),
        (evo_metrics.PoseRelation.rotation_angle_deg, ours.rotation_deg),
    ]:
        rpe = evo_metrics.RPE(
            relation, delta, evo_unit, all_pairs=all_pairs, pairs_from_reference=True
        )
        rpe.process_data((r_evo, e_evo))
        assert len(values) == len(rpe.error)
        assert_stats_equal(error_stats(values), rpe.get_all_statistics())


def test_rpe_in_seconds_equals_frames_on_a_uniform_clock():
    ref, est = make_pair(5)
    r, e = ours_aligned(ref, est, "se3")
    # Matched stamps are the reference's (30 Hz); on uniform stamps 1 s is 30 frames.
    uniform = Trajectory(np.arange(len(r)) / 30.0, r.poses)
    est_u = Trajectory(uniform.timestamps, e.poses)
    by_time = relative_errors(uniform, est_u, 1.0, "s", all_pairs=True, rel_tol=0.01)
    by_frames = relative_errors(uniform, est_u, 30, "frames", all_pairs=True)
    assert np.array_equal(by_time.pairs, by_frames.pairs)
    assert np.allclose(by_time.translation, by_frames.translation)
