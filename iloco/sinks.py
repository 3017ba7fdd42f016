"""What watches a running SLAM: viewers, publishers for other programs, status displays.

The loop that drives a front end or :class:`iloco.slam.Slam` (``iloco run``, ``iloco serve``,
:func:`iloco.live`) hands every step to its sinks as an :class:`Update` and calls
:meth:`Sink.finish` once at the end. Sinks must be cheap (the loop is real-time) and must never
raise into the loop for their own troubles (a viewer that went away, a client that hung up):
they log, count and carry on.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

from iloco.estimates import PoseEstimate
from iloco.types import Event, Trajectory
from iloco.view import SlamView


@dataclass(frozen=True, eq=False)
class Update:
    """One step: the input ``event`` and the estimate it produced (None when it made none).

    ``view`` is the running estimator's read model (:class:`iloco.view.SlamView`), for sinks
    that want more than the pose now and then (the optimised keyframes, map points, counts):
    ask it sparingly, it is the hot loop's. ``latency_s``: arrival of the event to the
    estimate, where the driver knows it.
    """

    event: Event
    estimate: PoseEstimate | None
    view: SlamView
    latency_s: float | None = None
    info: dict = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Finished:
    """The end of a run: the trajectories and the run's summary (``run.json``'s content)."""

    online: Trajectory | None
    final: Trajectory
    reference: Trajectory | None
    summary: dict


@runtime_checkable
class Sink(Protocol):
    def update(self, update: Update) -> None:
        """One step of the run."""
        ...

    def finish(self, finished: Finished) -> None:
        """The run has ended; release what the sink holds (sockets, files, viewers)."""
        ...


class SinkGroup:
    """Several sinks as one; a sink that raises is reported once and then left out."""

    def __init__(self, sinks: list[Sink] | None = None) -> None:
        self.sinks: list[Sink] = list(sinks or [])
        self.failures: dict[str, str] = {}

    def add(self, sink: Sink) -> None:
        self.sinks.append(sink)

    def update(self, update: Update) -> None:
        for sink in list(self.sinks):
            try:
                sink.update(update)
            except Exception as err:  # a sink's trouble must not stop the SLAM
                self._drop(sink, err)

    def finish(self, finished: Finished) -> None:
        for sink in list(self.sinks):
            try:
                sink.finish(finished)
            except Exception as err:
                self._drop(sink, err)

    def _drop(self, sink: Sink, err: Exception) -> None:
        name = type(sink).__name__
        self.failures[name] = f"{type(err).__name__}: {err}"
        logging.getLogger("iloco").warning("%s stopped: %s", name, self.failures[name])
        self.sinks.remove(sink)
