"""Back-end work beside tracking: a *tenant* on a worker, fed requests from a queue, handing
back results that the :class:`~iloco.slam.Slam` applies on its own thread.

**Why a process.** GTSAM's Python calls hold the GIL (``bench/bench_gil.py``,
``docs/architecture.md``): a GTSAM tenant on a thread would take turns with tracking, not run
beside it. ``executor="process"`` runs the tenant in a child interpreter of its own
(``python -c``, the same ``sys.path``), fed pickles through a pipe by a sender thread and
read back by a reader thread, so that the caller never waits on a pipe. Not
:mod:`multiprocessing`: its spawn and fork-server children import the caller's ``__main__``
again, which runs a user's unguarded script a second time; and a fork of this process would
copy its threads' locks. The child starts in a fraction of a second, beside tracking
(requests wait in the pipe meanwhile), and ends when the pipe closes, with its parent
too. ``"thread"`` suits tenants whose hot loops release the GIL (numba ``nogil``, OpenCV);
``"inline"`` does the work at once on the caller's thread (the serial order, for comparison
and for tests).

**When a result is applied** (``apply``):

- ``"deterministic"`` (offline): the result of the work tagged ``k`` (a keyframe index) is
  handed out when keyframe ``k + delay`` is made, waiting for it there if it is not in yet.
  What the Slam does with it then depends on the inputs only, never on the machine's load,
  so a run gives the same output run after run;
- ``"asap"`` (live): as soon as it is in, at the next event. One that comes more than
  ``deadline_s`` after it was asked for is still applied, and counted late.

**Nothing is lost when a worker dies.** Every request is kept (they are small: a keyframe's
measurements), so a worker process that died (killed, out of memory) is replaced by the
tenant built on the caller's thread and fed every request again; the outstanding results
come from it, and the run goes on inline. The failure is logged and counted.
"""

from __future__ import annotations

import logging
import os
import pickle
import queue
import struct
import subprocess
import sys
import threading
import time
import traceback
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Protocol

log = logging.getLogger("iloco.workers")

Executor = Literal["process", "thread", "inline"]
Apply = Literal["deterministic", "asap"]

#: How often (s) a wait for a worker's result checks that the worker is still alive.
_ALIVE_CHECK_S = 0.5
#: How long (s) closing waits for a worker to stop before it is terminated.
_CLOSE_TIMEOUT_S = 5.0
_STOP = None


class Tenant(Protocol):
    """What runs on a worker: requests are method names with their arguments."""

    def handle(self, method: str, args: tuple) -> Any: ...


class WorkerError(RuntimeError):
    """A request failed on the worker; the message carries the worker's traceback."""


@dataclass(frozen=True)
class Request:
    """``method(*args)`` on the tenant; ``tag``: the keyframe whose result it is (None: no
    result is wanted)."""

    method: str
    args: tuple
    tag: int | None = None
    number: int = 0  # its place among the worker's requests


@dataclass
class Result:
    """What a tagged request gave, and when."""

    tag: int
    value: Any
    asked_at: float  # time.perf_counter() when it was asked for
    compute_s: float  # the worker's time on it
    late: bool = False


@dataclass
class WorkerStats:
    """What ``run.json`` says of a worker."""

    executor: str
    apply: str
    requests: int = 0
    results: int = 0
    #: Results applied more than ``deadline_s`` after they were asked for (live).
    late: int = 0
    #: Time (s) from asking to applying: the largest, and the sum (for the mean).
    max_delay_s: float = 0.0
    total_delay_s: float = 0.0
    #: Time (s) the caller waited for results (deterministic application, the end).
    waited_s: float = 0.0
    #: The worker's own time on the requests (s).
    compute_s: float = 0.0
    failures: list[str] = field(default_factory=list)

    def as_dict(self) -> dict:
        out = asdict(self)
        out["mean_delay_s"] = self.total_delay_s / self.results if self.results else None
        return out


def _serve(make_tenant: Callable[[], Tenant], requests, results) -> None:
    """The worker's loop (a process or a thread): requests in, tagged results out."""
    tenant = make_tenant()
    while True:
        req = requests.get()
        if req is _STOP:
            return
        t0 = time.perf_counter()
        try:
            value = tenant.handle(req.method, req.args)
        except Exception:  # handed to the caller with its traceback
            results.put((req.number, req.tag, _Failed(traceback.format_exc()), 0.0))
            continue
        if req.tag is not None:
            results.put((req.number, req.tag, value, time.perf_counter() - t0))


@dataclass(frozen=True)
class _Failed:
    traceback: str


def _write(stream, obj: object) -> None:
    data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
    stream.write(struct.pack("<Q", len(data)))
    stream.write(data)
    stream.flush()


def _read(stream) -> object:
    """One pickle from ``stream``; EOFError when it ended (the other side is gone)."""
    head = stream.read(8)
    if len(head) < 8:
        raise EOFError("the pipe closed")
    (size,) = struct.unpack("<Q", head)
    data = stream.read(size)
    if len(data) < size:
        raise EOFError("the pipe closed mid-message")
    return pickle.loads(data)


class _PipeIn:
    """The child's requests, read from its pipe (a queue's ``get``)."""

    def __init__(self, fd: int) -> None:
        self._stream = os.fdopen(fd, "rb")

    def get(self) -> object:
        try:
            return _read(self._stream)
        except EOFError:
            return _STOP  # the parent closed the pipe, or died


class _PipeOut:
    def __init__(self, fd: int) -> None:
        self._stream = os.fdopen(fd, "wb")

    def put(self, item: object) -> None:
        _write(self._stream, item)


def child_main(requests_fd: int, results_fd: int) -> None:
    """The worker process's entry point: the tenant comes first, then its requests."""
    requests = _PipeIn(requests_fd)
    make_tenant = requests.get()
    if make_tenant is _STOP:
        return
    _serve(make_tenant, requests, _PipeOut(results_fd))


class _Gone:
    """The worker's results pipe ended (the worker process died)."""


class _ChildProcess:
    """A worker process and the two threads that talk to it."""

    def __init__(self, name: str, make_tenant: Callable[[], Tenant]) -> None:
        req_r, req_w = os.pipe()
        res_r, res_w = os.pipe()
        code = f"from iloco.workers import child_main; child_main({req_r}, {res_w})"
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p or os.getcwd() for p in sys.path)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", code], pass_fds=(req_r, res_w), env=env, close_fds=True
        )
        os.close(req_r)
        os.close(res_w)
        self.requests: queue.Queue = queue.Queue()
        self.results: queue.Queue = queue.Queue()
        self._to_child = os.fdopen(req_w, "wb")
        self._from_child = os.fdopen(res_r, "rb")
        self.requests.put(make_tenant)
        self._sender = threading.Thread(target=self._send, name=f"iloco-{name}-send", daemon=True)
        self._reader = threading.Thread(target=self._read, name=f"iloco-{name}-read", daemon=True)
        self._sender.start()
        self._reader.start()

    def _send(self) -> None:
        try:
            while True:
                item = self.requests.get()
                if item is _STOP:
                    break
                _write(self._to_child, item)
        except (BrokenPipeError, OSError, ValueError):
            pass  # the child is gone: the reader says so
        finally:
            try:
                self._to_child.close()  # the child's end-of-requests
            except OSError:
                pass

    def _read(self) -> None:
        while True:
            try:
                item = _read(self._from_child)
            except (EOFError, OSError, pickle.UnpicklingError):
                self.results.put(_Gone())
                return
            self.results.put(item)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, terminate: bool, timeout: float) -> None:
        self.requests.put(_STOP)
        if not terminate:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout)
        self._sender.join(timeout)
        self._reader.join(timeout)  # the child is gone: its pipe has ended
        if not self._reader.is_alive():
            self._from_child.close()


class BackEndWorker:
    """One tenant on one worker; see the module docstring.

    ``make_tenant``: builds the tenant where it runs (picklable for a process: a class or a
    module-level function); ``delay``: keyframes between a result's tag and its application
    (``"deterministic"``); ``deadline_s``: a live result later than this is counted late.
    """

    def __init__(
        self,
        name: str,
        make_tenant: Callable[[], Tenant],
        executor: Executor = "process",
        apply: Apply = "deterministic",
        delay: int = 2,
        deadline_s: float = 1.0,
        replay: bool = True,
    ) -> None:
        if delay < 0:
            raise ValueError("delay must be >= 0")
        self.name = name
        self.apply = apply
        self.delay = delay
        self.deadline_s = deadline_s
        self.stats = WorkerStats(executor, apply)
        self._make_tenant = make_tenant
        #: Keep every request to replay on a new tenant when the worker dies (False: a
        #: tenant whose requests are large or pile up; its death ends it, ``dead``).
        self.replay = replay
        self.dead = False
        self._count = 0
        self._log: list[Request] = []  # every request, to replay on a new tenant
        self._asked: deque[Request] = deque()  # tagged requests without a result yet
        self._asked_at: dict[int, float] = {}  # request number -> when
        self._ready: deque[Result] = deque()  # results in, not handed out yet
        self._tenant: Tenant | None = None
        self._process = None
        self._thread: threading.Thread | None = None
        self._closed = False
        if executor not in ("process", "thread", "inline"):
            raise ValueError(f"unknown executor {executor!r}")
        self._executor = executor
        self._started = False
        self._released = False

    def _start(self) -> None:
        """The worker, started with the first request (a Slam that never fuses starts none)."""
        self._started = True
        make_tenant = self._make_tenant
        if self._executor == "inline":
            self._tenant = make_tenant()
        elif self._executor == "thread":
            self._requests: Any = queue.Queue()
            self._results: Any = queue.Queue()
            self._thread = threading.Thread(
                target=_serve,
                args=(make_tenant, self._requests, self._results),
                name=f"iloco-{self.name}",
                daemon=True,
            )
            self._thread.start()
        else:
            try:
                self._process = _ChildProcess(self.name, make_tenant)
            except OSError as err:  # e.g. an embedded interpreter with no executable
                msg = f"worker {self.name}: no process could start ({err}); it runs inline"
                log.error(msg)
                self.stats.failures.append(msg)
                self._tenant = make_tenant()
                return
            self._requests, self._results = self._process.requests, self._process.results

    # --- asking --------------------------------------------------------------------------
    def call(self, method: str, *args: Any) -> None:
        """``method(*args)`` on the tenant, in order with the rest; no result."""
        self._send(Request(method, args))

    def ask(self, tag: int, method: str, *args: Any) -> None:
        """``method(*args)`` on the tenant; its result is handed out as ``tag``'s."""
        self._send(Request(method, args, int(tag)))

    def _send(self, req: Request) -> None:
        if self._closed:
            raise RuntimeError(f"worker {self.name} is closed")
        if self.dead:
            raise WorkerError(f"worker {self.name} died: {self.stats.failures[-1]}")
        if not self._started:
            self._start()
        if self._released:
            self._rebuild_inline()
        req = Request(req.method, req.args, req.tag, self._count)
        self._count += 1
        if self.replay:
            self._log.append(req)
        self.stats.requests += 1
        if req.tag is not None:
            self._asked.append(req)
            self._asked_at[req.number] = time.perf_counter()
        if self._tenant is not None:
            self._run_inline(req)
        else:
            self._requests.put(req)

    def _run_inline(self, req: Request) -> None:
        t0 = time.perf_counter()
        value = self._tenant.handle(req.method, req.args)
        if req.tag is not None:
            self._took(req.number, req.tag, value, time.perf_counter() - t0)

    # --- results -------------------------------------------------------------------------
    def due(self, keyframe: int | None = None) -> list[Result]:
        """The results to apply now: with ``"deterministic"``, those tagged up to
        ``keyframe - delay`` (waited for; none when ``keyframe`` is None); with ``"asap"``,
        all that are in."""
        if self.apply == "asap":
            self._collect(wait_for=None)
            return self._hand_out(lambda tag: True)
        if keyframe is None:
            return []
        upto = keyframe - self.delay
        self._collect(wait_for=upto)
        return self._hand_out(lambda tag: tag <= upto)

    def drain(self) -> list[Result]:
        """Every outstanding result, waited for (the end of the stream)."""
        self._collect(wait_for=float("inf"))
        return self._hand_out(lambda tag: True)

    def release(self) -> list[Result]:
        """The stream has ended: every outstanding result (waited for), and the worker
        stopped, so that a finished session holds no process or thread. A later request
        (a loop added after the end) builds the tenant on this thread from every request
        so far, and goes on there."""
        results = self.drain()
        if self._started and self._tenant is None and not self._released:
            self._stop_worker(terminate=False)
            self._released = True
        return results

    def _rebuild_inline(self) -> None:
        self._released = False
        self._replay_inline()

    def _hand_out(self, take: Callable[[int], bool]) -> list[Result]:
        out = []
        now = time.perf_counter()
        while self._ready and take(self._ready[0].tag):
            res = self._ready.popleft()
            delay = now - res.asked_at
            res.late = self.apply == "asap" and delay > self.deadline_s
            self.stats.results += 1
            self.stats.late += int(res.late)
            self.stats.total_delay_s += delay
            self.stats.max_delay_s = max(self.stats.max_delay_s, delay)
            out.append(res)
        return out

    def _took(self, number: int, tag: int, value: Any, compute_s: float) -> None:
        if isinstance(value, _Failed):
            raise WorkerError(f"worker {self.name}: request failed there:\n{value.traceback}")
        while self._asked and self._asked[0].number <= number:
            self._asked.popleft()
        self.stats.compute_s += compute_s
        asked_at = self._asked_at.pop(number, time.perf_counter())
        self._ready.append(Result(tag, value, asked_at, compute_s))

    def _collect(self, wait_for: float | None) -> None:
        """Take in the results that are in; then, while a request tagged up to
        ``wait_for`` has none, wait for it."""
        if self._tenant is not None or not self._started or self._released:
            return
        t0 = time.perf_counter()
        waited = False
        while True:
            block = wait_for is not None and bool(self._asked) and self._asked[0].tag <= wait_for
            try:
                if block:
                    item = self._results.get(timeout=_ALIVE_CHECK_S)
                else:
                    item = self._results.get_nowait()
            except queue.Empty:
                if not block:
                    break
                waited = True
                if not self._alive():
                    self._fail_over("the worker stopped")
                    return
                continue
            if isinstance(item, _Gone):
                self._fail_over(f"the worker process ended (exit code {self._exit_code()})")
                return
            waited = waited or block
            self._took(*item)
        if waited:
            self.stats.waited_s += time.perf_counter() - t0

    def _alive(self) -> bool:
        if self._process is not None:
            return self._process.alive()
        return self._thread is not None and self._thread.is_alive()

    def _exit_code(self) -> int | None:
        return None if self._process is None else self._process.proc.poll()

    def _fail_over(self, why: str) -> None:
        """The worker is gone: its tenant again on this thread, fed every request, and the
        results it had not handed back recomputed."""
        if not self.replay:
            msg = f"worker {self.name}: {why}; what it held is lost"
            log.error(msg)
            self.stats.failures.append(msg)
            self._stop_worker(terminate=True)
            self._asked.clear()
            self.dead = True
            return
        msg = f"worker {self.name}: {why}; its work goes on inline on the tracking thread"
        log.error(msg)
        self.stats.failures.append(msg)
        self._stop_worker(terminate=True)
        self._replay_inline()

    def _replay_inline(self) -> None:
        """The tenant built on this thread and fed every request so far; the results still
        owed are computed again."""
        self._tenant = self._make_tenant()
        missing = {r.number for r in self._asked}
        self._asked.clear()
        for req in self._log:
            if req.number in missing:
                self._asked.append(req)
                self._run_inline(req)
            else:
                self._tenant.handle(req.method, req.args)

    # --- the end -------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the worker (what it was still doing is dropped)."""
        if self._closed:
            return
        self._closed = True
        self._stop_worker(terminate=False)

    def _stop_worker(self, terminate: bool) -> None:
        proc, thread = self._process, self._thread
        self._process = self._thread = None
        if proc is not None:
            proc.stop(terminate, _CLOSE_TIMEOUT_S)
        elif thread is not None:
            self._requests.put(_STOP)
            thread.join(_CLOSE_TIMEOUT_S if not terminate else 0.0)

    def __del__(self) -> None:  # a Slam never closed must not leave a process behind
        if sys.is_finalizing():
            return  # the child ends by itself when this process's end of its pipe closes
        try:
            self.close()
        except Exception:
            pass
