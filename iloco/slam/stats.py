"""Counters and per-stage timings of a :class:`~iloco.slam.Slam` run, for its summary.

One :class:`Stats` is shared by the coordinator (frames, IMU samples, the per-frame clocks)
and keyframe fusion (keyframes and which measurement each got); the live status reads
``stats.keyframes`` while the session runs. Only the latest :data:`IMU_TIMES_KEPT` IMU-rate
estimates' durations are kept, so nothing but the per-frame record grows with the session.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: IMU-rate estimates' durations kept for the timing statistics (the latest ones).
IMU_TIMES_KEPT = 20000


@dataclass
class Stats:
    frames: int = 0
    imu: int = 0
    imu_estimates: int = 0
    keyframes: int = 0
    relative_direct: int = 0
    relative_composed: int = 0
    imu_only: int = 0
    anchors: int = 0
    #: The local map's measurements (the VO's local BA) taken as pose-graph constraints, and
    #: those whose keyframes the graph does not hold (the warm-up's, a smoother skip).
    map_constraints: int = 0
    map_unmatched: int = 0
    map_smoother: int = 0
    per_frame: list = field(default_factory=list)
    imu_ms: deque = field(default_factory=lambda: deque(maxlen=IMU_TIMES_KEPT))
    imu_ms_max: float = 0.0

    def add_imu_estimate(self, ms: float) -> None:
        self.imu_estimates += 1
        self.imu_ms.append(ms)
        self.imu_ms_max = max(self.imu_ms_max, ms)

    def counts(self) -> dict:
        """The counters, as the summary gives them."""
        return {
            "frames": self.frames,
            "imu_samples": self.imu,
            "imu_rate_estimates": self.imu_estimates,
            "keyframes": self.keyframes,
            "relative_factors": {
                "direct": self.relative_direct,
                "composed": self.relative_composed,
                "imu_only": self.imu_only,
                "anchors": self.anchors,
            },
            "local_map_constraints": {
                "added": self.map_constraints,
                "keyframes_not_in_graph": self.map_unmatched,
                "also_in_smoother": self.map_smoother,
            },
        }

    def timings(self) -> dict:
        """Per-stage statistics (ms), the IMU-rate estimates' (the latest ones), and the
        per-frame record. ``back_end_ms`` is everything but the front end."""
        stages: dict[str, list[float]] = {}
        for rec in self.per_frame:
            for k, v in rec.items():
                if k.endswith("_ms"):
                    stages.setdefault(k, []).append(v)
        table = {k: stats_ms(v) for k, v in stages.items()}
        if self.imu_ms:
            table["imu_estimate_ms"] = stats_ms(self.imu_ms)
            table["imu_estimate_ms"]["count"] = self.imu_estimates
            table["imu_estimate_ms"]["max"] = self.imu_ms_max
        return {"stages_ms": table, "per_frame": self.per_frame}


def stats_ms(values) -> dict:
    """Count, mean, median, 90th percentile and maximum of durations (ms)."""
    v = np.asarray(values, dtype=float)
    return {
        "count": int(v.size),
        "mean": float(np.mean(v)),
        "median": float(np.median(v)),
        "p90": float(np.percentile(v, 90)),
        "max": float(np.max(v)),
    }
