"""A phone session as a :class:`iloco.sources.Source`: events in time order, as they arrive.

The two streams arrive independently (pictures after decoding, IMU at once), so events wait
in a small reordering buffer until every connected stream has passed their time, or until they are
``window`` seconds older than the newest event (a stream that stalls cannot hold the rest).
An event older than one already handed out is dropped and counted. The consumer reads from a
bounded thread-safe queue; when the consumer is too slow, events are dropped and counted, so
that the server never blocks.
"""

from __future__ import annotations

import heapq
import itertools
import queue
import threading
from collections.abc import Iterator

from iloco.types import Event, Trajectory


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
        if event.t < self._released:
            self.late += 1
            return []
        self._latest[stream] = max(event.t, self._latest.get(stream, event.t))
        heapq.heappush(self._heap, (event.t, next(self._order), event))
        safe = max(min(self._latest.values()), max(self._latest.values()) - self.window)
        return self._pop_until(safe)

    def flush(self) -> list[Event]:
        return self._pop_until(float("inf"))

    def _pop_until(self, t: float) -> list[Event]:
        out = []
        while self._heap and self._heap[0][0] <= t:
            event = heapq.heappop(self._heap)[2]
            self._released = event.t
            out.append(event)
        return out


class LiveSession:
    """The events of one live phone session; :meth:`events` ends when the session ends."""

    def __init__(
        self, name: str, metadata: dict, window: float = 0.25, maxsize: int = 2048
    ) -> None:
        self.name = name
        self._metadata = dict(metadata)
        self._reorderer = Reorderer(window)
        self._queue: queue.Queue[Event] = queue.Queue(maxsize=maxsize)
        self._done = threading.Event()
        self._lock = threading.Lock()
        self.dropped_full = 0

    @property
    def metadata(self) -> dict:
        return dict(self._metadata)

    @property
    def dropped_late(self) -> int:
        return self._reorderer.late

    @property
    def finished(self) -> bool:
        return self._done.is_set()

    def update_metadata(self, **items: object) -> None:
        self._metadata.update(items)

    def expect(self, stream: str) -> None:
        """A stream has connected (see :meth:`Reorderer.expect`)."""
        with self._lock:
            self._reorderer.expect(stream)

    def put(self, stream: str, event: Event) -> None:
        """Producer side (the server): never blocks."""
        with self._lock:
            if self._done.is_set():
                return
            for e in self._reorderer.push(stream, event):
                self._offer(e)

    def finish(self) -> None:
        """The session ended: hand out what waits, then end :meth:`events`."""
        with self._lock:
            if self._done.is_set():
                return
            for e in self._reorderer.flush():
                self._offer(e)
            self._done.set()

    def _offer(self, event: Event) -> None:
        try:
            self._queue.put_nowait(event)
        except queue.Full:
            self.dropped_full += 1

    def events(self, poll: float = 0.05) -> Iterator[Event]:
        """Events in non-decreasing time order until the session has ended."""
        while True:
            try:
                yield self._queue.get(timeout=poll)
            except queue.Empty:
                if self._done.is_set() and self._queue.empty():
                    return

    def reference(self) -> Trajectory | None:
        return None
