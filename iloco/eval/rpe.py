"""Relative pose error: the drift over a fixed step, in frames, metres or seconds.

Pairs are chosen on the reference (its path length and its clock), so that two estimates
of one sequence are judged on the same pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from iloco.eval.stats import ErrorStats, error_stats
from iloco.geometry import invert_pose, rotation_angle
from iloco.types import Trajectory

DeltaUnit = Literal["frames", "m", "s"]
DELTA_UNITS: tuple[str, ...] = ("frames", "m", "s")


@dataclass(frozen=True)
class RelativeErrors:
    delta: float
    unit: str
    all_pairs: bool
    pairs: NDArray[np.int64]  # (K, 2) indices into the matched trajectories
    translation: NDArray[np.float64]  # m
    rotation_deg: NDArray[np.float64]
    reference_step: NDArray[np.float64]  # m travelled by the reference over each pair

    @property
    def translation_stats(self) -> ErrorStats:
        return error_stats(self.translation)

    @property
    def rotation_stats(self) -> ErrorStats:
        return error_stats(self.rotation_deg)

    @property
    def drift_percent(self) -> float:
        """Translation error per distance travelled, summed over pairs, in percent."""
        travelled = float(self.reference_step.sum())
        return 100.0 * float(self.translation.sum()) / travelled if travelled > 0 else float("nan")

    def as_dict(self) -> dict:
        return {
            "delta": self.delta,
            "delta_unit": self.unit,
            "all_pairs": self.all_pairs,
            "pairs": int(len(self.pairs)),
            "translation": self.translation_stats.as_dict(),
            "rotation_deg": self.rotation_stats.as_dict(),
            "drift_percent": self.drift_percent,
        }


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> NDArray[np.int64]:
    if delta < 1 or delta != int(delta):
        raise ValueError(f"a delta in frames must be a positive integer, got {delta}")
    delta = int(delta)
    starts = np.arange(0, n - delta) if all_pairs else np.arange(0, n - delta, delta)
    return np.stack([starts, starts + delta], axis=1).astype(np.int64)


def _pairs_by_coordinate(
    coordinate: NDArray[np.float64], delta: float, rel_tol: float, all_pairs: bool
) -> NDArray[np.int64]:
    """Pairs whose increase of a monotonic ``coordinate`` (path length, time) is ``delta``.

    All pairs: from every pose, the later pose whose step is nearest to ``delta``, kept when
    within ``delta * rel_tol``. Consecutive: the first pose at which the step reaches
    ``delta`` starts the next pair (evo's two rules).
    """
    if delta <= 0:
        raise ValueError(f"delta must be positive, got {delta}")
    n = len(coordinate)
    if all_pairs:
        pairs = []
        for i in range(n - 1):
            later = coordinate[i + 1 :] - coordinate[i]
            k = int(np.argmin(np.abs(later - delta)))
            if abs(later[k] - delta) <= delta * rel_tol:
                pairs.append((i, i + 1 + k))
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)
    ids = [0]
    for i in range(1, n):
        if coordinate[i] - coordinate[ids[-1]] >= delta:
            ids.append(i)
    return np.stack([ids[:-1], ids[1:]], axis=1).astype(np.int64).reshape(-1, 2)


def _path_coordinate(trajectory: Trajectory) -> NDArray[np.float64]:
    steps = np.linalg.norm(np.diff(trajectory.positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def relative_errors(
    reference: Trajectory,
    estimate: Trajectory,
    delta: float = 1,
    unit: str = "frames",
    all_pairs: bool = True,
    rel_tol: float = 0.1,
) -> RelativeErrors:
    """RPE of matched trajectories: ``E = (ref_i^-1 ref_j)^-1 (est_i^-1 est_j)`` per pair."""
    if len(reference) != len(estimate):
        raise ValueError("trajectories must be matched pose for pose")
    if unit not in DELTA_UNITS:
        raise ValueError(f"unknown delta unit {unit!r}; choose one of {', '.join(DELTA_UNITS)}")
    path = _path_coordinate(reference)
    if unit == "frames":
        pairs = _pairs_by_index(len(reference), delta, all_pairs)
    elif unit == "m":
        pairs = _pairs_by_coordinate(path, float(delta), rel_tol, all_pairs)
    else:
        pairs = _pairs_by_coordinate(reference.timestamps, float(delta), rel_tol, all_pairs)
    if len(pairs) == 0:
        raise ValueError(
            f"no pose pairs {delta} {unit} apart among {len(reference)} matched poses "
            f"(reference: {reference.duration:.2f} s, {path[-1]:.2f} m)"
        )
    i, j = pairs[:, 0], pairs[:, 1]
    d_ref = invert_pose(reference.poses[i]) @ reference.poses[j]
    d_est = invert_pose(estimate.poses[i]) @ estimate.poses[j]
    E = invert_pose(d_ref) @ d_est
    return RelativeErrors(
        delta=float(delta),
        unit=unit,
        all_pairs=all_pairs,
        pairs=pairs,
        translation=np.linalg.norm(E[:, :3, 3], axis=1),
        rotation_deg=np.degrees(rotation_angle(E[:, :3, :3])),
        reference_step=path[j] - path[i],
    )
