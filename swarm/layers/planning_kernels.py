"""The Planning layer's compiled kernel (numba; see `swarm.gbp.compiled`): the beliefs of every
robot's states from its prior, dynamics and collision messages."""

from __future__ import annotations

import numpy as np
from numba import types

from ..gbp.jit import FLOAT, INT, array_types, njit, solve_in_place


@njit(
    types.void(
        *array_types(INT, 1), *array_types(FLOAT, 3, 4, 4, 5), *array_types(INT, 1, 1), *array_types(FLOAT, 2, 3),
        *array_types(FLOAT, 3, 4, 3, writable=True),
    ),
    cache=True, error_model="numpy",
)
def chain_beliefs(
    robots: np.ndarray, prior_eta: np.ndarray, prior_lam: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray,
    row_robot: np.ndarray, row_state: np.ndarray, row_eta: np.ndarray, row_lam: np.ndarray,
    eta: np.ndarray, lam: np.ndarray, mean: np.ndarray,
) -> None:
    """The beliefs of the `robots`' states, in place in `eta`, `lam` and `mean`: each state's
    prior, then the message of the dynamics factor before it, then that of the one after it,
    then the messages of the collision rows (robot `row_robot`, state `row_state`, rows of the
    `robots` only) in row order; each mean solves lam mean = eta."""
    n_states, d = eta.shape[1], eta.shape[2]
    for robot in robots:
        for state in range(n_states):
            eta[robot, state] = prior_eta[robot, state]
            lam[robot, state] = prior_lam[robot, state]
            if state > 0:
                eta[robot, state] += msg_eta[robot, state - 1, 1]
                lam[robot, state] += msg_lam[robot, state - 1, 1]
            if state < n_states - 1:
                eta[robot, state] += msg_eta[robot, state, 0]
                lam[robot, state] += msg_lam[robot, state, 0]
    for row in range(row_robot.shape[0]):
        eta[row_robot[row], row_state[row]] += row_eta[row]
        lam[row_robot[row], row_state[row]] += row_lam[row]
    a = np.empty((d, d))
    b = np.empty((d, 1))
    for robot in robots:
        for state in range(n_states):
            a[:, :] = lam[robot, state]
            b[:, 0] = eta[robot, state]
            solve_in_place(a, b)
            mean[robot, state] = b[:, 0]
