"""What the live outputs cost the SLAM loop: wall time of ``Sink.update`` per event.

Run as ``python bench/bench_sinks.py [--seconds 10] [--source sim:room-loop] [--hd]``: feeds
the first seconds of a session (real rendered frames, 100 Hz IMU) with the reference poses as
estimates (plus 300 tracked features and a 20 000-point map, what the VO front end gives)
through each sink, with a client connected where the sink is a server; prints a table and
writes bench/results/sinks.json. ``--hd`` also runs the colour at the app's 1920x1080.
Figures: wall and CPU time of ``update`` on the loop's thread per frame and per IMU sample,
the loop's CPU share (percent of one core over the session's duration), and the whole
process's CPU share (the sinks' own threads included; compare with the "none" row).
The aim: well under a millisecond per event on average, so that the sinks do not eat into the
33 ms a frame has. On a loaded machine trust the CPU figures, not the wall ones.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from iloco.estimator import FrontEndView
from iloco.odometry.base import PoseEstimate
from iloco.sinks import Finished, Update
from iloco.types import ImuSample, RgbdFrame, Trajectory

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results" / "sinks.json"


class _Nothing:
    def update(self, update) -> None:
        pass

    def finish(self, finished) -> None:
        pass


class ReplayOdometry:
    """The reference poses as estimates, with the extras the sinks ask the VO for."""

    mode = "replay"
    world_frame = "gravity-aligned z-up, origin at the first camera"

    def __init__(self, reference: Trajectory) -> None:
        self.reference = reference
        rng = np.random.default_rng(0)
        self.last_inlier_pixels = rng.uniform(0, 600, (300, 2))
        self._map = rng.normal(0, 2, (20_000, 3))
        self.frames = 0

    def map_points_world(self) -> np.ndarray:
        return self._map

    def process(self, event) -> PoseEstimate | None:
        if not isinstance(event, RgbdFrame):
            return None
        i = int(np.argmin(np.abs(self.reference.timestamps - event.t)))
        self.frames += 1
        keyframe = self.frames % 10 == 1
        return PoseEstimate(event.t, self.reference.poses[i], keyframe=keyframe, inliers=300)


def load(source: str, seconds: float, hd: bool) -> tuple[list, Trajectory]:
    import cv2

    from iloco.sources.registry import open_source

    src = open_source(source)
    ref = src.reference()
    events, t0 = [], None
    upscaled: dict[int, np.ndarray] = {}
    for e in src.events():
        t0 = e.t if t0 is None else t0
        if e.t - t0 > seconds:
            break
        if hd and isinstance(e, RgbdFrame) and e.colour is not None:
            k = len(upscaled)
            if k < 30:  # 30 distinct 1080p pictures, reused: memory stays small
                upscaled[k] = cv2.resize(e.colour, (1920, 1080), interpolation=cv2.INTER_LINEAR)
            colour = upscaled[len(events) % len(upscaled)]
            e = RgbdFrame(e.t, e.intrinsics.scaled(1920, 1080), colour, e.depth, e.confidence)
        events.append(e)
    return events, ref


def _jsonl_client(port: int, stop: threading.Event) -> threading.Thread:
    def run():
        with socket.create_connection(("127.0.0.1", port)) as s:
            s.settimeout(0.2)
            while not stop.is_set():
                try:
                    if not s.recv(65536):
                        return
                except TimeoutError:
                    continue

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def _foxglove_client(sink, stop: threading.Event) -> threading.Thread:
    import websockets

    async def main():
        async with websockets.connect(
            f"ws://127.0.0.1:{sink.port}", subprotocols=["foxglove.sdk.v1"], max_size=None
        ) as ws:
            channels = []
            while len(channels) < 6:
                msg = json.loads(await ws.recv())
                if msg["op"] == "advertise":
                    channels += msg["channels"]
            subs = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    continue
                except Exception:
                    return

    thread = threading.Thread(target=lambda: asyncio.run(main()), daemon=True)
    thread.start()
    deadline = time.monotonic() + 10
    while not sink.map_channel.has_sinks() and time.monotonic() < deadline:
        time.sleep(0.01)
    return thread


def measure(name: str, make, events, reference, client=None) -> dict:
    """Per-event wall and CPU time of ``sink.update`` on this thread, and the whole process's
    CPU over the run (the sink's own threads included: JPEG worker, socket writers, rerun's)."""
    sink = make()
    stop = threading.Event()
    thread = client(sink, stop) if client else None
    odometry = ReplayOdometry(reference)
    updates = []
    for e in events:
        est = odometry.process(e)
        updates.append(Update(e, est, FrontEndView(odometry), latency_s=0.01 if est else None))
    wall = {"frame": [], "imu": []}
    cpu = {"frame": [], "imu": []}
    p0 = time.process_time()
    for update in updates:
        kind = "imu" if isinstance(update.event, ImuSample) else "frame"
        w, c = time.perf_counter(), time.thread_time()
        sink.update(update)
        cpu[kind].append(1e3 * (time.thread_time() - c))
        wall[kind].append(1e3 * (time.perf_counter() - w))
    t = time.perf_counter()
    sink.finish(Finished(reference, reference, None, {}))
    finish_ms = 1e3 * (time.perf_counter() - t)
    process_cpu = time.process_time() - p0
    stop.set()
    if thread is not None:
        thread.join(2)
    duration = events[-1].t - events[0].t
    f, i = np.array(wall["frame"]), np.array(wall["imu"])
    fc, ic = np.array(cpu["frame"]), np.array(cpu["imu"])
    return {
        "sink": name,
        "frames": len(f),
        "imu": len(i),
        "frame_wall_ms_median": float(np.median(f)),
        "frame_wall_ms_p95": float(np.percentile(f, 95)),
        "frame_wall_ms_max": float(f.max()),
        "frame_cpu_ms_median": float(np.median(fc)),
        "frame_cpu_ms_p95": float(np.percentile(fc, 95)),
        "imu_cpu_us_median": 1e3 * float(np.median(ic)),
        "loop_cpu_percent": 100.0 * (fc.sum() + ic.sum()) / 1e3 / duration,
        "process_cpu_percent": 100.0 * process_cpu / duration,
        "finish_ms": finish_ms,
    }


def with_slam(source: str, seconds: float, tmp: Path) -> dict:
    """The real Slam over the first ``seconds``, alone and then with every sink and a client.

    Two figures: the sinks' own time per event, and what they do to the Slam's time per frame
    (the sinks' threads — socket writers, JPEG encoding — share the cores and the GIL).
    """
    from iloco.publish.foxglove import FoxgloveSink
    from iloco.publish.jsonlines import JsonLinesSink
    from iloco.slam import Slam
    from iloco.sources.registry import open_source
    from iloco.viz.rerun_sink import RerunSink

    src = open_source(source)
    events = []
    for e in src.events():
        if events and e.t - events[0].t > seconds:
            break
        events.append(e)
    out = {}
    for label in ("alone", "with sinks"):
        slam = Slam(metadata=src.metadata)
        sinks, stop, threads = [], threading.Event(), []
        if label == "with sinks":
            sinks = [
                RerunSink(f"rrd:{tmp / 'slam.rrd'}"),
                JsonLinesSink(port=0),
                FoxgloveSink(port=0),
            ]
            threads = [_jsonl_client(sinks[1].server.port, stop), _foxglove_client(sinks[2], stop)]
        slam_ms, slam_cpu, sink_ms, sink_cpu = [], [], [], []
        p0 = time.process_time()
        for e in events:
            t, c = time.perf_counter(), time.thread_time()
            est = slam.process(e)
            t1, c1 = time.perf_counter(), time.thread_time()
            if isinstance(e, RgbdFrame):
                slam_ms.append(1e3 * (t1 - t))
                slam_cpu.append(1e3 * (c1 - c))
            update = Update(e, est, slam.view, latency_s=t1 - t)
            for sink in sinks:
                sink.update(update)
            sink_ms.append(1e3 * (time.perf_counter() - t1))
            sink_cpu.append(1e3 * (time.thread_time() - c1))
        process_cpu = time.process_time() - p0
        final = slam.final_trajectory()
        for sink in sinks:
            sink.finish(Finished(slam.online_trajectory(), final, None, {}))
        stop.set()
        for th in threads:
            th.join(2)
        out[label] = {
            "slam_frame_wall_ms_median": float(np.median(slam_ms)),
            "slam_frame_cpu_ms_median": float(np.median(slam_cpu)),
            "sinks_wall_ms_per_event_mean": float(np.mean(sink_ms)),
            "sinks_cpu_ms_per_event_mean": float(np.mean(sink_cpu)),
            "sinks_cpu_share_of_loop_percent": 100.0
            * sum(sink_cpu)
            / (sum(sink_cpu) + sum(slam_cpu)),
            "process_cpu_s": process_cpu,
        }
        r = out[label]
        print(
            f"Slam {label:<10}: frame wall {r['slam_frame_wall_ms_median']:6.1f} ms, cpu "
            f"{r['slam_frame_cpu_ms_median']:6.1f} ms (median); sinks wall "
            f"{r['sinks_wall_ms_per_event_mean']:.3f}, cpu {r['sinks_cpu_ms_per_event_mean']:.3f}"
            f" ms/event ({r['sinks_cpu_share_of_loop_percent']:.1f} % of the loop's CPU); "
            f"process CPU {process_cpu:.1f} s for {seconds:.0f} s"
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", default="sim:room-loop")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--hd", action="store_true", help="also colour at 1920x1080")
    parser.add_argument("--slam", type=float, default=0.0, help="seconds of a real Slam run")
    args = parser.parse_args()

    from iloco.publish.foxglove import FoxgloveSink
    from iloco.publish.jsonlines import JsonLinesSink
    from iloco.viz.rerun_sink import RerunSink

    tmp = Path(tempfile.mkdtemp())
    cases = [
        ("none (the replay itself)", lambda: _Nothing(), None),
        (
            "jsonl (1 client)",
            lambda: JsonLinesSink(port=0),
            lambda s, stop: _jsonl_client(s.server.port, stop),
        ),
        ("foxglove (no client)", lambda: FoxgloveSink(port=0), None),
        ("foxglove (1 client, all topics)", lambda: FoxgloveSink(port=0), _foxglove_client),
        ("rerun rrd", lambda: RerunSink(f"rrd:{tmp / 'bench.rrd'}"), None),
        ("rerun web (no viewer)", lambda: RerunSink("web", grpc_port=0, web_port=0), None),
    ]
    rows = []
    sizes = [("640x360", False)] + ([("1920x1080", True)] if args.hd else [])
    for size, hd in sizes:
        events, reference = load(args.source, args.seconds, hd)
        for name, make, client in cases:
            if hd and name.startswith("rerun web"):
                continue  # the same work as the rrd file
            row = measure(name, make, events, reference, client)
            row["colour"] = size
            rows.append(row)
            print(
                f"{size:>9}  {name:<32} frame wall {row['frame_wall_ms_median']:5.2f} ms "
                f"(p95 {row['frame_wall_ms_p95']:5.2f}, max {row['frame_wall_ms_max']:5.1f}), "
                f"cpu {row['frame_cpu_ms_median']:5.2f} (p95 {row['frame_cpu_ms_p95']:5.2f}); "
                f"imu cpu {row['imu_cpu_us_median']:4.0f} us; loop cpu "
                f"{row['loop_cpu_percent']:4.1f} %, process cpu {row['process_cpu_percent']:5.1f} %"
                f"; finish {row['finish_ms']:4.0f} ms"
            )
    slam = with_slam(args.source, args.slam, tmp) if args.slam > 0 else None
    if (tmp / "bench.rrd").exists():
        print(
            f"rrd size for {args.seconds:.0f} s: {(tmp / 'bench.rrd').stat().st_size / 1e6:.1f} MB"
        )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(
        json.dumps(
            {
                "source": args.source,
                "seconds": args.seconds,
                "machine": {
                    "python": platform.python_version(),
                    "cpu": platform.processor(),
                    "cores": os.cpu_count(),
                },
                "rows": rows,
                "slam": slam,
            },
            indent=2,
        )
    )
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
