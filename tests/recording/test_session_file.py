"""Session files: what is written reads back exactly, and a killed writer loses < 1 s."""

import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from iloco.recording import RecordingError, SessionReader, SessionWriter
from iloco.recording import schema as s
from iloco.types import ImuSample, Intrinsics, RgbdFrame
from iloco.video import H264Encoder, psnr

K = Intrinsics(500.0, 500.0, 159.5, 89.5, 320, 180)


def textured(i: int) -> np.ndarray:
    """A smooth, moving test picture (what a camera sees, not noise)."""
    v, u = np.mgrid[0:180, 0:320].astype(float)
    x = u + 2.0 * i
    img = np.stack(
        [
            128 + 100 * np.sin(x / 9.0),
            128 + 90 * np.cos(v / 7.0 + x / 23.0),
            128 + 80 * np.sin((x + v) / 13.0),
        ],
        axis=-1,
    )
    return np.clip(img, 0, 255).astype(np.uint8)


def depth_map(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    d = (1.0 + rng.random((90, 160))).astype(np.float16)
    d[rng.random((90, 160)) < 0.05] = np.nan
    d[0, :3] = [0.0, -1.0, np.inf]  # the app's other ways of saying "no depth"
    return d


def write_session(path, frames=20, imu_rate=100.0, fps=10.0):
    enc = H264Encoder(320, 180, fps=fps, keyframe_interval=8)
    rng = np.random.default_rng(1)
    imu = []
    meta = {
        "source": "test",
        "image_streams": ["colour", "depth", "confidence"],
        "timing": "capture",
    }
    with SessionWriter(path, meta) as w:
        w.write_calibration(1.0, K)
        n_imu = int(frames / fps * imu_rate)
        for k in range(n_imu):
            t = 1.0 + k / imu_rate
            gyro, acc = rng.normal(0, 1, 3), rng.normal(0, 1, 3) + [0, 0, 9.81]
            w.write_imu(t, gyro, acc)
            w.write_device_motion(t, gyro, -acc / 9.80665, [0.0, -1.0, 0.0])
            imu.append((t, gyro, acc))
            if k % int(imu_rate / fps) == 0:
                i = k // int(imu_rate / fps)
                w.write_video(t, enc.encode(textured(i)))
                w.write_depth(t, depth_map(i), np.full((90, 160), i % 3, np.uint8))
                w.write_reference_pose(t, np.eye(4) + np.diag([0, 0, 0, 0]) * i)
    return imu


def test_round_trip_of_every_stream(tmp_path):
    path = tmp_path / "s.mcap"
    imu = write_session(path)
    reader = SessionReader(path)
    assert reader.metadata["source"] == "test" and reader.metadata["format_version"] == "1"
    events = list(reader.events())
    assert not reader.stats.truncated and reader.stats.decode_errors == 0
    times = [e.t for e in events]
    assert times == sorted(times)
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    samples = [e for e in events if isinstance(e, ImuSample)]
    assert len(frames) == 20 and len(samples) == len(imu)
    for sample, (t, gyro, acc) in zip(samples, imu, strict=True):
        assert sample.t == t and not sample.gravity_removed
        assert np.array_equal(sample.gyro, gyro) and np.array_equal(sample.accel, acc)  # bit-exact
    for i, f in enumerate(frames):
        assert f.intrinsics == K and f.depth_intrinsics == K.scaled(160, 90)
        expected = depth_map(i).astype(np.float32)
        expected[~(np.isfinite(expected) & (expected > 0))] = np.nan
        assert np.array_equal(f.depth, expected, equal_nan=True)  # the float16 values, exactly
        assert np.all(f.confidence == i % 3)
        assert psnr(f.colour, textured(i)) >= 35.0
    gravity_removed = [e for e in reader.events(imu="device_motion") if isinstance(e, ImuSample)]
    assert all(e.gravity_removed for e in gravity_removed)
    assert np.allclose(gravity_removed[5].accel, imu[5][2], rtol=1e-12)
    reference = reader.reference()
    assert reference is not None and len(reference) == 20


def test_a_file_cut_anywhere_reads_up_to_the_cut(tmp_path):
    path = tmp_path / "s.mcap"
    write_session(path, frames=10)
    data = path.read_bytes()
    full = sum(1 for _ in SessionReader(path).messages())
    for fraction in (0.2, 0.5, 0.9, 0.999):
        cut = tmp_path / f"cut{fraction}.mcap"
        cut.write_bytes(data[: int(len(data) * fraction)])
        reader = SessionReader(cut)
        n = sum(1 for _ in reader.messages())
        assert reader.stats.truncated and n <= full
        events = list(reader.events())  # never raises, whatever the cut
        assert [e.t for e in events] == sorted(e.t for e in events)


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not a recording")
    with pytest.raises(RecordingError, match="not an MCAP file"):
        SessionReader(bad)
    with pytest.raises(RecordingError, match="no such file"):
        SessionReader(tmp_path / "missing.mcap")


def test_negative_or_nan_timestamps_are_refused(tmp_path):
    with SessionWriter(tmp_path / "s.mcap") as w:
        with pytest.raises(ValueError, match="cannot be recorded"):
            w.write_imu(-1.0, [0, 0, 0], [0, 0, 9.8])
        with pytest.raises(ValueError, match="cannot be recorded"):
            w.write_imu(float("nan"), [0, 0, 0], [0, 0, 9.8])


WRITER_SCRIPT = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from iloco.recording import SessionWriter
    w = SessionWriter(sys.argv[1], {"source": "kill-test"})
    k = 0
    start = time.monotonic()
    while True:
        t = 1.0 + k / 100.0
        w.write_imu(t, [0.0, 0.0, float(k)], [0.0, 0.0, 9.81])
        if k % 10 == 0:
            w.write_depth(t, np.full((18, 32), k, np.float32))
        k += 1
        if k == 100:
            print("running", flush=True)
        # Real time: 100 samples per second of wall clock.
        time.sleep(max(0.0, start + k / 100.0 - time.monotonic()))
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="needs SIGKILL")
def test_kill_minus_9_keeps_everything_but_the_last_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITER_SCRIPT, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "running"
        time.sleep(2.0)  # about 3 s written in all
        alive_for = 1.0 + 2.0
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(timeout=10)
    reader = SessionReader(path)
    assert reader.metadata["source"] == "kill-test"
    imu = [m for m in reader.messages() if m.topic == s.TOPIC_IMU_RAW]
    assert reader.stats.truncated  # no footer: the writer never finished
    # Everything up to the last flush (at most 1 s old, plus scheduling slack) is there, in order.
    assert len(imu) >= 100 * (alive_for - 1.0) - 50
    z = [m.message["angular_velocity"][2] for m in imu]
    assert z == list(range(len(z)))
    depth = [m for m in reader.messages() if m.topic == s.TOPIC_DEPTH]
    assert len(depth) >= len(imu) // 10 - 1
