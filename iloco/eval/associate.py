"""Pairing the poses of two trajectories by timestamp."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from iloco.types import Trajectory

IndexArray = NDArray[np.int64]


def _nearest_within(
    stamps: NDArray[np.float64], sorted_other: NDArray[np.float64], max_diff: float
) -> tuple[IndexArray, IndexArray]:
    """For each stamp, the nearest of ``sorted_other`` if within ``max_diff``.

    On an exact tie the earlier stamp wins, as in evo, so that results agree with it.
    """
    n = len(sorted_other)
    j = np.minimum(np.searchsorted(sorted_other, stamps, side="right"), n - 1)
    diff_ub = sorted_other[j] - stamps
    diff_lb = np.where(j > 0, stamps - sorted_other[np.maximum(j - 1, 0)], np.inf)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    in_range = (stamps >= sorted_other[0] - max_diff) & (stamps <= sorted_other[-1] + max_diff)
    ok = (take_ub | take_lb) & in_range
    best = np.where(take_ub, j, j - 1)
    return np.nonzero(ok)[0], best[ok]


def associate(
    reference: Trajectory, estimate: Trajectory, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[IndexArray, IndexArray]:
    """Indices ``(i_ref, i_est)`` of poses at (nearly) the same time.

    Every pose of the sparser trajectory is matched to the nearest pose of the denser one
    within ``max_diff`` seconds; ``offset`` is added to the estimate's stamps first.
    """
    if max_diff < 0:
        raise ValueError("max_diff must be >= 0")
    if len(reference) == 0 or len(estimate) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    t_ref = reference.timestamps
    t_est = estimate.timestamps + offset
    if len(estimate) > len(reference):
        i_ref, i_est = _nearest_within(t_ref, t_est, max_diff)
    else:
        i_est, i_ref = _nearest_within(t_est, t_ref, max_diff)
    return i_ref.astype(np.int64), i_est.astype(np.int64)


def matched_pair(
    reference: Trajectory, estimate: Trajectory, max_diff: float = 0.01, offset: float = 0.0
) -> tuple[Trajectory, Trajectory]:
    """The two trajectories cut down to their associated poses, in the same order."""
    i_ref, i_est = associate(reference, estimate, max_diff, offset)
    if i_ref.size == 0:
        raise ValueError(
            f"no poses matched within {max_diff} s: reference spans "
            f"[{reference.timestamps[0]:.3f}, {reference.timestamps[-1]:.3f}] s, estimate "
            f"[{estimate.timestamps[0]:.3f}, {estimate.timestamps[-1]:.3f}] s"
        )
    return reference.select(i_ref), estimate.select(i_est)
