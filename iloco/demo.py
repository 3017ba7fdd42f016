"""The built-in default job of ``iloco demo``: the whole phone path, with no phone.

1. The simulator records a room-loop session (colour, LiDAR depth, IMU, ground truth).
2. The phone emulator streams it over loopback TCP, byte for byte as the iLoco app would,
   into the stream server, which decodes and records it as it arrives.
3. RGB-D visual odometry runs on what the server recorded, and its trajectory is scored
   against the simulator's ground truth, as ``iloco eval`` scores any trajectory.

The fusion and live-SLAM issues turn step 3 into the live visual-inertial SLAM.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from iloco.eval import Evaluation
from iloco.phone.emulator import PhoneEmulator, source_events
from iloco.phone.server import ServerConfig, ServerThread
from iloco.recording import SessionReader
from iloco.run import run_source
from iloco.sim.session import SimOptions, write_session

#: Picture size the emulator streams in the demo: the app's 1920x1080 costs too much time to
#: encode on a small machine for a first try; `iloco phone replay` streams it full size.
DEMO_RESOLUTION = (640, 360)


@dataclass
class DemoResult:
    out_dir: Path
    sent: dict
    recorded: dict
    evaluation: Evaluation | None
    run_summary: dict


def run_demo(
    out_dir: str | Path = "iloco-demo",
    duration: float = 10.0,
    seed: int = 0,
    say: Callable[[str], None] = print,
) -> DemoResult:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    simulated = out / "simulated.mcap"
    say(f"1/3 simulating {duration:g} s of room-loop (seed {seed}) -> {simulated}")
    write_session(SimOptions(duration=duration, seed=seed), simulated)
    truth = SessionReader(simulated)

    say("2/3 streaming it over loopback TCP as the iLoco app would, into `iloco serve`")
    logging.getLogger("iloco.phone").setLevel(logging.WARNING)
    config = ServerConfig(
        host="127.0.0.1",
        video_port=0,
        imu_port=0,
        out=out / "sessions",
        idle_timeout=1.0,
        min_free_bytes=0,
        status_interval=3600.0,
    )
    server = ServerThread(config).start()
    try:
        emulator = PhoneEmulator(
            "127.0.0.1",
            server.server.video_port,
            server.server.imu_port,
            speed=0.0,
            resolution=DEMO_RESOLUTION,
        )
        stats = emulator.run(source_events(truth))
        records = server.wait_finished(1, timeout=60.0)
    finally:
        server.stop()
    record = records[0]
    recorded = SessionReader(record.path)
    counts = recorded.topics()
    sent = {"pictures": stats.frames, "imu": stats.imu, "nal_units": stats.nal_units}
    received = {
        "pictures": counts.get("/camera/h264", 0),
        "imu": counts.get("/imu/device_motion", 0),
    }
    say(
        f"    sent {sent['pictures']} pictures and {sent['imu']} IMU samples; the server "
        f"recorded {received['pictures']} and {received['imu']} to {record.path}"
    )

    say("3/3 RGB-D visual odometry on the recorded session, scored against the ground truth")
    result = run_source(recorded, "vo", out / "run", reference=truth.reference())
    return DemoResult(out, sent, received, result.evaluation, result.summary)
