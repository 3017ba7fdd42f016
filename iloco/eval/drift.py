"""Error over time, and the iLoco paper's Figure-6 table (error at 10, 20, ..., 60 s).

Each run is aligned to its reference on its first seconds only, so that what the table
shows is drift, not an error spread thin by a whole-trajectory fit.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from iloco.eval.align import Alignment, align_from_poses
from iloco.eval.associate import matched_pair
from iloco.geometry import wrap_angle, yaw_about
from iloco.types import Trajectory

DEFAULT_TIMES: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0)


@dataclass(frozen=True)
class ErrorOverTime:
    """Errors of one run after aligning on its first ``align_seconds``."""

    elapsed: NDArray[np.float64]  # s since the first matched pose
    translation: NDArray[np.float64]  # m
    yaw_deg: NDArray[np.float64]  # signed heading error about the reference's up axis
    alignment: Alignment


def error_over_time(
    reference: Trajectory,
    estimate: Trajectory,
    align_seconds: float = 2.0,
    up: ArrayLike = (0.0, 0.0, 1.0),
    max_diff: float = 0.01,
) -> ErrorOverTime:
    """Translation and heading error of every matched pose, aligned on the first seconds."""
    ref, est = matched_pair(reference, estimate, max_diff)
    elapsed = ref.timestamps - ref.timestamps[0]
    head = elapsed <= align_seconds
    alignment = align_from_poses(ref.select(head), est.select(head))
    aligned = alignment.apply(est)
    trans = np.linalg.norm(aligned.positions - ref.positions, axis=1)
    # Heading error: the twist about "up" of the world-frame rotation error.
    R_err = np.einsum("nij,nkj->nik", aligned.rotations, ref.rotations)
    yaw = np.degrees(wrap_angle(yaw_about(R_err, up)))
    return ErrorOverTime(elapsed, trans, yaw, alignment)


def errors_at_times(
    run: ErrorOverTime, times: Sequence[float], tolerance: float = 0.5
) -> list[tuple[float, float] | None]:
    """(translation m, |yaw| deg) at each time; None past the run's end or in a gap."""
    out: list[tuple[float, float] | None] = []
    for t in times:
        k = int(np.argmin(np.abs(run.elapsed - t)))
        if abs(run.elapsed[k] - t) > tolerance:
            out.append(None)
        else:
            out.append((float(run.translation[k]), float(abs(run.yaw_deg[k]))))
    return out


@dataclass(frozen=True)
class DriftRow:
    time: float
    runs: int
    translation_mean: float | None
    translation_sd: float | None
    yaw_mean_deg: float | None
    yaw_sd_deg: float | None

    def cells(self) -> tuple[str, str]:
        """The row's translation (m, to 0.1 mm: fusion and vision differ by millimetres)
        and yaw cells as every table prints them; empty without runs."""
        if self.runs == 0:
            return "", ""
        return (
            f"{self.translation_mean:.4f} ± {self.translation_sd:.4f}",
            f"{self.yaw_mean_deg:.2f} ± {self.yaw_sd_deg:.2f}",
        )


@dataclass(frozen=True)
class DriftTable:
    """Mean +- SD over runs of the error at fixed times (SD: sample SD, 0 for one run)."""

    rows: list[DriftRow]
    align_seconds: float
    run_names: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {
            "align": "se3",
            "align_seconds": self.align_seconds,
            "runs": self.run_names,
            "rows": [row.__dict__ for row in self.rows],
        }

    def to_markdown(self, title: str | None = None) -> str:
        lines = [f"### {title}", ""] if title else []
        lines += [
            "| time (s) | runs | translation error (m) | yaw error (deg) |",
            "|---:|---:|---:|---:|",
        ]
        for r in self.rows:
            if r.runs == 0:
                lines.append(f"| {r.time:g} | 0 | | |")
            else:
                translation, yaw = r.cells()
                lines.append(f"| {r.time:g} | {r.runs} | {translation} | {yaw} |")
        return "\n".join(lines) + "\n"


def mean_sd(values: Sequence[float]) -> tuple[float | None, float | None]:
    """Mean and sample SD over runs (SD 0 for one run; None for none), as Figure 6 states
    them."""
    if not values:
        return None, None
    a = np.asarray(values)
    sd = float(np.std(a, ddof=1)) if a.size > 1 else 0.0
    return float(a.mean()), sd


def drift_table(
    runs: Sequence[tuple[Trajectory, Trajectory]],
    times: Sequence[float] = DEFAULT_TIMES,
    align_seconds: float = 2.0,
    up: ArrayLike = (0.0, 0.0, 1.0),
    max_diff: float = 0.01,
    names: Sequence[str] | None = None,
) -> DriftTable:
    """The Figure-6 table over several ``(reference, estimate)`` runs."""
    per_run = [
        errors_at_times(error_over_time(ref, est, align_seconds, up, max_diff), times)
        for ref, est in runs
    ]
    rows = []
    for k, t in enumerate(times):
        values = [r[k] for r in per_run if r[k] is not None]
        tm, ts = mean_sd([v[0] for v in values])
        ym, ys = mean_sd([v[1] for v in values])
        rows.append(DriftRow(float(t), len(values), tm, ts, ym, ys))
    run_names = list(names) if names else [f"run{i + 1}" for i in range(len(runs))]
    return DriftTable(rows, align_seconds, run_names)
