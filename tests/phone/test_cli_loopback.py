"""`iloco serve` and `iloco phone replay` as a user runs them: two processes over loopback."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from iloco.recording import SessionReader
from iloco.types import ImuSample, RgbdFrame


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_line(proc: subprocess.Popen, text: str, lines: list[str], timeout: float = 60.0):
    """Read the server's output (kept in ``lines``) until a line holds ``text``."""
    found = threading.Event()

    def pump() -> None:
        for line in proc.stdout:
            lines.append(line)
            if text in line:
                found.set()

    threading.Thread(target=pump, daemon=True).start()
    if not found.wait(timeout):
        raise AssertionError(f"server never said {text!r}: {''.join(lines)}")


@pytest.mark.skipif(sys.platform == "win32", reason="needs SIGINT")
def test_serve_records_what_replay_sends(tmp_path):
    video, imu = free_port(), free_port()
    env = dict(os.environ, ILOCO_CACHE_DIR=str(tmp_path / "cache"))
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "iloco",
            "serve",
            "--host",
            "127.0.0.1",
            "--video-port",
            str(video),
            "--imu-port",
            str(imu),
            "--out",
            str(tmp_path / "sessions"),
            "--idle-timeout",
            "1",
            "--status-interval",
            "1",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    try:
        lines: list[str] = []
        # Probing the ports would start a session of its own: wait for the server to say so.
        wait_for_line(server, "serving on", lines)
        replay = subprocess.run(
            [
                sys.executable,
                "-m",
                "iloco",
                "phone",
                "replay",
                "sim:room-loop",
                "-o",
                "duration=1",
                "-o",
                "blur_samples=1",
                "--speed",
                "0",
                "--resolution",
                "640x360",
                "--video-port",
                str(video),
                "--imu-port",
                str(imu),
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=180,
        )
        assert replay.returncode == 0, replay.stdout + replay.stderr
        assert "sent 30 pictures" in replay.stdout
        deadline = time.monotonic() + 30
        sessions: list = []
        while time.monotonic() < deadline and not sessions:
            time.sleep(0.5)
            sessions = list((tmp_path / "sessions").glob("session-*/session.mcap"))
        time.sleep(2.0)  # the session ends after 1 s of silence
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=30)
    out = "".join(lines)
    assert "no authentication" in out  # the warning a user must see
    assert len(sessions) == 1
    reader = SessionReader(sessions[0])
    events = list(reader.events())
    frames = [e for e in events if isinstance(e, RgbdFrame)]
    samples = [e for e in events if isinstance(e, ImuSample)]
    assert not reader.stats.truncated and len(frames) == 30
    assert len(samples) >= 95 and all(s.gravity_removed for s in samples)
