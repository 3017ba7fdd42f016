"""Where the viewer and publishers listen: 127.0.0.1 unless asked, every server on the chosen
interface with ``--output-host``, and the web viewer's address printed for the user."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("rerun", reason="rerun-sdk is the 'viewer' extra")
pytest.importorskip("foxglove", reason="foxglove-sdk is the 'publish' extra")

from iloco.sinks_factory import exposure_warning  # noqa: E402

NET_TCP = Path("/proc/net/tcp")


def _listening(pid: int) -> set[tuple[str, int]]:
    """The (IPv4 address, port) pairs on which process ``pid`` listens, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        cols = line.split()
        if cols[3] == "0A" and cols[9] in inodes:  # LISTEN, one of the process's sockets
            ip_hex, port_hex = cols[1].split(":")
            ip = ".".join(str(int(ip_hex[i : i + 2], 16)) for i in (6, 4, 2, 0))
            found.add((ip, int(port_hex, 16)))
    return found


def _run_until_viewer_waits(
    session: Path, out: Path, extra: list[str], stop: int = signal.SIGINT
) -> tuple[str, set]:
    """``iloco run ... --viewer web --publish jsonl,foxglove``: its output up to the wait for
    Ctrl-C, and its listening sockets while it ran (paused with SIGSTOP the moment the last
    server's address is printed: the publishers close when the run ends); then ``stop`` (Ctrl-C's
    SIGINT, or SIGTERM), which must end the wait at once and cleanly."""
    cmd = [
        sys.executable,
        "-m",
        "iloco",
        "run",
        str(session),
        "--out",
        str(out),
        "--viewer",
        "web",
        "--publish",
        "jsonl,foxglove",
        *extra,
    ]
    env = {**os.environ, "COLUMNS": "250", "PYTHONUNBUFFERED": "1"}
    # Ctrl-C reaches the run as it does from a terminal, however pytest itself was started
    # (a background job's children inherit SIGINT ignored, and the wait would time out).
    proc = subprocess.Popen(
        cmd,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    lines: list[str] = []
    sockets: set = set()
    try:
        deadline = time.monotonic() + 240
        assert proc.stdout is not None
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("JSON-lines poses:"):
                proc.send_signal(signal.SIGSTOP)
                sockets = _listening(proc.pid)
                proc.send_signal(signal.SIGCONT)
            if "stays up until Ctrl-C" in line:
                break
        else:
            pytest.fail("iloco run never reached the viewer's wait:\n" + "".join(lines))
        if not lines or "stays up until Ctrl-C" not in lines[-1]:
            pytest.fail("iloco run ended before the viewer's wait:\n" + "".join(lines))
    finally:
        proc.send_signal(stop)
        try:
            code = proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            pytest.fail(f"{signal.Signals(stop).name} did not end the viewer's wait within 20 s")
    assert code == 0, "".join(lines)
    return "".join(lines), sockets


@pytest.mark.skipif(not NET_TCP.exists(), reason="needs Linux's /proc to list listening sockets")
@pytest.mark.parametrize(
    ("host", "stop"),
    [(None, signal.SIGINT), ("127.0.0.2", signal.SIGTERM)],
    ids=["default-host-ctrl-c", "chosen-host-sigterm"],
)
def test_every_output_server_listens_on_the_chosen_interface(simulated, tmp_path, host, stop):
    session = simulated("room-loop", duration=2.0)
    extra = ["--output-host", host] if host else []
    output, sockets = _run_until_viewer_waits(session, tmp_path / "run", extra, stop)
    expected = host or "127.0.0.1"
    shown = "localhost" if host is None else host
    page = re.search(r"rerun web viewer: (http://\S+)", output)
    assert page, output
    web_port = int(re.match(rf"http://{re.escape(shown)}:(\d+)/\?url=", page.group(1)).group(1))
    assert f"url=rerun+http://{expected}:" in page.group(1)
    fox = re.search(rf"Foxglove WebSocket: ws://{re.escape(expected)}:(\d+)", output)
    jsonl = re.search(rf"JSON-lines poses: tcp://{re.escape(expected)}:(\d+)", output)
    assert fox and jsonl, output
    ports = {web_port, int(fox.group(1)), int(jsonl.group(1))}
    # Every listening socket of the run (viewer page, its gRPC relay, Foxglove, JSON lines).
    assert len(sockets) >= 4, sockets
    assert {ip for ip, _ in sockets} == {expected}, sockets
    assert ports <= {port for _, port in sockets}
    # The page address is printed again at the wait, where the user looks last.
    assert page.group(1) in output.splitlines()[-1]


def test_a_non_loopback_interface_gets_the_no_authentication_warning():
    assert exposure_warning("127.0.0.1") is None
    assert exposure_warning("127.0.0.2") is None  # still this computer only
    for host in ("0.0.0.0", "192.168.1.20", "myhost.local"):
        warning = exposure_warning(host)
        assert warning is not None and "no authentication" in warning and host in warning
