"""Readable terminal tables of an evaluation (rich)."""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from iloco.eval.drift import DriftTable
from iloco.eval.evaluate import Evaluation
from iloco.eval.stats import error_stats


def evaluation_table(evaluation: Evaluation, title: str = "accuracy") -> Table:
    """ATE (translation, rotation) and RPE statistics side by side."""
    rpe = evaluation.rpe
    unit = {"frames": "frame", "m": "m", "s": "s"}[rpe.unit]
    step = f"{rpe.delta:g} {unit}"
    columns = [
        ("ATE (m)", error_stats(evaluation.ate_translation), "{:.4f}"),
        ("ATE rot (deg)", error_stats(evaluation.ate_rotation_deg), "{:.3f}"),
        (f"RPE / {step} (m)", rpe.translation_stats, "{:.4f}"),
        (f"RPE / {step} (deg)", rpe.rotation_stats, "{:.3f}"),
    ]
    table = Table(
        title=f"{title}: {len(evaluation.reference)} matched poses, "
        f"{evaluation.reference.duration:.1f} s, {evaluation.reference.path_length:.2f} m, "
        f"aligned {evaluation.alignment.method}"
        + (
            f" (scale {evaluation.alignment.scale:.4f})"
            if evaluation.alignment.method == "sim3"
            else ""
        ),
    )
    table.add_column("")
    for name, _, _ in columns:
        table.add_column(name, justify="right")
    for stat in ("rmse", "mean", "median", "std", "min", "max"):
        table.add_row(stat, *[fmt.format(getattr(s, stat)) for _, s, fmt in columns])
    if rpe.unit == "m":
        table.caption = f"translational drift {rpe.drift_percent:.2f} % of distance travelled"
    return table


def drift_rich_table(drift: DriftTable, title: str = "error over time") -> Table:
    """The Figure-6 table: mean ± SD at fixed times, empty past a run's end."""
    table = Table(title=f"{title} (SE(3)-aligned on the first {drift.align_seconds:g} s)")
    table.add_column("time (s)", justify="right")
    table.add_column("runs", justify="right")
    table.add_column("translation (m)", justify="right")
    table.add_column("yaw (deg)", justify="right")
    for r in drift.rows:
        table.add_row(f"{r.time:g}", str(r.runs), *r.cells())
    return table


def print_evaluation(evaluation: Evaluation, console: Console | None = None) -> None:
    console = console or Console()
    console.print(evaluation_table(evaluation))
    console.print(drift_rich_table(evaluation.drift))
