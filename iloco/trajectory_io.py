"""Trajectory files: TUM (``t tx ty tz qx qy qz qw``) and KITTI (12 numbers of a 3x4 pose).

A line that cannot be read is never guessed at: it is reported with its file and line
number, as an error by default or, with ``skip_invalid=True``, as a warning that names the
line it left out.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from iloco.geometry import project_to_so3, quat_from_rotation, rotation_from_quat
from iloco.types import Trajectory

# A KITTI rotation printed with few digits is not exactly orthonormal; beyond this it is wrong.
_MAX_ROTATION_DEFECT = 1e-3


class TrajectoryFormatError(ValueError):
    """A trajectory file line that cannot be read, with where it is."""

    def __init__(self, path: str | Path, line_no: int, reason: str, line: str) -> None:
        self.path = str(path)
        self.line_no = line_no
        self.reason = reason
        self.line = line
        shown = line if len(line) <= 80 else line[:77] + "..."
        super().__init__(f"{self.path}:{line_no}: {reason}: {shown!r}")


def _data_lines(path: Path) -> Iterator[tuple[int, str, bool]]:
    """(line number, text, ends with a newline) for every non-blank, non-comment line."""
    with open(path, encoding="utf-8", errors="replace") as f:
        for no, raw in enumerate(f, start=1):
            text = raw.strip()
            if text and not text.startswith("#"):
                yield no, text, raw.endswith("\n")


def _parse_numbers(path: Path, no: int, text: str, complete: bool, count: int) -> np.ndarray:
    fields = text.replace(",", " ").split()
    if len(fields) != count:
        reason = f"expected {count} numbers, found {len(fields)}"
        if not complete:
            reason += " (truncated last line?)"
        raise TrajectoryFormatError(path, no, reason, text)
    try:
        values = np.array([float(x) for x in fields])
    except ValueError:
        raise TrajectoryFormatError(path, no, "not a number", text) from None
    if not np.all(np.isfinite(values)):
        raise TrajectoryFormatError(path, no, "non-finite value", text)
    return values


def _read_rows(path: Path, count: int, skip_invalid: bool, check) -> tuple[list[int], list]:
    numbers, rows = [], []
    for no, text, complete in _data_lines(path):
        try:
            values = _parse_numbers(path, no, text, complete, count)
            rows.append(check(path, no, text, values))
            numbers.append(no)
        except TrajectoryFormatError as err:
            if not skip_invalid:
                raise
            warnings.warn(f"skipped {err}", stacklevel=3)
    return numbers, rows


def _check_tum(path: Path, no: int, text: str, v: np.ndarray) -> np.ndarray:
    if np.linalg.norm(v[4:8]) < 1e-6:
        raise TrajectoryFormatError(path, no, "zero quaternion", text)
    return v


def read_tum(path: str | Path, skip_invalid: bool = False) -> Trajectory:
    """Read a TUM trajectory; timestamps must not go backwards."""
    path = Path(path)
    numbers, rows = _read_rows(path, 8, skip_invalid, _check_tum)
    if not rows:
        raise TrajectoryFormatError(path, 0, "no poses in file", "")
    data = np.array(rows)
    t = data[:, 0]
    back = np.nonzero(np.diff(t) < 0)[0]
    if back.size:
        i = int(back[0]) + 1
        raise TrajectoryFormatError(
            path, numbers[i], f"timestamp goes backwards (previous {t[i - 1]!r})", str(t[i])
        )
    poses = np.tile(np.eye(4), (len(t), 1, 1))
    poses[:, :3, :3] = rotation_from_quat(data[:, 4:8])
    poses[:, :3, 3] = data[:, 1:4]
    return Trajectory(t, poses, {"source": str(path), "format": "tum"})


def write_tum(path: str | Path, trajectory: Trajectory, header: str | None = None) -> None:
    """Write a TUM trajectory with enough digits to round-trip nanosecond stamps."""
    q = quat_from_rotation(trajectory.rotations)
    p = trajectory.positions
    with open(path, "w", encoding="utf-8") as f:
        if header:
            for line in header.splitlines():
                f.write(f"# {line}\n")
        for i, t in enumerate(trajectory.timestamps):
            f.write(
                f"{t:.9f} {p[i, 0]:.9f} {p[i, 1]:.9f} {p[i, 2]:.9f} "
                f"{q[i, 0]:.12f} {q[i, 1]:.12f} {q[i, 2]:.12f} {q[i, 3]:.12f}\n"
            )


def _check_kitti(path: Path, no: int, text: str, v: np.ndarray) -> np.ndarray:
    M = v.reshape(3, 4)
    R = M[:, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > _MAX_ROTATION_DEFECT or np.linalg.det(R) < 0:
        raise TrajectoryFormatError(path, no, "rotation part is not a rotation", text)
    pose = np.eye(4)
    pose[:3, :3] = project_to_so3(R)
    pose[:3, 3] = M[:, 3]
    return pose


def read_kitti(
    path: str | Path,
    timestamps: np.ndarray | str | Path | None = None,
    skip_invalid: bool = False,
) -> Trajectory:
    """Read a KITTI pose file; times from ``timestamps`` (array or a times.txt), else indices.

    Skipped lines keep their frame index, so a times file still lines up after a skip.
    """
    path = Path(path)
    numbers, poses = _read_rows(path, 12, skip_invalid, _check_kitti)
    if not poses:
        raise TrajectoryFormatError(path, 0, "no poses in file", "")
    # A frame's index is its position among all data lines, skipped ones included.
    all_lines = [no for no, _, _ in _data_lines(path)]
    index = np.array([all_lines.index(no) for no in numbers]) if skip_invalid else None
    if timestamps is None:
        times = np.arange(len(all_lines), dtype=float)
    elif isinstance(timestamps, (str, Path)):
        times = np.array([float(text.split()[0]) for _, text, _ in _data_lines(Path(timestamps))])
    else:
        times = np.asarray(timestamps, dtype=float)
    if len(times) != len(all_lines):
        raise ValueError(f"{path}: {len(all_lines)} poses but {len(times)} timestamps")
    t = times if index is None else times[index]
    return Trajectory(t, np.array(poses), {"source": str(path), "format": "kitti"})


def write_kitti(path: str | Path, trajectory: Trajectory) -> None:
    """Write the 3x4 pose rows; KITTI files carry no time, so keep a TUM file beside it."""
    with open(path, "w", encoding="utf-8") as f:
        for T in trajectory.poses:
            f.write(" ".join(f"{x:.9e}" for x in T[:3, :4].reshape(-1)) + "\n")


def read_trajectory(path: str | Path, skip_invalid: bool = False) -> Trajectory:
    """Read TUM or KITTI, told apart by the number of columns of the first data line."""
    path = Path(path)
    for _, text, _ in _data_lines(path):
        if len(text.replace(",", " ").split()) == 12:
            return read_kitti(path, skip_invalid=skip_invalid)
        break
    return read_tum(path, skip_invalid=skip_invalid)
