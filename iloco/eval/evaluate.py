"""One call from two trajectories to every figure ``iloco eval`` and ``metrics.json`` report."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from iloco.eval.align import Alignment, align_trajectory
from iloco.eval.associate import matched_pair
from iloco.eval.ate import absolute_errors
from iloco.eval.drift import DEFAULT_TIMES, DriftTable, drift_table
from iloco.eval.rpe import RelativeErrors, relative_errors
from iloco.eval.stats import error_stats
from iloco.types import Trajectory


@dataclass(frozen=True)
class Evaluation:
    reference: Trajectory  # matched poses only
    aligned: Trajectory  # the estimate, matched and aligned
    alignment: Alignment
    ate_translation: NDArray[np.float64]
    ate_rotation_deg: NDArray[np.float64]
    rpe: RelativeErrors
    drift: DriftTable
    max_diff: float

    def as_dict(self) -> dict:
        """The JSON of ``iloco eval`` and every ``metrics.json`` (see docs/formats.md)."""
        return {
            "align": self.alignment.method,
            "matched": len(self.reference),
            "max_diff": self.max_diff,
            "duration": self.reference.duration,
            "path_length": self.reference.path_length,
            "ate": error_stats(self.ate_translation).as_dict(),
            "ate_rotation_deg": error_stats(self.ate_rotation_deg).as_dict(),
            "rpe": self.rpe.as_dict(),
            "alignment": self.alignment.as_dict(),
            "drift": self.drift.as_dict(),
        }


def evaluate(
    reference: Trajectory,
    estimate: Trajectory,
    align: str = "se3",
    max_diff: float = 0.01,
    rpe_delta: float = 1.0,
    rpe_unit: str = "m",
    up: tuple[float, float, float] = (0.0, 0.0, 1.0),
) -> Evaluation:
    """Associate, align, and measure ATE, RPE and drift over time of ``estimate``.

    The default RPE is per metre travelled on the reference, with all pairs: it is the
    drift rate a user compares between systems. When the reference is shorter than
    ``rpe_delta`` metres, RPE falls back to consecutive frames.
    """
    ref, est = matched_pair(reference, estimate, max_diff)
    alignment = align_trajectory(ref, est, align)
    aligned = alignment.apply(est)
    trans, rot = absolute_errors(ref, aligned)
    try:
        rpe = relative_errors(ref, aligned, rpe_delta, rpe_unit)
    except ValueError:
        if rpe_unit == "frames":
            raise
        rpe = relative_errors(ref, aligned, 1, "frames")
    drift = drift_table([(ref, est)], DEFAULT_TIMES, up=up, max_diff=max_diff)
    return Evaluation(ref, aligned, alignment, trans, rot, rpe, drift, max_diff)
