"""What a source folder holds (``iloco info FOLDER``), in the same shape as a session's summary.

Loaders that can list their time stamps without reading images (``stream_times()``) are
summarised from those; any other source is read event by event.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from iloco.recording.info import stream_summary
from iloco.sources.base import Source
from iloco.types import ImuSample, RgbdFrame


def _times_from_events(source: Source) -> dict[str, np.ndarray]:
    times: dict[str, list[float]] = {}
    for e in source.events():
        if isinstance(e, RgbdFrame):
            if e.colour is not None:
                times.setdefault("colour", []).append(e.t)
            if e.depth is not None:
                times.setdefault("depth", []).append(e.t)
        elif isinstance(e, ImuSample):
            name = "IMU device motion" if e.gravity_removed else "IMU raw"
            times.setdefault(name, []).append(e.t)
    reference = source.reference()
    if reference is not None:
        times["reference poses"] = list(reference.timestamps)
    return {k: np.asarray(v) for k, v in times.items()}


def _folder_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def summarise_source(source: Source, path: str | Path | None = None) -> dict:
    """A JSON-ready description of ``source``, with the keys of
    :func:`iloco.recording.info.summarise_session` plus ``warnings``."""
    stream_times = getattr(source, "stream_times", None)
    times = stream_times() if callable(stream_times) else _times_from_events(source)
    meta = source.metadata
    resolutions = {"colour": meta.get("colour_resolution"), "depth": meta.get("depth_resolution")}
    resolutions["confidence"] = resolutions["depth"]
    streams = {}
    for name, t in times.items():
        if len(t) == 0:
            continue
        entry = stream_summary(t)
        if resolutions.get(name):
            entry["resolution"] = list(resolutions[name])
        streams[name] = entry
    starts = [v["start"] for v in streams.values()]
    ends = [v["end"] for v in streams.values()]
    duration = max(ends) - min(starts) if starts else 0.0
    size = _folder_size(Path(path)) if path is not None else 0
    return {
        "path": str(path) if path is not None else source.name,
        "kind": meta.get("protocol") or type(source).__name__,
        "metadata": meta,
        "duration_s": duration,
        "size_bytes": size,
        "size_per_minute_mb": size / 1e6 / (duration / 60.0) if size and duration > 0 else None,
        "truncated": False,
        "truncation": None,
        "streams": streams,
        "reference_trajectory": "reference poses" in streams,
        "warnings": list(meta.get("warnings", [])),
    }
