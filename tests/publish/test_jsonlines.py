"""The JSON-lines pose stream, checked by real clients on loopback sockets."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time

import numpy as np
import pytest
from sink_helpers import FakeOdometry, FakeView, events, pose_at, run_session

from iloco.geometry import make_pose, quat_from_rotation, so3_exp
from iloco.publish.jsonlines import JsonLinesServer, JsonLinesSink, encode_line
from iloco.sinks import Finished, SinkGroup, Update
from iloco.types import Trajectory


def _wait(predicate, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError("condition not reached")
        time.sleep(0.005)


def _connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.settimeout(10.0)
    sock.connect(("127.0.0.1", port))
    return sock


def _read_lines(sock: socket.socket, until_type: str = "end") -> list[dict]:
    """Every line up to and including the first of type ``until_type`` (or the server closing)."""
    out = []
    with sock.makefile("rb") as reader:
        for raw in reader:
            msg = json.loads(raw)
            out.append(msg)
            if msg.get("type") == until_type:
                break
    return out


def test_every_pose_arrives_in_order_with_its_values():
    sink = JsonLinesSink(port=0)
    client = _connect(sink.server.port)
    _wait(lambda: sink.server.client_count == 1)
    odometry, group = run_session([sink], n_frames=20, imu_poses=True)
    lines = _read_lines(client)
    client.close()
    assert not group.failures

    hello, world, poses, end = lines[0], lines[1], lines[2:-1], lines[-1]
    assert hello["type"] == "hello" and hello["protocol"] == "iloco-jsonl/1"
    assert "OpenCV" in hello["camera_axes"] and "xyzw" in hello["quaternion"]
    assert world == {"type": "world", "world_frame": FakeOdometry.world_frame}
    assert end == {"type": "end", "poses": len(odometry.estimates), "final_poses": 20}

    assert len(poses) == len(odometry.estimates) == 20 * 6  # every frame and IMU pose
    assert [p["seq"] for p in poses] == list(range(len(poses)))
    for p, est in zip(poses, odometry.estimates, strict=True):
        assert p["type"] == "pose"
        assert p["t"] == est.t  # JSON floats round-trip exactly
        T = pose_at(est.t)
        np.testing.assert_allclose(p["position"], T[:3, 3], atol=1e-12)
        np.testing.assert_allclose(p["quaternion_xyzw"], quat_from_rotation(T[:3, :3]), atol=1e-12)
        assert p["state"] == est.state.value
        assert p["phase"] == est.info["phase"]
        assert p["keyframe"] == est.keyframe
    assert sum(p["keyframe"] for p in poses) == 4
    assert [p["state"] for p in poses if p["phase"] == "fused"].count("lost") == 1
    assert all(p["latency_ms"] == 4.0 for p in poses)


def test_imu_rate_poses_can_be_left_out():
    sink = JsonLinesSink(port=0, imu_rate=False)
    client = _connect(sink.server.port)
    _wait(lambda: sink.server.client_count == 1)
    run_session([sink], n_frames=6, imu_poses=True)
    poses = [m for m in _read_lines(client) if m["type"] == "pose"]
    client.close()
    assert [p["t"] for p in poses] == pytest.approx([i / 10 for i in range(6)])
    assert {p["phase"] for p in poses} == {"fused"}


def test_a_client_that_hangs_up_mid_stream_never_reaches_the_loop():
    sink = JsonLinesSink(port=0)
    quitter = _connect(sink.server.port)
    # A hard close (RST): the server's next send fails with ECONNRESET / EPIPE.
    quitter.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    stayer = _connect(sink.server.port)
    _wait(lambda: sink.server.client_count == 2)
    gentle = _connect(sink.server.port)
    _wait(lambda: sink.server.client_count == 3)

    def hang_up(k, est):
        if k == 12:  # a few frames in
            _read_lines(quitter, until_type="hello")
            quitter.close()
            gentle.close()
            _wait(lambda: sink.server.client_count == 1)

    odometry, group = run_session([sink], n_frames=20, imu_poses=True, on_update=hang_up)
    assert not group.failures  # the sink was never dropped: it raised nothing
    lines = _read_lines(stayer)
    stayer.close()
    assert sink.server.stats.disconnects == 2
    assert len([m for m in lines if m["type"] == "pose"]) == len(odometry.estimates)


def test_a_slow_client_loses_its_oldest_lines_and_the_loop_never_waits():
    server = JsonLinesServer(port=0, max_lines=64)
    slow = _connect(server.port, rcvbuf=4096)  # a tiny window: the kernel holds little
    _wait(lambda: server.client_count == 1)
    payload = "x" * 480
    n = 20_000  # ~10 MB: more than the kernel's socket buffers hold
    for i in range(n):
        server.send(encode_line({"type": "pose", "seq": i, "pad": payload}))
    server.send(encode_line({"type": "end"}))
    assert server.stats.lines_dropped > 0
    lines = _read_lines(slow)
    seqs = [m["seq"] for m in lines if m["type"] == "pose"]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)  # whole lines, in order
    assert len(seqs) < n and seqs[-1] == n - 1  # old ones dropped, the newest kept
    assert len(seqs) + server.stats.lines_dropped == n
    slow.close()
    server.close(drain_s=0.0)


def test_a_late_client_gets_the_hello_then_the_poses_from_then_on():
    sink = JsonLinesSink(port=0)
    odometry = FakeOdometry()
    group = SinkGroup([sink])
    stream = list(events(10))
    client = None
    for k, event in enumerate(stream):
        if k == 6 * 5:  # just before the sixth frame
            client = _connect(sink.server.port)
            _wait(lambda: sink.server.client_count == 1)
        est = odometry.process(event)
        group.update(Update(event, est, FakeView(odometry)))
    sink.server.send(encode_line({"type": "end"}))
    lines = _read_lines(client)
    client.close()
    sink.server.close(drain_s=0.0)
    assert lines[0]["type"] == "hello"
    poses = [m for m in lines if m["type"] == "pose"]
    assert [p["seq"] for p in poses] == list(range(5, 10))


def test_the_server_binds_loopback_by_default_and_close_is_prompt():
    server = JsonLinesServer(port=0)
    assert server.host == "127.0.0.1"
    server.send(b"nobody listens\n")  # no client: nothing queued, nothing raised
    thread = threading.Thread(target=server.close)
    thread.start()
    thread.join(timeout=5.0)
    assert not thread.is_alive()
    with pytest.raises(OSError):
        _connect(server.port).recv(1)


def test_a_loops_correction_comes_as_its_own_line_when_it_changes():
    """The online poses jump when a loop moves the map: the jump's transform is announced
    once, before the first pose it is in, never repeated."""
    from iloco.odometry.base import PoseEstimate, TrackingState

    sink = JsonLinesSink(port=0)
    client = _connect(sink.server.port)
    _wait(lambda: sink.server.client_count == 1)
    odometry = FakeOdometry()
    fix = make_pose(so3_exp([0.0, 0.0, 0.1]), [0.05, -0.02, 0.0])
    corrections = [np.eye(4)] * 3 + [fix] * 3
    empty = Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    for i, T_fix in enumerate(corrections):
        est = PoseEstimate(
            0.1 * i,
            pose_at(0.1 * i),
            TrackingState.OK,
            info={"phase": "fused", "T_map_from_odom": T_fix},
        )
        sink.update(Update(None, est, FakeView(odometry)))
    sink.finish(Finished(online=empty, final=empty, reference=None, summary={}))
    lines = _read_lines(client)
    client.close()
    kinds = [m["type"] for m in lines]
    assert kinds == [
        "hello",
        "world",
        "pose",
        "pose",
        "pose",
        "map_from_odom",
        "pose",
        "pose",
        "pose",
        "end",
    ]
    line = lines[5]
    assert line["t"] == pytest.approx(0.3)
    np.testing.assert_allclose(line["position"], fix[:3, 3], atol=1e-12)
    np.testing.assert_allclose(line["quaternion_xyzw"], quat_from_rotation(fix[:3, :3]), atol=1e-12)
