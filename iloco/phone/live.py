"""A phone session as a :class:`iloco.sources.Source`: events in time order, as they arrive.

The two streams arrive independently (pictures after decoding, IMU at once), so events wait
in a small reordering buffer until every connected stream has passed their time, or until they are
``window`` seconds older than the newest event (a stream that stalls cannot hold the rest).
An event older than one already handed out is dropped and counted.

The consumer reads from a bounded queue, in time order, and the server never blocks on it.
**Back-pressure**: when the consumer falls behind, colour frames are dropped, the oldest
waiting one first, so that at most ``max_frames`` wait (the freshest picture is processed
next); IMU samples are never dropped for that (the consumer needs them all, in order). Only a
consumer that stalls altogether (``maxsize`` events waiting, a minute of IMU by default) makes
new events drop, counted in ``dropped_full``. The recording is written elsewhere
(:mod:`iloco.phone.recorder`) and loses nothing either way.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Iterator
from pathlib import Path

from iloco.types import Event, RgbdFrame, Trajectory

#: Picture stamps whose arrival time is remembered until their frame is decoded.
_ARRIVALS_KEPT = 256


class Reorderer:
    """Events from several streams in, events in non-decreasing time order out."""

    def __init__(self, window: float = 0.25) -> None:
        self.window = window
        self._heap: list[tuple[float, int, Event]] = []
        self._order = itertools.count()
        self._latest: dict[str, float] = {}
        self._released = float("-inf")
        self.late = 0

    def expect(self, stream: str) -> None:
        """A stream has connected: hold other streams' events until it has passed them."""
        self._latest.setdefault(stream, float("-inf"))

    def push(self, stream: str, event: Event) -> list[Event]:
        """Add one event of ``stream``; the events that can be handed out now."""
        return [e for e, _ in self.push_tagged(stream, event)]

    def push_tagged(self, stream: str, event: Event, tag: object = None) -> list[tuple]:
        """:meth:`push` with a value carried along with each event: ``(event, tag)`` out."""
        if event.t < self._released:
            self.late += 1
            return []
        self._latest[stream] = max(event.t, self._latest.get(stream, event.t))
        heapq.heappush(self._heap, (event.t, next(self._order), event, tag))
        safe = max(min(self._latest.values()), max(self._latest.values()) - self.window)
        return self._pop_until(safe)

    def flush(self) -> list[Event]:
        return [e for e, _ in self.flush_tagged()]

    def flush_tagged(self) -> list[tuple]:
        return self._pop_until(float("inf"))

    def _pop_until(self, t: float) -> list[tuple]:
        out = []
        while self._heap and self._heap[0][0] <= t:
            _, _, event, tag = heapq.heappop(self._heap)
            self._released = event.t
            out.append((event, tag))
        return out


class LiveSession:
    """The events of one live phone session; :meth:`events` ends when the session ends.

    ``recording`` (the session's MCAP path) and ``stats`` (its
    :class:`iloco.phone.stats.SessionStats`) are set by the server for the consumer's outputs
    and status display.
    """

    def __init__(
        self,
        name: str,
        metadata: dict,
        window: float = 0.25,
        maxsize: int = 6000,
        max_frames: int = 1,
    ) -> None:
        if max_frames < 1 or maxsize < 1:
            raise ValueError("maxsize and max_frames must be >= 1")
        self.name = name
        # "live": the SLAM applies its workers' results as soon as they are in (iloco.workers).
        self._metadata = {**metadata, "live": True}
        self._reorderer = Reorderer(window)
        self.maxsize = maxsize
        self.max_frames = max_frames
        self._queue: deque[tuple[Event, float]] = deque()
        self._frames_waiting = 0
        self._arrivals: OrderedDict[float, float] = OrderedDict()
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self.recording: Path | None = None
        self.stats = None
        self.dropped_full = 0
        #: Colour frames dropped because the consumer was behind (back-pressure).
        self.dropped_frames = 0
        self.frames_in = 0
        self.imu_in = 0

    @property
    def metadata(self) -> dict:
        return dict(self._metadata)

    @property
    def dropped_late(self) -> int:
        return self._reorderer.late

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    @property
    def waiting(self) -> int:
        """Events handed out by the reorderer that the consumer has not taken yet."""
        return len(self._queue)

    def update_metadata(self, **items: object) -> None:
        self._metadata.update(items)

    def expect(self, stream: str) -> None:
        """A stream has connected (see :meth:`Reorderer.expect`)."""
        with self._lock:
            self._reorderer.expect(stream)

    def arrived(self, t: float, at: float | None = None) -> None:
        """A packet stamped ``t`` arrived (``time.perf_counter()``); its event's latency
        is measured from the first such packet."""
        at = time.perf_counter() if at is None else at
        with self._lock:
            if t not in self._arrivals:
                self._arrivals[t] = at
                while len(self._arrivals) > _ARRIVALS_KEPT:
                    self._arrivals.popitem(last=False)

    def put(self, stream: str, event: Event) -> None:
        """Producer side (the server): never blocks."""
        now = time.perf_counter()
        with self._lock:
            if self._done.is_set():
                return
            arrival = self._arrivals.pop(event.t, now)
            if isinstance(event, RgbdFrame):
                self.frames_in += 1
            else:
                self.imu_in += 1
            for e, at in self._reorderer.push_tagged(stream, event, arrival):
                self._offer(e, at)

    def finish(self) -> None:
        """The session ended: hand out what waits, then end :meth:`events`."""
        with self._lock:
            if self._done.is_set():
                return
            for e, at in self._reorderer.flush_tagged():
                self._offer(e, at)
            self._done.set()
            self._ready.notify_all()

    def _offer(self, event: Event, arrival: float) -> None:
        """Queue one event (the lock is held): a frame beyond ``max_frames`` pushes out the
        oldest waiting frame; a full queue drops the newcomer."""
        frame = isinstance(event, RgbdFrame)
        if frame and self._frames_waiting >= self.max_frames:
            self._drop_oldest_frame()
        full = len(self._queue) >= self.maxsize
        if full and not (self._frames_waiting and self._drop_oldest_frame()):
            self.dropped_full += 1
            return
        self._queue.append((event, arrival))
        self._frames_waiting += frame
        self._ready.notify()

    def _drop_oldest_frame(self) -> bool:
        for i, (e, _) in enumerate(self._queue):
            if isinstance(e, RgbdFrame):
                del self._queue[i]
                self._frames_waiting -= 1
                self.dropped_frames += 1
                return True
        return False

    def timed_events(self, poll: float = 0.05) -> Iterator[tuple[Event, float]]:
        """``(event, arrival)`` in time order until the session has ended; ``arrival`` is
        the ``time.perf_counter()`` at which its first packet came in."""
        while True:
            with self._ready:
                while not self._queue:
                    if self._done.is_set():
                        return
                    self._ready.wait(poll)
                event, arrival = self._queue.popleft()
                if isinstance(event, RgbdFrame):
                    self._frames_waiting -= 1
            yield event, arrival

    def events(self, poll: float = 0.05) -> Iterator[Event]:
        """Events in non-decreasing time order until the session has ended."""
        for event, _ in self.timed_events(poll):
            yield event

    def reference(self) -> Trajectory | None:
        return None
