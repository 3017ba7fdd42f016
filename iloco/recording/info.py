"""What a session file holds: streams, rates, counts, resolutions, gaps, size per minute."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from iloco.recording import schema as s
from iloco.recording.reader import SessionReader

_STREAM_NAMES = {
    s.TOPIC_VIDEO: "colour (H.264)",
    s.TOPIC_DEPTH: "depth",
    s.TOPIC_CONFIDENCE: "confidence",
    s.TOPIC_IMU_RAW: "IMU raw",
    s.TOPIC_DEVICE_MOTION: "IMU device motion",
    s.TOPIC_REFERENCE: "reference poses",
    s.TOPIC_REFERENCE_IMU: "reference IMU states",
    s.TOPIC_CAMERA_CALIBRATION: "camera calibration",
    s.TOPIC_DEPTH_CALIBRATION: "depth calibration",
}
# An interval longer than this many times the median one is a gap.
GAP_FACTOR = 3.0


def stream_summary(times: np.ndarray | list[float]) -> dict:
    """Count, span, mean rate, gaps and repeated stamps of one stream's time stamps."""
    t = np.sort(np.asarray(times))
    out: dict = {"count": int(t.size), "start": float(t[0]), "end": float(t[-1])}
    if t.size > 1:
        dt = np.diff(t)
        median = float(np.median(dt))
        out["rate_hz"] = float((t.size - 1) / (t[-1] - t[0])) if t[-1] > t[0] else None
        gaps = dt[dt > GAP_FACTOR * median] if median > 0 else np.zeros(0)
        out["gaps"] = int(gaps.size)
        out["longest_gap_s"] = float(gaps.max()) if gaps.size else 0.0
        out["repeated_stamps"] = int(np.sum(dt == 0))
    return out


_stream_summary = stream_summary  # the former private name


def summarise_session(path: str | Path) -> dict:
    """A JSON-ready description of a session file (``iloco info --json``)."""
    reader = SessionReader(path)
    times: dict[str, list[float]] = {}
    sizes: dict[str, tuple[int, int]] = {}
    encodings: dict[str, str] = {}
    for m in reader.messages():
        times.setdefault(m.topic, []).append(m.t)
        msg = m.message
        if m.topic in (s.TOPIC_DEPTH, s.TOPIC_CONFIDENCE) and m.topic not in sizes:
            sizes[m.topic] = (msg.width, msg.height)
            encodings[m.topic] = msg.encoding
        elif m.topic == s.TOPIC_CAMERA_CALIBRATION and m.topic not in sizes:
            sizes[s.TOPIC_VIDEO] = (msg.width, msg.height)
    streams = {}
    for topic, ts in times.items():
        entry = {"topic": topic, **stream_summary(ts)}
        if topic in sizes:
            entry["resolution"] = list(sizes[topic])
        if topic in encodings:
            entry["encoding"] = encodings[topic]
        streams[_STREAM_NAMES.get(topic, topic)] = entry
    starts = [v["start"] for v in streams.values()]
    ends = [v["end"] for v in streams.values()]
    duration = max(ends) - min(starts) if starts else 0.0
    size = Path(path).stat().st_size
    return {
        "path": str(path),
        "kind": "iloco session (MCAP)",
        "metadata": reader.metadata,
        "duration_s": duration,
        "size_bytes": size,
        "size_per_minute_mb": size / 1e6 / (duration / 60.0) if duration > 0 else None,
        "truncated": reader.stats.truncated,
        "truncation": reader.stats.truncation_reason or None,
        "streams": streams,
        "reference_trajectory": s.TOPIC_REFERENCE in times,
    }
