"""Helpers of the live tests: the simulated session they share and an emulated phone.

Not a conftest.py (a second conftest would shadow the root one that other folders import).
"""

from __future__ import annotations

import threading

from iloco.config import SlamConfig
from iloco.phone.emulator import PhoneEmulator, source_events
from iloco.phone.server import ServerConfig
from iloco.recording import SessionReader

#: The live tests' session: 6 s of room loop (0.5 s still at the start), one exposure sample
#: per picture (a cheap render).
SIM = {"duration": 6.0, "blur_samples": 1, "stationary": 0.5}
#: Streamed as 640x360 pictures (the app's 1920x1080 costs too much to encode in a test).
RESOLUTION = (640, 360)


def slam_config() -> SlamConfig:
    """Fusion may start after 3 s of motion instead of 6, so that it runs live in 8 s; and
    with a time offset known to 3 ms (not 1 ms): live, the SLAM sees only the frames it has
    time for, and the offset found from half the frames is less sure."""
    config = SlamConfig()
    offset = config.time_offset.model_copy(update={"window_s": 3.0, "max_sigma_s": 0.003})
    return config.model_copy(update={"time_offset": offset})


def events_between(reader: SessionReader, start: float = 0.0, end: float = float("inf")):
    """The events the app would send, from ``start`` to ``end`` seconds into the session."""
    t0 = None
    for event in source_events(reader):
        t0 = event.t if t0 is None else t0
        if start <= event.t - t0 < end:
            yield event


def stream_in_background(
    video_port: int, imu_port: int, events, speed: float = 1.0
) -> tuple[threading.Thread, PhoneEmulator, list]:
    """An emulated phone streaming ``events`` on a thread; join it, then read its stats."""
    emulator = PhoneEmulator("127.0.0.1", video_port, imu_port, speed, RESOLUTION)
    errors: list = []

    def run() -> None:
        try:
            emulator.run(events)
        except BaseException as err:
            errors.append(err)

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, emulator, errors


def server_config(out) -> ServerConfig:
    """A loopback server on free ports recording into ``out``, quiet (no status lines)."""
    return ServerConfig(
        host="127.0.0.1",
        video_port=0,
        imu_port=0,
        out=out,
        min_free_bytes=0,
        status_interval=3600.0,
    )
