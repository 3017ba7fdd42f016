"""The stream server (``iloco serve``): the app's two TCP streams in, sessions out.

asyncio, one event loop: each connection frames its bytes (:mod:`iloco.phone.wire`) and hands
packets to the current :class:`iloco.phone.session.PhoneSession`. A session starts with the
first connection; the other stream may join within ``join_window`` seconds; it ends when
every connection has closed or been silent for ``idle_timeout`` seconds. One phone at a time:
another address is refused while a session runs. A connection whose bytes break the format
(a length over its cap) is dropped with a log line; the server itself never stops on input.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path

from iloco.phone.live import LiveSession
from iloco.phone.recorder import DEFAULT_MIN_FREE_BYTES
from iloco.phone.session import PhoneSession
from iloco.phone.stats import render_status
from iloco.phone.wire import Framer, FramingError

log = logging.getLogger("iloco.phone")

VIDEO_PORT = 25005
IMU_PORT = 13005


@dataclass
class ServerConfig:
    """Everything ``iloco serve`` can set. Port 0 picks a free port (tests)."""

    host: str = "0.0.0.0"
    video_port: int = VIDEO_PORT
    imu_port: int = IMU_PORT
    out: Path | None = Path("sessions")
    allow: frozenset[str] | None = None
    join_window: float = 10.0
    idle_timeout: float = 5.0
    #: Stream quiet time after a slice that completes a picture (s); the app sends a
    #: picture's NAL units back to back, so a few ms is plenty.
    quiet_time: float = 0.004
    min_free_bytes: int = DEFAULT_MIN_FREE_BYTES
    status_interval: float = 5.0
    reorder_window: float = 0.25
    #: Build a live source for each session (needs a consumer, see ``on_session``).
    live: bool = False
    #: Colour frames that may wait for a slow consumer; more are dropped, oldest first.
    live_max_frames: int = 1
    read_limit: int = 1 << 20


@dataclass
class SessionRecord:
    """A finished session: where it was recorded and what it counted."""

    name: str
    phone_address: str
    path: Path | None
    stats: dict
    streams: set[str] = field(default_factory=set)
    recording_stopped: str | None = None


class _Connection(asyncio.Protocol):
    """One TCP stream from the phone (video or IMU)."""

    def __init__(self, server: PhoneServer, kind: str) -> None:
        self.server = server
        self.kind = kind
        self.framer = Framer(kind)
        self.transport: asyncio.Transport | None = None
        self.address = "?"
        self.session: PhoneSession | None = None
        self.last_data = time.monotonic()
        self.open = False
        self._skipped = 0
        self._timer: asyncio.TimerHandle | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        peer = transport.get_extra_info("peername")
        self.address = str(peer[0]) if peer else "?"
        self.session = self.server._admit(self)
        if self.session is None:
            transport.abort()
            return
        self.open = True

    def data_received(self, data: bytes) -> None:
        session = self.session
        if session is None or not self.open or session.closed:
            return
        self.last_data = time.monotonic()
        try:
            packets = self.framer.feed(data)
        except FramingError as err:
            log.error(
                "%s stream from %s: %s; dropping the connection", self.kind, self.address, err
            )
            session.stats.drop(f"{self.kind} connection dropped (bad header)")
            self.close()
            return
        session.stats.garbage_bytes += self.framer.skipped - self._skipped
        self._skipped = self.framer.skipped
        try:
            if self.kind == "video":
                live = session.live
                for p in packets:
                    if live is not None:
                        live.arrived(p.t)  # latency is measured from the first packet
                    session.video_packet(p)
                self._arm_timer()
            else:
                for p in packets:
                    session.imu_packet(p)
        except Exception:  # a bug must not take the server down; say where it happened
            log.exception("%s stream from %s: packet handling failed", self.kind, self.address)
            session.stats.drop("internal error")

    def _arm_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        session = self.session
        if session is not None and session.video_waiting:
            loop = asyncio.get_running_loop()
            self._timer = loop.call_later(self.server.config.quiet_time, self._quiet)

    def _quiet(self) -> None:
        self._timer = None
        if self.session is not None and not self.session.closed:
            try:
                self.session.video_quiet()
            except Exception:
                log.exception("video stream from %s: picture handling failed", self.address)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.abort()

    def detach(self) -> None:
        """The session is ending: stop feeding it (it closes on another thread) and hang up."""
        self.open = False
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None
        self.close()

    def connection_lost(self, exc: Exception | None) -> None:
        if self._timer is not None:
            self._timer.cancel()
        was_open, self.open = self.open, False
        if not was_open or self.session is None:
            return
        if self.framer.pending:
            self.session.stats.drop(f"{self.kind} packet cut by disconnect")
        if self.kind == "video" and not self.session.closed:
            try:
                self.session.video_ended()
            except Exception:
                log.exception("video stream from %s: picture handling failed", self.address)
        log.info("%s stream from %s closed", self.kind, self.address)
        self.server._connection_closed(self)


class PhoneServer:
    """Serves the app's two ports; ``on_session`` receives each new session's live source."""

    def __init__(
        self,
        config: ServerConfig | None = None,
        on_session: Callable[[LiveSession], None] | None = None,
    ) -> None:
        self.config = config or ServerConfig()
        self.on_session = on_session
        self.current: PhoneSession | None = None
        self.finished: list[SessionRecord] = []
        self.refused = 0
        self.video_port = self.config.video_port
        self.imu_port = self.config.imu_port
        self._connections: list[_Connection] = []
        self._session_start = 0.0
        self._session_streams: set[str] = set()
        self._servers: list[asyncio.Server] = []
        self._tasks: list[asyncio.Task] = []
        self._closing: set[asyncio.Task] = set()
        self._count = 0
        self._changed: asyncio.Condition | None = None

    # --- lifetime -------------------------------------------------------------------------

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._changed = asyncio.Condition()
        cfg = self.config
        video = await loop.create_server(
            lambda: _Connection(self, "video"), cfg.host, cfg.video_port, reuse_address=True
        )
        imu = await loop.create_server(
            lambda: _Connection(self, "imu"), cfg.host, cfg.imu_port, reuse_address=True
        )
        self._servers = [video, imu]
        self.video_port = video.sockets[0].getsockname()[1]
        self.imu_port = imu.sockets[0].getsockname()[1]
        self._tasks = [loop.create_task(self._watchdog()), loop.create_task(self._status())]
        log.info(
            "serving on %s: video port %d, IMU port %d", cfg.host, self.video_port, self.imu_port
        )

    async def stop(self) -> None:
        """Stop listening, end the current session (its recording is closed), and return."""
        for s in self._servers:
            s.close()
        if self.current is not None:
            await self._end_session("server stopped")
        if self._closing:
            await asyncio.gather(*self._closing)
        for t in self._tasks:
            t.cancel()
        for s in self._servers:
            await s.wait_closed()

    async def wait_finished(self, count: int, timeout: float) -> list[SessionRecord]:
        """Wait until ``count`` sessions have ended (tests, the emulator's check)."""
        assert self._changed is not None
        async with self._changed:
            await asyncio.wait_for(
                self._changed.wait_for(lambda: len(self.finished) >= count), timeout
            )
        return list(self.finished)

    # --- sessions -------------------------------------------------------------------------

    def _admit(self, conn: _Connection) -> PhoneSession | None:
        cfg = self.config
        if cfg.allow is not None and conn.address not in cfg.allow:
            log.warning("refused %s stream from %s: not in --allow", conn.kind, conn.address)
            self.refused += 1
            return None
        if self.current is None:
            self._start_session(conn.address)
        session = self.current
        assert session is not None
        if conn.address != session.phone_address:
            log.warning(
                "refused %s stream from %s: phone %s is connected (one phone at a time)",
                conn.kind,
                conn.address,
                session.phone_address,
            )
            self.refused += 1
            return None
        late = time.monotonic() - self._session_start
        if (
            conn.kind not in self._session_streams
            and self._session_streams
            and late > (cfg.join_window)
        ):
            log.warning(
                "refused %s stream from %s: it joined %.1f s after the session started "
                "(join window %.0f s)",
                conn.kind,
                conn.address,
                late,
                cfg.join_window,
            )
            self.refused += 1
            return None
        self._session_streams.add(conn.kind)
        self._connections.append(conn)
        if session.live is not None:
            session.live.expect(conn.kind)
        log.info("%s stream from %s joined %s", conn.kind, conn.address, session.name)
        return session

    def _start_session(self, address: str) -> None:
        cfg = self.config
        self._count += 1
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        name = f"session-{stamp}-{self._count}"
        path = None
        if cfg.out is not None:
            folder = Path(cfg.out) / name
            while folder.exists():
                self._count += 1
                name = f"session-{stamp}-{self._count}"
                folder = Path(cfg.out) / name
            path = folder / "session.mcap"
        live = None
        if cfg.live:
            live = LiveSession(
                f"live phone {address} ({name})",
                {},
                cfg.reorder_window,
                max_frames=cfg.live_max_frames,
            )
        session = PhoneSession(name, address, path, live, cfg.min_free_bytes)
        if live is not None:
            live.update_metadata(**session.metadata)
            live.recording = path
            live.stats = session.stats
        self.current = session
        self._session_start = time.monotonic()
        self._session_streams = set()
        log.info("%s started (phone %s), recording to %s", name, address, path or "nowhere")
        if live is not None and self.on_session is not None:
            self.on_session(live)

    def _connection_closed(self, conn: _Connection) -> None:
        if conn in self._connections:
            self._connections.remove(conn)
        if conn.session is self.current and not any(c.open for c in self._connections):
            self._schedule_end("both streams closed")

    def _schedule_end(self, reason: str) -> None:
        if self.current is None:
            return
        task = asyncio.get_running_loop().create_task(self._end_session(reason))
        self._closing.add(task)
        task.add_done_callback(self._closing.discard)

    async def _end_session(self, reason: str) -> None:
        session = self.current
        if session is None:
            return
        self.current = None
        for c in [c for c in self._connections if c.session is session]:
            c.detach()
            self._connections.remove(c)
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, session.close)
        if session.live is not None and session.live.dropped_frames:
            session.stats.drops["live: colour frames dropped (processing behind)"] = (
                session.live.dropped_frames
            )
        recorder = session.recorder
        record = SessionRecord(
            name=session.name,
            phone_address=session.phone_address,
            path=recorder.path if recorder is not None else None,
            stats=session.stats.as_dict(),
            streams=set(self._session_streams),
            recording_stopped=recorder.stopped if recorder is not None else None,
        )
        log.info(
            "%s ended (%s): %s", session.name, reason, render_status(session.name, session.stats)
        )
        self.finished.append(record)
        assert self._changed is not None
        async with self._changed:
            self._changed.notify_all()

    async def _watchdog(self) -> None:
        """Ends a session whose streams have all gone silent."""
        period = max(0.02, min(0.25, self.config.idle_timeout / 4))
        while True:
            await asyncio.sleep(period)
            session = self.current
            if session is None:
                continue
            now = time.monotonic()
            conns = [c for c in self._connections if c.session is session and c.open]
            if all(now - c.last_data >= self.config.idle_timeout for c in conns):
                silent = "silent" if conns else "closed"
                await self._end_session(f"streams {silent} for {self.config.idle_timeout:g} s")

    async def _status(self) -> None:
        while True:
            await asyncio.sleep(self.config.status_interval)
            if self.current is not None:
                log.info(render_status(self.current.name, self.current.stats))


class ServerThread:
    """A :class:`PhoneServer` on an event loop of its own thread (tests, embedding)."""

    def __init__(
        self,
        config: ServerConfig,
        on_session: Callable[[LiveSession], None] | None = None,
    ) -> None:
        self.server = PhoneServer(config, on_session)
        self._loop = asyncio.new_event_loop()
        self._started = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="iloco-serve", daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        try:
            self._loop.run_until_complete(self.server.start())
        except BaseException as err:  # reported to start()
            self._error = err
            self._started.set()
            return
        self._started.set()
        self._loop.run_forever()

    def start(self) -> ServerThread:
        self._thread.start()
        self._started.wait(10)
        if self._error is not None:
            raise self._error
        return self

    def wait_finished(self, count: int, timeout: float = 10.0) -> list[SessionRecord]:
        fut = asyncio.run_coroutine_threadsafe(
            self.server.wait_finished(count, timeout), self._loop
        )
        return fut.result(timeout + 1)

    def stop(self) -> None:
        if not self._thread.is_alive():
            return
        fut = asyncio.run_coroutine_threadsafe(self.server.stop(), self._loop)
        fut.result(30)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        self._loop.close()

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def print_connect_help(config: ServerConfig, print_line: Callable[[str], None] = print) -> None:
    """Where the app should connect, and the warning every user must see."""
    from iloco.phone.lan import lan_addresses

    addresses = lan_addresses()
    if addresses:
        print_line("Type one of these addresses into the iLoco app: " + ", ".join(addresses))
    else:
        print_line("No LAN address found: is this computer on the phone's Wi-Fi network?")
    print_line(
        f"Ports: video {config.video_port}, IMU {config.imu_port} (open them in the firewall)."
    )
    print_line(
        "Warning: the app's protocol has no authentication: anyone on this network can "
        "stream to these ports"
        + (
            " (only --allow addresses are accepted)."
            if config.allow
            else "; use --allow PHONE_IP to restrict it."
        )
    )


def serve(config: ServerConfig, print_line: Callable[[str], None] = print) -> None:
    """``iloco serve --mode record``: print where to connect, then record sessions until
    interrupted (Ctrl-C); :mod:`iloco.realtime.runner` serves with the SLAM running."""
    print_connect_help(config, print_line)

    async def main() -> None:
        server = PhoneServer(config)
        await server.start()
        try:
            await asyncio.Event().wait()
        finally:
            await server.stop()

    try:
        asyncio.run(main())
    except KeyboardInterrupt:
        print_line("stopped")
