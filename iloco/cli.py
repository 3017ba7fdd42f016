"""The ``iloco`` command line: one sub-command per job, each with examples in its --help."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console

app = typer.Typer(
    name="iloco",
    help="Real-time visual-inertial SLAM for LiDAR iPhones, and the tools to measure it.",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode="markdown",
)
console = Console()
err_console = Console(stderr=True, soft_wrap=True)  # errors stay on one line

_UP_AXES = {
    "z": (0.0, 0.0, 1.0),
    "-z": (0.0, 0.0, -1.0),
    "y": (0.0, 1.0, 0.0),
    "-y": (0.0, -1.0, 0.0),
    "x": (1.0, 0.0, 0.0),
    "-x": (-1.0, 0.0, 0.0),
}


def _fail(message: str) -> None:
    from rich.markup import escape

    # Escaped: a fix such as pip install 'iloco[viewer]' must print as written.
    err_console.print(f"[bold red]error:[/] {escape(message)}")
    raise typer.Exit(code=2)


@app.command("eval")
def eval_command(
    reference: Path = typer.Argument(
        ..., help="Reference trajectory (TUM or KITTI).", exists=True, dir_okay=False
    ),
    estimate: Path = typer.Argument(
        ..., help="Estimated trajectory (TUM or KITTI).", exists=True, dir_okay=False
    ),
    align: str = typer.Option("se3", "--align", help="Alignment: se3, sim3 or none."),
    max_diff: float = typer.Option(
        0.01, "--max-diff", help="Largest time difference (s) of an associated pair."
    ),
    rpe_delta: float = typer.Option(1.0, "--rpe-delta", help="RPE step."),
    rpe_unit: str = typer.Option("m", "--rpe-unit", help="Unit of the RPE step: frames, m or s."),
    up: str = typer.Option(
        "z", "--up", help="The reference's up axis for yaw errors: z, y, -y, ..."
    ),
    plot: Path | None = typer.Option(
        None, "--plot", help="Write a PNG: top view and error over time."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Write the metrics as JSON."),
    skip_invalid: bool = typer.Option(
        False, "--skip-invalid", help="Skip unreadable lines (with a warning) instead of failing."
    ),
) -> None:
    """Accuracy of ESTIMATE against REFERENCE: ATE, RPE, and drift at 10, 20, ..., 60 s.

    Poses are associated by timestamp, the estimate is aligned to the reference, and the
    errors are printed as tables (metres and degrees).

    **Examples**

    - `iloco eval reference.tum trajectory.tum`
    - `iloco eval gt.tum est.tum --align sim3 --plot eval.png --json metrics.json`
    - `iloco eval gt.tum est.txt --rpe-delta 10 --rpe-unit frames --up y`
    """
    from iloco.eval import evaluate
    from iloco.eval.align import ALIGN_METHODS
    from iloco.eval.plot import plot_evaluation
    from iloco.eval.rpe import DELTA_UNITS
    from iloco.eval.table import print_evaluation
    from iloco.trajectory_io import TrajectoryFormatError, read_trajectory

    if align not in ALIGN_METHODS:
        _fail(f"--align must be one of {', '.join(ALIGN_METHODS)}, not {align!r}")
    if rpe_unit not in DELTA_UNITS:
        _fail(f"--rpe-unit must be one of {', '.join(DELTA_UNITS)}, not {rpe_unit!r}")
    if up not in _UP_AXES:
        _fail(f"--up must be one of {', '.join(_UP_AXES)}, not {up!r}")
    try:
        ref = read_trajectory(reference, skip_invalid=skip_invalid)
        est = read_trajectory(estimate, skip_invalid=skip_invalid)
        evaluation = evaluate(ref, est, align, max_diff, rpe_delta, rpe_unit, _UP_AXES[up])
    except (TrajectoryFormatError, ValueError) as err:
        _fail(str(err))
    print_evaluation(evaluation, console)
    if json_out:
        json_out.write_text(json.dumps(evaluation.as_dict(), indent=2) + "\n")
        console.print(f"metrics written to {json_out}")
    if plot:
        plot_evaluation(evaluation, plot, up=_UP_AXES[up])
        console.print(f"plot written to {plot}")


@app.command("info")
def info_command(
    path: Path = typer.Argument(..., help="A session recording (.mcap) or a folder holding one."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of tables."),
    option: list[str] = typer.Option(
        [], "--option", "-o", help="Loader option KEY=VALUE for dataset folders (repeatable)."
    ),
) -> None:
    """What a recording or dataset holds: duration, streams with rates and counts,
    resolutions, gaps, size per minute, and whether it has a reference trajectory.

    **Examples**

    - `iloco info session.mcap`
    - `iloco info runs/session-20261213-101500-1/`
    - `iloco info session.mcap --json | jq .streams`
    - `iloco info ~/stray/2024-05-01/` (Stray Scanner, 3D Scanner App, ios_logger, TUM RGB-D,
      EuRoC, plain RGB-D folders, iLoco server .npy)
    - `iloco info kinect-rgbd-5/ -o fx=518 -o fy=519 -o cx=325.5 -o cy=253.5`
    """
    from iloco.recording import RecordingError
    from iloco.recording.info import summarise_session
    from iloco.sources import SourceError
    from iloco.sources.info import summarise_source
    from iloco.sources.registry import open_source

    target = path
    if path.is_dir() or path.suffix == ".npy":
        candidates = sorted(path.glob("*.mcap")) if path.is_dir() else []
        if not candidates:
            try:
                summary = summarise_source(open_source(path, **_loader_options(option)), path)
            except SourceError as err:
                _fail(str(err))
            if as_json:
                print(json.dumps(summary, indent=2))
                return
            _print_info(summary)
            for warning in summary["warnings"]:
                console.print(f"  [yellow]warning:[/] {warning}")
            return
        target = candidates[0]
    try:
        summary = summarise_session(target)
    except RecordingError as err:
        _fail(str(err))
    if as_json:
        print(json.dumps(summary, indent=2))
        return
    _print_info(summary)


def _loader_options(items: list[str]) -> dict:
    """KEY=VALUE loader options: numbers become floats, a,b,c tuples of floats."""
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            _fail(f"--option takes KEY=VALUE, not {item!r}")
        try:
            parts = [float(v) for v in value.split(",")]
            out[key] = parts[0] if len(parts) == 1 else tuple(parts)
        except ValueError:
            out[key] = value
    return out


@app.command("convert")
def convert_command(
    source: str = typer.Argument(..., help="Dataset folder, video_data_*.npy, .mcap or KIND:PATH."),
    out: Path = typer.Argument(..., help="The session file to write (.mcap).", dir_okay=False),
    duration: float | None = typer.Option(None, "--duration", help="Only the first N seconds."),
    crf: int = typer.Option(18, "--crf", help="H.264 quality of colour (0 lossless; 18 default)."),
    option: list[str] = typer.Option(
        [], "--option", "-o", help="Loader option KEY=VALUE (repeatable): imu=fused, fx=518, ..."
    ),
) -> None:
    """Write any input (Stray Scanner, 3D Scanner App, ios_logger, TUM RGB-D, EuRoC, plain RGB-D
    folder, iLoco server .npy) as an iloco session; colour becomes H.264, the rest is lossless.

    **Examples**

    - `iloco convert ~/stray/2024-05-01 session.mcap`
    - `iloco convert iphone-arkit-imu-44s/ ios.mcap -o imu=both`
    - `iloco convert kinect-rgbd-5/ k.mcap -o fx=518 -o fy=519 -o cx=325.5 -o cy=253.5`
    """
    from iloco.sources import SourceError
    from iloco.sources.convert import convert_to_mcap
    from iloco.sources.registry import open_source

    if out.suffix != ".mcap":
        _fail(f"{out}: the output must be a .mcap file")
    try:
        src = open_source(source, **_loader_options(option))
        result = convert_to_mcap(src, out, duration=duration, crf=crf)
    except (SourceError, ValueError) as err:
        _fail(str(err))
    console.print(f"[bold]{out}[/]: {result['frames']} frames from {src.name}")
    for topic, count in sorted(result["counts"].items()):
        console.print(f"  {topic}: {count}")
    for warning in src.metadata.get("warnings", []) + result["notes"]:
        console.print(f"  [yellow]warning:[/] {warning}")


def _load_slam_config(path: Path | None):
    """The Slam configuration with the YAML overlay at ``path`` (defaults without one)."""
    if path is None:
        return None
    import yaml
    from pydantic import ValidationError

    from iloco.config import load_config

    try:
        return load_config(path)
    except (OSError, ValueError, ValidationError, yaml.YAMLError) as err:
        _fail(f"{path}: {err}")


_NO_LOCAL_BA_HELP = "Turn the VO's local map (its bundle adjustment) off, for comparison."
_MESH_HELP = (
    "The dense map: the keyframes' depth fused (TSDF) into mesh.ply in each session's folder, "
    "and live in the viewer (iloco[dense])."
)
_NO_LOOPS_HELP = "Turn loop closing off, for comparison."


def _switches(slam_config, no_local_ba: bool, no_loops: bool):
    """``slam_config`` (None: the defaults) with the local BA and loop closing off when asked."""
    from iloco.config import switched

    return switched(slam_config, local_ba=not no_local_ba, loops=not no_loops)


def _print_info(summary: dict) -> None:
    from rich.table import Table

    meta = summary["metadata"]
    per_min = summary["size_per_minute_mb"]
    console.print(
        f"[bold]{summary['path']}[/]: {summary['kind']}, {summary['duration_s']:.1f} s, "
        f"{summary['size_bytes'] / 1e6:.1f} MB" + (f" ({per_min:.1f} MB/min)" if per_min else "")
    )
    if meta:
        console.print(
            "  " + ", ".join(f"{k}={v}" for k, v in meta.items() if not isinstance(v, (dict, list)))
        )
    if summary["truncated"]:
        console.print(
            f"  [yellow]cut off[/] (read up to the last whole chunk): {summary['truncation']}"
        )
    table = Table()
    for col in ("stream", "count", "rate (Hz)", "resolution", "gaps", "longest gap (s)"):
        table.add_column(col, justify="left" if col == "stream" else "right")
    for name, st in summary["streams"].items():
        rate = st.get("rate_hz")
        res = st.get("resolution")
        table.add_row(
            name,
            str(st["count"]),
            f"{rate:.2f}" if rate else "",
            f"{res[0]}x{res[1]}" if res else "",
            str(st.get("gaps", "")),
            f"{st.get('longest_gap_s', 0.0):.3f}" if st.get("gaps") else "",
        )
    console.print(table)
    console.print(f"  reference trajectory: {'yes' if summary['reference_trajectory'] else 'no'}")


def _parse_spans(values: list[str], option: str) -> tuple[tuple[float, float], ...]:
    from iloco.sources.base import SourceError
    from iloco.sources.sim import time_spans

    try:
        return tuple(span for v in values for span in time_spans(v, option))
    except SourceError as err:
        _fail(str(err))


def _parse_size(value: str, option: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        _fail(f"{option} takes WIDTHxHEIGHT, e.g. 640x360, not {value!r}")
    return w, h


@app.command("simulate")
def simulate_command(
    scenario: str = typer.Argument(
        "room-loop", help="room-loop, textureless, fast-turns, two-rooms, corridor or long-walk."
    ),
    out: Path = typer.Option(Path("session.mcap"), "--out", help="The session file to write."),
    duration: float = typer.Option(60.0, "--duration", help="Seconds of recording."),
    seed: int = typer.Option(0, "--seed", help="Random seed: equal seeds give equal sessions."),
    timing: str = typer.Option(
        "capture",
        "--timing",
        help="capture: true capture stamps; app: the iLoco app's send-time stamps.",
    ),
    blackout: list[str] = typer.Option(
        [], "--blackout", help="START:SECONDS with the camera covered (repeatable)."
    ),
    kidnap: list[str] = typer.Option(
        [],
        "--kidnap",
        help="START:SECONDS with the camera covered and the IMU off while the phone is "
        "carried >= 2 m away and turned >= 90 deg (repeatable).",
    ),
    start: int = typer.Option(
        0, "--start", help="Start variant: another start pose in the same scene."
    ),
    size: str = typer.Option("640x360", "--size", help="Colour resolution."),
    depth_size: str = typer.Option("320x180", "--depth-size", help="Depth resolution."),
    stationary: float = typer.Option(
        1.5, "--stationary", help="Seconds standing still at the start (0: moving start)."
    ),
    gyro_residual: bool = typer.Option(
        True,
        "--gyro-residual/--exact-gyro",
        help="rotationRate with CoreMotion's measured residual bias (as a real phone), or an "
        "exact correction.",
    ),
) -> None:
    """Render a simulated LiDAR-iPhone session (colour, depth, IMU, ground truth) to MCAP.

    The gyro is the app's bias-corrected rotationRate with the residual measured on a real
    phone (`--exact-gyro`: corrected exactly, kinder than any phone); `iloco info` says which.

    **Examples**

    - `iloco simulate room-loop --duration 60 --out room.mcap`
    - `iloco simulate fast-turns --duration 20 --timing app --seed 3 --out fast.mcap`
    - `iloco simulate textureless --blackout 10:3 --out blind.mcap`
    - `iloco simulate room-loop --kidnap 30:3 --timing app --out kidnapped.mcap`
    - `iloco simulate room-loop --exact-gyro --out kind.mcap`
    """
    from rich.progress import Progress

    from iloco.sim.session import SimOptions, write_session

    try:
        options = SimOptions(
            scenario=scenario,
            duration=duration,
            seed=seed,
            timing=timing,
            blackouts=_parse_spans(blackout, "--blackout"),
            kidnaps=_parse_spans(kidnap, "--kidnap"),
            start_variant=start,
            colour_size=_parse_size(size, "--size"),
            depth_size=_parse_size(depth_size, "--depth-size"),
            stationary=stationary,
            gyro_residual=gyro_residual,
        )
    except ValueError as err:
        _fail(str(err))
    with Progress(console=console, transient=True) as progress:
        task = progress.add_task(f"simulating {scenario}", total=None)

        def update(done: int, total: int) -> None:
            progress.update(task, completed=done, total=total)

        write_session(options, out, progress=update)
    console.print(
        f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB); see it with `iloco info {out}`"
    )


_OUTPUT_HOST_HELP = (
    "Interface the viewer and publishers listen on (web viewer, its gRPC relay, Foxglove, "
    "JSON lines): 127.0.0.1 unless asked, 0.0.0.0 for every interface."
)


def _check_output_host(host: str) -> None:
    """Fail now on an --output-host this computer cannot listen on, not at serve's first
    phone session (its sinks are made per session, on the runner's thread)."""
    import socket

    try:
        with socket.socket() as probe:
            probe.bind((host, 0))
    except OSError as err:
        _fail(f"--output-host {host}: cannot listen there ({err})")


def _sink_factory(
    viewer: str | None, publish: list[str], output_host: str = "127.0.0.1", mesh: bool = False
):
    """What ``--viewer`` / ``--publish`` ask for, as a function giving fresh sinks (None when
    neither is given) that prints where each server can be reached; ``mesh``: the viewer
    shows the dense map as it grows."""
    if not viewer and not publish:
        return None
    from iloco.optional import MissingPart, require
    from iloco.sinks_factory import addresses, exposure_warning, make_sinks, publisher_names

    names = publisher_names(publish)
    try:  # before any session starts (serve makes its sinks per phone session, on a thread)
        if viewer:
            require("viewer", "--viewer")
            if mesh:
                require("dense", "--mesh")
        if "foxglove" in names:
            require("publish", "--publish foxglove")
    except MissingPart as err:
        _fail(str(err))
    _check_output_host(output_host)
    warning = exposure_warning(output_host)

    def make() -> list:
        try:
            sinks = make_sinks(viewer, list(publish), host=output_host, rerun_mesh=mesh or None)
        except (ImportError, ValueError, OSError) as err:
            _fail(str(err))
        for line in addresses(sinks):
            console.print(line, highlight=False, soft_wrap=True)
        if warning:
            console.print(f"[yellow]{warning}[/]")
        return sinks

    return make


@app.command("run")
def run_command(
    source: str = typer.Argument(
        ..., help="A recording, dataset folder, KIND:PATH or sim:SCENARIO."
    ),
    mode: str | None = typer.Option(
        None,
        "--mode",
        help="fused (visual front end + IMU in GTSAM), imu, vo (RGB-D, ICP fallback), icp, or "
        "paper (the iLoco paper's own pipeline, a baseline) "
        "[default: the --config's mode, else fused].",
    ),
    out: Path = typer.Option(Path("iloco-run"), "--out", help="Folder for the outputs."),
    option: list[str] = typer.Option(
        [], "--option", "-o", help="Source option KEY=VALUE (repeatable), e.g. duration=20."
    ),
    config: Path | None = typer.Option(
        None,
        "--config",
        "-c",
        help="YAML overlay of the settings (any part of a run's config.yaml; a whole one "
        "runs that run again, its source options included).",
    ),
    viewer: str | None = typer.Option(
        None, "--viewer", help="Stream the run to rerun: web, native or rrd:FILE (comma-separated)."
    ),
    publish: list[str] = typer.Option(
        [], "--publish", help="Publish poses for other programs: foxglove, jsonl (or both: a,b)."
    ),
    output_host: str = typer.Option("127.0.0.1", "--output-host", help=_OUTPUT_HOST_HELP),
    no_local_ba: bool = typer.Option(False, "--no-local-ba", help=_NO_LOCAL_BA_HELP),
    no_loops: bool = typer.Option(False, "--no-loops", help=_NO_LOOPS_HELP),
    save_map: Path | None = typer.Option(
        None, "--save-map", help="Write the session's map there (keyframes, pictures, poses)."
    ),
    load_map: Path | None = typer.Option(
        None, "--load-map", help="Find the session in this saved map; poses in its frame."
    ),
    mesh: bool = typer.Option(
        False, "--mesh", help="Fuse the keyframes' depth into a 3D mesh: mesh.ply (iloco[dense])."
    ),
    nerfstudio: Path | None = typer.Option(
        None, "--nerfstudio", help="Write the keyframes for nerfstudio there (transforms.json)."
    ),
    colmap: Path | None = typer.Option(
        None, "--colmap", help="Write the keyframes as a COLMAP text model there."
    ),
) -> None:
    """Estimate the camera trajectory of a source with one front end, and score it.

    Writes trajectory.tum (camera poses, capture time on the IMU clock), trajectory.kitti,
    run.json, config.yaml (every setting, and the source's options: `--config` it to run
    again), and where the source has a reference: reference.tum, metrics.json and eval.png.
    The fused mode also writes trajectory_online.tum and timings.json.

    **Examples**

    - `iloco run sim:room-loop -o duration=20 -o timing=app --out runs/room`
    - `iloco run ~/stray/2024-05-01 --mode icp --out runs/stray`
    - `iloco run iphone-arkit-imu-44s/ --mode imu -o imu=fused`
    - `iloco run session.mcap --viewer web --publish jsonl`
    - `iloco run sim:room-loop --config runs/room/config.yaml --out runs/again`
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from iloco.config import SlamConfig
    from iloco.eval.table import print_evaluation
    from iloco.optional import MissingPart
    from iloco.run import FRONT_ENDS, run_source
    from iloco.sources import SourceError
    from iloco.sources.registry import open_source

    slam_config = _switches(_load_slam_config(config) or SlamConfig(), no_local_ba, no_loops)
    mode = mode or slam_config.mode
    if mode not in FRONT_ENDS:
        _fail(f"--mode must be one of {', '.join(FRONT_ENDS)}, not {mode!r}")
    _require_dense(mesh or nerfstudio is not None or colmap is not None)
    make_sinks = _sink_factory(viewer, publish, output_host, mesh)
    options = _loader_options(option)
    if slam_config.source.spec == source:  # the same source again: its options, then ours
        options = {**slam_config.source.options, **options}
    try:
        src = open_source(source, **options)  # it records how: run_source writes that down
    except SourceError as err:
        _fail(str(err))
    sinks = make_sinks() if make_sinks is not None else None
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[t]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task(f"{mode} on {src.name}", total=None, t="")
        first: list[float] = []

        def update(t: float) -> None:
            first.append(t) if not first else None
            progress.update(task, t=f"{t - first[0]:.1f} s")

        try:
            result = run_source(
                src, mode, out, progress=update, config=slam_config, sinks=sinks,
                save_map=save_map, load_map=_read_map_or_none(load_map), mesh=mesh,
                nerfstudio=nerfstudio, colmap=colmap,
            )  # fmt: skip
        except (SourceError, ValueError, MissingPart) as err:
            _fail(str(err))
    states = result.summary["tracking_states"]
    console.print(
        f"{result.summary['estimates']} poses, tracking {states}, "
        f"{result.summary['real_time_factor'] or 0:.1f}x real time"
    )
    fused = result.summary.get("fused")
    if fused and fused.get("time_offset_applied_s") is not None:
        console.print(f"camera-IMU time offset {1e3 * fused['time_offset_applied_s']:.1f} ms")
    if result.evaluation is not None:
        print_evaluation(result.evaluation, console)
    found = (result.summary.get("fused") or {}).get("saved_map", {})
    if found.get("loaded"):
        where = f"at {found['found_at']:.2f} s" if found["found"] else "not found: own frame"
        console.print(f"in the loaded map: {where}")
    saved = result.summary.get("map")
    if saved is not None and saved.get("saved"):
        console.print(
            f"map: {saved['keyframes']} keyframes in {saved['saved']} "
            f"({saved['bytes'] / 1e6:.1f} MB)"
        )
    elif saved is not None:
        console.print(f"[yellow]no map saved: {saved['why']}[/]")
    dense = result.summary.get("dense")
    if dense is not None:
        console.print(_dense_line(dense))
    views = result.summary.get("views")
    if views is not None:
        written = [views[k] for k in ("nerfstudio", "colmap") if views.get(k)]
        if written:
            console.print(
                f"{views['views']} {views['from']} for view synthesis: {', '.join(written)}"
            )
        else:
            console.print(f"[yellow]no views written: {views['why']}[/]")
    console.print(f"outputs in {out}/")
    if viewer and "web" in viewer.split(","):
        _keep_web_viewer()


def _require_dense(mesh: bool) -> None:
    """``--mesh`` without the dense extra fails before any work, naming the fix."""
    if not mesh:
        return
    from iloco.optional import MissingPart, require

    try:
        require("dense", "--mesh")
    except MissingPart as err:
        _fail(str(err))


def _dense_line(dense: dict) -> str:
    """One line on the mesh a run made (or why it made none)."""
    if dense.get("mesh") is None:
        return f"[yellow]no mesh: {dense['why']}[/]"
    per = dense.get("integrate_ms_median", dense.get("integrate_ms_mean"))
    what = "keyframes" if "from" not in dense else "frames"
    line = (
        f"mesh: {dense['triangles']:,} triangles from {dense['fused']} {what} at "
        f"{100 * dense['voxel_m']:.0f} cm voxels, {per:.0f} ms a {what[:-1]}"
    )
    agree = dense.get("depth_agreement", {}).get("median_m")
    if agree is not None:
        line += f"; agrees with the depth to {100 * agree:.1f} cm (median)"
    acc = dense.get("truth", {}).get("accuracy", {}).get("median_m")
    if acc is not None:
        comp = dense["truth"]["completeness"]["fraction"]
        line += f"; {100 * acc:.1f} cm from the true surfaces, {100 * comp:.0f} % of them covered"
    return line


def _read_map_or_none(path: Path | None):
    """The saved map at ``path``, or None (and one line saying why) when it cannot be used:
    the session goes on without it."""
    if path is None:
        return None
    from iloco.maps import MapError, read_map

    try:
        saved = read_map(path)
    except MapError as err:
        err_console.print(f"[bold yellow]map not loaded:[/] {err}; going on without it")
        return None
    console.print(f"map: {len(saved.keyframes)} keyframes from {path}")
    return saved


def _keep_web_viewer() -> None:
    """The web viewer lives in this process: keep it up until the user is done looking.

    Ctrl-C ends the wait, and so does SIGTERM (a service manager's stop, or ``kill``): a run
    started in the background of a script has SIGINT ignored and would otherwise stay up.
    """
    import signal
    import threading

    from iloco.viz.rerun_sink import web_viewer_pages

    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda signum, frame: done.set())
    pages = ", ".join(web_viewer_pages())
    console.print(f"the rerun web viewer stays up until Ctrl-C: {pages}", highlight=False)
    try:
        while not done.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)


@app.command("compare")
def compare_command(
    sources: list[str] = typer.Argument(
        ...,
        help="One or more recordings, dataset folders, KIND:PATH or sim:SCENARIO (with a "
        "reference); several are several runs of one Figure-6 table.",
    ),
    out: Path = typer.Option(Path("iloco-compare"), "--out", help="Folder for the outputs."),
    option: list[str] = typer.Option(
        [], "--option", "-o", help="Source option KEY=VALUE (repeatable), e.g. duration=20."
    ),
    modes: str = typer.Option(
        "imu,vo,fused", "--modes", help="Comma-separated modes to run: imu, vo, icp, fused, paper."
    ),
    seeds: str | None = typer.Option(
        None,
        "--seeds",
        help="Comma-separated seeds of a simulated source (sim:SCENARIO): one run per seed.",
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="YAML overlay of the fused mode's settings."
    ),
    no_local_ba: bool = typer.Option(False, "--no-local-ba", help=_NO_LOCAL_BA_HELP),
    no_loops: bool = typer.Option(False, "--no-loops", help=_NO_LOOPS_HELP),
) -> None:
    """Run several modes (IMU only, VO, fused) on the same source and compare their accuracy.

    Each mode's outputs (those of `iloco run`) go to OUT/MODE/. OUT/figure6.md and
    OUT/figure6.json hold the iLoco paper's Figure-6 table per mode (error at 10, 20, ...,
    60 s, SE(3)-aligned on the first 2 s) and, per time, the modes from the lowest error to
    the highest; OUT/compare.json each mode's ATE RMSE, RPE drift and tracking states;
    OUT/trajectories.png every trajectory against the reference, and the error over time.

    With several runs (several sources, or `--seeds`), each run's comparison goes to
    OUT/RUN/ and OUT/figure6.md the table as the paper defines it: mean ± SD over the runs.

    Which of the Figure-6 clauses hold is printed and written (figure6.md, compare.json):
    fused lowest and IMU-only highest in translation at every time; fused lowest in yaw from
    20 s on; fused ATE at most 0.6x the VO's on the mean and no run above 0.85x.

    **Examples**

    - `iloco compare sim:room-loop -o duration=60 --out runs/compare`
    - `iloco compare sim:room-loop -o duration=60 --seeds 0,1,2 --out runs/figure6`
    - `iloco compare session.mcap --modes vo,fused --out runs/vo-vs-fused`
    - `iloco compare ~/stray/2024-05-01 --modes imu,icp,fused -c slam.yaml`
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from iloco.compare import compare_modes, compare_runs
    from iloco.run import FRONT_ENDS
    from iloco.sources import SourceError
    from iloco.sources.registry import open_source

    mode_list = [m.strip() for m in modes.split(",") if m.strip()]
    bad = [m for m in mode_list if m not in FRONT_ENDS]
    if not mode_list or bad:
        _fail(f"--modes takes a comma-separated list of {', '.join(FRONT_ENDS)}, not {modes!r}")
    seed_list: list[int | None] = [None]
    if seeds is not None:
        try:
            seed_list = [int(s) for s in seeds.split(",") if s.strip()]
        except ValueError:
            _fail(f"--seeds takes comma-separated integers, not {seeds!r}")
        if not seed_list or len(set(seed_list)) != len(seed_list):
            _fail(f"--seeds takes distinct comma-separated integers, not {seeds!r}")
        not_sim = [s for s in sources if not s.startswith("sim:")]
        if not_sim:
            _fail(f"--seeds is for simulated sources (sim:SCENARIO), not {', '.join(not_sim)}")
    slam_config = _switches(_load_slam_config(config), no_local_ba, no_loops)
    options = _loader_options(option)
    if seeds is not None and "seed" in options:
        _fail("give the seeds with --seeds or -o seed=N, not both")

    def opener(source: str, seed: int | None):
        extra = {} if seed is None else {"seed": float(seed)}
        return lambda: open_source(source, **{**options, **extra})

    runs = []
    for k, source in enumerate(sources):
        for seed in seed_list:
            name = _run_name(source, None if len(sources) == 1 else k)
            name += "" if seed is None else f"-seed{seed}"
            runs.append((name, opener(source, seed)))
    for _, open_it in runs:
        try:
            first = open_it()
        except SourceError as err:
            _fail(str(err))
        if first.reference() is None:
            _fail(f"{first.name} has no reference trajectory to compare against")
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.fields[t]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=True) as progress:
        tasks: dict[tuple[str, str], int] = {}
        starts: dict[tuple[str, str], float] = {}

        def update(run: str, mode: str, t: float) -> None:
            key = (run, mode)
            if key not in tasks:
                tasks[key] = progress.add_task(f"{mode} on {run}", total=None, t="")
                starts[key] = t
            progress.update(tasks[key], t=f"{t - starts[key]:.1f} s")

        try:
            if len(runs) == 1:
                name, open_it = runs[0]
                result = compare_modes(
                    open_it,
                    mode_list,
                    out,
                    config=slam_config,
                    progress=lambda m, t: update(name, m, t),
                )
                per_run = {result.summary["source"]: result}
            else:
                multi = compare_runs(
                    runs,
                    mode_list,
                    out,
                    config=slam_config,
                    progress=update,
                )
                per_run = multi.runs
        except (SourceError, ValueError) as err:
            _fail(str(err))
    for result in per_run.values():
        _print_comparison(result, None if len(runs) == 1 else result.out_dir)
    if len(runs) > 1:
        _print_figure6(multi.tables, f"over {len(runs)} runs")
    summary = multi.summary if len(runs) > 1 else next(iter(per_run.values())).summary
    for clause in summary.get("figure6_clauses", []):
        verdict = "[green]holds[/]" if clause["holds"] else "[bold red]does not hold[/]"
        console.print(f"{clause['clause']}: {verdict} ({clause['detail']})", highlight=False)
    files = "figure6.md, figure6.json, compare.json"
    files += ", trajectories.png" if len(runs) == 1 else "; one folder per run"
    console.print(f"outputs in {out}/ ({files})")


def _run_name(source: str, index: int | None) -> str:
    """A folder name for one compared source: its scenario or file name, made unique by
    its position among several (``index``)."""
    stem = source.split(":", 1)[1] if source.startswith("sim:") else Path(source).stem
    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in stem) or "source"
    return stem if index is None else f"{index + 1}-{stem}"


def _print_comparison(result, out_dir: Path | None) -> None:
    from rich.table import Table

    where = "" if out_dir is None else f" ({out_dir})"
    table = Table(title=f"{len(result.modes)} modes on {result.summary['source']}{where}")
    table.add_column("mode")
    for name in ("ATE RMSE (m)", "ATE rot (deg)", "RPE drift (%)", "poses", "tracking"):
        table.add_column(name, justify="right" if name != "tracking" else "left")
    for mode in result.modes:
        s = result.summary["modes"][mode]
        drift = s["rpe_drift_percent"]
        table.add_row(
            mode,
            f"{s['ate_rmse_m']:.4f}",
            f"{s['ate_rotation_rmse_deg']:.3f}",
            "" if drift is None else f"{drift:.2f}",
            str(s["estimates"]),
            ", ".join(f"{k} {v}" for k, v in s["tracking_states"].items()),
        )
    console.print(table)
    if out_dir is None:
        _print_figure6(result.tables, "")


def _print_figure6(tables: dict, label: str) -> None:
    from iloco.compare import error_order
    from iloco.eval.table import drift_rich_table

    suffix = f" {label}" if label else ""
    for mode, drift_table in tables.items():
        console.print(drift_rich_table(drift_table, title=f"Figure 6, {mode}{suffix}"))
    if len(tables) > 1:
        for o in error_order(tables):
            if o["translation"]:
                console.print(
                    f"{o['time']:g} s: translation {' < '.join(o['translation'])}; "
                    f"yaw {' < '.join(o['yaw'])}"
                )


config_app = typer.Typer(help="The fused pipeline's settings.", no_args_is_help=True)
app.add_typer(config_app, name="config")


@config_app.command("dump")
def config_dump_command(
    config: Path | None = typer.Argument(None, help="A YAML overlay to apply first."),
) -> None:
    """Print the fused mode's settings as YAML (the defaults, or with an overlay)."""
    from iloco.config import dump_config, load_config

    typer.echo(dump_config(load_config(config)), nl=False)


phone_app = typer.Typer(
    help="The phone link without a phone: stream a source as the iLoco app would.",
    no_args_is_help=True,
)
app.add_typer(phone_app, name="phone")


@app.command("serve")
def serve_command(
    host: str = typer.Option("0.0.0.0", "--host", help="Address to listen on."),
    video_port: int = typer.Option(25005, "--video-port", help="Video + depth port of the app."),
    imu_port: int = typer.Option(13005, "--imu-port", help="IMU port of the app."),
    out: Path = typer.Option(Path("sessions"), "--out", help="Folder for session recordings."),
    mode: str = typer.Option(
        "fused",
        "--mode",
        help="SLAM run live on each session: fused, vo, icp, imu, paper; or record "
        "(recording only).",
    ),
    config: Path | None = typer.Option(
        None, "--config", "-c", help="YAML overlay of the fused mode's settings."
    ),
    allow: str | None = typer.Option(
        None, "--allow", help="Accept only these phone addresses (comma-separated)."
    ),
    idle_timeout: float = typer.Option(
        5.0, "--idle-timeout", help="A session ends when its streams are silent this long (s)."
    ),
    min_free_mb: float = typer.Option(
        500.0, "--min-free-mb", help="Stop recording (and keep serving) below this free disk."
    ),
    status_interval: float = typer.Option(
        5.0, "--status-interval", help="Seconds between status lines (when not a terminal)."
    ),
    viewer: str | None = typer.Option(
        None, "--viewer", help="Stream each session to rerun: web, native or rrd:FILE."
    ),
    publish: list[str] = typer.Option(
        [], "--publish", help="Publish poses for other programs: foxglove, jsonl (or both: a,b)."
    ),
    output_host: str = typer.Option("127.0.0.1", "--output-host", help=_OUTPUT_HOST_HELP),
    no_local_ba: bool = typer.Option(False, "--no-local-ba", help=_NO_LOCAL_BA_HELP),
    no_loops: bool = typer.Option(False, "--no-loops", help=_NO_LOOPS_HELP),
    load_map: Path | None = typer.Option(
        None, "--load-map", help="Find each session in this saved map; poses in its frame."
    ),
    mesh: bool = typer.Option(False, "--mesh", help=_MESH_HELP),
) -> None:
    """Receive the iLoco app's streams, run the SLAM on them live, and record each session.

    Prints this computer's LAN addresses to type into the app. Each session is recorded to
    `OUT/session-YYYYmmdd-HHMMSS-N/session.mcap` as it arrives, while the SLAM (`--mode`,
    fused by default) runs on it in real time with a live status (rates, tracking,
    keyframes, loops, latency, drops). When processing falls behind, colour frames are
    dropped (never IMU, never the recording). When the phone leaves or on Ctrl-C, the
    session ends: the recording is closed and the outputs of `iloco run` (trajectory.tum,
    run.json, ...) are written into its folder.

    **Examples**

    - `iloco serve`
    - `iloco serve --out runs --allow 192.168.1.23`
    - `iloco serve --host 127.0.0.1 --video-port 35005 --imu-port 33005`
    - `iloco serve --mode record` (record only, no SLAM)
    - `iloco serve --viewer web --publish foxglove`
    """
    import logging

    from rich.logging import RichHandler

    from iloco.phone.server import ServerConfig, print_connect_help, serve
    from iloco.run import FRONT_ENDS

    logging.basicConfig(
        level=logging.INFO, format="%(message)s", handlers=[RichHandler(console=err_console)]
    )
    allowed = frozenset(a.strip() for a in allow.split(",") if a.strip()) if allow else None
    if idle_timeout <= 0 or min_free_mb < 0 or status_interval <= 0:
        _fail("--idle-timeout and --status-interval must be > 0, --min-free-mb >= 0")
    if mode != "record" and mode not in FRONT_ENDS:
        _fail(f"--mode must be record or one of {', '.join(FRONT_ENDS)}, not {mode!r}")
    slam_config = _switches(_load_slam_config(config), no_local_ba, no_loops)
    _require_dense(mesh)
    make_sinks = _sink_factory(viewer, publish, output_host, mesh)
    server_config = ServerConfig(
        host=host,
        video_port=video_port,
        imu_port=imu_port,
        out=out,
        allow=allowed,
        idle_timeout=idle_timeout,
        min_free_bytes=int(min_free_mb * 1e6),
        status_interval=status_interval,
    )
    if mode == "record":
        try:
            serve(server_config, console.print)
        except OSError as err:
            _fail(f"cannot listen on {host}:{video_port}/{imu_port}: {err}")
        return
    from iloco.realtime.runner import LiveRunner, stop_on_ctrl_c
    from iloco.realtime.status import LiveStatus

    def sinks_for(live) -> list:
        status = LiveStatus(live.name, live, console, console.print, status_interval)
        return [status, *(make_sinks() if make_sinks is not None else [])]

    def ended(result) -> None:
        live = result.live
        where = result.out_dir if result.run is not None else f"nowhere ({result.error})"
        console.print(
            f"{result.name} ended: {live['frames_in']} pictures, {live['imu_in']} IMU samples, "
            f"{live['frames_dropped']} colour frames dropped "
            f"({live['frames_dropped_percent']:.0f} %); outputs: {where}"
        )

    print_connect_help(server_config, console.print)
    try:
        runner = LiveRunner(
            server_config, mode, slam_config, make_sinks=sinks_for,
            saved_map=_read_map_or_none(load_map), mesh=mesh,
        )  # fmt: skip
        runner.start()
    except OSError as err:
        _fail(f"cannot listen on {host}:{video_port}/{imu_port}: {err}")
    console.print(f"running the {mode} SLAM live on each session; Ctrl-C stops")
    try:
        with stop_on_ctrl_c(runner, console.print):
            runner.run(on_result=ended)
    except KeyboardInterrupt:
        console.print("aborted")
    finally:
        runner.stop()
    console.print("stopped")


@phone_app.command("replay")
def phone_replay_command(
    source: str = typer.Argument(
        ..., help="A recording (.mcap or its folder), or any source path."
    ),
    host: str = typer.Option("127.0.0.1", "--host", help="The server's address."),
    video_port: int = typer.Option(25005, "--video-port", help="The server's video port."),
    imu_port: int = typer.Option(13005, "--imu-port", help="The server's IMU port."),
    speed: float = typer.Option(1.0, "--speed", help="Pace: 1 real time, 2 twice, 0 flat out."),
    resolution: str | None = typer.Option(
        None, "--resolution", help="Video size WxH instead of the app's 1920x1080 (1920x1440)."
    ),
    option: list[str] = typer.Option(
        [], "--option", "-o", help="Source option KEY=VALUE (repeatable), e.g. duration=20."
    ),
) -> None:
    """Stream SOURCE to `iloco serve` exactly as the iLoco app would.

    H.264 Baseline, one NAL unit per packet, float16 depth, intrinsics relative to 1920x1080
    and 100 Hz userAcceleration/rotationRate, paced at the source's times.

    **Examples**

    - `iloco phone replay runs/session-20261213-101500-1/`
    - `iloco phone replay session.mcap --speed 0 --resolution 640x360`
    - `iloco phone replay sim:room-loop -o duration=20 --speed 0`
    """
    from iloco.phone.emulator import EmulatorError, replay
    from iloco.sources import SourceError

    size = _parse_size(resolution, "--resolution") if resolution else None
    try:
        stats = replay(source, host, video_port, imu_port, speed, size, _loader_options(option))
    except (EmulatorError, SourceError, ValueError) as err:
        _fail(str(err))
    except OSError as err:
        _fail(f"cannot stream to {host}:{video_port}/{imu_port}: {err}")
    console.print(
        f"sent {stats.frames} pictures ({stats.nal_units} NAL units) and {stats.imu} IMU "
        f"samples, {stats.bytes / 1e6:.1f} MB"
    )


@app.command("demo")
def demo_command(
    out: Path = typer.Option(Path("iloco-demo"), "--out", help="Folder for the demo's outputs."),
    duration: float = typer.Option(30.0, "--duration", help="Seconds of simulated session."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulated session."),
    mode: str = typer.Option(
        "fused", "--mode", help="The SLAM run live: fused, vo, icp, imu, paper."
    ),
    speed: float = typer.Option(
        1.0, "--speed", help="The emulated phone's pace: 1 as the app streams, 2 twice as fast."
    ),
    viewer: str | None = typer.Option(
        None, "--viewer", help="Stream the demo to rerun: web, native or rrd:FILE."
    ),
    publish: list[str] = typer.Option(
        [], "--publish", help="Publish poses for other programs: foxglove, jsonl (or both: a,b)."
    ),
    output_host: str = typer.Option("127.0.0.1", "--output-host", help=_OUTPUT_HOST_HELP),
    no_local_ba: bool = typer.Option(False, "--no-local-ba", help=_NO_LOCAL_BA_HELP),
    no_loops: bool = typer.Option(False, "--no-loops", help=_NO_LOOPS_HELP),
    mesh: bool = typer.Option(False, "--mesh", help=_MESH_HELP),
) -> None:
    """The built-in default job: the whole live phone path, with no phone and no download.

    A simulated LiDAR-iPhone session (rendered once, then cached) is streamed over loopback
    TCP exactly as the iLoco app streams it, into the live stream server that `iloco serve`
    runs: it is recorded as it arrives while the full SLAM runs on it in real time, with the
    live status on screen. At the end, the session's outputs are scored against the
    simulator's ground truth.

    **Examples**

    - `iloco demo`
    - `iloco demo --out /tmp/demo --duration 60 --seed 3`
    - `iloco demo --viewer web`
    """
    from iloco.demo import run_demo
    from iloco.eval.table import print_evaluation
    from iloco.run import FRONT_ENDS

    if mode not in FRONT_ENDS:
        _fail(f"--mode must be one of {', '.join(FRONT_ENDS)}, not {mode!r}")
    if duration <= 0 or speed <= 0:
        _fail("--duration and --speed must be > 0")
    _require_dense(mesh)
    make_sinks = _sink_factory(viewer, publish, output_host, mesh)
    console.print(
        "[bold]iloco demo[/]: simulated phone -> loopback TCP -> stream server (recording) -> "
        f"live {mode} SLAM -> accuracy against the ground truth"
    )
    try:
        result = run_demo(
            out,
            duration,
            seed,
            say=console.print,
            console=console,
            mode=mode,
            speed=speed,
            sinks=make_sinks,
            slam_config=_switches(None, no_local_ba, no_loops),
            mesh=mesh,
        )
    except (ValueError, RuntimeError, OSError) as err:
        _fail(str(err))
    summary = result.run_summary
    states = summary["tracking_states"]
    latency = (summary.get("latency_ms") or {}).get("frame")
    console.print(
        f"    tracking: {states}"
        + (
            f"; frame latency p50 {latency['p50']:.0f} ms, p95 {latency['p95']:.0f} ms"
            if latency
            else ""
        )
    )
    if result.evaluation is not None:
        print_evaluation(result.evaluation, console)
        ate = result.evaluation.as_dict()["ate"]
        console.print(
            f"[bold]accuracy[/]: ATE RMSE {ate['rmse']:.3f} m over "
            f"{result.evaluation.reference.path_length:.1f} m of walk"
        )
    assert result.session is not None
    folder = result.session.out_dir
    console.print(
        f"outputs in {folder}/: session.mcap (the recording), trajectory.tum, "
        "trajectory_online.tum, reference.tum, metrics.json, eval.png, run.json"
        + (", mesh.ply (the dense map)" if (folder / "mesh.ply").is_file() else "")
    )
    dense = result.run_summary.get("dense")
    if dense is not None:
        console.print(_dense_line(dense))
    from iloco.report import write_report

    try:
        page = write_report(folder)
    except (OSError, ValueError) as err:
        console.print(f"no report: {err}")
    else:
        console.print(f"[bold]report[/]: {page}")
    if viewer and "web" in viewer.split(","):
        _keep_web_viewer()


@app.command("mesh")
def mesh_command(
    run_dir: Path = typer.Argument(..., help="A run folder of iloco run (or a live session's)."),
    out: Path = typer.Option(Path("mesh.ply"), "--out", help="The mesh: .ply, .obj or .glb."),
    voxel: float | None = typer.Option(
        None, "--voxel", help="Voxel edge in metres [default: the run's, 0.02]."
    ),
    trajectory: Path | None = typer.Option(
        None,
        "--trajectory",
        help="Pose the frames with this TUM trajectory instead (e.g. a reference).",
    ),
    decimate: int = typer.Option(0, "--decimate", help="Simplify to about this many triangles."),
    points: Path | None = typer.Option(
        None, "--points", help="Also write the surface as a PLY point cloud."
    ),
    nerfstudio: Path | None = typer.Option(
        None, "--nerfstudio", help="Write the fused frames for nerfstudio there (transforms.json)."
    ),
    colmap: Path | None = typer.Option(
        None, "--colmap", help="Write the fused frames as a COLMAP text model there."
    ),
    every_m: float = typer.Option(0.1, "--every-m", help="Fuse a frame each this far of travel."),
    every_deg: float = typer.Option(10.0, "--every-deg", help="... or each this much of turn."),
) -> None:
    """Fuse a finished run's depth into a 3D mesh (TSDF), posed by its trajectory.

    The frames are read again from the source the run's config.yaml names. Needs the dense
    extra: pip install 'iloco[dense]'.

    **Examples**

    - `iloco mesh runs/room --out room.glb`
    - `iloco mesh runs/stray --trajectory runs/stray/reference.tum --out arkit.ply`
    - `iloco mesh runs/room --voxel 0.01 --decimate 200000 --nerfstudio ns/ --colmap colmap/`
    """
    from iloco.mapping.export import (
        MESH_FORMATS,
        decimated,
        write_colmap,
        write_mesh,
        write_nerfstudio,
        write_ply,
    )
    from iloco.mapping.from_run import mesh_from_run
    from iloco.optional import MissingPart
    from iloco.run_files import RunFiles
    from iloco.sources import SourceError

    if out.suffix.lower().lstrip(".") not in MESH_FORMATS:
        _fail(f"--out must end in one of .{', .'.join(MESH_FORMATS)}, not {out.name!r}")
    files = RunFiles(run_dir)
    if not files.config.is_file():
        _fail(f"{run_dir}: no config.yaml: not a run folder of iloco run")
    config = _load_slam_config(files.config).dense
    if voxel is not None:
        if voxel <= 0:
            _fail(f"--voxel must be positive, not {voxel}")
        config = config.model_copy(update={"voxel_m": voxel})
    try:
        made = mesh_from_run(
            run_dir, trajectory, config, every_m, every_deg,
            keep_views=nerfstudio is not None or colmap is not None,
        )  # fmt: skip
    except (MissingPart, SourceError, ValueError, OSError) as err:
        _fail(str(err))
    mesh = decimated(made.mesh, decimate) if decimate else made.mesh
    try:
        write_mesh(out, mesh)
    except (ValueError, OSError) as err:
        _fail(str(err))
    console.print(
        f"{made.frames} frames fused at {100 * config.voxel_m:g} cm voxels "
        f"({1e3 * made.integrate_s / made.frames:.0f} ms a frame), {len(mesh):,} triangles "
        f"extracted in {made.extract_s:.2f} s: {out}"
    )
    agree = made.depth_agreement.get("median_m")
    if agree is not None:
        console.print(
            f"agreement with the depth: median |rendered - measured| {100 * agree:.2f} cm "
            f"over {made.depth_agreement['frames']} frames"
        )
    if points is not None:
        write_ply(points, mesh, points_only=True)
        console.print(f"point cloud: {points}")
    if nerfstudio is not None:
        console.print(f"nerfstudio: {write_nerfstudio(nerfstudio, made.views)}")
    if colmap is not None:
        console.print(f"COLMAP: {write_colmap(colmap, made.views, cloud=mesh)}")


@app.command("report")
def report_command(
    run_dir: Path = typer.Argument(
        ..., help="A folder of `iloco run`, `iloco compare` or `iloco serve`.", file_okay=False
    ),
    out: Path | None = typer.Option(
        None, "--out", help="Where to write the page (default RUN_DIR/report.html)."
    ),
    times: str = typer.Option(
        "10,20,30,40,50,60", "--times", help="Times (s) of the Figure-6 table, comma-separated."
    ),
) -> None:
    """A self-contained HTML report of a run: accuracy, trajectories, timing, tracking.

    The Figure-6 table per mode, the trajectory against the reference from above, the error
    over time, RPE, timing histograms, tracking losses, loop closures, the camera-IMU time
    offset, and a live session's drops and latency, recomputed from the folder's files with
    `iloco.eval`. One file, readable offline (figures inline, no scripts, no network).

    **Examples**

    - `iloco report iloco-run`
    - `iloco report /tmp/cmp --out /tmp/cmp.html`
    - `iloco report iloco-run --times 5,10,15`
    """
    from iloco.report import NotARunFolder, write_report

    try:
        grid = [float(t) for t in times.split(",") if t.strip()]
    except ValueError:
        _fail(f"--times must be numbers separated by commas, not {times!r}")
    if not grid or any(t <= 0 for t in grid):
        _fail(f"--times must be positive numbers separated by commas, not {times!r}")
    try:
        path = write_report(run_dir, out, times=grid)
    except NotARunFolder as err:
        _fail(str(err))
    except OSError as err:
        _fail(f"cannot write the report: {err}")
    console.print(f"report: {path} ({path.stat().st_size / 1e6:.1f} MB)")


vocab_app = typer.Typer(
    help="The loop closer's vocabulary of binary words (place recognition).",
    no_args_is_help=True,
)
app.add_typer(vocab_app, name="vocab")


@vocab_app.command("train")
def vocab_train_command(
    out: Path = typer.Option(..., "--out", "-o", help="The vocabulary file to write (.npz)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the views and of the clustering."),
    branching: int | None = typer.Option(None, "--branching", help="Children per node (k)."),
    levels: int | None = typer.Option(None, "--levels", help="Depth of the tree (L)."),
    views: int | None = typer.Option(None, "--views", help="Random views per texture."),
) -> None:
    """Train a vocabulary on views of the vocabulary textures (never the test ones).

    The same seed gives the same vocabulary (the same id). The shipped one is
    `iloco vocab train --seed 0 --out iloco/loop/data/vocabulary.npz`; it takes about a
    minute.

    **Examples**

    - `iloco vocab train --seed 0 --out vocab.npz`
    - `iloco vocab train --out small.npz --branching 10 --levels 3 --views 20`
    """
    from iloco.loop.train import DEFAULT_VIEWS, train_default
    from iloco.loop.vocabulary import DEFAULT_BRANCHING, DEFAULT_LEVELS

    k = DEFAULT_BRANCHING if branching is None else branching
    L = DEFAULT_LEVELS if levels is None else levels
    n_views = DEFAULT_VIEWS if views is None else views
    if k < 2 or L < 1 or n_views < 1:
        _fail("--branching must be at least 2, --levels and --views at least 1")
    vocab, info = train_default(seed=seed, views=n_views, branching=k, levels=L)
    try:
        path = vocab.save(out)
    except OSError as err:
        _fail(f"cannot write the vocabulary: {err}")
    console.print(
        f"trained in {info['time_s']:.1f} s (ORB {info['features_s']:.1f} s, tree "
        f"{info['tree_s']:.1f} s): {info['images']} images, {info['descriptors']} descriptors, "
        f"{info['words']} words (k={k}, L={L})"
    )
    console.print(f"vocabulary {vocab.id}: {path} ({path.stat().st_size / 1e6:.2f} MB)")


@app.command("doctor")
def doctor_command(
    json_out: bool = typer.Option(False, "--json", help="Print the checks as JSON, for scripts."),
) -> None:
    """What this install has and lacks, with the command that mends each gap.

    Python, iloco and every dependency (inside the tested bounds?), the extras (viewer,
    publish, dense) and the system libraries they load, the numba and simulation caches, this
    computer's LAN addresses and whether the phone's ports are free. Exits 1 when a required
    part is missing.

    **Examples**

    - `iloco doctor`
    - `iloco doctor --json > doctor.json`
    """
    from iloco.doctor import diagnose

    result = diagnose()
    if json_out:
        typer.echo(json.dumps(result, indent=2))
    else:
        _print_doctor(result)
    if not result["ok"]:
        raise typer.Exit(code=1)


def _print_doctor(result: dict) -> None:
    from rich.markup import escape
    from rich.table import Table

    colours = {"ok": "green", "warn": "yellow", "missing": "bold red", "info": "cyan"}
    table = Table(title="iloco doctor", show_lines=False, expand=True)
    table.add_column("check", overflow="fold", ratio=1)
    table.add_column("status", no_wrap=True)
    table.add_column("detail, and the fix", overflow="fold", ratio=3)
    section = None
    for row in result["checks"]:
        if row["section"] != section:
            section = row["section"]
            table.add_section()
            table.add_row(f"[bold]{escape(section)}[/]", "", "")
        detail = escape(row["detail"])
        if row["fix"]:
            detail += f"\n[bold]fix:[/] {escape(row['fix'])}"
        status = f"[{colours[row['status']]}]{row['status']}[/]"
        table.add_row("  " + escape(row["name"]), status, detail)
    console.print(table)
    ok = result["ok"]
    console.print("all required parts are there" if ok else "[bold red]a required part is missing")


def main() -> None:
    app()


if __name__ == "__main__":
    main()
