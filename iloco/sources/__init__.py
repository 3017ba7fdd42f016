"""Sources: every input (live phone, recording, app folder, dataset, simulator) as events."""

from iloco.sources.base import Source, SourceError

__all__ = ["Source", "SourceError"]
