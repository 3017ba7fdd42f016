"""Metrics on a real reference trajectory (EuRoC V1_01 Vicon ground truth)."""

import numpy as np
import pytest

from iloco.eval import evaluate
from iloco.geometry import invert_pose, rotation_from_quat, se3_exp
from iloco.trajectory_io import read_tum
from iloco.types import Trajectory


def euroc_state_csv(path) -> Trajectory:
    """EuRoC's ground-truth state CSV: ns stamps, position, then quaternion w first."""
    data = np.loadtxt(path, delimiter=",", comments="#")
    poses = np.tile(np.eye(4), (len(data), 1, 1))
    poses[:, :3, :3] = rotation_from_quat(data[:, [5, 6, 7, 4]])
    poses[:, :3, 3] = data[:, 1:4]
    return Trajectory(data[:, 0] * 1e-9, poses)


def test_tum_file_and_state_csv_of_euroc_agree(shared_data):
    folder = shared_data("euroc-v1_01-micro")
    tum = read_tum(folder / "groundtruth_camrate_tum.txt")
    csv = euroc_state_csv(folder / "groundtruth_state.csv")
    assert len(tum) == 2895
    d = evaluate(csv, tum, align="none").as_dict()
    # The same poses written twice; they differ by the TUM file's six decimals only.
    assert d["matched"] == len(tum)
    assert d["ate"]["max"] < 2e-6 and d["ate_rotation_deg"]["max"] < 1e-3


def test_raw_vicon_differs_from_the_body_state_by_a_fixed_lever_arm(shared_data):
    folder = shared_data("euroc-v1_01-micro")
    body = read_tum(folder / "groundtruth_camrate_tum.txt")
    vicon = read_tum(folder / "groundtruth_200hz_tum.txt")
    ev = evaluate(vicon, body, align="none", max_diff=0.003)
    assert ev.as_dict()["matched"] > 2800
    # In the body frame the offset between the two is (nearly) constant, about 4 cm: the
    # 200 Hz file is the Vicon marker frame, not the IMU body frame. ATE sees 4 cm of error
    # that is only this lever arm, so never evaluate an IMU-frame estimate against it.
    offset = (invert_pose(ev.reference.poses) @ ev.aligned.poses)[:, :3, 3]
    assert np.linalg.norm(np.median(offset, axis=0)) == pytest.approx(0.043, abs=0.005)
    assert np.std(offset, axis=0).max() < 0.005


def test_drift_of_a_perturbed_real_trajectory(shared_data):
    ref = read_tum(shared_data("euroc-v1_01-micro") / "groundtruth_camrate_tum.txt")
    # A constant 1 % scale error about the first pose: the drift at time t is 1 % of the
    # distance of the pose from the first one, whatever the trajectory does.
    origin = ref.positions[0]
    poses = ref.poses.copy()
    poses[:, :3, 3] = origin + 1.01 * (ref.positions - origin)
    est = Trajectory(ref.timestamps, se3_exp([0, 0, 0.5, 1, 2, 3])[None] @ poses)
    ev = evaluate(ref, est, align="none")
    assert ev.as_dict()["ate"]["rmse"] > 1.0
    run_errors = ev.drift.rows
    distance = np.linalg.norm(ref.positions - origin, axis=1)
    elapsed = ref.timestamps - ref.timestamps[0]
    for row in run_errors:
        k = int(np.argmin(np.abs(elapsed - row.time)))
        assert row.translation_mean == pytest.approx(0.01 * distance[k], abs=2e-3)
        assert row.yaw_mean_deg == pytest.approx(0.0, abs=1e-6)
