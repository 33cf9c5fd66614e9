"""The Goal layer's compiled kernel (numba; see `swarm.gbp.compiled`): each robot's signal and
exploration targets from its Information beliefs, in one pass over the robots and the cells."""

from __future__ import annotations

import numpy as np
from numba import types

from ..gbp.jit import BOOL, FLOAT, INT, array_types, njit


@njit(
    types.void(
        *array_types(INT, 1), *array_types(FLOAT, 3), INT, INT, BOOL, *array_types(FLOAT, 2, 2), FLOAT, *array_types(INT, 1, writable=True),
        *array_types(INT, 1, writable=True), *array_types(FLOAT, 1, writable=True), *array_types(BOOL, 1, writable=True),
    ),
    cache=True,
)
def goal_targets(
    rows: np.ndarray, mean: np.ndarray, psi: int, zeta: int, keep_target: bool, positions: np.ndarray, centres: np.ndarray,
    equally_near: float, cell: np.ndarray, lowest: np.ndarray, lowest_psi: np.ndarray, exploring: np.ndarray,
) -> None:
    """The Goal layers' targets read from the Information beliefs `mean` (robots, cells, d), row
    `rows[i]` for robot i, in one pass over its cells (no copy of the beliefs): the cell of
    lowest psi mean (the first of equals) and its psi; whether some cell is unvisited (zeta mean
    not above 0); and, in place in `cell`, the exploration cell: kept if `keep_target` and still
    unvisited, else the unvisited cell nearest the robot at `positions[i]`, the lowest-indexed
    of those within `equally_near` m^2 of the nearest squared distance; -1 when every cell is
    visited."""
    n_cells = mean.shape[1]
    for i in range(rows.shape[0]):
        r = rows[i]
        low, best, any_unvisited = 0, mean[r, 0, psi], False
        for c in range(n_cells):
            value = mean[r, c, psi]
            if value < best:
                low, best = c, value
            if not mean[r, c, zeta] > 0.0:
                any_unvisited = True
        lowest[i], lowest_psi[i], exploring[i] = low, best, any_unvisited
        if not any_unvisited:
            cell[i] = -1
            continue
        held = cell[i]
        if keep_target and held != -1 and not mean[r, held, zeta] > 0.0:
            continue
        x, y = positions[i, 0], positions[i, 1]
        nearest = np.inf
        for c in range(n_cells):
            if not mean[r, c, zeta] > 0.0:
                dx, dy = centres[c, 0] - x, centres[c, 1] - y
                nearest = min(nearest, dx * dx + dy * dy)
        for c in range(n_cells):
            if not mean[r, c, zeta] > 0.0:
                dx, dy = centres[c, 0] - x, centres[c, 1] - y
                if dx * dx + dy * dy <= nearest + equally_near:
                    cell[i] = c
                    break
