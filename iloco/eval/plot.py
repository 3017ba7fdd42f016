"""Figures of an evaluation: the trajectories from above, and the error over time."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from iloco.eval.evaluate import Evaluation


def _top_view_axes(up: ArrayLike) -> tuple[int, int]:
    """The two world axes that span the floor for the given up direction."""
    k = int(np.argmax(np.abs(np.asarray(up, dtype=float))))
    a, b = [i for i in range(3) if i != k]
    return a, b


def plot_evaluation(
    evaluation: Evaluation,
    path: str | Path,
    up: ArrayLike = (0.0, 0.0, 1.0),
    labels: tuple[str, str] = ("reference", "estimate"),
) -> Path:
    """Write a PNG: top view of reference and aligned estimate, and ATE over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref, est = evaluation.reference, evaluation.aligned
    a, b = _top_view_axes(up)
    names = "xyz"
    fig, (ax_top, ax_err) = plt.subplots(
        1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1, 1.3]}
    )
    ax_top.plot(ref.positions[:, a], ref.positions[:, b], "k-", lw=1.5, label=labels[0])
    ax_top.plot(
        est.positions[:, a],
        est.positions[:, b],
        "-",
        color="tab:red",
        lw=1.2,
        label=f"{labels[1]} ({evaluation.alignment.method}-aligned)",
    )
    ax_top.plot(ref.positions[0, a], ref.positions[0, b], "go", label="start")
    ax_top.set_xlabel(f"{names[a]} (m)")
    ax_top.set_ylabel(f"{names[b]} (m)")
    ax_top.set_aspect("equal", adjustable="datalim")
    ax_top.grid(True, alpha=0.3)
    ax_top.legend(loc="best", fontsize=8)
    ax_top.set_title("top view")

    elapsed = ref.timestamps - ref.timestamps[0]
    rmse = float(np.sqrt(np.mean(evaluation.ate_translation**2)))
    ax_err.plot(
        elapsed,
        evaluation.ate_translation,
        color="tab:red",
        lw=1.0,
        label=f"translation error (ATE RMSE {rmse:.3f} m)",
    )
    ax_err.set_xlabel("time (s)")
    ax_err.set_ylabel("translation error (m)")
    ax_err.grid(True, alpha=0.3)
    ax_rot = ax_err.twinx()
    ax_rot.plot(
        elapsed,
        evaluation.ate_rotation_deg,
        color="tab:blue",
        lw=0.8,
        alpha=0.7,
        label="rotation error",
    )
    ax_rot.set_ylabel("rotation error (deg)")
    lines = ax_err.get_legend_handles_labels()
    lines2 = ax_rot.get_legend_handles_labels()
    ax_err.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper left", fontsize=8)
    ax_err.set_title("error over time")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
