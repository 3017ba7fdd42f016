"""``iloco run``: one front end over one source, and every output a user expects from it.

Writes ``trajectory.tum`` (camera poses), ``trajectory.kitti``, and, when the source has a
reference, ``reference.tum``, ``metrics.json`` (the JSON of ``iloco eval``) and ``eval.png``;
``run.json`` says what ran, on what, how long it took, and what the front end reported.
The ``fused`` mode (:class:`iloco.slam.Slam`: visual front end + IMU in GTSAM) writes its
final (pose-graph) trajectory as ``trajectory.tum`` and also ``trajectory_online.tum`` (what
it emitted causally), ``timings.json`` (per frame and per stage) and ``config.yaml``.

:class:`SlamLoop` is the loop itself, shared with the live path (``iloco serve``,
:func:`iloco.live`), which writes the same files into each session's folder.
"""

from __future__ import annotations

import time
import zipfile
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

from iloco.config import MODES, SlamConfig, SourceConfig, for_source, write_config
from iloco.estimates import PoseEstimate, TrackingState
from iloco.estimator import Estimator, as_estimator
from iloco.eval import Evaluation, evaluate
from iloco.odometry.base import Odometry
from iloco.pipeline import prefetched
from iloco.run_files import RunFiles, write_json
from iloco.sinks import Finished, Sink, SinkGroup, Update
from iloco.sources.base import Source
from iloco.trajectory_io import write_kitti, write_tum
from iloco.types import Event, RgbdFrame, Trajectory

#: What ``--mode`` takes: the fused SLAM, or one front end alone.
FRONT_ENDS = MODES
#: An output made at the end with the estimator still open: (estimator, evaluation or None,
#: run folder) -> what it adds to ``run.json``.
Finisher = Callable[[Estimator, "Evaluation | None", Path], "dict | None"]


def configured(config: SlamConfig | None, mode: str, metadata: dict | None) -> SlamConfig:
    """The tree a run of ``mode`` on this source runs with (and writes as config.yaml)."""
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    config = (config or SlamConfig()).model_copy(update={"mode": mode})
    return for_source(config, metadata)


def make_front_end(
    mode: str, metadata: dict | None = None, config: SlamConfig | None = None
) -> Odometry:
    """The estimator of ``mode``: :class:`iloco.slam.Slam` for "fused", else the front end."""
    config = configured(config, mode, metadata)
    if mode == "fused":
        from iloco.slam import Slam

        return Slam(config, metadata=metadata)
    if mode == "paper":
        from iloco.paper import PaperSlam

        return PaperSlam(config, metadata=metadata)
    from iloco.odometry.factory import make_odometry

    return make_odometry(mode, config)


def up_axis(metadata: dict) -> tuple[float, float, float]:
    """The reference world's up axis, from the source's stated world frame."""
    frame = str(metadata.get("world_frame", "")).lower()
    return (0.0, 1.0, 0.0) if "y-up" in frame else (0.0, 0.0, 1.0)


@dataclass
class RunResult:
    out_dir: Path
    trajectory: Trajectory
    evaluation: Evaluation | None
    summary: dict


def _percentiles_ms(values: list[float]) -> dict | None:
    """p50/p95/p99 and max of durations in seconds, in ms; None when there are none."""
    if not values:
        return None
    a = np.asarray(values) * 1e3
    return {
        "count": int(a.size),
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
    }


class SlamLoop:
    """One estimator driven over events, every step handed to the sinks.

    ``iloco run`` (every event of a source, as fast as it goes) and ``iloco serve`` /
    :func:`iloco.live` (a live session, with back-pressure upstream) share it, so that both
    count, report and write their outputs the same way (:meth:`finish`).
    """

    def __init__(
        self,
        estimator: Estimator | Odometry,
        mode: str,
        sinks: list[Sink] | None = None,
        config: SlamConfig | None = None,
    ) -> None:
        self.estimator = as_estimator(estimator)
        self.mode = mode
        #: The tree the run ran with, written as config.yaml (:func:`configured`).
        self.config = config
        self.sinks = sinks if isinstance(sinks, SinkGroup) else SinkGroup(sinks)
        self.counts: Counter[str] = Counter()
        self.states: Counter[str] = Counter()
        self.per_event: list[float] = []
        self.lost_times: list[float] = []
        #: Arrival of an event to its estimate (s), for frames and for IMU samples; and
        #: arrival of a frame to the start of its processing (transport, decoding, queue).
        self.latency: dict[str, list[float]] = {"frame": [], "imu": [], "frame_wait": []}
        #: Estimates per ``info["phase"]`` (the fused mode's warmup, fused, imu) and the
        #: time (s after the first event) of each phase's first estimate.
        self.phases: Counter[str] = Counter()
        self.phase_start: dict[str, float] = {}
        self._t_first: float | None = None
        self.started = time.perf_counter()

    def step(self, event: Event, arrival: float | None = None) -> PoseEstimate | None:
        """Process one event; ``arrival``: when it came in (``time.perf_counter()``)."""
        frame = isinstance(event, RgbdFrame)
        self.counts["frames" if frame else "imu"] += 1
        if self._t_first is None:
            self._t_first = event.t
        t0 = time.perf_counter()
        if frame and arrival is not None:
            self.latency["frame_wait"].append(t0 - arrival)
        estimate: PoseEstimate | None = self.estimator.process(event)
        done = time.perf_counter()
        step = self.estimator.is_step(event)
        if step:
            self.per_event.append(done - t0)
        latency = None
        if estimate is not None:
            phase = estimate.info.get("phase")
            if phase is not None:
                self.phases[str(phase)] += 1
                self.phase_start.setdefault(str(phase), estimate.t - self._t_first)
            # Tracking states count what was tracked: frames (IMU samples in the imu mode),
            # not the fused mode's IMU-rate predictions between them.
            if step:
                self.states[estimate.state.value] += 1
                if estimate.state == TrackingState.LOST:
                    self.lost_times.append(estimate.t)
            if arrival is not None:
                latency = done - arrival
                self.latency["frame" if frame else "imu"].append(latency)
        if self.sinks.sinks:
            self.sinks.update(Update(event, estimate, self.estimator.view, latency))
        return estimate

    def finish(
        self,
        out_dir: str | Path,
        source_name: str,
        metadata: dict,
        reference: Trajectory | None = None,
        extra: dict | None = None,
        finishers: Sequence[Finisher] = (),
    ) -> RunResult:
        """Write every output file of ``iloco run`` into ``out_dir`` and end the sinks.

        ``extra`` goes into ``run.json`` (a live session's drops and rates); ``finishers``:
        what needs the estimator still open (a saved map, the mesh), each called with it, the
        evaluation (or None) and ``out_dir``, its dict going into ``run.json``.
        """
        wall = time.perf_counter() - self.started
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        files = RunFiles(out)
        estimator, mode = self.estimator, self.mode
        estimator.finish()
        trajectory = estimator.trajectory()
        if len(trajectory) == 0:
            raise ValueError(f"the {mode} front end produced no pose from {source_name}")
        write_tum(files.trajectory, trajectory, header=f"iloco run --mode {mode}: camera poses")
        write_kitti(files.kitti, trajectory)
        if self.config is not None:
            write_config(self.config, files.config)
        estimator.write_outputs(out)
        duration = float(trajectory.timestamps[-1] - trajectory.timestamps[0])
        per_event = self.per_event
        summary = {
            "mode": mode,
            "source": source_name,
            "source_metadata": metadata,
            "events": dict(self.counts),
            "estimates": len(trajectory),
            "tracking_states": dict(self.states),
            "lost_at": self.lost_times[:1000],
            "wall_s": wall,
            "real_time_factor": duration / wall if wall > 0 else None,
            "per_event_ms": {
                "median": float(np.median(per_event) * 1e3) if per_event else None,
                "p90": float(np.percentile(per_event, 90) * 1e3) if per_event else None,
            },
        }
        if self.phases:
            summary["phases"] = {"estimates": dict(self.phases), "first_at_s": self.phase_start}
        latency = {k: _percentiles_ms(v) for k, v in self.latency.items() if v}
        if latency:
            summary["latency_ms"] = latency
        summary.update(estimator.report())
        summary.update(extra or {})
        evaluation = None
        if reference is not None:
            write_tum(files.reference, reference, header="reference camera poses")
            try:
                evaluation = evaluate(reference, trajectory, up=up_axis(metadata))
            except ValueError as err:
                summary["evaluation_error"] = str(err)
            else:
                write_json(files.metrics, evaluation.as_dict())
                from iloco.eval.plot import plot_evaluation

                plot_evaluation(
                    evaluation, files.eval_plot, up=up_axis(metadata), labels=("reference", mode)
                )
        for finisher in finishers:
            summary.update(finisher(estimator, evaluation, out) or {})
        write_json(files.summary, summary)
        online = estimator.online_trajectory()
        self.sinks.finish(Finished(online, trajectory, reference, summary))
        estimator.close()
        return RunResult(out, trajectory, evaluation, summary)


def run_source(
    source: Source,
    mode: str,
    out_dir: str | Path,
    front_end: Odometry | None = None,
    progress: Callable[[float], None] | None = None,
    reference: Trajectory | None = None,
    config=None,
    sinks: list[Sink] | None = None,
    prefetch: bool = True,
    save_map: str | Path | None = None,
    load_map=None,
    mesh: bool = False,
    nerfstudio: str | Path | None = None,
    colmap: str | Path | None = None,
) -> RunResult:
    """Run ``mode``'s front end over every event of ``source``; write the outputs.

    ``save_map``: write the session's map there (:mod:`iloco.maps`; the fused mode only);
    ``load_map``: a :class:`~iloco.maps.SavedMap` to find the session in and report its
    poses in (and, with ``save_map``, to extend); ``mesh``: fuse the keyframes' depth into a
    mesh at the end (``mesh.ply``, :mod:`iloco.mapping`); ``nerfstudio``, ``colmap``: write the
    keyframes there for view synthesis (:mod:`iloco.mapping.export`).

    ``reference`` overrides the source's own (e.g. a live recording of a simulated session);
    ``config``: the fused mode's :class:`iloco.config.SlamConfig`; ``sinks`` watch every step
    (viewers, publishers). Offline, nothing is dropped: every event is processed in turn.
    ``prefetch``: read the source (and decode it) on a worker thread and prepare each frame
    (ORB) on others ahead of the tracker (:func:`iloco.pipeline.prefetched`): the same
    estimates, on two cores.
    """
    config = configured(config, mode, source.metadata)
    opened_as = getattr(source, "opened_as", None)  # what ran, whatever the config named
    if opened_as is not None or config.source.spec is None:
        spec, options = opened_as or (source.name, {})
        config = config.model_copy(update={"source": SourceConfig(spec=spec, options=options)})
    estimator = as_estimator(front_end or make_front_end(mode, source.metadata, config))
    if load_map is not None:
        if not hasattr(estimator, "load_map"):
            raise ValueError(f"--load-map needs the fused mode, not {mode}")
        estimator.load_map(load_map)
    loop = SlamLoop(estimator, mode, sinks, config)
    for event in _events(source, estimator, prefetch):
        loop.step(event)
        if progress is not None:
            progress(event.t)
    if reference is None:
        reference = source.reference()
    finishers: list[Finisher] = []
    if save_map is not None:
        finishers.append(partial(_save_map, Path(save_map), source))
    if mesh:
        from iloco.mapping.outputs import dense_outputs

        finishers.append(partial(dense_outputs, config.dense, source.metadata))
    if nerfstudio is not None or colmap is not None:
        from iloco.mapping.outputs import view_outputs

        paths = (None if p is None else Path(p) for p in (nerfstudio, colmap))
        finishers.append(partial(view_outputs, *paths))
    return loop.finish(out_dir, source.name, source.metadata, reference, finishers=finishers)


def _save_map(
    path: Path, source: Source, estimator: Estimator, evaluation: Evaluation | None, out: Path
) -> dict:
    """``run.json``'s ``map``: the session's keyframes written as a saved map."""
    from iloco.maps import session_map, write_map

    store = getattr(estimator, "keyframes", None)
    if store is None or not len(store):
        return {"map": {"saved": None, "why": "only the fused mode keeps keyframes"}}
    loops = getattr(estimator, "loops", None)
    vocabulary = getattr(getattr(loops, "closer", None), "vocabulary", None)
    if store.images is not None:
        store.images.flush()
    saved = session_map(
        store, {"name": source.name, "source": str(getattr(source, "path", source.name))},
        vocabulary=getattr(vocabulary, "id", None),
        previous=getattr(estimator, "saved_map", None),
        T_map_from_session=getattr(estimator, "T_map_from_session", None),
    )  # fmt: skip
    write_map(path, saved)
    with zipfile.ZipFile(path) as z:  # the old map's copied as well as this session's
        pictures = sum(name.startswith("pictures/") for name in z.namelist())
    return {
        "map": {
            "saved": str(path), "keyframes": len(saved.keyframes), "with_pictures": pictures,
            "bytes": path.stat().st_size,
        }
    }  # fmt: skip


#: Threads that prepare frames ahead, where the front end allows several: two kept the
#: tracker fed on two cores (``bench/bench_pipeline.py``: it waited 9 s of a 60 s session
#: for one, 3 s for two); more only take turns for the GIL.
PREPARERS = 2


def _events(source: Source, estimator: Estimator, prefetch: bool) -> Iterator[Event]:
    """The source's events, read on a worker thread and prepared ahead on others, when
    asked for."""
    if not prefetch:
        return iter(source.events())
    preparers = PREPARERS if getattr(estimator, "parallel_prepare", False) else 1
    return prefetched(source.events(), estimator.prepare, separate_reader=True, preparers=preparers)
