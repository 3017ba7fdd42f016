"""H.264 pictures to RGB with PyAV, one complete access unit per call, off the event loop.

Whole access units go straight to the decoder (no bitstream parser, which would hold each
picture back until the next one starts), with frame threading off for the same reason. The
server runs :meth:`PictureDecoder.decode` in a one-thread executor, so pictures stay in order
and the event loop never waits for the codec.
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np


class PictureDecoder:
    """One H.264 stream's decoder; counts what it could not decode instead of raising."""

    def __init__(self) -> None:
        import av

        self._av = av
        self._ctx = av.CodecContext.create("h264", "r")
        self._ctx.thread_type = "NONE"
        self._ctx.flags |= av.codec.context.Flags.low_delay
        self.errors = 0
        self.decoded = 0
        self.last_error = ""
        self.seconds = 0.0  # time spent decoding, for the stats

    def decode(self, access_unit: bytes) -> list[np.ndarray]:
        """The RGB pictures (H, W, 3) uint8 that this access unit completes (normally one)."""
        start = time.perf_counter()
        try:
            frames = self._ctx.decode(self._av.Packet(access_unit))
            pictures = [f.to_ndarray(format="rgb24") for f in frames]
        except (self._av.error.FFmpegError, ValueError) as err:
            self.errors += 1
            self.last_error = str(err)
            pictures = []
        self.seconds += time.perf_counter() - start
        self.decoded += len(pictures)
        return pictures


class BackgroundDecoder:
    """A :class:`PictureDecoder` behind a one-thread executor: ordered, never on the caller."""

    def __init__(self) -> None:
        self.decoder = PictureDecoder()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="iloco-h264")

    def submit(self, access_unit: bytes) -> Future[list[np.ndarray]]:
        return self._pool.submit(self.decoder.decode, access_unit)

    def close(self, wait: bool = True) -> None:
        self._pool.shutdown(wait=wait)
