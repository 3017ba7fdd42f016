"""The per-cell cap (compiled) against its definition: each cell's strongest, ties in order."""

import numpy as np
import pytest

from iloco.odometry.features import grid_cap, grid_cells


def _reference(uv, response, size, grid, n_features):
    gx, gy = grid
    cap = max(1, int(np.ceil(n_features / (gx * gy))))
    cell = grid_cells(uv, size, grid)
    keep = []
    for c in np.unique(cell):
        members = np.flatnonzero(cell == c)
        # Strongest first; equal responses in index order (a stable sort).
        ranked = members[np.argsort(-response[members], kind="stable")]
        keep.extend(ranked[:cap])
    return np.sort(np.array(keep, dtype=np.int64))


@pytest.mark.parametrize("seed", range(5))
def test_grid_cap_equals_its_definition(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(0, 5000))
    uv = rng.uniform(0, 1, (n, 2)) * [640, 360]
    # Few distinct values: many ties, which must break by index.
    response = rng.integers(0, 30, n).astype(np.float32)
    keep = grid_cap(uv, response, (640, 360), (8, 6), 1000)
    np.testing.assert_array_equal(keep, _reference(uv, response, (640, 360), (8, 6), 1000))
    counts = np.bincount(grid_cells(uv[keep], (640, 360), (8, 6)), minlength=48)
    assert counts.max(initial=0) <= 21


def test_grid_cap_same_in_float32_and_float64() -> None:
    """The responses sorted in their own precision keep the order (ties included)."""
    from iloco.odometry.features import grid_cap

    rng = np.random.default_rng(11)
    uv = rng.uniform(0, 640, (5000, 2)) * [1.0, 360 / 640]
    response = rng.choice(rng.uniform(0, 1e-3, 300).astype(np.float32), 5000)  # many ties
    a = grid_cap(uv, response, (640, 360), (8, 6), 1000)
    b = grid_cap(uv, response.astype(np.float64), (640, 360), (8, 6), 1000)
    assert np.array_equal(a, b)
    # Each cell keeps at most its share, and a kept point is never weaker than a dropped
    # one of its cell.
    cap = int(np.ceil(1000 / 48))
    from iloco.odometry.features import grid_cells

    cell = grid_cells(uv, (640, 360), (8, 6))
    kept = np.zeros(5000, bool)
    kept[a] = True
    for c in np.unique(cell):
        m = cell == c
        assert kept[m].sum() == min(cap, m.sum())
        if (~kept[m]).any():
            assert response[m & kept].min() >= response[m & ~kept].max()
