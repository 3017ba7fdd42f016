"""What the server shows while it serves: rates, decode errors and drops, as plain counters.

The counters are filled by the session and read by a renderer (one status line, for a log
or a rich ``Live`` display), so that both are testable without a terminal.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field


class RateMeter:
    """Events per second over the last ``window`` seconds of wall time."""

    def __init__(self, window: float = 2.0) -> None:
        self.window = window
        self._times: deque[float] = deque()

    def tick(self, now: float | None = None) -> None:
        now = time.monotonic() if now is None else now
        self._times.append(now)
        self._trim(now)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        self._trim(now)
        return len(self._times) / self.window

    def _trim(self, now: float) -> None:
        while self._times and self._times[0] < now - self.window:
            self._times.popleft()


@dataclass
class SessionStats:
    """Counters of one phone session (all monotonic; ``drops`` names why each was dropped)."""

    video_packets: int = 0
    video_bytes: int = 0
    imu_packets: int = 0
    pictures: int = 0
    decoded: int = 0
    decode_errors: int = 0
    imu_samples: int = 0
    garbage_bytes: int = 0
    late_slices: int = 0
    decode_latency_total: float = 0.0
    decode_latency_max: float = 0.0
    drops: dict[str, int] = field(default_factory=dict)
    video_rate: RateMeter = field(default_factory=RateMeter)
    picture_rate: RateMeter = field(default_factory=RateMeter)
    imu_rate: RateMeter = field(default_factory=RateMeter)

    def drop(self, reason: str, n: int = 1) -> None:
        self.drops[reason] = self.drops.get(reason, 0) + n

    def decode_latency(self, seconds: float) -> None:
        self.decode_latency_total += seconds
        self.decode_latency_max = max(self.decode_latency_max, seconds)

    @property
    def decode_latency_mean(self) -> float:
        return self.decode_latency_total / self.decoded if self.decoded else 0.0

    def as_dict(self) -> dict:
        return {
            "video_packets": self.video_packets,
            "video_bytes": self.video_bytes,
            "imu_packets": self.imu_packets,
            "pictures": self.pictures,
            "decoded": self.decoded,
            "decode_errors": self.decode_errors,
            "imu_samples": self.imu_samples,
            "garbage_bytes": self.garbage_bytes,
            "late_slices": self.late_slices,
            "decode_latency_mean_s": self.decode_latency_mean,
            "decode_latency_max_s": self.decode_latency_max,
            "drops": dict(self.drops),
        }


def render_status(name: str, stats: SessionStats, now: float | None = None) -> str:
    """One status line: rates, totals, decode errors and drops."""
    drops = ", ".join(f"{k} {v}" for k, v in sorted(stats.drops.items())) or "none"
    return (
        f"{name}: video {stats.video_rate.rate(now):.0f} NAL/s, "
        f"pictures {stats.picture_rate.rate(now):.1f}/s ({stats.decoded} decoded, "
        f"{stats.decode_errors} errors, {stats.decode_latency_mean * 1e3:.1f} ms), "
        f"IMU {stats.imu_rate.rate(now):.0f}/s ({stats.imu_samples}); drops: {drops}"
    )
