"""Session recordings: one MCAP file per session, written as data arrives, read as a source."""

from iloco.recording.reader import RecordingError, SessionReader
from iloco.recording.writer import SessionWriter

__all__ = ["RecordingError", "SessionReader", "SessionWriter"]
