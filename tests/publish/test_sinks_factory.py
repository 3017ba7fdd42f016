"""``make_sinks``: what ``--viewer`` and ``--publish`` turn into."""

from __future__ import annotations

import socket

import pytest
from sink_helpers import run_session

from iloco.sinks import Sink
from iloco.sinks_factory import make_sinks


def test_no_viewer_and_nothing_published_is_no_sink():
    assert make_sinks(None, []) == []


def test_each_output_becomes_its_sink(tmp_path):
    pytest.importorskip("rerun")
    pytest.importorskip("foxglove")
    from iloco.publish.foxglove import FoxgloveSink
    from iloco.publish.jsonlines import JsonLinesSink
    from iloco.viz.rerun_sink import RerunSink

    sinks = make_sinks(
        f"rrd:{tmp_path / 'run.rrd'}",
        ["jsonl", "foxglove", "jsonl"],
        jsonl_port=0,
        foxglove_port=0,
        rerun_image_width=64,
    )
    assert [type(s) for s in sinks] == [RerunSink, JsonLinesSink, FoxgloveSink]
    assert all(isinstance(s, Sink) for s in sinks)
    assert sinks[0].image_width == 64
    assert sinks[1].server.host == "127.0.0.1" and sinks[2].host == "127.0.0.1"
    _, group = run_session(sinks, n_frames=3)
    assert not group.failures
    assert (tmp_path / "run.rrd").stat().st_size > 0


def test_unknown_outputs_and_taken_ports_fail_before_the_run():
    with pytest.raises(ValueError, match="unknown --publish"):
        make_sinks(None, ["ros"])
    pytest.importorskip("rerun")
    with pytest.raises(ValueError, match="unknown viewer"):
        make_sinks("browser", [])
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError):
            make_sinks(None, ["jsonl"], jsonl_port=taken.getsockname()[1])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_same_ports_serve_one_session_after_another():
    """``iloco serve`` makes fresh sinks for each phone session: the ports must come back."""
    pytest.importorskip("foxglove")
    ports = {"jsonl_port": _free_port(), "foxglove_port": _free_port()}
    for _ in range(2):
        sinks = make_sinks(None, ["jsonl", "foxglove"], **ports)
        _, group = run_session(sinks, n_frames=3)
        assert not group.failures


def test_a_failed_start_frees_the_ports_already_taken():
    pytest.importorskip("foxglove")
    fox = _free_port()
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        with pytest.raises(OSError):
            make_sinks(
                None, ["foxglove", "jsonl"], foxglove_port=fox, jsonl_port=taken.getsockname()[1]
            )
    sinks = make_sinks(None, ["foxglove"], foxglove_port=fox)  # free again
    sinks[0].close()
