"""Batched GBP arithmetic in information form.

Every function works on a stack of factors of one kind at once (a leading axis of rows), so a
layer update is a handful of numpy calls whatever the number of cells, factors or neighbours.
Shapes: d is the variable dimension, k the number of variables of a factor, m the dimension of
its measurement; D = k * d.
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import os
from pathlib import Path

import numpy as np
from numpy.linalg import _umath_linalg


@functools.cache
def compiled(module: str = f"{__package__}.compiled"):
    """A module of compiled kernels (`swarm.gbp.compiled`, or a layer's own), imported on first
    use: numba takes a second to import, which commands that run no robot should not pay.
    Cached, since the layers ask for theirs at every call."""
    return importlib.import_module(module)


def kernels_cached(module: str) -> bool:
    """Whether numba's cache beside a module of compiled kernels holds them, made since its
    source last changed: an index file per kernel (`@njit` at the start of a line) newer than
    the source; the indexes of kernels since moved or renamed stay behind, older. If not, the
    first use compiles them. Where the cache lives elsewhere (NUMBA_CACHE_DIR), this cannot
    tell, and says True."""
    if os.environ.get("NUMBA_CACHE_DIR"):
        return True
    source = Path(importlib.util.find_spec(module).origin)
    changed = source.stat().st_mtime
    fresh = [index for index in (source.parent / "__pycache__").glob(f"{source.stem}.*.nbi") if index.stat().st_mtime >= changed]
    return len(fresh) >= sum(line.startswith("@njit") for line in source.read_text().splitlines())


def linearised_potential(
    jacobian: np.ndarray, precision: np.ndarray, x0: np.ndarray, residual: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Factor potential linearised at x0, one compiled pass over the rows
    (`compiled.linearised_potentials`).

    jacobian (n, m, D), precision (n, m, m), x0 (n, D), residual = z - h(x0) (n, m); a jacobian
    or precision the same for every row may come as one row. Returns eta_f = J^T L (J x0 + z -
    h(x0)) of shape (n, D) and L_f = J^T L J of shape (n, D, D).
    """
    n, (m, size) = x0.shape[0], jacobian.shape[1:]
    eta, lam = np.empty((n, size)), np.empty((n, size, size))
    compiled().linearised_potentials(
        np.broadcast_to(jacobian, (n, m, size)), np.broadcast_to(precision, (n, m, m)), x0, np.broadcast_to(residual, (n, m)), eta, lam,
    )
    return eta, lam


class PairwisePotential:
    """Pairwise factor potentials laid out for the compiled chain kernel
    (`compiled.chain_messages`): for the message to each slot, the other slot's block, the
    cross block and the own block, stacked (slot 0's rows first), so a linear kind's potential,
    which never changes, is laid out once instead of at every iteration."""

    def __init__(self, eta_f: np.ndarray, lam_f: np.ndarray):
        d = lam_f.shape[1] // 2
        lam_00, lam_01 = lam_f[:, :d, :d], lam_f[:, :d, d:]
        lam_10, lam_11 = lam_f[:, d:, :d], lam_f[:, d:, d:]
        eta_0, eta_1 = eta_f[:, :d], eta_f[:, d:]
        # To slot 0 the other is slot 1, and the other way round.
        self.other_lam = np.concatenate([lam_11, lam_00])
        self.other_eta = np.concatenate([eta_1, eta_0])
        self.cross = np.concatenate([lam_01, lam_10])
        self.own_lam = np.concatenate([lam_00, lam_11])
        self.own_eta = np.concatenate([eta_0, eta_1])


def solve_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve; a singular row yields NaN instead of failing the batch.

    It calls the LAPACK kernel behind `np.linalg.solve` directly, which fills a singular row
    with NaN and solves the others; `np.linalg.solve`'s checks and conversions around it cost
    more than the solve itself on these small matrices, and the numbers are the same."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.solve(a, b, signature="dd->d")


def means(eta: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Means of a stack of Gaussians in information form: solve lam mu = eta row by row."""
    if eta.shape[0] == 0:
        return np.zeros_like(eta)
    return solve_rows(lam, eta[..., None])[..., 0]


def information_from_moments(mean: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Gaussians from means (n, d) and standard deviations (d,) or (n, d)."""
    precision = np.broadcast_to(np.asarray(sigma, dtype=float) ** -2.0, mean.shape)
    lam = np.zeros(mean.shape + (mean.shape[-1],))
    idx = np.arange(mean.shape[-1])
    lam[..., idx, idx] = precision
    return precision * mean, lam
