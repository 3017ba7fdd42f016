"""``iloco.live(...)``: live poses for robot code in the same process.

::

    import iloco

    for estimate in iloco.live():            # serves the iLoco app's two ports
        x, y, z = estimate.T_world_from_cam[:3, 3]
        robot.update(estimate.t, x, y, z)

or with a callback, on a thread of its own::

    stream = iloco.live(callback=robot.on_pose)
    ...
    stream.stop()

Each estimate is a :class:`iloco.odometry.base.PoseEstimate`, handed over as soon as the SLAM
has made it (the online, causal pose). Every session is recorded and gets the outputs of
``iloco run`` in its folder when it ends, as with ``iloco serve``. Imports stay inside the
functions so that ``import iloco`` stays quick.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from iloco.odometry.base import PoseEstimate
    from iloco.realtime.runner import LiveResult, LiveRunner
    from iloco.sinks import Sink


class LiveStream:
    """The running server of :func:`live`: iterate it for poses, or give it a callback.

    The server listens from construction on, so ``video_port`` / ``imu_port`` are known
    (port 0 picks free ones) before the phone (or the emulator) connects.
    """

    def __init__(self, runner: LiveRunner, sessions: int | None, timeout: float | None) -> None:
        self.runner = runner
        self.sessions = sessions
        self.timeout = timeout
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._iterating = False

    @property
    def video_port(self) -> int:
        return self.runner.video_port

    @property
    def imu_port(self) -> int:
        return self.runner.imu_port

    @property
    def results(self) -> list[LiveResult]:
        """The sessions ended so far, with their output folders."""
        return list(self.runner.results)

    def __iter__(self) -> Iterator[PoseEstimate]:
        if self._thread is not None or self._iterating:
            raise RuntimeError("iterate a live stream once, and not with a callback")
        self._iterating = True
        try:
            yield from self.runner.estimates(self.sessions, self.timeout)
        finally:
            self.runner.stop()

    def _serve(self, callback: Callable[[PoseEstimate], None]) -> None:
        try:
            self.runner.run(self.sessions, callback, self.timeout)
        except BaseException as err:  # handed to wait()
            self._error = err
        finally:
            self.runner.stop()

    def start_callback(self, callback: Callable[[PoseEstimate], None]) -> LiveStream:
        self._thread = threading.Thread(
            target=self._serve, args=(callback,), name="iloco-live", daemon=True
        )
        self._thread.start()
        return self

    def wait(self, timeout: float | None = None) -> list[LiveResult]:
        """Callback form: wait until the sessions asked for have ended (or the stream was
        stopped); re-raises what the SLAM thread raised."""
        if self._thread is not None:
            self._thread.join(timeout)
        if self._error is not None:
            raise self._error
        return self.results

    def stop(self) -> None:
        """End the current session cleanly (outputs written) and stop serving."""
        self.runner.request_stop()
        if self._thread is not None and threading.current_thread() is not self._thread:
            self._thread.join(60)

    def __enter__(self) -> LiveStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self.runner.stop()


def live(
    host: str = "0.0.0.0",
    video_port: int = 25005,
    imu_port: int = 13005,
    *,
    mode: str = "fused",
    out: str | Path | None = "sessions",
    sessions: int | None = None,
    timeout: float | None = None,
    callback: Callable[[PoseEstimate], None] | None = None,
    config=None,
    sinks: Callable[[object], list[Sink]] | None = None,
    idle_timeout: float = 5.0,
    allow: frozenset[str] | None = None,
) -> LiveStream:
    """Serve the iLoco app and run the SLAM live; poses as they are made.

    ``host``, ``video_port``, ``imu_port``: where to listen (the app's ports by default; 0
    picks a free one). ``mode``: the front end (``fused``: the full SLAM). ``out``: the folder
    of the session recordings and their outputs (None: record nothing, write nothing).
    ``sessions``: stop after this many phone sessions (None: until :meth:`LiveStream.stop`).
    ``timeout``: the longest wait (s) for a phone to connect. ``callback``: called with each
    estimate on a thread of the stream's own instead of iterating. ``config``: a
    :class:`iloco.config.SlamConfig`; ``sinks(live_session)``: viewers or publishers for
    each session.
    """
    from iloco.phone.server import ServerConfig
    from iloco.realtime.runner import LiveRunner

    server = ServerConfig(
        host=host,
        video_port=video_port,
        imu_port=imu_port,
        out=None if out is None else Path(out),
        allow=allow,
        idle_timeout=idle_timeout,
        status_interval=3600.0,
    )
    runner = LiveRunner(server, mode, config, make_sinks=sinks).start()
    stream = LiveStream(runner, sessions, timeout)
    if callback is not None:
        stream.start_callback(callback)
    return stream
