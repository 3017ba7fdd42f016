"""The error after a gap, in the frame of the poses before it: a known jump is measured."""

import numpy as np
import pytest

from iloco.eval.recovery import error_after_gap
from iloco.geometry import make_pose, so3_exp
from iloco.types import Trajectory


def _walk(n: int = 200) -> Trajectory:
    t = np.arange(n) * 0.1
    poses = np.stack(
        [
            make_pose(so3_exp([0.0, 0.0, 0.05 * k]), [np.cos(0.03 * k), np.sin(0.03 * k), 0.01 * k])
            for k in range(n)
        ]
    )
    return Trajectory(t, poses)


def test_a_rigid_frame_change_is_no_error_and_a_jump_after_the_gap_is_measured() -> None:
    ref = _walk()
    frame = make_pose(so3_exp([0.1, -0.2, 0.7]), [3.0, -1.0, 0.5])
    est = ref.transformed(frame)
    clean = error_after_gap(ref, est, gap_start=8.0, gap_end=10.0)
    assert clean.ate_m < 1e-9 and clean.rotation_deg < 1e-6
    assert clean.before == 80 and clean.after == 100
    # After the gap the estimate is 10 cm and 2 deg off (in the reference's frame): the
    # alignment on the poses before it does not hide that, as a whole-run alignment would.
    jumped = ref.poses.copy()
    off = make_pose(so3_exp([0.0, 0.0, np.radians(2.0)]), [0.1, 0.0, 0.0])
    jumped[100:] = off @ jumped[100:]
    # the positions rotate about the origin too: the truth of the error, pose by pose
    want = np.linalg.norm((jumped[100:] - ref.poses[100:])[:, :3, 3], axis=1)
    res = error_after_gap(ref, Trajectory(ref.timestamps, jumped).transformed(frame), 8.0, 10.0)
    assert res.ate_m == pytest.approx(np.sqrt(np.mean(want**2)), rel=1e-6)
    assert res.rotation_deg == pytest.approx(2.0, rel=1e-6)


def test_a_gap_without_poses_before_or_after_is_refused() -> None:
    ref = _walk()
    with pytest.raises(ValueError, match="before the gap"):
        error_after_gap(ref, ref, 0.1, 1.0)
    with pytest.raises(ValueError, match="after the gap"):
        error_after_gap(ref, ref, 5.0, 100.0)
    with pytest.raises(ValueError, match="end after"):
        error_after_gap(ref, ref, 5.0, 4.0)
