"""Accuracy of a trajectory against a reference: association, alignment, ATE, RPE, drift."""

from iloco.eval.align import Alignment, align_trajectory, umeyama
from iloco.eval.associate import associate, matched_pair
from iloco.eval.ate import absolute_errors
from iloco.eval.drift import DriftTable, drift_table, errors_at_times
from iloco.eval.evaluate import Evaluation, evaluate
from iloco.eval.rpe import RelativeErrors, relative_errors
from iloco.eval.stats import ErrorStats, error_stats

__all__ = [
    "Alignment",
    "DriftTable",
    "ErrorStats",
    "Evaluation",
    "RelativeErrors",
    "absolute_errors",
    "align_trajectory",
    "associate",
    "drift_table",
    "error_stats",
    "errors_at_times",
    "evaluate",
    "matched_pair",
    "relative_errors",
    "umeyama",
]
