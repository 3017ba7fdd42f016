"""The live loop: the stream server's sessions in, a SLAM on each, poses and outputs out.

The server (:mod:`iloco.phone.server`) runs on a thread of its own and records every session
as it arrives; each session's events come out of its :class:`iloco.phone.live.LiveSession`
in time order, with back-pressure there (colour frames dropped while SLAM is behind, never
IMU, never the recording). This module runs :class:`iloco.run.SlamLoop` (the loop of
``iloco run``) on them, on the caller's thread, and when the session ends (the phone left,
or Ctrl-C) writes ``iloco run``'s outputs into the session's folder beside its recording.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from collections.abc import Callable, Generator, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from iloco.config import SourceConfig
from iloco.odometry.base import PoseEstimate
from iloco.phone.live import LiveSession
from iloco.phone.server import ServerConfig, ServerThread
from iloco.run import FRONT_ENDS, RunResult, SlamLoop, configured, make_front_end
from iloco.sinks import Finished, Sink
from iloco.types import Trajectory

log = logging.getLogger("iloco.realtime")


@dataclass
class LiveResult:
    """One live session, ended: where its outputs are and what it counted."""

    name: str
    out_dir: Path | None
    recording: Path | None
    run: RunResult | None
    live: dict = field(default_factory=dict)
    error: str | None = None


def live_counters(live: LiveSession) -> dict:
    """What the live path counted for a session (``run.json``'s ``live``)."""
    stats = live.stats.as_dict() if live.stats is not None else None
    frames_in = live.frames_in
    return {
        "recording": None if live.recording is None else str(live.recording),
        "frames_in": frames_in,
        "imu_in": live.imu_in,
        "frames_dropped": live.dropped_frames,
        "frames_dropped_percent": 100.0 * live.dropped_frames / frames_in if frames_in else 0.0,
        "imu_dropped": 0 if not live.dropped_full else None,
        "dropped_queue_full": live.dropped_full,
        "dropped_out_of_order": live.dropped_late,
        "max_frames_waiting": live.max_frames,
        "server": stats,
    }


class LiveRunner:
    """The stream server with a SLAM on every session (``iloco serve``, ``iloco demo``,
    :func:`iloco.live`).

    ``make_sinks(live)`` gives each session's sinks (viewers, publishers, a
    :class:`iloco.realtime.status.LiveStatus`); ``reference`` scores every session against a
    known trajectory (the simulator's, in the demo and the tests); ``out`` holds the
    outputs of sessions the server does not record.
    """

    def __init__(
        self,
        server: ServerConfig,
        mode: str = "fused",
        slam_config=None,
        make_sinks: Callable[[LiveSession], list[Sink]] | None = None,
        reference: Trajectory | None = None,
        out: Path | None = None,
        saved_map=None,
        mesh: bool = False,
    ) -> None:
        server.live = True
        #: Write each session's dense map (``mesh.ply``, ``run.json``'s ``dense``) at its end.
        self.mesh = mesh
        #: A saved map (:class:`iloco.maps.SavedMap`) every session is found in.
        self.saved_map = saved_map
        self.config = server
        self.mode = mode
        self.slam_config = slam_config
        self.make_sinks = make_sinks
        self.reference = reference
        self.out = out
        self.results: list[LiveResult] = []
        self._sessions: queue.Queue[LiveSession] = queue.Queue()
        self._thread = ServerThread(server, on_session=self._sessions.put)
        self._stop = threading.Event()
        self._server_stopped = False
        self._stop_lock = threading.Lock()
        if mode not in FRONT_ENDS:  # fail here, not when the phone connects
            raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(FRONT_ENDS)}")

    # --- lifetime ------------------------------------------------------------------------
    def start(self) -> LiveRunner:
        if self.mode not in ("imu", "record"):
            # Compile the front ends' kernels now: with an empty numba cache they would
            # otherwise take the first seconds of the first session (every frame dropped).
            from iloco.odometry.warmup import warm_up_front_ends

            log.info("front ends ready in %.1f s", warm_up_front_ends())
        self._thread.start()
        return self

    @property
    def video_port(self) -> int:
        return self._thread.server.video_port

    @property
    def imu_port(self) -> int:
        return self._thread.server.imu_port

    def request_stop(self) -> None:
        """End the current session as if the phone had left, and serve no more: its
        recording is closed, what it queued is processed, its outputs are written.

        Returns at once (safe in a signal handler: the server is stopped on another thread).
        """
        if not self._stop.is_set():
            self._stop.set()
            threading.Thread(target=self.stop, name="iloco-live-stop", daemon=True).start()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def stop(self) -> None:
        """Stop the server now and wait for it (the current session's recording is closed)."""
        self._stop.set()
        with self._stop_lock:
            if not self._server_stopped:
                self._server_stopped = True
                self._thread.stop()

    def __enter__(self) -> LiveRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # --- sessions ------------------------------------------------------------------------
    def next_session(self, timeout: float | None = None) -> LiveSession | None:
        """The next session to start (None after ``timeout`` or once stopping)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._stop.is_set():
            wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
            if wait <= 0:
                return None
            try:
                return self._sessions.get(timeout=wait)
            except queue.Empty:
                continue
        try:  # a session that started as we were told to stop still gets its outputs
            return self._sessions.get_nowait()
        except queue.Empty:
            return None

    def session_estimates(self, live: LiveSession) -> Generator[PoseEstimate, None, LiveResult]:
        """Run the SLAM on one session, yielding each estimate as it is made; when the
        session ends, write its outputs and return its :class:`LiveResult`."""
        config = configured(self.slam_config, self.mode, live.metadata)
        config = config.model_copy(update={"source": SourceConfig(spec="live phone session")})
        odometry = make_front_end(self.mode, live.metadata, config)
        if self.saved_map is not None and hasattr(odometry, "load_map"):
            odometry.load_map(self.saved_map)
        sinks = self.make_sinks(live) if self.make_sinks is not None else []
        loop = SlamLoop(odometry, self.mode, sinks, config)
        for sink in sinks:
            start = getattr(sink, "start", None)
            if callable(start):
                start()
        try:
            for event, arrival in live.timed_events():
                estimate = loop.step(event, arrival)
                if estimate is not None:
                    yield estimate
        finally:
            result = self._finish(live, loop)
            self.results.append(result)
        return result

    def _finish(self, live: LiveSession, loop: SlamLoop) -> LiveResult:
        folder = live.recording.parent if live.recording is not None else None
        if folder is None and self.out is not None:
            folder = Path(self.out) / live.name.split("(")[-1].rstrip(")")
        counters = live_counters(live)
        result = LiveResult(live.name, folder, live.recording, None, counters)
        if folder is None:  # nothing recorded, nothing to write: just release the sinks
            self._release(loop, counters)
            return result
        try:
            result.run = loop.finish(
                folder, live.name, live.metadata, self.reference, {"live": counters},
                finishers=self._finishers(live),
            )  # fmt: skip
        except ValueError as err:  # e.g. a phone that sent no usable picture
            result.error = str(err)
            log.warning("%s: no outputs written: %s", live.name, err)
            self._release(loop, counters)
        return result

    def _finishers(self, live: LiveSession) -> list:
        if not self.mesh:
            return []
        from iloco.config import SlamConfig
        from iloco.mapping.outputs import dense_outputs

        dense = (self.slam_config or SlamConfig()).dense
        return [partial(dense_outputs, dense, live.metadata)]

    def _release(self, loop: SlamLoop, counters: dict) -> None:
        """End the sinks of a session that wrote no outputs (their ports, files, viewers)."""
        try:
            trajectory = loop.estimator.online_trajectory()  # no final pass
        except Exception:  # a front end with nothing to give
            trajectory = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        loop.sinks.finish(Finished(trajectory, trajectory, self.reference, {"live": counters}))
        loop.estimator.close()

    def sessions(
        self, count: int | None = None, timeout: float | None = None
    ) -> Iterator[LiveSession]:
        """The next ``count`` sessions (all, until stopped, when None) as they start;
        ``timeout``: the longest wait for one to start."""
        done = 0
        while count is None or done < count:
            live = self.next_session(timeout)
            if live is None:
                return
            yield live
            done += 1

    def estimates(
        self, sessions: int | None = None, timeout: float | None = None
    ) -> Iterator[PoseEstimate]:
        """Every estimate of the next ``sessions`` sessions (see :meth:`sessions`)."""
        for live in self.sessions(sessions, timeout):
            yield from self.session_estimates(live)

    def run(
        self,
        sessions: int | None = None,
        on_estimate: Callable[[PoseEstimate], None] | None = None,
        timeout: float | None = None,
        on_result: Callable[[LiveResult], None] | None = None,
    ) -> list[LiveResult]:
        """Serve ``sessions`` sessions (until stopped when None), calling ``on_estimate``
        with each estimate and ``on_result`` as each session ends; their results."""
        first = len(self.results)
        for live in self.sessions(sessions, timeout):
            for estimate in self.session_estimates(live):
                if on_estimate is not None:
                    on_estimate(estimate)
            if on_result is not None:
                on_result(self.results[-1])
        return self.results[first:]


@contextmanager
def stop_on_ctrl_c(runner: LiveRunner, say: Callable[[str], None] = print) -> Iterator[None]:
    """Ctrl-C ends the current session cleanly (outputs written); a second one aborts.

    Only in the main thread (where Python delivers signals); elsewhere it does nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame) -> None:
        if runner.stopping:
            raise KeyboardInterrupt
        say("stopping: finishing the session and writing its outputs (Ctrl-C again to abort)")
        runner.request_stop()

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
