"""TUM and KITTI files: round trips, and every unreadable line reported where it is."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iloco.trajectory_io import (
    TrajectoryFormatError,
    read_kitti,
    read_trajectory,
    read_tum,
    write_kitti,
    write_tum,
)
from iloco.types import Trajectory


def random_trajectory(n: int = 50, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 5, (n, 3))
    t = 1_700_000_000.0 + np.cumsum(rng.uniform(0.01, 0.05, n))
    return Trajectory(t, poses)


def test_tum_round_trip_keeps_nanosecond_stamps(tmp_path):
    traj = random_trajectory()
    write_tum(tmp_path / "a.tum", traj, header="made by a test\nsecond line")
    back = read_tum(tmp_path / "a.tum")
    assert np.allclose(back.timestamps, traj.timestamps, rtol=0, atol=2e-9)
    assert np.allclose(back.poses, traj.poses, atol=1e-9)


def test_kitti_round_trip_with_times(tmp_path):
    traj = random_trajectory()
    write_kitti(tmp_path / "a.txt", traj)
    np.savetxt(tmp_path / "times.txt", traj.timestamps, fmt="%.9f")
    back = read_kitti(tmp_path / "a.txt", timestamps=tmp_path / "times.txt")
    assert np.allclose(back.poses, traj.poses, atol=1e-8)
    assert np.allclose(back.timestamps, traj.timestamps, atol=1e-9)
    by_index = read_trajectory(tmp_path / "a.txt")
    assert np.array_equal(by_index.timestamps, np.arange(len(traj), dtype=float))


def test_comments_blank_lines_and_commas_are_fine(tmp_path):
    p = tmp_path / "c.tum"
    p.write_text(
        "# t x y z qx qy qz qw\n\n0.0 0 0 0 0 0 0 1\n   \n# mid comment\n1.0,1,2,3,0,0,0,2\n"
    )
    traj = read_tum(p)
    assert len(traj) == 2
    assert np.allclose(traj.positions[1], [1, 2, 3])
    assert np.allclose(traj.rotations[1], np.eye(3))  # the quaternion is normalised


def test_truncated_last_line_is_reported_with_its_line_number(tmp_path):
    traj = random_trajectory(5)
    write_tum(tmp_path / "t.tum", traj, header="h")
    text = (tmp_path / "t.tum").read_text()
    (tmp_path / "t.tum").write_text(text[: len(text) - 20])  # cut inside the last line
    with pytest.raises(TrajectoryFormatError) as info:
        read_tum(tmp_path / "t.tum")
    assert info.value.line_no == 6  # one header line, then poses on lines 2..6
    assert "truncated" in str(info.value) and "t.tum:6" in str(info.value)
    with pytest.warns(UserWarning, match="t.tum:6"):
        partial = read_tum(tmp_path / "t.tum", skip_invalid=True)
    assert len(partial) == 4


@pytest.mark.parametrize(
    "line, reason",
    [
        ("1.0 0 0 0 0 0 0", "expected 8 numbers"),
        ("1.0 0 0 zero 0 0 0 1", "not a number"),
        ("1.0 0 0 nan 0 0 0 1", "non-finite"),
        ("1.0 0 0 0 0 0 0 0", "zero quaternion"),
        ("-5.0 0 0 0 0 0 0 1", "backwards"),
    ],
)
def test_malformed_tum_lines(tmp_path, line, reason):
    p = tmp_path / "m.tum"
    p.write_text(f"0.0 0 0 0 0 0 0 1\n{line}\n2.0 0 0 0 0 0 0 1\n")
    with pytest.raises(TrajectoryFormatError, match=reason) as info:
        read_tum(p)
    assert info.value.line_no == 2


def test_kitti_rejects_a_non_rotation_and_keeps_frame_indices_when_skipping(tmp_path):
    p = tmp_path / "k.txt"
    good = "1 0 0 0 0 1 0 0 0 0 1 0"
    p.write_text(f"{good}\n2 0 0 0 0 1 0 0 0 0 1 0\n{good}\n")
    with pytest.raises(TrajectoryFormatError, match="not a rotation") as info:
        read_kitti(p)
    assert info.value.line_no == 2
    with pytest.warns(UserWarning):
        traj = read_kitti(p, skip_invalid=True)
    assert traj.timestamps.tolist() == [0.0, 2.0]


def test_empty_file_is_an_error(tmp_path):
    p = tmp_path / "e.tum"
    p.write_text("# nothing here\n")
    with pytest.raises(TrajectoryFormatError, match="no poses"):
        read_trajectory(p)
