"""``iloco compare``: several modes (imu, vo, fused) over one source, side by side.

Each mode runs with :func:`iloco.run.run_source` into ``DIR/<mode>/`` (every file of
``iloco run``). Then, in ``DIR``:

- ``figure6.md`` and ``figure6.json``: the iLoco paper's Figure-6 table per mode, the error
  at 10, 20, ..., 60 s after an SE(3) alignment on the first 2 s (one run per mode, so
  runs=1 and SD 0 at times within the session, empty rows past its end);
- ``compare.json``: per mode, ATE RMSE, RPE drift % and the tracking states;
- ``trajectories.png``: a top view of the reference and every mode's SE(3)-aligned
  trajectory, and each mode's translation error over time.

**Several runs** (:func:`compare_runs`: several sources, or one simulated scenario over
several seeds) are what the Figure-6 table is defined over: each run is compared as above in
``DIR/<run>/``, and ``DIR/figure6.md`` / ``figure6.json`` hold the mean ± SD over the runs
per mode, ``DIR/compare.json`` each run's summary and the ATE's mean ± SD per mode. Both
tables' JSON also says, per time and column, the modes from the lowest error to the highest
(``order``): whether the fusion is lowest and the IMU alone highest, at a glance.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from iloco import run_files
from iloco.eval.drift import DEFAULT_TIMES, DriftTable, drift_table, mean_sd
from iloco.run import FRONT_ENDS, RunResult, run_source, up_axis
from iloco.run_files import write_json
from iloco.sources.base import Source

DEFAULT_MODES: tuple[str, ...] = ("imu", "vo", "fused")


@dataclass
class CompareResult:
    out_dir: Path
    modes: list[str]
    runs: dict[str, RunResult]
    tables: dict[str, DriftTable]
    summary: dict  # the content of compare.json


@dataclass
class MultiCompareResult:
    """Several runs' comparisons and the Figure-6 tables over all of them."""

    out_dir: Path
    modes: list[str]
    runs: dict[str, CompareResult]  # by run name
    tables: dict[str, DriftTable]  # per mode, over the runs
    summary: dict  # the content of DIR/compare.json


def compare_modes(
    source: Source | Callable[[], Source],
    modes: Sequence[str] = DEFAULT_MODES,
    out_dir: str | Path = "iloco-compare",
    config=None,
    progress: Callable[[str, float], None] | None = None,
    times: Sequence[float] = DEFAULT_TIMES,
) -> CompareResult:
    """Run every mode over ``source`` and write the comparison files in ``out_dir``.

    ``source`` is a source or a function opening one; a function is called once per mode,
    so a source that can be iterated only once still works. ``config``: the fused mode's
    :class:`iloco.config.SlamConfig`; ``progress(mode, t)`` is called per event.
    """
    modes = list(dict.fromkeys(modes))
    if not modes:
        raise ValueError("no mode to compare")
    unknown = [m for m in modes if m not in FRONT_ENDS]
    if unknown:
        raise ValueError(
            f"unknown mode(s) {', '.join(unknown)}; choose from {', '.join(FRONT_ENDS)}"
        )
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs: dict[str, RunResult] = {}
    src: Source | None = None
    for mode in modes:
        src = source() if callable(source) else source
        if src.reference() is None:
            raise ValueError(f"{src.name} has no reference trajectory to compare against")
        update = None if progress is None else (lambda t, m=mode: progress(m, t))
        result = run_source(src, mode, out / mode, progress=update, config=config)
        if result.evaluation is None:
            reason = result.summary.get("evaluation_error", "no evaluation")
            raise ValueError(f"the {mode} trajectory cannot be scored: {reason}")
        runs[mode] = result
    assert src is not None
    up = up_axis(src.metadata)
    tables = {
        mode: drift_table(
            [(r.evaluation.reference, r.trajectory)],
            times,
            up=up,
            max_diff=r.evaluation.max_diff,
            names=[mode],
        )
        for mode, r in runs.items()
    }
    summary = {
        "source": src.name,
        "up": list(up),
        "modes": {mode: _mode_summary(r) for mode, r in runs.items()},
    }
    ate = {mode: {src.name: m["ate_rmse_m"]} for mode, m in summary["modes"].items()}
    summary["figure6_clauses"] = figure6_clauses(tables, ate)
    write_json(out / run_files.COMPARE, summary)
    _write_figure6(out, src.name, times, tables, summary["figure6_clauses"])
    plot_comparison(runs, out / run_files.TRAJECTORIES_PLOT, up=up)
    return CompareResult(out, modes, runs, tables, summary)


def compare_runs(
    sources: Sequence[tuple[str, Callable[[], Source]]],
    modes: Sequence[str] = DEFAULT_MODES,
    out_dir: str | Path = "iloco-compare",
    config=None,
    progress: Callable[[str, str, float], None] | None = None,
    times: Sequence[float] = DEFAULT_TIMES,
) -> MultiCompareResult:
    """:func:`compare_modes` on every ``(run name, opener)`` into ``out_dir/<name>/``, then
    the Figure-6 table per mode over all the runs (``progress(run, mode, t)`` per event)."""
    if not sources:
        raise ValueError("no run to compare")
    names = [name for name, _ in sources]
    if len(set(names)) != len(names) or any(not n or "/" in n for n in names):
        raise ValueError(f"run names must be distinct folder names, got {names}")
    out = Path(out_dir)
    results: dict[str, CompareResult] = {}
    for name, opener in sources:
        update = None if progress is None else (lambda m, t, n=name: progress(n, m, t))
        results[name] = compare_modes(opener, modes, out / name, config, update, times)
    per_run = list(results.values())
    first = per_run[0]
    up = first.summary["up"]
    tables = {
        mode: drift_table(
            [(r.runs[mode].evaluation.reference, r.runs[mode].trajectory) for r in per_run],
            times,
            up=up,
            max_diff=first.runs[mode].evaluation.max_diff,
            names=names,
        )
        for mode in first.modes
    }
    ate = {}
    for mode in first.modes:
        values = [r.summary["modes"][mode]["ate_rmse_m"] for r in results.values()]
        mean, sd = mean_sd(values)
        ate[mode] = {"mean": mean, "sd": sd, "runs": dict(zip(names, values, strict=True))}
    title = ", ".join(names)
    clauses = figure6_clauses(tables, {mode: a["runs"] for mode, a in ate.items()})
    summary = {
        "runs": {name: r.summary for name, r in results.items()},
        "up": list(up),
        "ate_rmse_m": ate,
        "figure6_clauses": clauses,
    }
    write_json(out / run_files.COMPARE, summary)
    _write_figure6(out, title, times, tables, clauses)
    return MultiCompareResult(out, first.modes, results, tables, summary)


def error_order(tables: dict[str, DriftTable]) -> list[dict]:
    """Per time: the modes from the lowest mean error to the highest, in translation and in
    yaw (modes without a value at that time left out)."""
    first = next(iter(tables.values()))
    order = []
    for k, row in enumerate(first.rows):
        cells = {mode: t.rows[k] for mode, t in tables.items() if t.rows[k].runs > 0}
        order.append(
            {
                "time": row.time,
                "translation": sorted(cells, key=lambda m: cells[m].translation_mean),
                "yaw": sorted(cells, key=lambda m: cells[m].yaw_mean_deg),
            }
        )
    return order


#: The Figure-6 clauses (the issue that restated them on a realistic phone): the yaw clause
#: holds from this time on, and the fused ATE's largest ratio to the VO's, mean and per run.
YAW_FROM_S = 20.0
ATE_RATIO_MEAN, ATE_RATIO_EACH = 0.6, 0.85


def figure6_clauses(tables: dict[str, DriftTable], ate: dict[str, dict[str, float]]) -> list[dict]:
    """Which of the Figure-6 clauses hold, each with the figures that decide it.

    - translation: the fusion lowest and the IMU alone highest at every time, on the mean;
    - yaw: the fusion lowest from :data:`YAW_FROM_S` on, on the mean;
    - ATE: the fusion's at most :data:`ATE_RATIO_MEAN` times the VO's, as the mean of the
      runs' ratios, and no run above :data:`ATE_RATIO_EACH` times.

    ``ate``: per mode, each run's ATE RMSE by run name. A clause whose modes were not
    compared is left out.
    """
    clauses = []
    order = [o for o in error_order(tables) if o["translation"]]
    if {"fused", "imu"} <= set(tables) and len(tables) > 2 and order:
        misses = [
            o["time"]
            for o in order
            if o["translation"][0] != "fused" or o["translation"][-1] != "imu"
        ]
        clauses.append(
            {
                "clause": "translation: fused lowest and imu highest at every time (mean)",
                "holds": not misses,
                "detail": "every time" if not misses else f"not at {_times(misses)} s",
            }
        )
    if "fused" in tables and len(tables) > 1:
        later = [o for o in order if o["time"] >= YAW_FROM_S]
        misses = [o["time"] for o in later if o["yaw"][0] != "fused"]
        clauses.append(
            {
                "clause": f"yaw: fused lowest from {YAW_FROM_S:g} s on (mean)",
                "holds": bool(later) and not misses,
                "detail": (
                    "no time from then on"
                    if not later
                    else "every time"
                    if not misses
                    else f"not at {_times(misses)} s"
                ),
            }
        )
    if {"fused", "vo"} <= set(ate):
        ratios = {run: ate["fused"][run] / ate["vo"][run] for run in ate["fused"]}
        mean_ratio = float(np.mean(list(ratios.values())))  # the mean of the runs' ratios
        worst = max(ratios, key=ratios.get)
        clauses.append(
            {
                "clause": (
                    f"ATE: fused <= {ATE_RATIO_MEAN:g}x the VO on the mean, "
                    f"no run above {ATE_RATIO_EACH:g}x"
                ),
                "holds": mean_ratio <= ATE_RATIO_MEAN and ratios[worst] <= ATE_RATIO_EACH,
                "detail": f"mean {mean_ratio:.2f}x, highest {ratios[worst]:.2f}x ({worst})",
                "ratios": ratios,
                "mean_ratio": mean_ratio,
            }
        )
    return clauses


def _times(times: list[float]) -> str:
    return ", ".join(f"{t:g}" for t in times)


def _write_figure6(
    out: Path,
    title: str,
    times: Sequence[float],
    tables: dict[str, DriftTable],
    clauses: list[dict] | None = None,
) -> None:
    figure6 = {
        "source": title,
        "times": [float(t) for t in times],
        "modes": {mode: table.as_dict() for mode, table in tables.items()},
        "order": error_order(tables),
        "clauses": clauses or [],
    }
    write_json(out / run_files.FIGURE6_JSON, figure6)
    (out / run_files.FIGURE6_MD).write_text(figure6_markdown(title, tables, clauses))


def _mode_summary(result: RunResult) -> dict:
    ev = result.evaluation.as_dict()
    return {
        "ate_rmse_m": ev["ate"]["rmse"],
        "ate_rotation_rmse_deg": ev["ate_rotation_deg"]["rmse"],
        # Drift per distance travelled; None where the reference was too short for
        # per-metre pairs and the RPE fell back to consecutive frames.
        "rpe_drift_percent": (
            _finite(ev["rpe"]["drift_percent"]) if ev["rpe"]["delta_unit"] == "m" else None
        ),
        "rpe_delta": f"{ev['rpe']['delta']:g} {ev['rpe']['delta_unit']}",
        "rpe_translation_rmse_m": ev["rpe"]["translation"]["rmse"],
        "matched": ev["matched"],
        "estimates": result.summary["estimates"],
        "tracking_states": result.summary["tracking_states"],
        "real_time_factor": result.summary["real_time_factor"],
        "out_dir": str(result.out_dir),
    }


def _finite(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


def figure6_markdown(
    source_name: str, tables: dict[str, DriftTable], clauses: list[dict] | None = None
) -> str:
    """One section per mode: the Figure-6 table (mean ± SD over runs), then per time the
    modes from the lowest error to the highest, then which of the clauses hold."""
    first = next(iter(tables.values()))
    runs = len(first.run_names)
    over = "one run per mode, so the SD is 0" if runs == 1 else f"{runs} runs per mode"
    lines = [
        f"## Figure 6: error over time on {source_name}",
        "",
        f"Each mode's trajectory is SE(3)-aligned to the reference on its first "
        f"{first.align_seconds:g} s; errors are mean ± SD over runs ({over}); rows past the "
        "end of the session are empty.",
        "",
    ]
    for mode, table in tables.items():
        lines.append(table.to_markdown(title=mode))
    order = [o for o in error_order(tables) if o["translation"]]
    if len(tables) > 1 and order:
        lines += [
            "### lowest to highest error",
            "",
            "| time (s) | translation | yaw |",
            "|---:|---|---|",
        ]
        lines += [
            f"| {o['time']:g} | {' < '.join(o['translation'])} | {' < '.join(o['yaw'])} |"
            for o in order
        ]
        lines.append("")
    if clauses:
        lines += ["### the Figure-6 clauses", "", "| clause | holds | figures |", "|---|---|---|"]
        lines += [
            f"| {c['clause']} | {'yes' if c['holds'] else '**no**'} | {c['detail']} |"
            for c in clauses
        ]
        lines.append("")
    return "\n".join(lines)


def plot_comparison(runs: dict[str, RunResult], path: str | Path, up=(0.0, 0.0, 1.0)) -> Path:
    """Top view of the reference and every SE(3)-aligned trajectory; error over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from iloco.eval.plot import _top_view_axes

    a, b = _top_view_axes(up)
    names = "xyz"
    colours = {"imu": "tab:orange", "vo": "tab:blue", "icp": "tab:purple", "fused": "tab:red"}
    fig, (ax_top, ax_err) = plt.subplots(
        1, 2, figsize=(13, 5.5), gridspec_kw={"width_ratios": [1, 1.3]}
    )
    # The longest matched reference is drawn; every mode's is a subset of the same poses.
    reference = max((r.evaluation.reference for r in runs.values()), key=len)
    t0 = min(float(r.evaluation.reference.timestamps[0]) for r in runs.values())
    ax_top.plot(
        reference.positions[:, a],
        reference.positions[:, b],
        "k--",
        lw=1.2,
        zorder=5,
        label="reference",
    )
    ax_top.plot(reference.positions[0, a], reference.positions[0, b], "go", label="start")
    for mode, r in runs.items():
        ev = r.evaluation
        rmse = float(np.sqrt(np.mean(ev.ate_translation**2)))
        colour = colours.get(mode)
        ax_top.plot(
            ev.aligned.positions[:, a],
            ev.aligned.positions[:, b],
            "-",
            color=colour,
            lw=1.1,
            label=f"{mode} (ATE {rmse:.3f} m)",
        )
        ax_err.plot(
            ev.reference.timestamps - t0, ev.ate_translation, "-", color=colour, lw=1.0, label=mode
        )
    ax_top.set_xlabel(f"{names[a]} (m)")
    ax_top.set_ylabel(f"{names[b]} (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("top view (SE(3)-aligned)")
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("translation error (m)")
    ax_err.grid(True, alpha=0.3)
    ax_err.legend(loc="upper left", fontsize=8)
    ax_err.set_title("translation error over time (SE(3)-aligned)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
