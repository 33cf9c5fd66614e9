"""How the compiled kernels are made: numba's njit releasing the GIL, the array types of their
explicit signatures, and the small dense solve several kernels share. Apart from the kernels
themselves, so that each kernel module compiles on its own (`swarm.engine.load_kernels` compiles
them side by side on a first run).
"""

from __future__ import annotations

import numpy as np
from numba import njit as numba_njit, types


def array_types(dtype, *dimensions: int, writable: bool = False) -> list:
    """Arrays of any layout; read-only unless `writable` (writable arrays convert to read-only
    ones, so inputs take either)."""
    return [types.Array(dtype, ndim, "A", readonly=not writable) for ndim in dimensions]


FLOAT, INT, BOOL = types.float64, types.int64, types.boolean


def njit(*signatures, **options):
    """numba's njit, releasing the GIL while a kernel runs: Zenoh's threads, which need it to hand
    a message over, keep reading the process's links (a link that cannot deliver for
    `wait_before_close` is closed, and its messages lost)."""
    return numba_njit(*signatures, nogil=True, **options)


@njit(cache=True, error_model="numpy")
def solve_in_place(a: np.ndarray, b: np.ndarray) -> None:
    """Solve a x = b for x in place of b, a (n, n) and b (n, m), by Gaussian elimination with
    partial pivoting (a is overwritten)."""
    n, m = a.shape[0], b.shape[1]
    for column in range(n):
        pivot = column
        largest = abs(a[column, column])
        for row in range(column + 1, n):
            if abs(a[row, column]) > largest:
                largest = abs(a[row, column])
                pivot = row
        if pivot != column:
            for j in range(n):
                a[column, j], a[pivot, j] = a[pivot, j], a[column, j]
            for j in range(m):
                b[column, j], b[pivot, j] = b[pivot, j], b[column, j]
        inverse = 1.0 / a[column, column]
        for row in range(column + 1, n):
            factor = a[row, column] * inverse
            if factor != 0.0:
                for j in range(column + 1, n):
                    a[row, j] -= factor * a[column, j]
                for j in range(m):
                    b[row, j] -= factor * b[column, j]
    for row in range(n - 1, -1, -1):
        inverse = 1.0 / a[row, row]
        for j in range(m):
            total = b[row, j]
            for k in range(row + 1, n):
                total -= a[row, k] * b[k, j]
            b[row, j] = total * inverse
