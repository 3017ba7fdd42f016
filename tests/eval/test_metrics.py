"""Closed-form checks of association, alignment, ATE/RPE and the drift table."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iloco.eval import (
    associate,
    drift_table,
    errors_at_times,
    evaluate,
    relative_errors,
    umeyama,
)
from iloco.eval.drift import error_over_time
from iloco.geometry import make_pose, se3_exp, so3_exp
from iloco.types import Trajectory


def straight_walk(n: int = 601, rate: float = 10.0, speed: float = 0.5) -> Trajectory:
    t = np.arange(n) / rate
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3] = speed * t
    poses[:, 1, 3] = 0.5 * np.sin(0.3 * t)
    poses[:, :3, :3] = [so3_exp([0, 0, 0.2 * np.sin(0.1 * x)]) for x in t]
    return Trajectory(t, poses)


def test_umeyama_recovers_a_known_similarity_from_noisy_points():
    rng = np.random.default_rng(0)
    src = rng.uniform(-3, 3, (500, 3))
    R = Rotation.from_rotvec([0.4, -1.1, 0.7]).as_matrix()
    t, s = np.array([1.0, -2.0, 0.5]), 1.7
    dst = s * src @ R.T + t + rng.normal(0, 0.01, src.shape)
    R_est, t_est, s_est = umeyama(src, dst, with_scale=True)
    assert np.degrees(np.arccos((np.trace(R_est.T @ R) - 1) / 2)) < 0.05
    assert np.allclose(t_est, t, atol=5e-3) and s_est == pytest.approx(s, abs=1e-3)
    R_rigid, _, s_rigid = umeyama(src, s * src @ R.T + t, with_scale=False)
    assert s_rigid == 1.0 and np.allclose(R_rigid, R, atol=1e-9)  # a pure scale leaves R alone


def test_umeyama_refuses_degenerate_points():
    line = np.outer(np.linspace(0, 1, 10), [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="degenerate"):
        umeyama(line, line)
    with pytest.raises(ValueError, match="at least 3"):
        umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_association_takes_the_nearest_stamp_within_max_diff():
    ref = Trajectory(np.array([0.0, 1.0, 2.0, 3.0]), np.tile(np.eye(4), (4, 1, 1)))
    est = Trajectory(np.array([0.004, 0.995, 2.02, 2.996, 3.5]), np.tile(np.eye(4), (5, 1, 1)))
    i_ref, i_est = associate(ref, est, max_diff=0.01)
    assert i_ref.tolist() == [0, 1, 3] and i_est.tolist() == [0, 1, 3]
    i_ref, i_est = associate(ref, est, max_diff=0.01, offset=-0.02)
    assert i_ref.tolist() == [2] and i_est.tolist() == [2]


def test_a_rigidly_moved_copy_has_zero_error_after_se3_but_not_without():
    ref = straight_walk()
    est = ref.transformed(se3_exp([0.1, 0.2, 1.0, 3.0, 1.0, -2.0]))
    ev = evaluate(ref, est, align="se3")
    assert ev.as_dict()["ate"]["rmse"] < 1e-9 and ev.rpe.translation_stats.max < 1e-9
    assert evaluate(ref, est, align="none").as_dict()["ate"]["rmse"] > 1.0
    scaled = ref.transformed(np.eye(4), scale=0.5)
    ev = evaluate(ref, scaled, align="sim3")
    assert ev.alignment.scale == pytest.approx(2.0) and ev.as_dict()["ate"]["rmse"] < 1e-9


def test_rpe_per_metre_of_a_known_scale_drift():
    ref = straight_walk()
    est = ref.transformed(np.eye(4), scale=1.02)  # 2 % too long everywhere
    rpe = relative_errors(ref, est, 1.0, "m")
    # The error over each step is 2 % of its length, so 2 % drift.
    assert rpe.drift_percent == pytest.approx(2.0, rel=1e-3)
    assert rpe.translation_stats.mean == pytest.approx(0.02, rel=0.05)


def test_drift_table_aligns_on_the_first_seconds_and_leaves_the_end_empty():
    ref = straight_walk(n=451)  # 45 s
    # A heading error that grows at 0.1 deg/s about z, and no error in the first 2 s.
    poses = ref.poses.copy()
    for k, t in enumerate(ref.timestamps):
        poses[k] = make_pose(so3_exp([0, 0, np.radians(0.1 * max(t - 2.0, 0.0))])) @ poses[k]
    est = Trajectory(ref.timestamps, poses)
    run = error_over_time(ref, est, align_seconds=2.0)
    at = errors_at_times(run, [10, 20, 40, 50, 60])
    assert at[0][1] == pytest.approx(0.8, abs=1e-6) and at[2][1] == pytest.approx(3.8, abs=1e-6)
    assert at[3] is None and at[4] is None  # past the 45 s end: left empty, not extrapolated
    # Position error at 40 s: the rotation about the origin moved the point 2 sin(theta/2) r.
    r = np.linalg.norm(ref.positions[400, :2])
    assert at[2][0] == pytest.approx(2 * np.sin(np.radians(3.8) / 2) * r, rel=1e-6)
    table = drift_table([(ref, est), (ref, ref)], times=[10, 40, 60])
    row10, row40, row60 = table.rows
    assert row10.runs == 2 and row10.yaw_mean_deg == pytest.approx(0.4, abs=1e-6)
    assert row10.yaw_sd_deg == pytest.approx(np.std([0.8, 0.0], ddof=1), abs=1e-6)
    assert row60.runs == 0 and row60.translation_mean is None
    md = table.to_markdown("t")
    assert "| 60 | 0 | | |" in md and "0.400 ±" not in md and "0.40 ±" in md


def test_drift_alignment_is_well_posed_over_a_stationary_start():
    ref = straight_walk()
    poses = ref.poses.copy()
    poses[:30] = poses[0]  # standing still for 3 s
    ref = Trajectory(ref.timestamps, poses)
    est = ref.transformed(se3_exp([0.0, 0.0, 0.9, 1.0, 2.0, 0.0]))
    run = error_over_time(ref, est, align_seconds=2.0)
    assert run.translation.max() < 1e-9 and np.abs(run.yaw_deg).max() < 1e-9


def test_yaw_error_uses_the_given_up_axis():
    ref = straight_walk()
    est = Trajectory(ref.timestamps, ref.poses.copy())
    est.poses[300:] = make_pose(so3_exp([0, np.radians(5.0), 0])) @ est.poses[300:]
    run_y = error_over_time(ref, est, up=(0, 1, 0))
    run_z = error_over_time(ref, est, up=(0, 0, 1))
    assert abs(run_y.yaw_deg[-1]) == pytest.approx(5.0, abs=1e-6)
    assert abs(run_z.yaw_deg[-1]) < 1e-6


def test_metrics_json_has_the_documented_keys():
    ref = straight_walk()
    d = evaluate(ref, ref.transformed(se3_exp([0, 0, 0.1, 0.2, 0, 0]))).as_dict()
    assert {"align", "matched", "ate", "rpe"} <= d.keys()
    assert set(d["ate"]) >= {"rmse", "mean", "median", "max", "std"}
    assert d["matched"] == len(ref)
    json.dumps(d)  # plain JSON types only


def test_an_alignment_read_back_from_its_dict_is_the_same_transform() -> None:
    """``metrics.json``'s ``alignment`` (what the report and the benches move meshes by)."""
    from iloco.eval.align import Alignment
    from iloco.geometry import se3_exp

    T = se3_exp(np.array([0.2, -0.1, 0.4, 1.0, -2.0, 0.5]))
    original = Alignment("se3", T[:3, :3], T[:3, 3], 1.0)
    back = Alignment.from_dict(json.loads(json.dumps(original.as_dict())))
    assert back.method == "se3" and back.scale == 1.0
    assert np.allclose(back.matrix, T, atol=1e-12)
