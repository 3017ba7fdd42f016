"""The files of a run folder: their names, what each holds, and where it lies.

One owner, so that ``iloco run`` and ``iloco serve`` (which write a run folder), ``iloco
compare`` (one run folder per mode) and ``iloco report`` (which reads them) cannot drift
apart on a name.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

TRAJECTORY = "trajectory.tum"
ONLINE = "trajectory_online.tum"
KITTI = "trajectory.kitti"
REFERENCE = "reference.tum"
MESH = "mesh.ply"
METRICS = "metrics.json"
EVAL_PLOT = "eval.png"
SUMMARY = "run.json"
TIMINGS = "timings.json"
CONFIG = "config.yaml"
#: A comparison folder's own files (beside one run folder per mode or per run).
COMPARE = "compare.json"
FIGURE6_MD = "figure6.md"
FIGURE6_JSON = "figure6.json"
TRAJECTORIES_PLOT = "trajectories.png"

#: The files of a run folder, and what each one is (for a report's file list).
DESCRIPTIONS: dict[str, str] = {
    SUMMARY: "what ran, on what, how long it took",
    TRAJECTORY: "final camera trajectory",
    ONLINE: "online (causal) camera trajectory",
    REFERENCE: "reference (ground truth) camera trajectory",
    METRICS: "accuracy as iloco eval computed it at the end of the run",
    TIMINGS: "per-stage and per-frame processing times",
    CONFIG: "every setting of the run and its source's options (--config it to run again)",
    KITTI: "final trajectory, KITTI format",
    EVAL_PLOT: "the run's own accuracy figure",
    MESH: "the dense map: the keyframes' depth fused (iloco run --mesh), PLY",
}


@dataclass(frozen=True)
class RunFiles:
    """The paths of one run folder's files."""

    folder: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "folder", Path(self.folder))

    @property
    def trajectory(self) -> Path:
        return self.folder / TRAJECTORY

    @property
    def online(self) -> Path:
        return self.folder / ONLINE

    @property
    def kitti(self) -> Path:
        return self.folder / KITTI

    @property
    def reference(self) -> Path:
        return self.folder / REFERENCE

    @property
    def metrics(self) -> Path:
        return self.folder / METRICS

    @property
    def eval_plot(self) -> Path:
        return self.folder / EVAL_PLOT

    @property
    def summary(self) -> Path:
        return self.folder / SUMMARY

    @property
    def timings(self) -> Path:
        return self.folder / TIMINGS

    @property
    def config(self) -> Path:
        return self.folder / CONFIG

    def is_run(self) -> bool:
        """Whether the folder holds a run (its summary or its trajectory)."""
        return self.summary.is_file() or self.trajectory.is_file()


def write_json(path: Path, data: object, indent: int = 2) -> None:
    """``data`` as indented JSON with a final newline (what every run file's JSON looks like)."""
    Path(path).write_text(json.dumps(data, indent=indent, default=str) + "\n")
