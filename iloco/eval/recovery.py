"""How well a run came back from a gap (the camera covered, the phone carried elsewhere):
the error of the poses after it, in the frame of the poses before it.

An ATE aligned on the whole trajectory would hide a jump: the alignment would split it
between the two halves. Aligned on the poses *before* the gap only, and scored on those
after it, the error says whether the run put the second half in the first half's frame,
which is what relocalisation promises.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from iloco.eval.align import umeyama
from iloco.eval.associate import matched_pair
from iloco.geometry import rotation_angle
from iloco.types import Trajectory


@dataclass(frozen=True)
class GapError:
    """Errors after a gap: ``ate_m`` (RMS of the positions), ``max_m``, ``rotation_deg``
    (RMS), over ``after`` poses, the alignment fitted on ``before`` poses."""

    before: int
    after: int
    ate_m: float
    max_m: float
    rotation_deg: float

    def as_dict(self) -> dict:
        return asdict(self)


def error_after_gap(
    reference: Trajectory,
    estimate: Trajectory,
    gap_start: float,
    gap_end: float,
    max_diff: float = 0.01,
) -> GapError:
    """The estimate aligned (SE(3), Umeyama on positions) to the reference on its poses
    before ``gap_start``, and scored on those from ``gap_end`` on (times on the estimate's
    clock; poses paired within ``max_diff`` s)."""
    if not gap_end >= gap_start:
        raise ValueError(f"the gap must end after it starts: {gap_start} .. {gap_end}")
    ref, est = matched_pair(reference, estimate, max_diff)
    t = est.timestamps
    before, after = t < gap_start, t >= gap_end
    if before.sum() < 3:
        raise ValueError(f"{int(before.sum())} matched poses before the gap: need 3 to align")
    if not after.any():
        raise ValueError("no matched pose after the gap")
    R, p, _ = umeyama(est.positions[before], ref.positions[before])
    pos = est.positions[after] @ R.T + p
    d = np.linalg.norm(pos - ref.positions[after], axis=1)
    R_err = np.einsum("nji,jk,nkl->nil", ref.rotations[after], R, est.rotations[after])
    rot = np.degrees(rotation_angle(R_err))
    return GapError(
        before=int(before.sum()),
        after=int(after.sum()),
        ate_m=float(np.sqrt(np.mean(d**2))),
        max_m=float(d.max()),
        rotation_deg=float(np.sqrt(np.mean(rot**2))),
    )
