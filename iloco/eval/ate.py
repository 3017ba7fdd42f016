"""Absolute trajectory error: how far each aligned pose is from its reference."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from iloco.geometry import rotation_angle
from iloco.types import Trajectory


def absolute_errors(
    reference: Trajectory, aligned: Trajectory
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Per-pose translation error (m) and rotation error (deg) of matched trajectories."""
    if len(reference) != len(aligned):
        raise ValueError("trajectories must be matched pose for pose")
    trans = np.linalg.norm(aligned.positions - reference.positions, axis=1)
    R_err = np.einsum("nji,njk->nik", reference.rotations, aligned.rotations)
    rot = np.degrees(rotation_angle(R_err))
    return trans, rot
