"""The fused back end over several simulated seeds, its front end recorded once.

The RGB-D VO is deterministic and (with ``gyro_hint`` off) does not see the IMU, so its
estimates on a session are recorded once (``CACHE/vo-replay/``) and the Slam's back end is
replayed over them: a 60 s room loop takes ~5 s instead of ~60, so back-end settings can be
compared over several seeds side by side. The replay is the full ``Slam`` (time offset,
warm-up, smoother, pose graph) with the recorded estimates as its front end; it reproduces a
full ``iloco run --mode fused`` exactly (the same final trajectory).

Per seed: the fused (final) ATE against the VO's, and their ratio; over the seeds: the
Figure-6 table of the IMU alone, the VO and the fused (mean over seeds), and, per variant, the
three from the lowest error to the highest at each time (what ``iloco compare --seeds``
prints, in a minute instead of ten).

Beside them, a diagnostic no real run can have: ``vo@capture``, the same VO poses stamped with
the frames' true capture times (the simulator's reference) instead of the app's send times.
The app stamps video tens of ms late and a VO alone cannot know by how much, so its poses lag
the reference; in a turn at 30 deg/s, 30 ms of lag is 0.9 deg of heading. This row shows how
much of the VO's error is that lag, and how the fusion compares with a VO that had none.

Each ``--variant NAME=KEY=VALUE[,KEY=VALUE...]`` is a config overlay (dotted keys of
:class:`iloco.config.SlamConfig`), replayed beside the defaults.

Prints a table and writes ``bench/results/fusion_seeds.json``.

    python bench/bench_fusion_seeds.py                          # seeds 0-4, 60 s, app stamps
    python bench/bench_fusion_seeds.py --seeds 0,1 --exact-gyro   # the kinder, exact gyro
    python bench/bench_fusion_seeds.py --variant no-anchors=smoother.vo_anchors=false
"""

from __future__ import annotations

import argparse
import json
import pickle
import time
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

from iloco import __version__
from iloco.compare import error_order
from iloco.config import SlamConfig, load_config
from iloco.eval import evaluate
from iloco.eval.drift import DEFAULT_TIMES, drift_table
from iloco.odometry.base import PoseEstimate
from iloco.odometry.rgbd import RgbdOdometry
from iloco.odometry.settings import config_for_source
from iloco.recording import SessionReader
from iloco.run import make_front_end
from iloco.slam import Slam
from iloco.sources.sim import cache_dir, open_simulated
from iloco.types import ImuSample, RgbdFrame, Trajectory


class RecordedVo:
    """The VO front end's recorded estimates, handed out by frame stamp."""

    mode = "vo"

    def __init__(self, estimates: dict[float, PoseEstimate]) -> None:
        self.estimates = estimates

    def process(self, event: RgbdFrame) -> PoseEstimate:
        return self.estimates[event.t]

    def trajectory(self) -> Trajectory:
        ts = sorted(self.estimates)
        return Trajectory(np.array(ts), np.array([self.estimates[t].T_world_from_cam for t in ts]))


def recorded_vo(session: SessionReader) -> RecordedVo:
    """The VO's estimates on ``session``, from the cache or computed once."""
    folder = cache_dir() / "vo-replay"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{Path(session.path).stem}-{__version__}.pkl"
    if path.exists():
        return RecordedVo(pickle.loads(path.read_bytes()))
    vo = RgbdOdometry(config_for_source(session.metadata))
    estimates = {e.t: vo.process(e) for e in session.events() if isinstance(e, RgbdFrame)}
    partial = path.with_suffix(".partial")
    partial.write_bytes(pickle.dumps(estimates))
    partial.replace(path)
    return RecordedVo(estimates)


def overlay(text: str) -> dict:
    """``a.b=1,c=x`` -> ``{"a": {"b": 1.0}, "c": "x"}`` (true/false, numbers, strings)."""
    data: dict = {}
    for item in filter(None, text.split(",")):
        key, _, raw = item.partition("=")
        value: object = raw
        if raw in ("true", "false"):
            value = raw == "true"
        else:
            try:
                value = float(raw)
            except ValueError:
                pass
        node = data
        *parents, last = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node[last] = value
    return data


def imu_only(session: SessionReader) -> Trajectory:
    """``iloco run --mode imu``'s trajectory: the IMU odometry over the session's samples."""
    odometry = make_front_end("imu", session.metadata)
    for event in session.events(decode_video=False):
        if isinstance(event, ImuSample):
            odometry.process(event)
    return odometry.trajectory()


def capture_stamped(reference: Trajectory, vo: Trajectory) -> Trajectory:
    """The VO's poses at the frames' capture times (the simulator's reference has one pose
    per frame, in capture order, as the VO has one estimate per frame)."""
    if len(vo.timestamps) != len(reference.timestamps):
        raise ValueError(
            f"{len(vo.timestamps)} VO poses for {len(reference.timestamps)} frames: "
            "cannot pair them by order"
        )
    return Trajectory(reference.timestamps.copy(), vo.poses.copy(), {"stamps": "capture"})


def replay(session: SessionReader, vo: RecordedVo, config: SlamConfig) -> tuple[Slam, float]:
    slam = Slam(config, metadata=session.metadata, front_end=vo)
    start = time.perf_counter()
    for event in session.events(decode_video=False):
        slam.process(event)
    slam.finish()
    return slam, time.perf_counter() - start


def _ate(reference: Trajectory, estimate: Trajectory) -> float:
    return float(evaluate(reference, estimate).as_dict()["ate"]["rmse"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0,1,2,3,4")
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--scenario", default="room-loop")
    parser.add_argument(
        "--exact-gyro",
        action="store_true",
        help="rotationRate corrected exactly (the default keeps CoreMotion's measured residual)",
    )
    parser.add_argument("--variant", action="append", default=[], help="NAME=KEY=VALUE,...")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    variants = {"default": {}}
    for v in args.variant:
        name, _, text = v.partition("=")
        variants[name] = overlay(text)
    console = Console(width=140)
    sessions = {
        s: open_simulated(
            args.scenario,
            duration=args.duration,
            timing="app",
            seed=s,
            gyro_residual=not args.exact_gyro,
        )
        for s in seeds
    }
    vos = {s: recorded_vo(sessions[s]) for s in seeds}
    refs = {s: sessions[s].reference() for s in seeds}
    vo_runs = {s: vos[s].trajectory() for s in seeds}
    vo_ate = {s: _ate(refs[s], vo_runs[s]) for s in seeds}
    vo_table = drift_table([(refs[s], vo_runs[s]) for s in seeds])
    at_capture = {s: capture_stamped(refs[s], vo_runs[s]) for s in seeds}
    capture_ate = {s: _ate(refs[s], at_capture[s]) for s in seeds}
    capture_table = drift_table([(refs[s], at_capture[s]) for s in seeds])
    imu_table = drift_table([(refs[s], imu_only(sessions[s])) for s in seeds])
    results: dict = {"seeds": seeds, "duration_s": args.duration, "variants": {}}
    results["gyro_residual"] = not args.exact_gyro
    results["vo"] = {"ate_m": vo_ate, "figure6": vo_table.as_dict()}
    results["imu"] = {"figure6": imu_table.as_dict()}
    results["vo@capture"] = {"ate_m": capture_ate, "figure6": capture_table.as_dict()}
    table = Table(title=f"{args.scenario} {args.duration:g} s, app stamps, seeds {args.seeds}")
    columns = ("fused / VO ATE per seed (cm)", "ratio mean / max", "vs vo@capture", "replay s")
    for col in ("variant", *columns):
        table.add_column(col)
    fused_tables = {}
    for name, data in variants.items():
        config = load_config(overrides=data)
        runs, ratios, capture_ratios, cells, wall = [], {}, {}, [], 0.0
        for s in seeds:
            slam, seconds = replay(sessions[s], vos[s], config)
            wall += seconds
            final = slam.final_trajectory()
            ate = _ate(refs[s], final)
            ratios[s] = ate / vo_ate[s]
            capture_ratios[s] = ate / capture_ate[s]
            cells.append(f"{100 * ate:.2f}/{100 * vo_ate[s]:.2f}")
            runs.append((refs[s], final))
        fused = fused_tables[name] = drift_table(runs)
        lower = [
            {
                "time": f.time,
                "translation": f.translation_mean < v.translation_mean,
                "yaw": f.yaw_mean_deg < v.yaw_mean_deg,
            }
            for f, v in zip(fused.rows, vo_table.rows, strict=True)
            if f.runs
        ]
        results["variants"][name] = {
            "overlay": data,
            "ratio": ratios,
            "ratio_vs_vo_at_capture": capture_ratios,
            "figure6": fused.as_dict(),
            "fused_lower_than_vo": lower,
            "order": error_order({"imu": imu_table, "vo": vo_table, "fused": fused}),
            "order_vs_vo_at_capture": error_order(
                {"imu": imu_table, "vo@capture": capture_table, "fused": fused}
            ),
            "replay_s": wall,
        }
        r, c = list(ratios.values()), list(capture_ratios.values())
        table.add_row(
            name,
            " ".join(cells),
            f"{np.mean(r):.2f} / {max(r):.2f}",
            f"{np.mean(c):.2f} / {max(c):.2f}",
            f"{wall:.0f}",
        )
    console.print(table)
    figure6 = Table(title="Figure 6, mean over the seeds: translation cm / yaw deg")
    figure6.add_column("")
    for t in DEFAULT_TIMES:
        figure6.add_column(f"{t:g} s", justify="right")
    baselines = {"imu": imu_table, "vo": vo_table, "vo@capture": capture_table}
    for label, t in {**baselines, **fused_tables}.items():
        figure6.add_row(
            label,
            *(f"{100 * r.translation_mean:.2f}/{r.yaw_mean_deg:.2f}" for r in t.rows if r.runs),
        )
    console.print(figure6)
    for name, v in results["variants"].items():
        for key, label in (
            ("order", "lowest to highest (translation, yaw)"),
            ("order_vs_vo_at_capture", "against vo@capture"),
        ):
            cells = [
                f"{o['time']:g} s: {'<'.join(o['translation'])}, {'<'.join(o['yaw'])}"
                for o in v[key]
            ]
            console.print(f"{name}, {label}: " + "; ".join(cells))
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "fusion_seeds.json"
    path.write_text(json.dumps(results, indent=2, default=str) + "\n")
    console.print(f"wrote {path}")


if __name__ == "__main__":
    main()
