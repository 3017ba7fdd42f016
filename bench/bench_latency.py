"""Live latency: packet arrival to pose output, at the app's 30 frames/s 1920x1080 + 100 Hz IMU.

Run as ``python bench/bench_latency.py [--duration 20] [--mode fused]``; prints a table and
writes bench/results/latency.json.

The stream is a simulated room-loop session (taken from the simulator's cache; the 60 s
app-timing session ``iloco run sim:room-loop -o timing=app`` uses), encoded **beforehand**
exactly as the app sends it (H.264 Baseline 1920x1080, 320x180 float16 depth, intrinsics),
so that the sender only writes bytes on time and the emulator's own encoding does not load
the machine. It is sent over loopback TCP at the app's pace into the live server with the
SLAM (:class:`iloco.realtime.runner.LiveRunner`), in this process as ``iloco serve`` runs it.

Latency is measured from the arrival of an event's first packet at the server
(``LiveSession.arrived``; for a picture: its first NAL unit, before assembly and decoding) to
the moment the SLAM returns its estimate: for pictures (their pose), and for IMU samples
where the SLAM makes an estimate from one. Target (issue 7): p95 <= 50 ms on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import platform
import shutil
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from iloco.phone.emulator import FORMAT_16_9, AppFormat, Packet, PhoneEmulator, app_format
from iloco.phone.server import ServerConfig
from iloco.realtime.runner import LiveRunner
from iloco.sources.sim import cache_dir, open_simulated

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "latency.json"


def encode_stream(
    reader, duration: float, fmt: AppFormat = FORMAT_16_9
) -> tuple[list[Packet], dict]:
    """The first ``duration`` s of the session as the app's packets (the emulator's, encoded
    ahead), and what they hold."""
    phone = PhoneEmulator(resolution=fmt.video, fps=30.0, keyframe_interval=30)
    start = time.perf_counter()
    events = reader.events(imu="device_motion")
    t0 = None
    out: list[Packet] = []
    for packet in phone.packets(events):
        t0 = packet.t if t0 is None else t0
        if packet.t - t0 >= duration:
            break
        out.append(packet)
    encode_s = time.perf_counter() - start
    video_bytes = sum(len(p.data) for p in out if p.stream == "video")
    return out, {
        "frames": sum(p.stream == "video" for p in out),
        "imu": sum(p.stream == "imu" for p in out),
        "encode_s": encode_s,
        "video_mbit_s": 8e-6 * video_bytes / duration,
    }


def send(packets: list[Packet], video_port: int, imu_port: int) -> dict:
    """Write the packets at their times (the app's pace) on the two connections."""
    socks = {
        "video": socket.create_connection(("127.0.0.1", video_port)),
        "imu": socket.create_connection(("127.0.0.1", imu_port)),
    }
    late = []
    t0 = packets[0].t
    wall0 = time.perf_counter() + 0.2
    try:
        for packet in packets:
            delay = wall0 + (packet.t - t0) - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            else:
                late.append(-delay)
            socks[packet.stream].sendall(packet.data)
    finally:
        for s in socks.values():
            s.shutdown(socket.SHUT_WR)
            s.close()
    return {"sent_late_p95_ms": float(np.percentile(late, 95) * 1e3) if late else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds streamed")
    parser.add_argument("--mode", default="fused", help="the SLAM run live (fused, vo, ...)")
    parser.add_argument("--max-frames", type=int, default=1, help="frames that may wait")
    parser.add_argument(
        "--resolution", default="1920x1080", help="video size WxH (the app's: 1920x1080)"
    )
    parser.add_argument(
        "--switch-interval",
        type=float,
        default=0.0,
        help="Python's thread switch interval (s; 0: leave the default 0.005)",
    )
    args = parser.parse_args()

    print(f"encoding {args.duration:g} s at {args.resolution} beforehand ...", flush=True)
    reader = open_simulated("room-loop", duration=60.0, timing="app")
    size = tuple(int(v) for v in args.resolution.split("x"))
    fmt = app_format(16, 9, size)
    name = f"latency-{size[0]}x{size[1]}-{args.duration:g}s-packets.pickle"
    cached = cache_dir() / "bench" / name
    if cached.exists():  # the encoded stream of an earlier run (encoding takes a minute)
        packets, stream = pickle.loads(cached.read_bytes())
    else:
        packets, stream = encode_stream(reader, args.duration, fmt)
        cached.parent.mkdir(parents=True, exist_ok=True)
        cached.write_bytes(pickle.dumps((packets, stream)))
    if args.switch_interval:
        sys.setswitchinterval(args.switch_interval)
    print(
        f"  {stream['frames']} pictures, {stream['imu']} IMU samples, "
        f"{stream['video_mbit_s']:.1f} Mbit/s, encoded in {stream['encode_s']:.0f} s",
        flush=True,
    )
    folder = Path(tempfile.mkdtemp(prefix="iloco-latency-"))
    config = ServerConfig(
        host="127.0.0.1",
        video_port=0,
        imu_port=0,
        out=folder,  # recorded as `iloco serve` records
        min_free_bytes=0,
        status_interval=3600.0,
        live_max_frames=args.max_frames,
    )
    runner = LiveRunner(config, args.mode, reference=reader.reference())
    sender_out: dict = {}
    load_before = os.getloadavg()
    cpu0 = time.process_time()
    with runner:
        sender = threading.Thread(
            target=lambda: sender_out.update(send(packets, runner.video_port, runner.imu_port))
        )
        wall0 = time.perf_counter()
        sender.start()
        (result,) = runner.run(sessions=1, timeout=30)
        wall = time.perf_counter() - wall0
        sender.join()
    cpu = time.process_time() - cpu0
    assert result.run is not None, result.error
    summary = result.run.summary
    latency = summary.get("latency_ms", {})
    live = result.live
    frames_processed = summary["events"]["frames"]
    report = {
        "machine": {
            "python": platform.python_version(),
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "load_average_before": load_before,
            "load_average_after": os.getloadavg(),
        },
        "stream": {
            **stream,
            "duration_s": args.duration,
            "resolution": list(fmt.video),
            "depth": list(fmt.depth),
        },
        "mode": args.mode,
        "max_frames_waiting": args.max_frames,
        "switch_interval_s": sys.getswitchinterval(),
        "latency_ms": latency,
        "frames_in": live["frames_in"],
        "frames_processed": frames_processed,
        "frames_dropped": live["frames_dropped"],
        "frames_dropped_percent": live["frames_dropped_percent"],
        "dropped_out_of_order": live["dropped_out_of_order"],
        "imu_processed": summary["events"]["imu"],
        "imu_sent": stream["imu"],
        "decode_latency_mean_ms": 1e3 * live["server"]["decode_latency_mean_s"],
        "slam_per_frame_ms": summary["per_event_ms"],
        "phases": summary.get("phases"),
        "time_offset": (summary.get("fused") or {}).get("time_offset"),
        "wall_s": wall,
        "cpu_s": cpu,
        "sender": sender_out,
        "ate_rmse_m": None
        if result.run.evaluation is None
        else result.run.evaluation.as_dict()["ate"]["rmse"],
        "target": "p95 <= 50 ms, packet arrival to pose output",
    }
    from rich.console import Console
    from rich.table import Table

    title = f"live latency, {args.mode}, {args.resolution} @ 30 frames/s + 100 Hz IMU"
    table = Table(title=title)
    for col in ("estimates from", "count", "p50 (ms)", "p95 (ms)", "p99 (ms)", "max (ms)"):
        table.add_column(col, justify="left" if col == "estimates from" else "right")
    rows = (
        ("frame", "pictures"),
        ("imu", "IMU samples"),
        ("frame_wait", "(pictures: arrival to SLAM start)"),
    )
    for kind, label in rows:
        row = latency.get(kind)
        if row:
            table.add_row(
                label,
                str(row["count"]),
                *(f"{row[k]:.1f}" for k in ("p50", "p95", "p99", "max")),
            )
    console = Console()
    console.print(table)
    console.print(
        f"frames: {live['frames_in']} in, {frames_processed} processed, "
        f"{live['frames_dropped']} dropped ({live['frames_dropped_percent']:.0f} %), "
        f"{live['dropped_out_of_order']} too late; IMU {summary['events']['imu']} of "
        f"{stream['imu']}; decode {report['decode_latency_mean_ms']:.1f} ms mean; SLAM "
        f"{summary['per_event_ms']['median']:.0f} ms per frame (median); load "
        f"{load_before[0]:.1f} before"
    )
    shutil.rmtree(folder, ignore_errors=True)
    results = RESULTS  # the app's stream and the full SLAM; other settings beside it
    if (args.resolution, args.mode) != ("1920x1080", "fused"):
        results = RESULTS.with_name(f"latency-{args.resolution}-{args.mode}.json")
    results.parent.mkdir(parents=True, exist_ok=True)
    results.write_text(json.dumps(report, indent=2) + "\n")
    console.print(f"written to {results.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
