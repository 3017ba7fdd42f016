"""A simulated session, written and read back, is the session that was generated."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from iloco.recording import SessionReader
from iloco.sim.imu import synthesize_imu
from iloco.sim.session import SimOptions, plan_session, render_frames, write_session
from iloco.types import ImuSample, RgbdFrame
from iloco.video import psnr

SHORT = SimOptions(duration=2.0, seed=4)


@pytest.fixture(scope="module")
def capture_session(tmp_path_factory):
    path = tmp_path_factory.mktemp("sim") / "room.mcap"
    write_session(SHORT, path)
    return path


def test_frames_imu_and_truth_read_back_as_generated(capture_session):
    reader = SessionReader(capture_session)
    events = list(reader.events())
    assert not reader.stats.truncated and reader.stats.decode_errors == 0
    assert [e.t for e in events] == sorted(e.t for e in events)
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    samples = [e for e in events if isinstance(e, ImuSample)]
    plan = plan_session(SHORT)
    expected = list(render_frames(plan))
    assert len(frames) == len(expected) == 60
    origin = SHORT.clock_origin
    for got, want in zip(frames, expected, strict=True):
        assert got.t == pytest.approx(origin + want.t, abs=1e-9)
        assert (got.colour.shape, got.depth.shape) == ((360, 640, 3), (180, 320))
        assert psnr(got.colour, want.colour) >= 35.0  # through the real H.264 round trip
        assert np.array_equal(got.depth, want.depth.astype(np.float32), equal_nan=True)
        assert np.array_equal(got.confidence, want.confidence)
    imu = synthesize_imu(plan.motion, 0.0, SHORT.duration, seed=SHORT.seed)
    assert len(samples) == len(imu) == 200 and not samples[0].gravity_removed
    for k in (0, 57, 199):
        assert samples[k].t == pytest.approx(origin + imu.t[k], abs=1e-9)
        assert np.array_equal(samples[k].gyro, imu.raw_gyro[k])  # bit-exact
        assert np.array_equal(samples[k].accel, imu.specific_force[k])
    reference = reader.reference()
    truth = plan.motion.pose_cam(plan.frame_t)
    assert np.allclose(reference.poses, truth, atol=1e-12)
    states = reader.reference_imu_states()
    assert np.allclose(states["position"], imu.p_world_dev, atol=1e-12)


def test_depth_and_colour_look_like_a_lidar_iphone(capture_session):
    frames = [e for e in SessionReader(capture_session).events() if isinstance(e, RgbdFrame)]
    depth = np.stack([f.depth for f in frames])
    valid = np.isfinite(depth)
    assert valid.mean() > 0.5  # a room within LiDAR range (dropouts: see test_render.py)
    assert np.nanmax(depth) <= 5.0 + 0.1  # no return beyond 5 m (plus noise)
    assert frames[0].colour.std() > 20  # textured, not a flat picture
    assert frames[0].intrinsics.width == 640 and frames[0].depth_intrinsics.width == 320


def test_app_timing_is_late_as_the_app_is_and_says_by_how_much(tmp_path):
    options = SimOptions(duration=2.0, seed=1, timing="app", blur_samples=1)
    meta = write_session(options, tmp_path / "app.mcap")
    reader = SessionReader(tmp_path / "app.mcap")
    assert reader.metadata["timing"] == "send" and reader.metadata["gravity_removed"] is True
    frames = [e for e in reader.events() if isinstance(e, RgbdFrame)]
    reference = reader.reference()
    lateness = np.array([f.t for f in frames]) - reference.timestamps
    assert np.all((lateness >= 0.020 - 1e-9) & (lateness <= 0.040 + 1e-9))
    assert meta["video_time_offset_s"] == pytest.approx(lateness.mean(), abs=1e-9)
    samples = [e for e in reader.events() if isinstance(e, ImuSample)]
    assert all(s.gravity_removed for s in samples)
    assert 0.0 < meta["camera_imu_offset_s"] < 0.040


def test_blackout_covers_the_camera_and_the_imu_goes_on(tmp_path):
    options = SimOptions(duration=2.0, seed=2, blackouts=((0.5, 0.5),), blur_samples=1)
    write_session(options, tmp_path / "b.mcap")
    events = list(SessionReader(tmp_path / "b.mcap").events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    t0 = SHORT.clock_origin
    dark = [f for f in frames if t0 + 0.5 <= f.t < t0 + 1.0]
    assert len(dark) == 15
    assert all(np.isnan(f.depth).all() and f.colour.mean() < 10 for f in dark)
    assert all(np.isfinite(f.depth).any() for f in frames if f not in dark)
    imu_in_dark = [e for e in events if isinstance(e, ImuSample) and t0 + 0.5 <= e.t < t0 + 1.0]
    assert len(imu_in_dark) == 50


@pytest.mark.parametrize("timing", ["capture", "app"])
def test_a_kidnap_carries_the_phone_away_blind_and_without_imu(tmp_path, timing):
    """Camera covered and IMU silent for the kidnap's second; the phone comes out of it at
    least 2 m away and turned 90 deg, at a place it walked through before (a relocalisation
    has something to find), along a motion still smooth (a carried phone's speed)."""
    options = SimOptions(
        duration=9.0, seed=5, timing=timing, stationary=0.0, lap_time=0.0, fps=10.0,
        kidnaps=((7.0, 1.0),), colour_size=(160, 90), depth_size=(80, 45), blur_samples=1,
    )  # fmt: skip
    write_session(options, tmp_path / "k.mcap")
    reader = SessionReader(tmp_path / "k.mcap")
    events = list(reader.events())
    (kidnap,) = reader.metadata["kidnaps"]
    assert kidnap["moved_m"] >= 2.0 and kidnap["turned_deg"] >= 90.0
    t0 = options.clock_origin
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    dark = [f for f in frames if np.isnan(f.depth).all()]
    assert len(dark) == 10 and len(frames) == 90
    imu_t = np.array([e.t for e in events if isinstance(e, ImuSample)])
    lag = 0.1 if timing == "app" else 0.0  # send stamps trail capture
    assert not np.any((imu_t >= t0 + 7.0 + lag) & (imu_t < t0 + 8.0))
    # (the app's timer repeats some samples, which the server drops: ~80 a second are left)
    assert np.sum(imu_t < t0 + 7.0) >= 500 and np.sum(imu_t >= t0 + 8.0 + lag) >= 60
    ref = reader.reference()
    i0, i1 = np.searchsorted(ref.timestamps - t0, [7.0 - 1e-6, 8.0 - 1e-6])
    moved = np.linalg.norm(ref.poses[i1, :3, 3] - ref.poses[i0, :3, 3])
    assert moved == pytest.approx(kidnap["moved_m"], abs=0.15)
    # Back where it was about carried_back_s before, within the walk's sway.
    then = np.searchsorted(ref.timestamps - t0, 8.0 - kidnap["carried_back_s"] - 1e-6)
    assert np.linalg.norm(ref.poses[i1, :3, 3] - ref.poses[then, :3, 3]) < 0.1
    speed = np.linalg.norm(np.diff(ref.poses[:, :3, 3], axis=0), axis=1) * options.fps
    assert speed.max() < 15.0


def test_sessions_are_deterministic_by_seed():
    a = next(render_frames(plan_session(SimOptions(duration=1.0, seed=7))))
    b = next(render_frames(plan_session(SimOptions(duration=1.0, seed=7))))
    c = next(render_frames(plan_session(SimOptions(duration=1.0, seed=8))))
    assert np.array_equal(a.colour, b.colour) and np.array_equal(a.depth, b.depth, equal_nan=True)
    assert not np.array_equal(a.colour, c.colour)


def test_bad_options_are_refused():
    with pytest.raises(ValueError, match="unknown scenario"):
        SimOptions(scenario="moon")
    with pytest.raises(ValueError, match="timing"):
        SimOptions(timing="late")
    with pytest.raises(ValueError, match="blackout"):
        SimOptions(blackouts=((1.0, 0.0),))
    with pytest.raises(ValueError, match="kidnap"):
        SimOptions(kidnaps=((-1.0, 2.0),))


@pytest.mark.skipif(sys.platform == "win32", reason="needs SIGKILL")
def test_a_killed_simulator_leaves_a_readable_recording(tmp_path):
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "iloco",
            "simulate",
            "room-loop",
            "--duration",
            "20",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        # Wait until a few seconds of frames are on disk, then kill it without warning.
        while time.monotonic() < deadline:
            time.sleep(0.5)
            if out.exists() and out.stat().st_size > 3_000_000:
                break
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    reader = SessionReader(out)
    frames = [e for e in reader.events() if isinstance(e, RgbdFrame)]
    assert reader.stats.truncated and reader.metadata["scenario"] == "room-loop"
    assert len(frames) >= 10
    # Only the frame the cut went through may miss a part; nothing before it does.
    assert all(f.colour is not None and f.depth is not None for f in frames[:-1])
