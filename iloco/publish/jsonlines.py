"""Every pose as one JSON line over TCP: the live output for programs in any language.

A client connects (``nc 127.0.0.1 8766`` is one), reads a ``hello`` line that states the
frames and conventions, then one ``pose`` line per estimate, in order, a ``world`` line
before the first pose and whenever the estimator's world frame changes (the Slam's warm-up
poses are in the front end's world, the fused ones in the gravity-aligned one), and an
``end`` line when the run ends. The server is one thread with a selector; the SLAM loop only appends
bytes to each client's bounded queue, so a slow client loses its oldest lines (counted) and
a client that hangs up is forgotten: neither ever blocks or raises into the loop.
"""

from __future__ import annotations

import json
import logging
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from iloco.publish.common import CorrectionWatch, estimate_phase, pose_fields, world_frame
from iloco.sinks import Finished, Update

log = logging.getLogger("iloco")

DEFAULT_PORT = 8766
PROTOCOL = "iloco-jsonl/1"


def hello_message(world: str) -> dict:
    """The first line a client gets: what the numbers in the pose lines mean."""
    return {
        "type": "hello",
        "protocol": PROTOCOL,
        "pose": "T_world_from_camera: the camera's position and orientation in the world",
        "camera_axes": "OpenCV: x right, y down, z forward (optical axis)",
        "quaternion": "quaternion_xyzw: (x, y, z, w), Hamilton, rotates camera axes into world",
        "units": {"position": "m", "t": "s"},
        "clock": "t is the capture time on the IMU clock",
        "world_frame": world,
        "phases": {
            "warmup": "the visual front end alone, in its own world (the first camera), "
            "before fusion starts",
            "fused": "visual-inertial, in the fused world",
            "imu": "IMU-rate prediction between camera frames",
            "vo": "a visual or depth front end alone",
        },
        "map_from_odom": "a line whenever a loop closure moves the map: T_map_from_odom, the "
        "correction from then on already applied to the poses (a jump in them is this)",
    }


def pose_message(update: Update, seq: int) -> dict | None:
    """The pose line of one update (None when the update made no estimate)."""
    est = update.estimate
    if est is None:
        return None
    position, quat = pose_fields(est.T_world_from_cam)
    msg = {
        "type": "pose",
        "seq": seq,
        "t": float(est.t),
        "position": position,
        "quaternion_xyzw": quat,
        "state": est.state.value,
        "phase": estimate_phase(est),
        "keyframe": bool(est.keyframe),
    }
    if update.latency_s is not None:
        msg["latency_ms"] = round(1e3 * float(update.latency_s), 3)
    return msg


def encode_line(message: dict) -> bytes:
    return (json.dumps(message, separators=(",", ":")) + "\n").encode()


@dataclass
class _Client:
    sock: socket.socket
    address: str
    queue: deque = field(default_factory=deque)
    pending: memoryview | None = None
    dropped: int = 0


@dataclass
class ServerStats:
    clients_total: int = 0
    lines_sent: int = 0
    lines_dropped: int = 0
    disconnects: int = 0


class JsonLinesServer:
    """A TCP server that sends every line given to :meth:`send` to every connected client.

    ``max_lines``: each client's queue; past it the oldest queued line is dropped.
    ``hello``: called for each new client; its line is the first that client gets.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        max_lines: int = 1024,
        hello=None,
    ) -> None:
        self.max_lines = int(max_lines)
        self.hello = hello
        self.stats = ServerStats()
        self._lock = threading.Lock()
        self._clients: dict[int, _Client] = {}
        self._listener = socket.create_server((host, port), reuse_port=False)
        self._listener.setblocking(False)
        self.host, self.port = self._listener.getsockname()[:2]
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._selector = selectors.DefaultSelector()
        self._selector.register(self._listener, selectors.EVENT_READ, "accept")
        self._selector.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._closing = False
        self._wake_pending = False
        self._thread = threading.Thread(target=self._run, name="iloco-jsonl", daemon=True)
        self._thread.start()

    @property
    def client_count(self) -> int:
        with self._lock:
            return len(self._clients)

    def send(self, line: bytes) -> None:
        """Queue ``line`` for every client (never blocks; drops a slow client's oldest)."""
        with self._lock:
            if not self._clients:
                return
            for client in self._clients.values():
                if len(client.queue) >= self.max_lines:
                    client.queue.popleft()
                    client.dropped += 1
                    self.stats.lines_dropped += 1
                client.queue.append(line)
        if not self._wake_pending:  # one wake-up byte until the server thread has seen it
            self._wake_pending = True
            self._wake()

    def close(self, drain_s: float = 1.0) -> None:
        """Stop, after giving the clients up to ``drain_s`` to take what is queued."""
        deadline = time.monotonic() + drain_s
        while time.monotonic() < deadline and self._has_queued():
            time.sleep(0.01)
        self._closing = True
        self._wake()
        self._thread.join(timeout=2.0)

    # --- the server thread ---------------------------------------------------------------
    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except (BlockingIOError, OSError):
            pass  # a wake-up is already pending, or the server is gone

    def _has_queued(self) -> bool:
        with self._lock:
            return any(c.queue or c.pending for c in self._clients.values())

    def _run(self) -> None:
        try:
            while not self._closing:
                self._update_interest()
                for key, mask in self._selector.select(timeout=0.5):
                    if key.data == "accept":
                        self._accept()
                    elif key.data == "wake":
                        self._drain_wake()
                    else:
                        self._service(key.data, mask)
        except Exception as err:  # the loop must outlive any single failure
            log.warning("JSON-lines server stopped: %s", err)
        finally:
            self._shutdown()

    def _update_interest(self) -> None:
        with self._lock:
            clients = list(self._clients.values())
        for client in clients:
            want = selectors.EVENT_READ
            if client.pending is not None or client.queue:
                want |= selectors.EVENT_WRITE
            if self._selector.get_key(client.sock).events != want:
                self._selector.modify(client.sock, want, client)

    def _accept(self) -> None:
        try:
            sock, addr = self._listener.accept()
        except (BlockingIOError, OSError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client = _Client(sock, f"{addr[0]}:{addr[1]}")
        if self.hello is not None:
            try:
                client.queue.append(encode_line(self.hello()))
            except Exception as err:
                log.debug("hello line failed: %s", err)
        with self._lock:
            self._clients[sock.fileno()] = client
            self.stats.clients_total += 1
        self._selector.register(sock, selectors.EVENT_READ | selectors.EVENT_WRITE, client)
        log.info("JSON-lines client %s connected", client.address)

    def _drain_wake(self) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, OSError):
            pass
        self._wake_pending = False  # after draining: a later send writes a fresh byte

    def _service(self, client: _Client, mask: int) -> None:
        try:
            if mask & selectors.EVENT_READ:
                data = client.sock.recv(4096)  # clients send nothing; b"" means it hung up
                if not data:
                    raise ConnectionResetError("client closed the connection")
            if mask & selectors.EVENT_WRITE:
                self._write(client)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as err:
            self._drop(client, err)

    def _write(self, client: _Client) -> None:
        while True:
            if client.pending is None:
                with self._lock:
                    if not client.queue:
                        return
                    client.pending = memoryview(client.queue.popleft())
            sent = client.sock.send(client.pending)
            client.pending = client.pending[sent:] if sent < len(client.pending) else None
            if client.pending is not None:
                return  # the socket is full: wait for the next writable event
            self.stats.lines_sent += 1

    def _drop(self, client: _Client, err: BaseException) -> None:
        with self._lock:
            self._clients.pop(client.sock.fileno(), None)
            self.stats.disconnects += 1
        try:
            self._selector.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        log.info(
            "JSON-lines client %s left (%s; %d lines dropped)", client.address, err, client.dropped
        )

    def _shutdown(self) -> None:
        with self._lock:
            clients = list(self._clients.values())
            self._clients.clear()
        for client in clients:
            try:
                client.sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            client.sock.close()
        for sock in (self._listener, self._wake_r, self._wake_w):
            sock.close()
        self._selector.close()


class JsonLinesSink:
    """The :class:`~iloco.sinks.Sink` that streams every pose as a JSON line (see the module).

    ``imu_rate``: also the IMU-rate predictions (phase "imu"), when the estimator makes them.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        max_lines: int = 1024,
        imu_rate: bool = True,
    ) -> None:
        self.imu_rate = imu_rate
        self._world: str | None = None
        self.server = JsonLinesServer(host, port, max_lines, hello=self._hello)
        self.poses = 0
        self._correction = CorrectionWatch()
        log.info("JSON-lines poses on tcp://%s:%d", self.server.host, self.server.port)

    def _hello(self) -> dict:
        return hello_message(self._world or "not known yet: a world line comes before the poses")

    def update(self, update: Update) -> None:
        est = update.estimate
        if est is None or (not self.imu_rate and estimate_phase(est) == "imu"):
            return
        world = world_frame(update.view)
        if world != self._world:  # Slam's warm-up and fused worlds differ: say so in the stream
            self._world = world
            self.server.send(encode_line({"type": "world", "world_frame": world}))
        T = self._correction.changed(est)
        if T is not None:
            position, quat = pose_fields(T)
            line = {"type": "map_from_odom", "t": float(est.t), "position": position}
            self.server.send(encode_line({**line, "quaternion_xyzw": quat}))
        msg = pose_message(update, self.poses)
        self.poses += 1
        if msg is not None:
            self.server.send(encode_line(msg))

    def finish(self, finished: Finished) -> None:
        end = {"type": "end", "poses": self.poses, "final_poses": len(finished.final)}
        self.server.send(encode_line(end))
        self.server.close(drain_s=1.0)

    def close(self) -> None:
        """Stop without a run's end (a run that never started)."""
        self.server.close(drain_s=0.0)
