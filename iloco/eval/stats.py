"""Summary statistics of an error series, named as evo names them."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class ErrorStats:
    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    count: int

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


def error_stats(errors: ArrayLike) -> ErrorStats:
    """Statistics of non-negative errors; ``std`` is the population SD, as in evo."""
    e = np.asarray(errors, dtype=float).reshape(-1)
    if e.size == 0:
        raise ValueError("no errors to summarise (nothing was matched)")
    return ErrorStats(
        rmse=float(np.sqrt(np.mean(e * e))),
        mean=float(np.mean(e)),
        median=float(np.median(e)),
        std=float(np.std(e)),
        min=float(np.min(e)),
        max=float(np.max(e)),
        count=int(e.size),
    )
