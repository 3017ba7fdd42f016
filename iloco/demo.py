"""The built-in default job of ``iloco demo``: the whole live phone path, with no phone.

1. The simulator renders a room-loop session (colour, LiDAR depth, IMU, ground truth), once:
   it is cached (:mod:`iloco.sources.sim`), so the next demo starts at once.
2. The phone emulator encodes it as the app does (H.264, float16 depth) ahead of time, the
   phone's own work, then streams it over loopback TCP, byte for byte as the iLoco app would
   and at the app's pace, into the live stream server (what ``iloco serve`` runs): the server
   records it as it arrives and the full SLAM (``--mode fused``) runs on it live, with the
   live status on screen and colour frames dropped while the SLAM is behind.
3. When the stream ends, the session's outputs (those of ``iloco run``) are written beside its
   recording and scored against the simulator's ground truth.

Render cost: the demo renders 640x360 with one exposure sample per picture
(``blur_samples=1``: no motion blur) instead of the simulator's up to four, about 10 % less
CPU (54 s for 30 s of session on this machine) for the same accuracy (ATE 7.0 mm instead of
6.1 mm offline on 12 s); 480x270 would cost 35 s but tracks worse (10 mm). See
docs/live.md for the figures.
"""

from __future__ import annotations

import logging
import pickle
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from iloco.config import SlamConfig
from iloco.eval import Evaluation
from iloco.phone.emulator import Packet, PhoneEmulator, ReplayStats, source_events
from iloco.phone.server import ServerConfig
from iloco.realtime.runner import LiveResult, LiveRunner
from iloco.realtime.status import LiveStatus
from iloco.recording import SessionReader
from iloco.sinks import Sink

#: What the demo simulates: a room loop of ``duration`` seconds, rendered cheaply (above).
DEMO_SIM_OPTIONS = {"blur_samples": 1}
#: Picture size the emulator streams: the rendered size (the app's 1920x1080 costs too much
#: to encode live on a small machine; `iloco phone replay` and bench_latency stream it).
DEMO_RESOLUTION = (640, 360)


@dataclass
class DemoResult:
    out_dir: Path
    sent: dict
    recorded: dict
    evaluation: Evaluation | None
    run_summary: dict
    session: LiveResult | None = None


def simulated_session(
    duration: float, seed: int, say: Callable[[str], None], sim_options: dict | None = None
) -> SessionReader:
    """The demo's simulated session, from the cache (rendered the first time)."""
    from iloco.sim.session import SimOptions
    from iloco.sources.sim import open_simulated

    options = {"duration": duration, "seed": seed, **(sim_options or DEMO_SIM_OPTIONS)}
    SimOptions(**options)  # a bad option fails before any rendering
    say(f"    (rendered once, ~{2 * duration:.0f} s of CPU on a small machine, then cached)")
    start = time.perf_counter()
    reader = open_simulated("room-loop", **options)
    took = time.perf_counter() - start
    if took > 1.0:
        say(f"    rendered in {took:.0f} s (cached for the next demo: {reader.path})")
    else:
        say(f"    from the cache: {reader.path}")
    return reader


def encoded_stream(emulator: PhoneEmulator, truth: SessionReader, say) -> list[Packet]:
    """The session as the app's packets, encoded once (the phone's work: about 10 s for 30 s
    of session here) and cached beside its render (about 4 MB a second of session). A cache
    file that cannot be read is encoded again; one that cannot be written is not kept."""
    w, h = emulator.resolution or (0, 0)
    path = truth.path.with_name(f"{truth.path.stem}-app-{w}x{h}-{emulator.fps:g}fps.packets")
    try:
        packets = pickle.loads(path.read_bytes())
        if isinstance(packets, list) and all(isinstance(p, Packet) for p in packets[:1]):
            return packets
    except (OSError, EOFError, pickle.UnpicklingError, AttributeError, ValueError):
        pass
    start = time.perf_counter()
    packets = emulator.encode(source_events(truth))
    spent = time.perf_counter() - start
    say(f"    encoded as the app sends it in {spent:.0f} s (the phone's work, done ahead; cached)")
    try:
        tmp = path.with_suffix(".partial")
        tmp.write_bytes(pickle.dumps(packets, protocol=pickle.HIGHEST_PROTOCOL))
        tmp.replace(path)
    except OSError:
        pass
    return packets


def run_demo(
    out_dir: str | Path = "iloco-demo",
    duration: float = 30.0,
    seed: int = 0,
    say: Callable[[str], None] = print,
    console=None,
    mode: str = "fused",
    speed: float = 1.0,
    sinks: Callable[[], list[Sink]] | None = None,
    sim_options: dict | None = None,
    resolution: tuple[int, int] = DEMO_RESOLUTION,
    slam_config: SlamConfig | None = None,
    mesh: bool = False,
) -> DemoResult:
    """Simulate (or take from the cache), stream live into the SLAM, score; see the module.

    ``console``: a rich console for the live status (plain lines through ``say`` when it is
    not a terminal); ``speed``: the emulator's pace (1: the app's); ``sinks()``: viewers or
    publishers to add; ``sim_options``, ``resolution``: other simulator settings
    (:class:`iloco.sim.session.SimOptions` fields) and streamed picture size; ``mesh``: the
    dense map, ``mesh.ply`` in the session's folder (and live in a viewer among ``sinks``).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say(f"1/3 a simulated {duration:g} s room-loop session (seed {seed})")
    truth = simulated_session(duration, seed, say, sim_options)
    # The phone encodes its pictures on its own chip: here that is done before the stream,
    # so that the live part leaves this machine's cores to the server and the SLAM.
    emulator = PhoneEmulator("127.0.0.1", 0, 0, speed=speed, resolution=resolution)
    packets = encoded_stream(emulator, truth, say)

    say(
        f"2/3 streaming it over loopback TCP as the iLoco app would, into the live server, "
        f"with the {mode} SLAM running on it live"
    )
    logging.getLogger("iloco.phone").setLevel(logging.WARNING)
    config = ServerConfig(
        host="127.0.0.1",
        video_port=0,
        imu_port=0,
        out=out / "sessions",
        idle_timeout=5.0,
        min_free_bytes=0,
        status_interval=3600.0,
    )

    def make_sinks(live) -> list[Sink]:
        status = LiveStatus(live.name.split("(")[-1].rstrip(")"), live, console, say)
        return [status, *(sinks() if sinks is not None else [])]

    runner = LiveRunner(
        config, mode, slam_config, make_sinks=make_sinks, reference=truth.reference(), mesh=mesh
    )
    sent = ReplayStats()
    errors: list[BaseException] = []

    def stream() -> None:
        emulator.video_port, emulator.imu_port = runner.video_port, runner.imu_port
        try:
            emulator.send(packets)
        except BaseException as err:  # reported below, on the main thread
            errors.append(err)
        sent.__dict__.update(emulator.stats.__dict__)

    with runner:
        phone = threading.Thread(target=stream, name="iloco-demo-phone", daemon=True)
        phone.start()
        results = runner.run(sessions=1, timeout=60.0)
        phone.join(60)
    if errors:
        raise errors[0]
    if not results:
        raise RuntimeError("the emulated phone never reached the live server")
    session = results[0]
    counts = SessionReader(session.recording).topics() if session.recording else {}
    sent_counts = {"pictures": sent.frames, "imu": sent.imu, "nal_units": sent.nal_units}
    received = {
        "pictures": counts.get("/camera/h264", 0),
        "imu": counts.get("/imu/device_motion", 0),
    }
    live = session.live
    say(
        f"    sent {sent_counts['pictures']} pictures and {sent_counts['imu']} IMU samples; the "
        f"server recorded {received['pictures']} and {received['imu']} to {session.recording}"
    )
    say(
        f"    the live SLAM took {live['frames_in'] - live['frames_dropped']} of "
        f"{live['frames_in']} frames ({live['frames_dropped_percent']:.0f} % dropped while "
        f"it was behind) and all {live['imu_in']} IMU samples"
    )
    if session.error is not None:
        raise RuntimeError(f"the live session gave no outputs: {session.error}")
    assert session.run is not None
    say(f"3/3 outputs written to {session.out_dir}, scored against the simulator's ground truth")
    return DemoResult(
        out, sent_counts, received, session.run.evaluation, session.run.summary, session
    )
