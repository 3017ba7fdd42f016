"""Every benchmark row, side by side: iloco's modes, the iLoco paper's pipeline and the peers,
on the simulator's scenarios and every real folder of ``../shared/data``.

A row is one method on one input. Each runs in a process of its own (so its peak memory is
its own) and the rows run one at a time (their speeds are comparable: nothing else of ours
runs beside them). Per row: ATE RMSE (SE(3)-aligned), RPE per metre and drift in % of the
distance, throughput (session seconds per wall second), CPU per frame split into reading
(decode) and the estimator, and peak memory (RSS); per input, each row's ATE ratio to the
best peer that takes the same inputs. Renders of the simulator are cached
(``ILOCO_CACHE_DIR``), so a second run costs only the rows.

Writes ``bench/results/table.json`` (every figure, the machine, load average and date) and
``docs/benchmarks.md`` (the tables; its hand-written part above the marker is kept).

    python bench/run.py                      # the whole table (about an hour on 2 cores)
    python bench/run.py --quick              # a 20 s smoke of a few rows (CI runs this)
    python bench/run.py --inputs room-loop --methods fused,paper,kiss-icp
    python bench/run.py --scaling            # per-frame CPU and memory over long-walk lengths
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from iloco.peers import PEERS, make_peer

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("ILOCO_SHARED_DATA", ROOT.parent / "shared" / "data"))
MARKER = "<!-- bench/run.py writes below this line -->"


@dataclass(frozen=True)
class Input:
    """A source a row runs on; ``weak``: why its reference cannot rank methods (or None)."""

    name: str
    spec: str
    options: dict = field(default_factory=dict)
    weak: str | None = None
    shared: bool = False  # a folder of ../shared/data (skipped, saying so, when absent)


INPUTS = [
    Input("room-loop", "sim:room-loop", {"duration": 60, "timing": "app"}),
    Input("fast-turns", "sim:fast-turns", {"duration": 20, "timing": "app"}),
    Input("textureless", "sim:textureless", {"duration": 20, "timing": "app"}),
    Input("corridor", "sim:corridor", {"duration": 20, "timing": "app"}),
    Input("two-rooms", "sim:two-rooms", {"duration": 20, "timing": "app"}),
    Input("stray-walk", "iphone-stray-16s", shared=True),
    Input("scanner-head-walk", "iphone-3dscanner-head", shared=True),
    Input(
        "euroc-v1-01-micro",
        "euroc-v1_01-micro",
        weak="the platform is static while the images run (2 mm, 0.2 deg)",
        shared=True,
    ),
    Input(
        "kinect-5",
        "kinect-rgbd-5",
        {"fx": 518.0, "fy": 519.0, "cx": 325.5, "cy": 253.5, "depth_scale": 1000},
        weak="pose.txt is itself good only to a few cm (ICP disagrees by 2-7 cm); 5 frames",
        shared=True,
    ),
    Input("arkit-imu-44s", "iphone-arkit-imu-44s", shared=True),
]

#: method -> (what it needs of the source, what it is). "colour" implies depth too.
METHODS: dict[str, tuple[str, str]] = {
    "fused": ("depth", "iloco: visual front end + IMU in GTSAM, local BA, loops"),
    "fused-no-local-ba": ("colour", "iloco fused, the VO's local BA off"),
    "fused-no-loops": ("depth", "iloco fused, loop closing off"),
    "vo": ("colour", "iloco: RGB-D VO alone (ICP fallback)"),
    "icp": ("depth", "iloco: depth ICP alone"),
    "imu": ("imu", "iloco: IMU strapdown alone"),
    "paper": ("colour", "the iLoco paper's pipeline (--mode paper)"),
    "open3d-rgbd": ("colour", "peer: Open3D RGB-D odometry, hybrid term"),
    "open3d-icp": ("depth", "peer: Open3D point-to-plane ICP"),
    "kiss-icp": ("depth", "peer: KISS-ICP on the depth as a point cloud"),
}
PEER_METHODS = tuple(PEERS)
QUICK = [
    Input("room-loop", "sim:room-loop", {"duration": 4, "timing": "app"}),
]
QUICK_METHODS = ("fused", "paper", "open3d-icp", "kiss-icp")


def _source(inp: Input):
    from iloco.sources.registry import open_source

    spec = str(SHARED / inp.spec) if inp.shared else inp.spec
    return open_source(spec, **inp.options)


def _streams(metadata: dict) -> set[str]:
    streams = set(metadata.get("image_streams", ()))
    if metadata.get("imu") is not None or "simulator" in metadata:
        streams.add("imu")
    return streams


def takes(method: str, streams: set[str]) -> bool:
    """Whether ``method`` can run on a source with these streams."""
    need = METHODS[method][0]
    if need == "colour":
        return {"colour", "depth"} <= streams
    return need in streams


class _TimedSource:
    """The source, its reading (and decoding) timed: the CPU time of the thread that runs
    its iterator while inside it (iloco's modes read on a worker thread, the peers on this)."""

    def __init__(self, source) -> None:
        self._source = source
        self.read_cpu = 0.0
        self.frames = 0

    def __getattr__(self, name):
        return getattr(self._source, name)

    def events(self):
        from iloco.types import RgbdFrame

        it = iter(self._source.events())
        while True:
            t0 = time.thread_time()
            try:
                event = next(it)
            except StopIteration:
                return
            finally:
                self.read_cpu += time.thread_time() - t0
            if isinstance(event, RgbdFrame):
                self.frames += 1
            yield event


def _iloco_config(method: str):
    from iloco.config import SlamConfig, switched

    local_ba, loops = method != "fused-no-local-ba", method != "fused-no-loops"
    return switched(SlamConfig(), local_ba=local_ba, loops=loops)


def run_row(inp: Input, method: str) -> dict:
    """One row, in this process: the figures of ``method`` on ``inp``."""
    from iloco.eval import evaluate

    source = _TimedSource(_source(inp))
    reference = source.reference()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    if method in PEER_METHODS:
        peer = make_peer(method)
        stream0 = time.perf_counter()
        for event in source.events():
            peer.process(event)
        stream_wall = time.perf_counter() - stream0
        trajectory = peer.trajectory()
        extra: dict = {}
    else:
        from iloco.run import run_source

        mode = "fused" if method.startswith("fused") else method
        with tempfile.TemporaryDirectory() as out:
            result = run_source(source, mode, out, config=_iloco_config(method))
            summary = json.loads((Path(out) / "run.json").read_text())
        trajectory = result.trajectory
        stream_wall = summary["wall_s"]  # the loop over the events, as a phone streams them
        extra = {"paper": summary["paper"]} if "paper" in summary else {}
        if method == "paper" and "imu" not in _streams(source.metadata):
            extra["note"] = "no IMU in this source: the paper's VO alone"
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    frames = max(source.frames, 1)
    row = {
        "input": inp.name,
        "method": method,
        "frames": source.frames,
        "session_s": float(trajectory.timestamps[-1] - trajectory.timestamps[0])
        if len(trajectory.timestamps) > 1
        else 0.0,
        "wall_s": round(wall, 2),
        "cpu_ms_per_frame": {
            "total": round(1000 * cpu / frames, 2),
            "read": round(1000 * source.read_cpu / frames, 2),
            "estimator": round(1000 * (cpu - source.read_cpu) / frames, 2),
        },
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
        **extra,
    }
    row["x_real_time"] = _real_time(row["session_s"], wall)
    # Without the start (imports, warm-up, opening the source) and the end (final solve,
    # output files): how fast the events are taken in, which is what keeps up with a phone.
    row["x_real_time_stream"] = _real_time(row["session_s"], stream_wall)
    if reference is None:
        row["why_no_accuracy"] = "the source has no reference"
        return row
    try:
        ev = evaluate(reference, trajectory).as_dict()
    except ValueError as err:  # e.g. a trajectory that never moved: nothing to align
        row["why_no_accuracy"] = str(err)
        return row
    row["ate_m"] = ev["ate"]["rmse"]
    row["rpe_m_per_m"] = ev["rpe"]["translation"]["rmse"]
    row["drift_percent"] = ev["rpe"].get("drift_percent")
    row["path_m"] = ev["path_length"]
    return row


def _real_time(session_s: float, wall_s: float) -> float | None:
    """Session seconds per wall second, to two decimals (None for no wall time)."""
    return round(session_s / wall_s, 2) if wall_s > 0 else None


def _child(inp: Input, method: str, timeout_s: float) -> dict:
    """Run one row in a process of its own; its figures, or why it has none."""
    args = [sys.executable, __file__, "--row", json.dumps({"input": asdict(inp), "method": method})]
    try:
        done = subprocess.run(args, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"input": inp.name, "method": method, "error": f"over {timeout_s:.0f} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith("{")]
    if done.returncode != 0 or not lines:
        tail = (done.stderr or done.stdout).strip().splitlines()[-1:] or ["no output"]
        return {"input": inp.name, "method": method, "error": tail[0][:300]}
    return json.loads(lines[-1])


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def add_ratios(rows: list[dict]) -> None:
    """Each row's ATE over the best (lowest-ATE) peer's on the same input."""
    for row in rows:
        peers = [
            r
            for r in rows
            if r["input"] == row["input"]
            and r["method"] in PEER_METHODS
            and r.get("ate_m") is not None
        ]
        if peers and row.get("ate_m") is not None:
            best = min(peers, key=lambda r: r["ate_m"])
            row["best_peer"] = best["method"]
            row["ate_vs_best_peer"] = round(row["ate_m"] / best["ate_m"], 3)


def _fmt(x, digits=3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def markdown(rows: list[dict], skipped: list[str], meta: dict, weak: dict[str, str]) -> str:
    out = [
        MARKER,
        "",
        f"Generated by `python bench/run.py` on {meta['date']}: {meta['platform']}, "
        f"{meta['cpus']} CPUs, load average {meta['load_average']} at the start; "
        f"the whole table took {meta['wall_s'] / 60:.1f} min.",
        "",
    ]
    for name in dict.fromkeys(r["input"] for r in rows):
        group = [r for r in rows if r["input"] == name]
        out += [f"### {name}", ""]
        if name in weak:
            out += [f"Weak reference ({weak[name]}): out of the lowest-ATE claim.", ""]
        out += [
            "| method | ATE (m) | RPE (m/m) | drift (%) | × real time (run / stream) "
            "| CPU ms/frame (read + estimator) | peak RSS (MB) | ATE / best peer |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in sorted(group, key=lambda r: (r.get("ate_m") is None, r.get("ate_m") or 0)):
            if "error" in r:
                out.append(f"| {r['method']} | failed: {r['error']} | | | | | | |")
                continue
            c = r["cpu_ms_per_frame"]
            ratio = (
                f"{r['ate_vs_best_peer']:.2f} ({r['best_peer']})"
                if "ate_vs_best_peer" in r
                else "–"
            )
            note = f" ({r['note']})" if "note" in r else ""
            if r.get("ate_m") is None and "why_no_accuracy" in r:
                note += f" (no ATE: {r['why_no_accuracy']})"
            out.append(
                f"| {r['method']}{note} | {_fmt(r.get('ate_m'), 4)} | "
                f"{_fmt(r.get('rpe_m_per_m'), 4)} | {_fmt(r.get('drift_percent'), 2)} | "
                f"{_fmt(r.get('x_real_time'), 2)} / {_fmt(r.get('x_real_time_stream'), 2)} | "
                f"{c['total']:.1f} "
                f"({c['read']:.1f} + {c['estimator']:.1f}) | {r['peak_rss_mb']:.0f} | {ratio} |"
            )
        out.append("")
    if skipped:
        out += ["Skipped:", ""] + [f"- {s}" for s in skipped] + [""]
    return "\n".join(out)


def write_doc(text: str, path: Path) -> None:
    head = path.read_text().split(MARKER)[0] if path.exists() else "# Benchmarks\n\n"
    path.write_text(head.rstrip() + "\n\n" + text)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--row", help=argparse.SUPPRESS)
    parser.add_argument("--quick", action="store_true", help="a short smoke of a few rows")
    parser.add_argument("--inputs", help="comma-separated input names (default: all)")
    parser.add_argument("--methods", help="comma-separated methods (default: all)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per row")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    parser.add_argument("--doc", type=Path, default=ROOT / "docs" / "benchmarks.md")
    args = parser.parse_args()
    if args.row:
        spec = json.loads(args.row)
        print(json.dumps(run_row(Input(**spec["input"]), spec["method"])))
        return
    inputs, methods = (QUICK, QUICK_METHODS) if args.quick else (INPUTS, tuple(METHODS))
    if args.inputs:
        wanted = set(args.inputs.split(","))
        inputs = [i for i in INPUTS + QUICK if i.name in wanted][: len(wanted)]
    if args.methods:
        methods = tuple(m for m in args.methods.split(",") if m in METHODS)
    meta = machine()
    t0 = time.perf_counter()
    # Untimed, not in the table: the first run after an install (or in a new checkout)
    # compiles the numba kernels into their cache, which every later row only loads.
    warm = _child(QUICK[0], "fused", args.timeout)
    print(f"warm-up row (untimed): {warm.get('error') or warm['wall_s']}", flush=True)
    rows: list[dict] = []
    skipped: list[str] = []
    text = ""
    for inp in inputs:
        if inp.shared and not (SHARED / inp.spec).is_dir():
            skipped.append(f"{inp.name}: {SHARED / inp.spec} is absent")
            continue
        streams = _streams(_source(inp).metadata)
        for method in methods:
            if not takes(method, streams):
                skipped.append(f"{inp.name} / {method}: needs {METHODS[method][0]}")
                continue
            row = _child(inp, method, args.timeout)
            rows.append(row)
            shown = row.get("error") or f"ATE {_fmt(row.get('ate_m'), 4)} m"
            print(f"{inp.name:20s} {method:18s} {shown}  ({row.get('wall_s', '?')} s)", flush=True)
            # Written after every row: a run cut short keeps what it measured.
            text = _write(args, rows, skipped, {**meta, "wall_s": time.perf_counter() - t0})
    print(text if rows else "no rows ran")


def _write(args: argparse.Namespace, rows: list[dict], skipped: list[str], meta: dict) -> str:
    add_ratios(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    name = "table-quick.json" if args.quick else "table.json"
    (args.out / name).write_text(
        json.dumps({"machine": meta, "rows": rows, "skipped": skipped}, indent=1)
    )
    weak = {i.name: i.weak for i in INPUTS if i.weak}
    text = markdown(rows, skipped, meta, weak)
    if not args.quick:
        write_doc(text, args.doc)
    return text


if __name__ == "__main__":
    main()
