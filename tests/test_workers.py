"""Back-end workers (iloco.workers): when results are applied, and that nothing is lost when
a worker fails. Real processes and threads; the tenants are small ones defined here."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from iloco.backend.pose_graph import PoseGraph, PoseGraphTenant
from iloco.geometry import make_pose, so3_exp
from iloco.slam.graph_worker import PoseGraphOnWorker
from iloco.workers import BackEndWorker, WorkerError


class Accumulator:
    """A running sum; ``total`` answers with it (plus a pause, to be slow on purpose)."""

    def __init__(self) -> None:
        self.sum = 0.0

    def handle(self, method: str, args: tuple):
        if method == "add":
            self.sum += args[0]
            return None
        if method == "total":
            time.sleep(args[0])
            return (self.sum, os.getpid())
        if method == "fail":
            raise ZeroDivisionError("on purpose")
        raise ValueError(method)


def _feed(worker: BackEndWorker, keyframes: int, pause: float = 0.0) -> list:
    """Keyframe k adds k and asks for the total under tag k; what ``due(k)`` handed out."""
    handed = []
    for k in range(keyframes):
        handed.append([(r.tag, r.value[0]) for r in worker.due(k)])
        worker.call("add", float(k))
        worker.ask(k, "total", pause)
    handed.append([(r.tag, r.value[0]) for r in worker.drain()])
    return handed


@pytest.mark.parametrize("executor", ["inline", "thread", "process"])
def test_deterministic_results_come_at_the_keyframe_delay_later(executor):
    worker = BackEndWorker("acc", Accumulator, executor=executor, delay=2)
    try:
        handed = _feed(worker, 6, pause=0.01)
    finally:
        worker.close()
    # Keyframe k gets the result asked at k - 2 (the sum 0 + ... + (k - 2)), nothing else.
    expected = [[] for _ in range(2)] + [[(k - 2, sum(range(k - 1)))] for k in range(2, 6)]
    expected.append([(4, sum(range(5))), (5, sum(range(6)))])
    assert handed == expected
    assert worker.stats.results == 6 and worker.stats.late == 0


def test_a_process_worker_runs_in_another_process():
    worker = BackEndWorker("acc", Accumulator, executor="process")
    worker.ask(0, "total", 0.0)
    (res,) = worker.drain()
    worker.close()
    assert res.value[1] != os.getpid()


def test_asap_applies_what_is_in_and_counts_the_late():
    worker = BackEndWorker("acc", Accumulator, executor="thread", apply="asap", deadline_s=0.05)
    try:
        worker.ask(0, "total", 0.2)  # slower than the deadline
        assert worker.due() == []  # not in yet: nothing waits for it
        deadline = time.perf_counter() + 10
        got = []
        while not got and time.perf_counter() < deadline:
            got = worker.due()
            time.sleep(0.01)
        assert len(got) == 1 and got[0].late
        worker.ask(1, "total", 0.0)
        got = []
        while not got and time.perf_counter() < deadline:
            got = worker.due()
            time.sleep(0.001)
        assert len(got) == 1 and not got[0].late
    finally:
        worker.close()
    assert worker.stats.late == 1 and worker.stats.results == 2


@pytest.mark.parametrize("executor", ["inline", "thread", "process"])
def test_a_failed_request_is_raised_with_the_workers_traceback(executor):
    worker = BackEndWorker("acc", Accumulator, executor=executor)
    try:
        with pytest.raises((WorkerError, ZeroDivisionError), match="on purpose"):
            worker.call("fail")
            worker.drain()
            worker.ask(0, "total", 0.0)
            worker.drain()
    finally:
        worker.close()


def test_a_killed_worker_process_loses_nothing():
    reference = _feed(BackEndWorker("acc", Accumulator, executor="inline"), 8)
    worker = BackEndWorker("acc", Accumulator, executor="process", delay=2)
    handed = []
    try:
        for k in range(8):
            handed.append([(r.tag, r.value[0]) for r in worker.due(k)])
            worker.call("add", float(k))
            worker.ask(k, "total", 0.0)
            if k == 4:
                # Results up to 4 in (the worker is running), then it is killed.
                handed.append([(r.tag, r.value[0]) for r in worker.due(k + 2)])
                os.kill(worker._process.proc.pid, signal.SIGKILL)
        handed.append([(r.tag, r.value[0]) for r in worker.drain()])
    finally:
        worker.close()
    flat = sorted(x for step in handed for x in step)
    assert flat == sorted(x for step in reference for x in step)
    assert len(worker.stats.failures) == 1 and "ended" in worker.stats.failures[0]


def test_a_worker_without_replay_keeps_no_log_and_its_death_ends_it():
    """``replay=False`` (the live dense map: large requests, best effort): no request is
    kept, a killed process is not rebuilt on the caller's thread, and a later request says
    that it died."""
    worker = BackEndWorker("acc", Accumulator, executor="process", apply="asap", replay=False)
    try:
        worker.call("add", 1.0)
        worker.ask(0, "total", 0.0)
        assert [r.value[0] for r in worker.drain()] == [1.0] and worker._log == []
        os.kill(worker._process.proc.pid, signal.SIGKILL)
        worker.ask(1, "total", 0.0)
        assert worker.drain() == [] and worker.dead and worker._tenant is None
        with pytest.raises(WorkerError, match="died"):
            worker.call("add", 2.0)
    finally:
        worker.close()


def test_closing_stops_the_process():
    worker = BackEndWorker("acc", Accumulator, executor="process")
    worker.call("add", 1.0)
    proc = worker._process.proc
    worker.close()
    assert proc.poll() is not None


def _loop_graph(graph) -> None:
    """A square walked twice with a loop between the laps' corners."""
    rng = np.random.default_rng(3)
    step = make_pose(so3_exp(np.array([0, 0, np.pi / 2])), np.array([1.0, 0, 0]))
    T = np.eye(4)
    cov = np.diag([1e-4] * 3 + [1e-3] * 3)
    for k in range(9):
        graph.add_keyframe(k, float(k), T)
        if k:
            noisy = step @ make_pose(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.02, 3))
            graph.add_odometry(k - 1, k, noisy, cov)
            T = T @ noisy
        if k % 3 == 2:
            graph.optimise()
    graph.add_loop(0, 8, np.eye(4), cov)
    graph.optimise()


def test_the_pose_graph_on_a_worker_ends_where_the_serial_one_does():
    serial = PoseGraph()
    _loop_graph(serial)
    on_worker = PoseGraphOnWorker(BackEndWorker("pose-graph", PoseGraphTenant, "process"))
    try:
        _loop_graph(on_worker)
        on_worker.sync()
    finally:
        on_worker.close()
    for k in range(9):
        np.testing.assert_array_equal(on_worker.pose(k), serial.pose(k))
    assert on_worker.loops == serial.loops == [(0, 8)]
    with pytest.raises(KeyError):
        on_worker.add_odometry(0, 42, np.eye(4), np.eye(6))


def test_a_released_worker_stops_and_a_later_request_goes_on_inline():
    worker = BackEndWorker("acc", Accumulator, executor="process")
    try:
        worker.call("add", 2.0)
        worker.ask(0, "total", 0.0)
        (res,) = worker.release()
        assert res.value[0] == 2.0
        assert worker._process is None  # no process held after the end
        worker.call("add", 3.0)  # e.g. a loop added after the end: the tenant rebuilt here
        worker.ask(1, "total", 0.0)
        (res,) = worker.drain()
        assert res.value == (5.0, os.getpid())
    finally:
        worker.close()
    assert not worker.stats.failures
