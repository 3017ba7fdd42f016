"""Reading and preparing frames one step ahead of the tracker, on a worker thread.

Why: offline, one thread did everything in turn: reading the file (zstd, protobuf), decoding
H.264, ORB, the depth lookup, then tracking and the back end. Decoding (PyAV), OpenCV and
the numba kernels (compiled ``nogil``) release the GIL, so a worker thread that reads the
next events and prepares the next frame (a front end's ``prepare(frame)``) runs on the
second core while the main thread tracks the current one.

Determinism: the events come out in the source's order, each exactly once, and a frame's
preparation depends on the frame and the configuration only (never on tracking state), so
the estimates are the same with and without the worker (a test checks this).
"""

from __future__ import annotations

import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Generic, TypeVar

from iloco.types import Event, RgbdFrame

T = TypeVar("T")

_DONE = object()


class _Preparing:
    """A frame handed on while a pool thread prepares it."""

    def __init__(self, frame: RgbdFrame, future: Future) -> None:
        self.frame = frame
        self.future = future


def _timed(prepare: Callable[[RgbdFrame], object], stats: PrefetchStats) -> Callable:
    """``prepare`` with its thread's CPU time added to ``stats.worker_cpu_s``."""
    lock = threading.Lock()

    def timed(frame: RgbdFrame) -> None:
        c0 = time.thread_time()
        prepare(frame)
        with lock:
            stats.worker_cpu_s += time.thread_time() - c0

    return timed


class _Failure:
    def __init__(self, error: BaseException) -> None:
        self.error = error


def prefetched(
    events: Iterable[Event],
    prepare: Callable[[RgbdFrame], object] | None = None,
    frames_ahead: int = 2,
    max_events: int = 512,
    stats: PrefetchStats | None = None,
    separate_reader: bool = False,
    preparers: int = 1,
) -> Iterator[Event]:
    """``events`` in their order, read on a worker thread, each frame passed to ``prepare``
    there before it is handed on.

    At most ``frames_ahead`` frames (and ``max_events`` events) wait, so memory stays flat
    and a slow consumer holds the reader back. An error in the worker (reading or
    preparing) is raised here, at its place in the stream. Closing the iterator early
    stops the worker. ``stats`` is filled in as it goes (which side waited for which).
    ``separate_reader``: read (and decode) on a thread of its own, ahead of the one that
    prepares: three threads share the work, so that two cores stay busy even when reading
    plus preparing takes longer than tracking. ``preparers``: frames prepared on a pool of
    this many threads, each frame on one (``prepare`` must then be safe to call from several
    threads at once), handed on in order: when preparing a frame takes longer than tracking
    it, two preparers keep the tracker fed.
    """
    stats = stats if stats is not None else PrefetchStats()
    reader_stats = PrefetchStats()
    if separate_reader:
        events = prefetched(events, None, frames_ahead, max_events, reader_stats)
    if frames_ahead < 1 or preparers < 1:
        raise ValueError("frames_ahead and preparers must be at least 1")
    pool = None
    if preparers > 1 and prepare is not None:
        pool = ThreadPoolExecutor(preparers, thread_name_prefix="iloco-prepare")
        prepare = _timed(prepare, stats)
        frames_ahead = max(frames_ahead, preparers + 1)
    out: queue.Queue = queue.Queue(maxsize=max_events)
    slots = threading.Semaphore(frames_ahead)
    stop = threading.Event()

    def put(item: object) -> bool:
        while not stop.is_set():
            try:
                out.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        cpu0 = time.thread_time()
        try:
            for event in events:
                if isinstance(event, RgbdFrame):
                    w0 = time.perf_counter()
                    while not slots.acquire(timeout=0.1):
                        if stop.is_set():
                            return
                    stats.worker_wait_s += time.perf_counter() - w0
                    stats.frames += 1
                    if pool is not None:
                        if not put(_Preparing(event, pool.submit(prepare, event))):
                            return
                        continue
                    if prepare is not None:
                        prepare(event)
                if not put(event):
                    return
            put(_DONE)
        except BaseException as err:  # handed to the consumer, raised there
            put(_Failure(err))
        finally:
            stats.worker_cpu_s += time.thread_time() - cpu0
            close = getattr(events, "close", None)
            if close is not None:
                close()  # e.g. an inner prefetch: its worker stops too

    worker = threading.Thread(target=work, name="iloco-prefetch", daemon=True)
    worker.start()
    try:
        while True:
            w0 = time.perf_counter()
            item = out.get()
            stats.consumer_wait_s += time.perf_counter() - w0
            if item is _DONE:
                return
            if isinstance(item, _Failure):
                raise item.error
            if isinstance(item, _Preparing):
                w0 = time.perf_counter()
                item.future.result()  # its error, if any, raised here
                stats.consumer_wait_s += time.perf_counter() - w0
                item = item.frame
            if isinstance(item, RgbdFrame):
                slots.release()
            yield item  # type: ignore[misc]
    finally:
        stop.set()
        worker.join(timeout=5.0)
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        stats.reader_cpu_s = reader_stats.worker_cpu_s


@dataclass
class PrefetchStats:
    """Where a prefetched run waited: the worker for the tracker (``worker_wait_s``: the
    tracker is the slower side) or the tracker for the worker (``consumer_wait_s``), and the
    worker thread's own CPU time (reading, decoding, preparing), set when it ends."""

    frames: int = 0
    worker_cpu_s: float = 0.0
    #: The reading thread's CPU time (``separate_reader``), set when it ends.
    reader_cpu_s: float = 0.0
    worker_wait_s: float = 0.0
    consumer_wait_s: float = 0.0


class PreparedFrames(Generic[T]):
    """What a front end prepared ahead for each frame (by identity), taken once by the
    tracker; at most ``size`` are kept (frames prepared but never tracked fall out)."""

    def __init__(self, size: int = 8) -> None:
        self._items: deque[tuple[RgbdFrame, T]] = deque()
        self._lock = threading.Lock()
        self._size = size

    def put(self, frame: RgbdFrame, value: T) -> None:
        with self._lock:
            self._items.append((frame, value))
            while len(self._items) > self._size:
                self._items.popleft()

    def take(self, frame: RgbdFrame) -> T | None:
        """The value prepared for ``frame`` (dropping those of frames before it in time:
        with several preparers they may come in out of order), or None."""
        with self._lock:
            for i, (f, value) in enumerate(self._items):
                if f is frame:
                    del self._items[i]
                    kept = [(g, v) for g, v in self._items if g.t >= frame.t]
                    self._items = deque(kept)
                    return value
        return None

    def __len__(self) -> int:
        return len(self._items)
