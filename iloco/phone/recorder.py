"""A live session's recording: data written as it arrives, on a thread of its own.

Writing (and zstd-compressing) a chunk takes milliseconds that the event loop should not
wait for, so every write goes through a one-thread executor, in order. When free disk space
falls below ``min_free_bytes``, or a write fails, recording stops with a log line and the
file is closed so that it stays readable; the server goes on serving.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from iloco.recording import SessionWriter
from iloco.types import Intrinsics

log = logging.getLogger("iloco.phone")

DEFAULT_MIN_FREE_BYTES = 500 * 1024 * 1024


class Recorder:
    """One ``session.mcap``; every method returns at once and writes in the background."""

    def __init__(
        self,
        path: str | Path,
        metadata: dict,
        min_free_bytes: int = DEFAULT_MIN_FREE_BYTES,
        disk_free: Callable[[Path], int] | None = None,
        check_interval: float = 1.0,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.min_free_bytes = min_free_bytes
        self._disk_free = disk_free or (lambda p: shutil.disk_usage(p).free)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="iloco-record")
        self._writer: SessionWriter | None = None
        self._check_interval = check_interval
        self._last_check = float("-inf")
        self.stopped: str | None = None
        self.counts: dict[str, int] = {}
        self._pool.submit(self._open, dict(metadata)).result()

    def _open(self, metadata: dict) -> None:
        if self._space_left():
            try:
                self._writer = SessionWriter(self.path, metadata)
            except OSError as err:
                self._stop(f"cannot write {self.path}: {err}")

    def _space_left(self) -> bool:
        try:
            free = self._disk_free(self.path.parent)
        except OSError:
            return True
        if free < self.min_free_bytes:
            self._stop(
                f"free disk space {free / 1e6:.0f} MB is below {self.min_free_bytes / 1e6:.0f} MB: "
                f"recording to {self.path} stopped, serving goes on"
            )
            return False
        return True

    def _stop(self, reason: str) -> None:
        if self.stopped is None:
            self.stopped = reason
            log.error(reason)
        if self._writer is not None:
            try:
                self._writer.close()
            except OSError:
                pass
            self.counts = dict(self._writer.counts)
            self._writer = None

    def _run(self, job: Callable[[SessionWriter], None]) -> None:
        if self._writer is None:
            return
        now = time.monotonic()
        if now - self._last_check >= self._check_interval:
            self._last_check = now
            if not self._space_left():
                return
        try:
            job(self._writer)
        except Exception as err:  # a full disk, a bad value: the recording ends, serving goes on
            self._stop(f"recording to {self.path} failed ({err}); serving goes on")

    # --- what the session records ----------------------------------------------------------

    def picture(
        self, t: float, access_unit: bytes, depth: np.ndarray | None, intrinsics: Intrinsics | None
    ) -> None:
        """One picture, byte for byte, with its depth (float16) and colour calibration."""

        def job(w: SessionWriter) -> None:
            if intrinsics is not None:
                w.write_calibration(t, intrinsics)
            w.write_video(t, access_unit)
            if depth is not None:
                w.write_depth(t, depth, None)

        self._pool.submit(self._run, job)

    def device_motion(self, t: float, rotation_rate, user_acceleration_g) -> None:
        self._pool.submit(
            self._run, lambda w: w.write_device_motion(t, rotation_rate, user_acceleration_g)
        )

    def close(self) -> None:
        """Write what is queued, close the file (it stays readable), and stop the thread."""

        def finish() -> None:
            if self._writer is not None:
                self.counts = dict(self._writer.counts)
                try:
                    self._writer.close()
                except OSError as err:
                    log.error("closing %s failed: %s", self.path, err)
                self._writer = None

        self._pool.submit(finish)
        self._pool.shutdown(wait=True)
