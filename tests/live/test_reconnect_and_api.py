"""A phone that leaves and comes back makes two complete sessions; ``iloco.live`` yields
poses, iterated or through a callback; a slow consumer loses colour frames, never IMU."""

from __future__ import annotations

import json
import threading
import time

from live_helpers import SIM, events_between, server_config, stream_in_background

import iloco
from iloco.realtime.runner import LiveRunner
from iloco.recording import SessionReader
from iloco.types import ImuSample, RgbdFrame


def test_a_phone_that_reconnects_gives_two_complete_sessions(simulated, tmp_path):
    truth = SessionReader(simulated("room-loop", **SIM))
    runner = LiveRunner(server_config(tmp_path / "sessions"), "fused", reference=truth.reference())
    sent: list = []
    errors: list = []

    def phone() -> None:  # streams 2 s, leaves (both connections close), comes back for 2 s
        for start, end in ((0.0, 2.0), (2.0, 4.0)):
            thread, emulator, failed = stream_in_background(
                runner.video_port, runner.imu_port, events_between(truth, start, end), 2.0
            )
            thread.join(60)
            errors.extend(failed)
            sent.append(emulator.stats)
            time.sleep(0.5)

    with runner:
        app = threading.Thread(target=phone, daemon=True)
        app.start()
        results = runner.run(sessions=2, timeout=30)
        app.join(60)
    assert not errors and len(results) == 2
    assert results[0].recording != results[1].recording
    for result, stats in zip(results, sent, strict=True):
        assert result.error is None and result.run is not None
        counts = SessionReader(result.recording).topics()  # recorded, closed, readable
        assert counts["/camera/h264"] == stats.frames == 60
        assert counts["/imu/device_motion"] == stats.imu
        summary = json.loads((result.out_dir / "run.json").read_text())
        assert summary["events"]["imu"] == stats.imu
        assert (result.out_dir / "trajectory.tum").exists()
        assert (result.out_dir / "metrics.json").exists()
        assert result.run.evaluation.as_dict()["ate"]["rmse"] < 0.05


def test_iloco_live_yields_poses_as_they_are_made(simulated, tmp_path):
    truth = SessionReader(simulated("room-loop", **SIM))
    stream = iloco.live("127.0.0.1", 0, 0, out=tmp_path / "sessions", sessions=1, timeout=30)
    phone, emulator, errors = stream_in_background(
        stream.video_port, stream.imu_port, events_between(truth, 0.0, 2.0), speed=1.0
    )
    got = []
    first_pose_at = None
    for estimate in stream:
        if first_pose_at is None:
            first_pose_at = time.monotonic()
            streaming = phone.is_alive()
        got.append(estimate)
    phone.join(30)
    assert not errors and got
    assert streaming  # the first pose came while the phone was still streaming
    times = [e.t for e in got]
    assert times == sorted(times)
    assert all(e.T_world_from_cam.shape == (4, 4) for e in got)
    (result,) = stream.results
    assert (result.out_dir / "trajectory.tum").exists()


def test_iloco_live_with_a_callback(simulated, tmp_path):
    truth = SessionReader(simulated("room-loop", **SIM))
    got = []
    stream = iloco.live(
        "127.0.0.1", 0, 0, out=None, sessions=1, timeout=30, callback=got.append, mode="vo"
    )
    phone, emulator, errors = stream_in_background(
        stream.video_port, stream.imu_port, events_between(truth, 0.0, 1.0), speed=0.0
    )
    phone.join(30)
    results = stream.wait(60)
    assert not errors and len(results) == 1
    assert results[0].run is None  # nothing recorded, nothing written
    assert 0 < len(got) <= emulator.stats.frames


class SlowSink:
    """A consumer that takes 80 ms for every frame (a slow viewer, an overloaded machine)."""

    def __init__(self) -> None:
        self.events: list = []

    def update(self, update) -> None:
        self.events.append(update.event)
        if isinstance(update.event, RgbdFrame):
            time.sleep(0.08)

    def finish(self, finished) -> None:
        pass


def test_a_slow_consumer_loses_colour_frames_never_imu_nor_the_recording(simulated, tmp_path):
    truth = SessionReader(simulated("room-loop", **SIM))
    sink = SlowSink()
    runner = LiveRunner(server_config(tmp_path / "sessions"), "imu", make_sinks=lambda live: [sink])
    with runner:
        phone, emulator, errors = stream_in_background(
            runner.video_port, runner.imu_port, events_between(truth, 0.0, 2.0), speed=1.0
        )
        (result,) = runner.run(sessions=1, timeout=30)
        phone.join(30)
    assert not errors
    sent = emulator.stats
    imu_seen = [e.t for e in sink.events if isinstance(e, ImuSample)]
    frames_seen = [e for e in sink.events if isinstance(e, RgbdFrame)]
    assert len(imu_seen) == sent.imu and imu_seen == sorted(imu_seen)  # all IMU, in order
    assert result.live["frames_dropped"] >= sent.frames // 3  # 80 ms a frame at 30 frames/s
    assert len(frames_seen) + result.live["frames_dropped"] == sent.frames
    counts = SessionReader(result.recording).topics()  # the recording lost nothing
    assert counts["/camera/h264"] == sent.frames and counts["/imu/device_motion"] == sent.imu


def test_stopping_mid_session_closes_the_recording_and_writes_the_outputs(simulated, tmp_path):
    """What Ctrl-C does in `iloco serve` (its signal handler calls request_stop)."""
    truth = SessionReader(simulated("room-loop", **SIM))
    runner = LiveRunner(server_config(tmp_path / "sessions"), "fused")
    with runner:
        phone, emulator, errors = stream_in_background(
            runner.video_port, runner.imu_port, events_between(truth), speed=1.0
        )

        def ctrl_c_after_two_seconds_of_stream() -> None:
            while emulator.stats.frames < 60 and phone.is_alive():
                time.sleep(0.01)
            runner.request_stop()

        threading.Thread(target=ctrl_c_after_two_seconds_of_stream, daemon=True).start()
        (result,) = runner.run(timeout=30)  # returns once stopped
        phone.join(30)
    assert emulator.stats.frames < 180  # the phone was cut off mid-session
    assert result.error is None and result.run is not None
    reader = SessionReader(result.recording)
    counts = reader.topics()
    assert not reader.stats.truncated  # closed properly, with its summary
    assert 50 <= counts["/camera/h264"] <= emulator.stats.frames
    summary = json.loads((result.out_dir / "run.json").read_text())
    assert summary["events"]["imu"] == result.live["imu_in"] > 100
    assert (result.out_dir / "trajectory.tum").exists()


def test_a_live_session_is_found_in_a_saved_map(simulated, tmp_path):
    """``iloco serve --load-map``: the map of an offline run of the session, then the same
    session streamed live: found in the map, and its poses reported there."""
    from iloco.maps import read_map
    from iloco.run import run_source
    from iloco.sources.registry import open_source

    path = simulated("room-loop", **SIM)
    saved_path = tmp_path / "room.ilocomap"
    run_source(open_source(path), "fused", tmp_path / "offline", save_map=saved_path)
    saved = read_map(saved_path)
    truth = SessionReader(path)
    runner = LiveRunner(server_config(tmp_path / "sessions"), "fused", saved_map=saved)
    with runner:
        thread, _, failed = stream_in_background(
            runner.video_port, runner.imu_port, events_between(truth), 2.0
        )
        results = runner.run(sessions=1, timeout=60)
        thread.join(60)
    assert not failed and len(results) == 1 and results[0].run is not None
    found = json.loads((results[0].out_dir / "run.json").read_text())["fused"]["saved_map"]
    assert found["loaded"] and found["found"], found
