"""``iloco report RUN_DIR``: one self-contained HTML page about a run or a comparison.

A run folder is what ``iloco run`` (and ``iloco serve`` per session) writes; a comparison
folder is what ``iloco compare`` writes (one run folder per mode). The page is readable
offline and can be mailed as one file: the figures are inline base64 PNGs (matplotlib, Agg),
the style is inline, there is no script and no external reference.

Every accuracy figure is recomputed from the trajectory files with :mod:`iloco.eval` (the
same functions as ``iloco eval``), so the page cannot disagree with the files beside it; where
``metrics.json`` or ``figure6.json`` disagree with the recomputation the page says so.
A missing piece (no reference, no timings, an unreadable file) is said on the page, never an
error; a folder that holds no run at all is a :class:`NotARunFolder`.
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from iloco import run_files
from iloco.eval import Evaluation, evaluate
from iloco.eval.align import Alignment
from iloco.eval.drift import DEFAULT_TIMES, DriftRow, DriftTable, drift_table, error_over_time
from iloco.run import up_axis
from iloco.run_files import RunFiles
from iloco.trajectory_io import read_tum
from iloco.types import Trajectory

REPORT_NAME = "report.html"
#: The files of a run folder, and what each one is (for the page's file list).
RUN_FILES = run_files.DESCRIPTIONS
_COLOURS = {"imu": "tab:orange", "vo": "tab:blue", "icp": "tab:purple", "fused": "tab:red"}


class NotARunFolder(ValueError):
    """The folder holds neither a run (``run.json``/``trajectory.tum``) nor a comparison."""


# --- reading a folder ----------------------------------------------------------------------
@dataclass
class RunFolder:
    """What one run folder holds, read leniently: what cannot be read becomes a note."""

    path: Path
    name: str
    summary: dict
    trajectory: Trajectory | None
    online: Trajectory | None
    reference: Trajectory | None
    metrics: dict | None
    timings: dict | None
    config_text: str | None
    recordings: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def mode(self) -> str:
        return str(self.summary.get("mode") or self.name)

    @property
    def metadata(self) -> dict:
        meta = self.summary.get("source_metadata")
        return meta if isinstance(meta, dict) else {}


def is_run_folder(path: Path) -> bool:
    return RunFiles(path).is_run()


def _read_json(path: Path, notes: list[str]) -> dict | None:
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        notes.append(f"{path.name} could not be read: {err}")
        return None
    if not isinstance(data, dict):
        notes.append(f"{path.name} does not hold a JSON object")
        return None
    return data


def _read_trajectory(path: Path, notes: list[str]) -> Trajectory | None:
    if not path.is_file():
        return None
    try:
        return read_tum(path)
    except (OSError, ValueError) as err:
        notes.append(f"{path.name} could not be read: {err}")
        return None


def load_run(path: str | Path, name: str | None = None) -> RunFolder:
    """Read a run folder; raise :class:`NotARunFolder` when it is not one."""
    path = Path(path)
    if not path.is_dir():
        raise NotARunFolder(f"{path} is not a folder")
    if not is_run_folder(path):
        raise NotARunFolder(
            f"{path} is not a run folder: it has neither run.json nor trajectory.tum "
            "(make one with `iloco run SOURCE --out DIR` or `iloco compare SOURCE --out DIR`)"
        )
    notes: list[str] = []
    files = RunFiles(path)
    summary = _read_json(files.summary, notes)
    if summary is None and not files.summary.exists():
        notes.append("no run.json: what ran and on what is unknown")
    config = files.config
    config_text = None
    if config.is_file():
        try:
            config_text = config.read_text()
        except OSError as err:
            notes.append(f"config.yaml could not be read: {err}")
    recordings = sorted(p for p in path.glob("*.mcap") if p.is_file())
    return RunFolder(
        path=path,
        name=name or path.name,
        summary=summary or {},
        trajectory=_read_trajectory(files.trajectory, notes),
        online=_read_trajectory(files.online, notes),
        reference=_read_trajectory(files.reference, notes),
        metrics=_read_json(files.metrics, notes),
        timings=_read_json(files.timings, notes),
        config_text=config_text,
        recordings=recordings,
        notes=notes,
    )


@dataclass
class ReportInput:
    """A run folder (one run) or a comparison folder (one run per mode)."""

    path: Path
    kind: str  # "run" or "compare"
    runs: list[RunFolder]
    compare: dict | None = None
    figure6: dict | None = None
    notes: list[str] = field(default_factory=list)


def load_folder(path: str | Path) -> ReportInput:
    """Tell a run folder from a comparison folder and read it."""
    path = Path(path)
    if not path.exists():
        raise NotARunFolder(f"{path} does not exist")
    if not path.is_dir():
        raise NotARunFolder(f"{path} is not a folder (give the folder a run wrote)")
    if is_run_folder(path):
        return ReportInput(path, "run", [load_run(path)])
    notes: list[str] = []
    compare = _read_json(path / run_files.COMPARE, notes)
    figure6 = _read_json(path / run_files.FIGURE6_JSON, notes)
    names: list[str] = []
    if compare and isinstance(compare.get("modes"), dict):
        names = [m for m in compare["modes"] if is_run_folder(path / m)]
        missing = [m for m in compare["modes"] if m not in names]
        if missing:
            notes.append(f"compare.json names {', '.join(missing)} but no run folder of theirs")
    else:
        names = sorted(p.name for p in path.iterdir() if p.is_dir() and is_run_folder(p))
    if not names and compare and isinstance(compare.get("runs"), dict):
        raise NotARunFolder(
            f"{path} is a comparison over several runs (figure6.md holds their table): "
            f"report one run's folder, e.g. {path / next(iter(compare['runs']), '')}"
        )
    if not names:
        raise NotARunFolder(
            f"{path} is not a run folder: it has no run.json or trajectory.tum, and no "
            "sub-folder that has (make one with `iloco run SOURCE --out DIR` or "
            "`iloco compare SOURCE --out DIR`)"
        )
    runs = [load_run(path / n, name=n) for n in names]
    return ReportInput(path, "compare", runs, compare, figure6, notes)


# --- the accuracy, recomputed ----------------------------------------------------------------
@dataclass
class Scored:
    """One trajectory scored against the reference: whole-trajectory and Figure-6 alignment."""

    label: str
    mode: str
    online: bool
    trajectory: Trajectory
    evaluation: Evaluation
    table: DriftTable
    drift_elapsed: np.ndarray  # s since the first matched pose
    drift_translation: np.ndarray  # m, aligned on the first seconds only
    drift_yaw_deg: np.ndarray


@dataclass
class RunScores:
    up: tuple[float, float, float]
    max_diff: float
    scored: list[Scored]  # final first, then online
    notes: list[str]


def run_up_axis(run: RunFolder) -> tuple[float, float, float]:
    """The reference's up axis: run.json's stated one, else the source's world frame."""
    up = run.summary.get("up")
    if isinstance(up, list) and len(up) == 3:
        return (float(up[0]), float(up[1]), float(up[2]))
    return up_axis(run.metadata)


def score_run(
    run: RunFolder,
    times: Sequence[float] = DEFAULT_TIMES,
    up: Sequence[float] | None = None,
) -> RunScores:
    """Evaluate the final and the online trajectory against the reference with iloco.eval."""
    up = tuple(up) if up is not None else run_up_axis(run)
    max_diff = float((run.metrics or {}).get("max_diff", 0.01))
    notes: list[str] = []
    scored: list[Scored] = []
    if run.reference is None:
        notes.append(
            "no reference trajectory (reference.tum) in this folder: no accuracy can be "
            "computed; the source had no ground truth"
        )
        return RunScores(up, max_diff, scored, notes)
    candidates = [("final", run.trajectory), ("online", run.online)]
    for kind, trajectory in candidates:
        if trajectory is None:
            continue
        label = run.mode if kind == "final" else f"{run.mode} (online)"
        try:
            ev = evaluate(run.reference, trajectory, up=up, max_diff=max_diff)
            table = drift_table(
                [(run.reference, trajectory)], times, up=up, max_diff=max_diff, names=[label]
            )
            over = error_over_time(run.reference, trajectory, table.align_seconds, up, max_diff)
        except ValueError as err:
            notes.append(f"the {kind} trajectory cannot be scored: {err}")
            continue
        scored.append(
            Scored(
                label,
                run.mode,
                kind == "online",
                trajectory,
                ev,
                table,
                over.elapsed,
                over.translation,
                over.yaw_deg,
            )
        )
    if run.trajectory is None:
        notes.append("no readable trajectory.tum: there is no final trajectory to score")
    if scored and run.metrics and "ate" in run.metrics and scored[0].label == run.mode:
        stored = run.metrics["ate"].get("rmse")
        now = scored[0].evaluation.as_dict()["ate"]["rmse"]
        if isinstance(stored, (int, float)) and not math.isclose(
            stored, now, rel_tol=1e-6, abs_tol=1e-9
        ):
            notes.append(
                f"metrics.json says ATE RMSE {stored:.4f} m, the trajectory files give "
                f"{now:.4f} m: the files changed after the run (this page uses the files)"
            )
    return RunScores(up, max_diff, scored, notes)


# --- HTML pieces -------------------------------------------------------------------------------
def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _num(value: Any, digits: int = 3, unit: str = "") -> str:
    if value is None or isinstance(value, bool):
        return "—" if value is None else str(value)
    if isinstance(value, (int, np.integer)):
        return f"{value}{unit}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        return str(value)
    if not math.isfinite(v):
        return "—"
    return f"{v:.{digits}f}{unit}"


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]], attrs: str = "") -> str:
    """An HTML table; cells are escaped text."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{_e(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table {attrs}><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _kv_table(items: Sequence[tuple[str, Any]], attrs: str = 'class="kv"') -> str:
    rows = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in items)
    return f"<table {attrs}><tbody>{rows}</tbody></table>"


def _note(text: str, cls: str = "note") -> str:
    return f'<p class="{cls}">{_e(text)}</p>'


def _flatten(value: Any, prefix: str = "") -> list[tuple[str, Any]]:
    """Nested dicts as ``a.b: value`` rows; long lists summarised."""
    if isinstance(value, dict):
        out: list[tuple[str, Any]] = []
        for k, v in value.items():
            out += _flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return out
    if isinstance(value, list) and len(value) > 8:
        nums = _numbers(value)
        if nums is not None:
            return [(prefix, f"{len(value)} values, median {np.median(nums):.3g}")]
        return [(prefix, f"{len(value)} items")]
    if isinstance(value, float):
        return [(prefix, f"{value:.6g}")]
    return [(prefix, value)]


def _numbers(value: Any) -> np.ndarray | None:
    if not isinstance(value, list) or not value:
        return None
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return None
    return np.asarray(value, dtype=float)


def figure6_html(table: DriftTable, label: str) -> str:
    """The Figure-6 table of one mode (``class="figure6"``, ``data-mode`` = its label)."""
    rows = []
    for r in table.rows:
        trans, yaw = r.cells()
        rows.append((f"{r.time:g}", r.runs, trans, yaw))
    return _table(
        ["time (s)", "runs", "translation error (m)", "yaw error (deg)"],
        rows,
        attrs=f'class="figure6" data-mode="{_e(label)}"',
    )


# --- figures -------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _subplots(*args, left: float = 0.85, hspace: float = 0.45, wspace: float = 0.3, **kwargs):
    """``plt.subplots`` with fixed margins in inches (``left``): a layout engine's extra
    drawing pass costs more than drawing the figure."""
    fig, axes = _plt().subplots(*args, **kwargs)
    width, height = fig.get_size_inches()
    fig.subplots_adjust(
        left=left / width,
        right=1 - 0.2 / width,
        bottom=0.55 / height,
        top=1 - 0.35 / height,
        hspace=hspace,
        wspace=wspace,
    )
    return fig, axes


def _img(fig, alt: str) -> str:
    """The figure as an inline PNG ``<img>`` (closes the figure)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    _plt().close(fig)
    data = base64.b64encode(buf.getvalue()).decode("ascii")
    return f'<img alt="{_e(alt)}" src="data:image/png;base64,{data}">'


def _style(s: Scored, k: int) -> tuple[str, str]:
    """Colour and line style: the mode's colour for the final trajectory, cyan dashes online."""
    if s.online:
        return "tab:cyan", "--"
    return _COLOURS.get(s.mode, f"C{k}"), "-"


def _axes_names(up: Sequence[float]) -> tuple[int, int]:
    from iloco.eval.plot import _top_view_axes

    return _top_view_axes(up)


def top_view_figure(reference: Trajectory, items: Sequence[Scored], up: Sequence[float]) -> str:
    """The paper's Figure 7: trajectories from above (the plane normal to up), SE(3)-aligned."""
    a, b = _axes_names(up)
    names = "xyz"
    fig, ax = _subplots(figsize=(7, 6))
    ax.plot(reference.positions[:, a], reference.positions[:, b], "k--", lw=1.3, label="reference")
    ax.plot(reference.positions[0, a], reference.positions[0, b], "go", label="start")
    for k, s in enumerate(items):
        p = s.evaluation.aligned.positions
        rmse = s.evaluation.as_dict()["ate"]["rmse"]
        colour, style = _style(s, k)
        ax.plot(
            p[:, a], p[:, b], style, color=colour, lw=1.1, label=f"{s.label} (ATE {rmse:.3f} m)"
        )
    ax.set_xlabel(f"{names[a]} (m)")
    ax.set_ylabel(f"{names[b]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title("top view, SE(3)-aligned on the whole trajectory")
    return _img(fig, "top view of the trajectories against the reference")


def error_figure(items: Sequence[Scored], t0: float) -> str:
    """ATE per pose (whole-trajectory alignment) and the drift (aligned on the first 2 s)."""
    fig, (ax1, ax2, ax3) = _subplots(3, 1, figsize=(10, 8), sharex=True)
    for k, s in enumerate(items):
        ev = s.evaluation
        colour, style = _style(s, k)
        t = ev.reference.timestamps - t0
        ax1.plot(t, ev.ate_translation, style, color=colour, lw=1.0, label=s.label)
        ax2.plot(t, ev.ate_rotation_deg, style, color=colour, lw=1.0, label=s.label)
        start = float(ev.reference.timestamps[0]) - t0
        ax3.plot(
            s.drift_elapsed + start, s.drift_translation, style, color=colour, lw=1.0, label=s.label
        )
    ax1.set_ylabel("ATE translation (m)")
    ax1.set_title("absolute error per pose (SE(3)-aligned on the whole trajectory)")
    ax2.set_ylabel("ATE rotation (deg)")
    align = items[0].table.align_seconds
    ax3.set_ylabel("drift (m)")
    ax3.set_title(f"translation error, aligned on the first {align:g} s only (Figure 6's)")
    ax3.set_xlabel("time since the start of the run (s)")
    for ax in (ax1, ax2, ax3):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize=8)
    return _img(fig, "error over time")


def rpe_figure(items: Sequence[Scored], t0: float) -> str:
    """RPE per pair over time (pair start) and its histogram."""
    fig, (ax1, ax2) = _subplots(1, 2, figsize=(11, 3.6), gridspec_kw={"width_ratios": [2, 1]})
    for k, s in enumerate(items):
        rpe = s.evaluation.rpe
        if len(rpe.pairs) == 0:
            continue
        colour, _ = _style(s, k)
        t = s.evaluation.reference.timestamps[rpe.pairs[:, 0]] - t0
        order = np.argsort(t, kind="stable")
        ax1.plot(t[order], rpe.translation[order], ".", ms=2, color=colour, label=s.label)
        ax2.hist(rpe.translation, bins=30, color=colour, alpha=0.5, label=s.label)
    rpe = items[0].evaluation.rpe
    step = f"{rpe.delta:g} {'frame' if rpe.unit == 'frames' else rpe.unit}"
    ax1.set_xlabel("pair start (s)")
    ax1.set_ylabel(f"RPE translation per {step} (m)")
    ax2.set_xlabel(f"RPE translation per {step} (m)")
    ax2.set_ylabel("pairs")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    return _img(fig, "relative pose error")


def _per_frame_stages(timings: dict) -> dict[str, np.ndarray]:
    frames = timings.get("per_frame")
    stages: dict[str, list[float]] = {}
    if isinstance(frames, list):
        for rec in frames:
            if not isinstance(rec, dict):
                continue
            for k, v in rec.items():
                if k.endswith("_ms") and isinstance(v, (int, float)):
                    stages.setdefault(k, []).append(float(v))
    return {k: np.asarray(v) for k, v in stages.items()}


def timing_figures(timings: dict, t0: float) -> str:
    """A histogram per stage, and each frame's total over time (is it flat?)."""
    stages = _per_frame_stages(timings)
    if not stages:
        return ""
    names = list(stages)
    cols = min(3, len(names))
    rows = math.ceil(len(names) / cols)
    fig, axes = _subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), squeeze=False, hspace=0.7)
    for ax, name in zip(axes.ravel(), names, strict=False):
        v = stages[name]
        # A few slow frames (the first, a fusion start) would squash the rest to one bar.
        top = float(np.percentile(v, 99)) if len(v) >= 20 else float(v.max())
        over = int(np.sum(v > top))
        ax.hist(v[v <= top], bins=min(40, max(5, len(v) // 3)), color="tab:blue", alpha=0.8)
        ax.axvline(float(np.median(v)), color="k", lw=1, ls="--")
        title = f"{name[:-3]}: median {np.median(v):.1f} ms"
        if over:
            title += f"; {over} over {top:.0f} ms not shown, max {v.max():.0f}"
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("ms")
        ax.grid(True, alpha=0.3)
    for ax in axes.ravel()[len(names) :]:
        ax.set_visible(False)
    parts = [_img(fig, "timing histograms per stage")]
    frames = [r for r in timings.get("per_frame", []) if isinstance(r, dict) and "t" in r]
    key = "total_ms" if "total_ms" in stages else names[0]
    pts = [(float(r["t"]), float(r[key])) for r in frames if isinstance(r.get(key), (int, float))]
    if pts:
        t, v = np.asarray(pts).T
        fig, ax = _subplots(figsize=(10, 2.6))
        ax.plot(t - t0, v, ".", ms=2, color="tab:blue")
        if v.max() > 10 * max(float(np.median(v)), 1e-3):
            ax.set_yscale("log")
        ax.set_xlabel("time since the start of the run (s)")
        ax.set_ylabel(f"{key[:-3]} (ms)")
        ax.grid(True, alpha=0.3)
        ax.set_title(f"{key[:-3]} per frame over time")
        parts.append(_img(fig, "time per frame over time"))
    return "".join(parts)


def _loops(run: RunFolder) -> tuple[int, list[dict]]:
    """Loop closures: their count and whatever records run.json holds about them."""
    fused = run.summary.get("fused") if isinstance(run.summary.get("fused"), dict) else {}
    records: list[dict] = []
    for holder in (run.summary, fused):
        value = holder.get("loops")
        if isinstance(value, list):
            records += [r for r in value if isinstance(r, dict)]
        elif isinstance(value, dict) and isinstance(value.get("events"), list):
            records += [r for r in value["events"] if isinstance(r, dict)]
    count = fused.get("pose_graph_loops")
    count = int(count) if isinstance(count, (int, float)) else 0
    return max(count, len(records)), records


def _loop_time(record: dict) -> float | None:
    for key in ("t", "time", "t_query", "t_j", "stamp"):
        value = record.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    return None


def _frame_states(timings: dict | None) -> list[tuple[float, str]]:
    """Per-frame tracking states, where the per-frame record carries them."""
    out = []
    for rec in (timings or {}).get("per_frame", []) or []:
        if isinstance(rec, dict) and isinstance(rec.get("t"), (int, float)):
            state = rec.get("state", rec.get("tracking_state", rec.get("front_end_state")))
            if isinstance(state, str):
                out.append((float(rec["t"]), state))
    return out


def _gap_limit(times: np.ndarray) -> float:
    """A pause longer than this (3 x the median spacing, at least 0.2 s) is a gap."""
    return max(3.0 * float(np.median(np.diff(times))), 0.2) if len(times) > 2 else np.inf


def _gaps(times: np.ndarray) -> list[tuple[float, float]]:
    """Stretches with no pose, longer than :func:`_gap_limit`."""
    if len(times) < 3:
        return []
    dt = np.diff(times)
    return [(float(times[i]), float(times[i + 1])) for i in np.flatnonzero(dt > _gap_limit(times))]


def _spans(times: np.ndarray, limit: float) -> list[tuple[float, float]]:
    """``(start, length)`` of the stretches where ``times`` come no more than ``limit`` apart."""
    if len(times) == 0:
        return []
    times = np.sort(times)
    cuts = np.flatnonzero(np.diff(times) > limit)
    starts = np.r_[0, cuts + 1]
    ends = np.r_[cuts, len(times) - 1]
    return [
        (float(times[i]), max(float(times[j] - times[i]), 1e-3))
        for i, j in zip(starts, ends, strict=True)
    ]


def tracking_figure(run: RunFolder, t0: float) -> str:
    """Poses, tracking states, losses and loop closures on one time axis."""
    spans: list[tuple[str, np.ndarray, str]] = []
    if run.trajectory is not None:
        spans.append(("final poses", run.trajectory.timestamps, "tab:green"))
    if run.online is not None:
        spans.append(("online poses", run.online.timestamps, "tab:olive"))
    states = _frame_states(run.timings)
    for state in sorted({s for _, s in states}):
        times = np.array([t for t, s in states if s == state])
        spans.append((f"state: {state}", times, "tab:gray"))
    lost = [float(t) for t in run.summary.get("lost_at", []) or [] if isinstance(t, (int, float))]
    _, loops = _loops(run)
    events = [
        ("lost", lost, "tab:red"),
        ("loop closure", [t for t in map(_loop_time, loops) if t is not None], "k"),
    ]
    names = [n for n, _, _ in spans] + [n for n, _, _ in events]
    fig, ax = _subplots(figsize=(10, 1.2 + 0.4 * len(names)), left=1.5)
    frames = run.trajectory.timestamps if run.trajectory is not None else np.zeros(0)
    limit = _gap_limit(frames) if len(frames) > 2 else 0.2
    for k, (_, times, colour) in enumerate(spans):
        bars = [(a - t0, w) for a, w in _spans(np.asarray(times), limit)]
        ax.broken_barh(bars, (k - 0.35, 0.7), color=colour)
    for k, (_, times, colour) in enumerate(events, start=len(spans)):
        if times:
            ax.vlines(np.asarray(times) - t0, k - 0.35, k + 0.35, color=colour, lw=0.8)
    for a, b in _gaps(frames):
        ax.axvspan(a - t0, b - t0, color="tab:red", alpha=0.15)
    ax.set_yticks(range(len(names)), names)
    ax.set_ylim(-0.6, len(names) - 0.4)
    ax.invert_yaxis()
    ax.set_xlabel("time since the start of the run (s)")
    ax.grid(True, axis="x", alpha=0.3)
    ax.set_title(f"tracking over time (red band: no final pose for over {limit:.2g} s)")
    return _img(fig, "tracking over time")


def compare_figure(scores: dict[str, RunScores]) -> str:
    """Every mode's final trajectory from above, and its translation error over time."""
    finals = [s.scored[0] for s in scores.values() if s.scored and not s.scored[0].online]
    if not finals:
        return ""
    reference = max((s.evaluation.reference for s in finals), key=len)
    up = next(iter(scores.values())).up
    t0 = min(float(s.evaluation.reference.timestamps[0]) for s in finals)
    return top_view_figure(reference, finals, up) + error_figure(finals, t0)


# --- sections ----------------------------------------------------------------------------------
def _t0(run: RunFolder) -> float:
    starts = [
        float(tr.timestamps[0])
        for tr in (run.reference, run.trajectory, run.online)
        if tr is not None and len(tr)
    ]
    return min(starts) if starts else 0.0


def _clock(run: RunFolder) -> str:
    fused = run.summary.get("fused")
    timing = run.metadata.get("timing", run.metadata.get("protocol"))
    if isinstance(fused, dict) and fused.get("time_offset_applied_s") is not None:
        return (
            "capture time on the IMU clock (camera–IMU offset "
            f"{1e3 * float(fused['time_offset_applied_s']):.1f} ms applied)"
        )
    if timing:
        return f"the source's stamps (timing: {timing}); no camera–IMU offset applied by this mode"
    return "the source's stamps; no camera–IMU offset applied by this mode"


def header_section(run: RunFolder, scores: RunScores) -> str:
    s = run.summary
    events = s.get("events") if isinstance(s.get("events"), dict) else {}
    per_event = s.get("per_event_ms") if isinstance(s.get("per_event_ms"), dict) else {}
    traj = run.trajectory
    items: list[tuple[str, Any]] = [
        ("folder", str(run.path)),
        ("source", s.get("source", "not stated (run.json missing or unreadable)")),
        ("mode", run.mode),
        (
            "duration",
            f"{traj.duration:.2f} s of poses, {traj.timestamps[0]:.3f} – "
            f"{traj.timestamps[-1]:.3f} s"
            if traj is not None and len(traj)
            else "no poses",
        ),
        ("frames", events.get("frames", "—")),
        ("IMU samples", events.get("imu", "—")),
        ("estimates", s.get("estimates", len(traj) if traj is not None else "—")),
        ("world frame (estimate)", s.get("world_frame", "not stated in run.json")),
        ("world frame (source)", run.metadata.get("world_frame", "not stated")),
        ("up axis (top view, yaw)", f"({', '.join(f'{u:g}' for u in scores.up)})"),
        ("clock", _clock(run)),
        ("wall time", _num(s.get("wall_s"), 2, " s")),
        ("real-time factor", _num(s.get("real_time_factor"), 2, "x")),
        (
            "time per event (median / p90)",
            f"{_num(per_event.get('median'), 1)} / {_num(per_event.get('p90'), 1)} ms",
        ),
    ]
    for rec in run.recordings:
        items.append(
            ("recording", f"{rec.relative_to(run.path)} ({rec.stat().st_size / 1e6:.1f} MB)")
        )
    parts = [_kv_table(items)]
    files = [
        (name, "present" if (run.path / name).is_file() else "missing", what)
        for name, what in RUN_FILES.items()
    ]
    parts.append("<details><summary>files of the run folder</summary>")
    parts.append(_table(["file", "", "what"], files) + "</details>")
    if run.config_text is not None:
        parts.append(
            f"<details><summary>configuration (config.yaml)</summary><pre>{_e(run.config_text)}"
            "</pre></details>"
        )
    else:
        parts.append(_note(f"no config.yaml: the {run.mode} mode runs with fixed settings"))
    if run.metadata:
        meta = json.dumps(run.metadata, indent=1, default=str)
        parts.append(f"<details><summary>source metadata</summary><pre>{_e(meta)}</pre></details>")
    return "".join(parts)


def _past_the_end(s: Scored) -> str:
    """Say so when the run is too short for a row of the Figure-6 table."""
    empty = [r.time for r in s.table.rows if r.runs == 0]
    if not empty:
        return ""
    span = float(s.drift_elapsed[-1]) if len(s.drift_elapsed) else 0.0
    return _note(
        f"the matched poses span {span:.1f} s: the rows at {', '.join(f'{t:g}' for t in empty)} s "
        "are past the end of the run (left empty, not extrapolated)"
    )


def accuracy_section(run: RunFolder, scores: RunScores, level: int) -> str:
    h = f"h{level}"
    parts = [_note(n, "warn") for n in scores.notes]
    if not scores.scored:
        if run.reference is not None and not scores.notes:
            parts.append(_note("nothing could be scored against the reference", "warn"))
        return "".join(parts)
    rows = []
    for s in scores.scored:
        d = s.evaluation.as_dict()
        rpe = d["rpe"]
        rows.append(
            (
                s.label,
                d["matched"],
                _num(d["duration"], 1),
                _num(d["path_length"], 2),
                _num(d["ate"]["rmse"], 4),
                _num(d["ate"]["max"], 4),
                _num(d["ate_rotation_deg"]["rmse"], 3),
                f"{rpe['delta']:g} {rpe['delta_unit']}",
                _num(rpe["translation"]["rmse"], 4),
                _num(rpe["rotation_deg"]["rmse"], 3),
                _num(rpe["drift_percent"], 2) if rpe["delta_unit"] == "m" else "—",
            )
        )
    parts.append(
        _table(
            [
                "trajectory",
                "matched",
                "s",
                "path (m)",
                "ATE RMSE (m)",
                "ATE max (m)",
                "ATE rot RMSE (deg)",
                "RPE step",
                "RPE RMSE (m)",
                "RPE rot RMSE (deg)",
                "drift (%)",
            ],
            rows,
            attrs='class="ate"',
        )
    )
    parts.append(
        _note(
            f"SE(3)-aligned on the whole trajectory, poses paired within {scores.max_diff:g} s; "
            "RPE pairs chosen on the reference (1 m steps, or 1 frame when the path is shorter)."
        )
    )
    align = scores.scored[0].table.align_seconds
    parts.append(
        f"<{h}>Figure 6: error at fixed times</{h}>"
        + _note(
            f"Each trajectory SE(3)-aligned to the reference on its first {align:g} s only, so "
            "that drift shows; mean ± SD over runs (one run here, SD 0); rows past the end of "
            "the run are empty."
        )
    )
    for s in scores.scored:
        parts.append(f"<p><b>{_e(s.label)}</b></p>" + figure6_html(s.table, s.label))
    parts.append(_past_the_end(scores.scored[0]))
    t0 = _t0(run)
    parts.append(f"<{h}>Trajectory from above (Figure 7)</{h}>")
    if run.online is None:
        parts.append(_note("no trajectory_online.tum: the final trajectory is the only one"))
    parts.append(top_view_figure(run.reference, scores.scored, scores.up))
    parts.append(f"<{h}>Error over time</{h}>" + error_figure(scores.scored, t0))
    parts.append(f"<{h}>Relative pose error</{h}>" + rpe_figure(scores.scored, t0))
    return "".join(parts)


def timing_section(run: RunFolder) -> str:
    if run.timings is None:
        per = run.summary.get("per_event_ms") or {}
        text = f"no timings.json: the {run.mode} mode does not record per-stage times" + (
            f"; run.json says {_num(per.get('median'), 1)} ms median, "
            f"{_num(per.get('p90'), 1)} ms p90 per event"
            if isinstance(per, dict) and per.get("median") is not None
            else ""
        )
        return _note(text)
    stages = run.timings.get("stages_ms")
    parts = []
    if isinstance(stages, dict) and stages:
        rows = [
            (
                name,
                st.get("count", "—"),
                _num(st.get("mean"), 1),
                _num(st.get("median"), 1),
                _num(st.get("p90"), 1),
                _num(st.get("max"), 1),
            )
            for name, st in stages.items()
            if isinstance(st, dict)
        ]
        parts.append(_table(["stage", "frames", "mean (ms)", "median", "p90", "max"], rows))
    figures = timing_figures(run.timings, _t0(run))
    parts.append(figures or _note("timings.json has no per-frame record to plot"))
    return "".join(parts)


def tracking_section(run: RunFolder) -> str:
    s = run.summary
    states = s.get("tracking_states") if isinstance(s.get("tracking_states"), dict) else {}
    parts = []
    if states:
        total = sum(v for v in states.values() if isinstance(v, (int, float))) or 1
        rows = [(k, v, f"{100 * v / total:.1f} %") for k, v in states.items()]
        parts.append(_table(["state", "estimates", "share"], rows))
    else:
        parts.append(_note("run.json states no tracking states"))
    lost = s.get("lost_at") or []
    t0 = _t0(run)
    if lost:
        shown = ", ".join(f"{float(t) - t0:.2f}" for t in lost[:20])
        more = f" (and {len(lost) - 20} more)" if len(lost) > 20 else ""
        parts.append(_note(f"lost {len(lost)} times, at {shown} s{more} after the start"))
    else:
        parts.append(_note("tracking was never lost"))
    if run.trajectory is not None or run.online is not None:
        parts.append(tracking_figure(run, t0))
    return "".join(parts)


#: run.json keys of a live session (``iloco serve``): what each holds.
LIVE_KEYS: dict[str, str] = {
    "live": "live session: arrivals, drops (back-pressure), recording",
    "drops": "drops",
    "latency_ms": "latency, packet arrival to pose (ms)",
    "latency": "latency",
}


def live_section(run: RunFolder) -> str:
    """Drops and latency of a live session (``iloco serve``), where run.json holds them."""
    parts = []
    for key, title in LIVE_KEYS.items():
        value = run.summary.get(key)
        if value is None:
            continue
        parts.append(f"<p><b>{_e(title)}</b></p>")
        parts.append(
            _stats_table(value)
            or _kv_table(_flatten(value) if isinstance(value, dict) else [(key, value)])
        )
        series = _series(value)
        if series:
            parts.append(_histograms(series, title))
    if not parts:
        return _note("not a live session: run.json records no drops and no latency")
    return "".join(parts)


def _stats_table(value: Any) -> str:
    """``{name: {stat: number}}`` (e.g. latency percentiles per stream) as one table."""
    if not isinstance(value, dict) or not value:
        return ""
    if not all(isinstance(v, dict) and v for v in value.values()):
        return ""
    cols = list(dict.fromkeys(k for v in value.values() for k in v))
    flat = [x for v in value.values() for x in v.values()]
    if not all(isinstance(x, (int, float)) or x is None for x in flat):
        return ""
    rows = [
        [name] + [_num(v.get(c), 1) if isinstance(v.get(c), float) else v.get(c, "—") for c in cols]
        for name, v in value.items()
    ]
    return _table([""] + cols, rows)


def _series(value: Any, prefix: str = "") -> dict[str, np.ndarray]:
    """Numeric lists (e.g. latency samples) inside a JSON value."""
    out: dict[str, np.ndarray] = {}
    if isinstance(value, dict):
        for k, v in value.items():
            out.update(_series(v, f"{prefix}.{k}" if prefix else str(k)))
    else:
        nums = _numbers(value)
        if nums is not None and len(nums) > 8:
            out[prefix] = nums
    return out


def _histograms(series: dict[str, np.ndarray], title: str) -> str:
    names = list(series)[:6]
    fig, axes = _subplots(1, len(names), figsize=(4 * len(names), 2.8), squeeze=False)
    for ax, name in zip(axes.ravel(), names, strict=False):
        v = series[name]
        ax.hist(v, bins=40, color="tab:purple", alpha=0.8)
        ax.set_title(f"{name}: p50 {np.median(v):.3g}, p95 {np.percentile(v, 95):.3g}", fontsize=9)
        ax.grid(True, alpha=0.3)
    return _img(fig, f"{title} histograms")


def loop_section(run: RunFolder) -> str:
    count, records = _loops(run)
    if count == 0:
        return _note("no loop closure yet")
    t0 = _t0(run)
    parts = [_note(f"{count} loop closure(s) in the pose graph")]
    if records:
        keys = list(dict.fromkeys(k for r in records for k in r))[:8]
        rows = []
        for r in records:
            row = []
            for k in keys:
                v = r.get(k)
                row.append(_num(v, 3) if isinstance(v, float) else ("" if v is None else v))
            rows.append(row)
        times = [t for t in map(_loop_time, records) if t is not None]
        if times:
            parts.append(
                _note("at " + ", ".join(f"{t - t0:.2f}" for t in times) + " s after the start")
            )
        parts.append(_table(keys, rows))
    else:
        parts.append(_note("run.json records their count only, not when they happened"))
    return "".join(parts)


def offset_section(run: RunFolder) -> str:
    fused = run.summary.get("fused")
    stated = run.metadata.get("camera_imu_offset_s")
    if not isinstance(fused, dict):
        text = f"the {run.mode} mode estimates no camera–IMU time offset"
        if isinstance(stated, (int, float)):
            text += f" (the source states {1e3 * stated:.1f} ms)"
        return _note(text)
    rows = []
    for label, key in (
        ("at start", "time_offset"),
        ("refined (whole session)", "time_offset_refined"),
    ):
        est = fused.get(key)
        if isinstance(est, dict):
            rows.append(
                (
                    label,
                    _num(1e3 * est["offset_s"], 2)
                    if isinstance(est.get("offset_s"), (int, float))
                    else "—",
                    _num(est.get("score"), 3),
                    est.get("pairs", "—"),
                    "yes" if est.get("ok") else "no",
                    est.get("reason") or "",
                )
            )
        else:
            rows.append((label, "—", "—", "—", "—", "not estimated"))
    applied = fused.get("time_offset_applied_s")
    rows.append(("applied", _num(None if applied is None else 1e3 * applied, 2), "", "", "", ""))
    if isinstance(stated, (int, float)):
        rows.append(("stated by the source", _num(1e3 * stated, 2), "", "", "", "metadata"))
    return _table(["offset", "ms", "score", "pairs", "ok", "note"], rows, attrs='class="offset"')


def mesh_in_reference_frame(run: RunFolder, mesh):
    """The mesh moved by the run's own alignment to its reference, and the up there (the
    world's own up where there is no reference: z for gravity-aligned worlds, the first
    camera's -y otherwise)."""
    alignment = (run.metrics or {}).get("alignment")
    if isinstance(alignment, dict) and "rotation" in alignment:
        return mesh.transformed(Alignment.from_dict(alignment).matrix), run_up_axis(run)
    world = str(
        run.summary.get("world_frame") or (run.summary.get("fused") or {}).get("world_frame")
    )
    return mesh, (0.0, 0.0, 1.0) if "z-up" in world or "gravity" in world else (0.0, -1.0, 0.0)


def _extent_text(mesh, up) -> str:
    """The mesh's size across, along and up (:meth:`iloco.mapping.tsdf.Mesh.box_size`)."""
    a, b, h = mesh.box_size(up)
    return f"{a:.2f} × {b:.2f} m, {h:.2f} m high"


def dense_section(run: RunFolder) -> str:
    """The dense map: its size, cost and agreement with the depth (and with the truth, on the
    simulator), and pictures of it from above and in perspective."""
    dense = run.summary.get("dense")
    if not isinstance(dense, dict):
        return _note("no dense map (iloco run --mesh makes one)")
    if dense.get("mesh") is None:
        return _note(f"no dense map: {dense.get('why', 'not made')}")
    agree = dense.get("depth_agreement") or {}
    items: list[tuple[str, Any]] = [
        ("voxel", _num(100 * dense["voxel_m"], 1, " cm")),
        ("keyframes fused", dense.get("fused")),
        ("triangles", f"{dense.get('triangles', 0):,}"),
        ("extent", " × ".join(f"{v:.2f}" for v in dense.get("extent_m", [])) + " m"),
        ("area", _num(dense.get("area_m2"), 1, " m²")),
        ("memory (voxel blocks)", _num(dense.get("memory_bytes", 0) / 1e6, 1, " MB")),
        ("integration per keyframe (median)", _num(dense.get("integrate_ms_median"), 1, " ms")),
        ("extraction", _num(dense.get("extract_s"), 2, " s")),
        ("agreement with the depth (median |rendered − measured|)", _num(
            None if agree.get("median_m") is None else 100 * agree["median_m"], 2, " cm")),
    ]  # fmt: skip
    for key, label in (("truth", ""), ("truth_without_following", " (not following the loops)")):
        truth = dense.get(key) or {}
        acc, comp = truth.get("accuracy"), truth.get("completeness")
        if isinstance(acc, dict) and isinstance(comp, dict):
            items.append((f"distance from the true surfaces, median{label}",
                          _num(100 * acc["median_m"], 2, " cm")))  # fmt: skip
            items.append((f"true surface within 3 cm{label}",
                          _num(100 * comp["fraction"], 1, " %")))  # fmt: skip
    parts = [_kv_table(items)]
    path = run.path / run_files.MESH
    if path.is_file():
        try:
            from iloco.mapping.export import read_mesh
            from iloco.mapping.render import png_bytes, render

            mesh, up = mesh_in_reference_frame(run, read_mesh(path))
            parts.append(_note(f"the room's extent: {_extent_text(mesh, up)}"))
            for view, alt in (("top", "the mesh from above"), ("perspective", "the mesh")):
                data = base64.b64encode(png_bytes(render(mesh, view, up))).decode("ascii")
                parts.append(f'<img alt="{alt}" src="data:image/png;base64,{data}">')
        except ImportError as err:  # MissingPart: the dense extra is not installed here
            parts.append(_note(f"no pictures of the mesh: {err}"))
    return "".join(parts)


def run_sections(run: RunFolder, scores: RunScores, level: int = 2) -> str:
    """Every section of one run, headed at ``level``."""
    h = f"h{level}"
    sub = level + 1
    parts = [_note(n, "warn") for n in run.notes]
    parts.append(f"<{h}>Run</{h}>" + header_section(run, scores))
    parts.append(f"<{h}>Accuracy</{h}>" + accuracy_section(run, scores, sub))
    parts.append(f"<{h}>Tracking</{h}>" + tracking_section(run))
    parts.append(f"<{h}>Loop closures</{h}>" + loop_section(run))
    if "dense" in run.summary:
        parts.append(f"<{h}>Dense map</{h}>" + dense_section(run))
    parts.append(f"<{h}>Camera–IMU time offset</{h}>" + offset_section(run))
    parts.append(f"<{h}>Timing</{h}>" + timing_section(run))
    parts.append(f"<{h}>Drops and latency</{h}>" + live_section(run))
    return "".join(parts)


_STYLE = """
body{font-family:system-ui,sans-serif;max-width:1100px;margin:1em auto;padding:0 1em;color:#222}
h1{font-size:1.5em}h2{border-bottom:1px solid #ccc;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.5em 0;font-size:.9em}
th,td{border:1px solid #ddd;padding:.2em .6em;text-align:right}
th{background:#f4f4f4}table.kv th,table.kv td{text-align:left}
td:first-child{text-align:left}img{max-width:100%;display:block;margin:.5em 0}
pre{background:#f7f7f7;padding:.6em;overflow:auto;font-size:.85em}
.note{color:#444}.warn{color:#a40;font-weight:600}section.mode{margin-top:2.5em}
"""


def _page(title: str, body: str) -> str:
    from iloco import __version__

    stamp = _dt.datetime.now().isoformat(timespec="seconds")
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head><body>"
        f"<h1>{_e(title)}</h1>"
        f'<p class="note">iloco {_e(__version__)}, written {_e(stamp)}; every figure is '
        "recomputed from the trajectory files with iloco.eval.</p>"
        f"{body}</body></html>\n"
    )


def render_report(folder: ReportInput, times: Sequence[float] = DEFAULT_TIMES) -> str:
    """The whole page as a string."""
    if folder.kind == "run":
        run = folder.runs[0]
        scores = score_run(run, times)
        return _page(
            f"iloco report: {run.mode} on {run.summary.get('source', run.path.name)}",
            run_sections(run, scores),
        )
    compare = folder.compare or {}
    fallback = compare.get("up") if isinstance(compare.get("up"), list) else None
    scores = {
        r.name: score_run(r, times, up=None if r.metadata or fallback is None else fallback)
        for r in folder.runs
    }
    source = compare.get("source") or folder.runs[0].summary.get("source", folder.path.name)
    parts = [_note(n, "warn") for n in folder.notes]
    parts.append("<h2>Comparison</h2>")
    parts.append(
        _kv_table(
            [
                ("folder", str(folder.path)),
                ("source", source),
                ("modes", ", ".join(r.name for r in folder.runs)),
                ("up axis", f"({', '.join(f'{u:g}' for u in next(iter(scores.values())).up)})"),
            ]
        )
    )
    rows = []
    for r in folder.runs:
        sc = scores[r.name]
        if sc.scored and sc.scored[0].label == r.mode:
            d = sc.scored[0].evaluation.as_dict()
            ate, rot = _num(d["ate"]["rmse"], 4), _num(d["ate_rotation_deg"]["rmse"], 3)
        else:
            ate = rot = "—"
        states = r.summary.get("tracking_states") or {}
        rows.append(
            (
                r.name,
                ate,
                rot,
                r.summary.get("estimates", "—"),
                ", ".join(f"{k} {v}" for k, v in states.items())
                if isinstance(states, dict)
                else "—",
                _num(r.summary.get("real_time_factor"), 2, "x"),
            )
        )
    parts.append(
        _table(
            ["mode", "ATE RMSE (m)", "ATE rot RMSE (deg)", "estimates", "tracking", "real time"],
            rows,
            attrs='class="ate"',
        )
    )
    parts.append("<h2>Figure 6: error at fixed times, every mode</h2>")
    parts.append(
        _note(
            "Each mode's final trajectory SE(3)-aligned to the reference on its first 2 s only; "
            "mean ± SD over runs (one run per mode, SD 0); rows past the end are empty."
        )
    )
    past = ""
    for name, sc in scores.items():
        finals = [s for s in sc.scored if not s.online]
        if finals:
            parts.append(f"<p><b>{_e(name)}</b></p>" + figure6_html(finals[0].table, name))
            past = past or _past_the_end(finals[0])
        else:
            parts.append(_note(f"{name}: " + "; ".join(sc.notes or ["nothing scored"]), "warn"))
    parts.append(past)
    parts.append(_figure6_side_by_side(scores))
    parts += _figure6_agreement(folder.figure6, scores, times)
    parts.append("<h2>Every mode from above (Figure 7) and its error over time</h2>")
    parts.append(compare_figure(scores) or _note("no mode could be scored", "warn"))
    for r in folder.runs:
        parts.append(
            f'<section class="mode"><h2>Mode {_e(r.name)}</h2>'
            + run_sections(r, scores[r.name], level=3)
            + "</section>"
        )
    return _page(f"iloco report: comparison on {source}", "".join(parts))


def _figure6_side_by_side(scores: dict[str, RunScores]) -> str:
    """The paper's layout: one row per time, the modes side by side."""
    tables = {
        name: finals[0].table
        for name, sc in scores.items()
        if (finals := [s for s in sc.scored if not s.online])
    }
    if len(tables) < 2:
        return ""
    first = next(iter(tables.values()))
    headers = ["time (s)"] + [f"{n} {q}" for n in tables for q in ("(m)", "(deg)")]
    rows = []
    for k, row in enumerate(first.rows):
        cells: list[str] = [f"{row.time:g}"]
        for table in tables.values():
            cells += list(table.rows[k].cells())
        rows.append(cells)
    return "<p><b>side by side</b></p>" + _table(headers, rows, attrs='class="figure6-all"')


def _figure6_agreement(
    figure6: dict | None, scores: dict[str, RunScores], times: Sequence[float]
) -> list[str]:
    """Say whether compare's figure6.json agrees with the tables recomputed here."""
    if not figure6 or not isinstance(figure6.get("modes"), dict):
        return [_note("no figure6.json beside the runs")]
    if [float(t) for t in figure6.get("times", [])] != [float(t) for t in times]:
        return [_note("figure6.json holds other times than this page's")]
    differ = []
    for name, sc in scores.items():
        stored = figure6["modes"].get(name)
        if not sc.scored or not isinstance(stored, dict):
            continue
        for row, old in zip(sc.scored[0].table.rows, stored.get("rows", []), strict=False):
            if row.cells() != DriftRow(**old).cells():
                differ.append(f"{name} at {row.time:g} s")
    if differ:
        return [_note("figure6.json differs from the files: " + ", ".join(differ), "warn")]
    return [_note("figure6.json agrees with the tables above")]


def write_report(
    run_dir: str | Path,
    out: str | Path | None = None,
    times: Sequence[float] = DEFAULT_TIMES,
) -> Path:
    """Write the report of ``run_dir`` (``RUN_DIR/report.html`` by default); return its path."""
    folder = load_folder(run_dir)
    path = Path(out) if out is not None else folder.path / REPORT_NAME
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(render_report(folder, times), encoding="utf-8")
    return path
