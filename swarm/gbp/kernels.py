"""Batched GBP arithmetic in information form.

Every function works on a stack of factors of one kind at once (a leading axis of rows), so a
layer update is a handful of numpy calls whatever the number of cells, factors or neighbours.
Shapes: d is the variable dimension, k the number of variables of a factor, m the dimension of
its measurement; D = k * d.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.linalg import _umath_linalg


@functools.cache
def compiled():
    """The compiled kernels (`swarm.gbp.compiled`), imported on first use: numba takes a second
    to import, which commands that run no robot should not pay. Cached, since the layers ask
    for it at every call."""
    from . import compiled as module

    return module


def linearised_potential(
    jacobian: np.ndarray, precision: np.ndarray, x0: np.ndarray, residual: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Factor potential linearised at x0.

    jacobian (n, m, D), precision (n, m, m), x0 (n, D), residual = z - h(x0) (n, m).
    Returns eta_f = J^T L (J x0 + z - h(x0)) of shape (n, D) and L_f = J^T L J of shape (n, D, D).
    """
    jt_lambda = np.swapaxes(jacobian, 1, 2) @ precision
    lam = jt_lambda @ jacobian
    target = (jacobian @ x0[:, :, None])[:, :, 0] + residual
    eta = (jt_lambda @ target[:, :, None])[:, :, 0]
    return eta, lam


def factor_to_variable(
    eta_f: np.ndarray,
    lam_f: np.ndarray,
    eta_in: np.ndarray,
    lam_in: np.ndarray,
    targets: tuple[int, ...] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Messages from each factor to its variables, by Schur complement.

    eta_f (n, D), lam_f (n, D, D): the factor potentials; eta_in (n, k, d), lam_in (n, k, d, d):
    the incoming variable-to-factor messages. For each target slot a, the potential plus the
    incoming messages of the other slots is marginalised onto a. Returns (n, len(targets), d) and
    (n, len(targets), d, d). Rows whose potential is zero (an inactive factor) give zero messages
    without a solve; rows whose solve fails or is not finite give zero messages too (see
    `zero_non_finite_rows`).
    """
    n, k, d = eta_in.shape
    slots = tuple(range(k)) if targets is None else targets
    out_eta = np.zeros((n, len(slots), d))
    out_lam = np.zeros((n, len(slots), d, d))
    if n == 0:
        return out_eta, out_lam
    if k == 1:
        out_eta[:, 0] = eta_f
        out_lam[:, 0] = lam_f
        return out_eta, out_lam
    active = np.any(lam_f.reshape(n, -1) != 0.0, axis=1)
    if not active.all():
        sub_eta, sub_lam = factor_to_variable(
            eta_f[active], lam_f[active], eta_in[active], lam_in[active], slots
        )
        out_eta[active] = sub_eta
        out_lam[active] = sub_lam
        return out_eta, out_lam
    # Joint of the factor with every slot's incoming message; each target's own is removed below.
    joint_lam = lam_f.copy()
    joint_eta = eta_f.copy()
    for slot in range(k):
        block = slice(slot * d, (slot + 1) * d)
        joint_lam[:, block, block] += lam_in[:, slot]
        joint_eta[:, block] += eta_in[:, slot]
    for column, a in enumerate(slots):
        own = slice(a * d, (a + 1) * d)
        rest = np.r_[0 : a * d, (a + 1) * d : k * d]
        lam_ab = joint_lam[:, own][:, :, rest]
        rhs = np.concatenate([np.swapaxes(lam_ab, 1, 2), joint_eta[:, rest, None]], axis=2)
        solved = _solve_rows(joint_lam[:, rest][:, :, rest], rhs)
        out_lam[:, column] = lam_f[:, own, own] - lam_ab @ solved[:, :, :d]
        out_eta[:, column] = eta_f[:, own] - (lam_ab @ solved[:, :, d:])[:, :, 0]
    return out_eta, out_lam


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


def _solve_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched solve; a singular row yields NaN (zeroed later) instead of failing the batch.

    It calls the LAPACK kernel behind `np.linalg.solve` directly, which fills a singular row
    with NaN and solves the others; `np.linalg.solve`'s checks and conversions around it cost
    more than the solve itself on these small matrices, and the numbers are the same."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore", under="ignore"):
        return _umath_linalg.solve(a, b, signature="dd->d")


def zero_non_finite_rows(eta: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Replace every message that is not finite by a zero message, in place; return which it
    zeroed (eta's shape without its last axis). A message's precision is whatever `lam` holds
    per row of eta (its whole matrix or its diagonal): every number of it is looked at."""
    bad = ~np.isfinite(eta).all(axis=-1)
    bad |= ~np.isfinite(lam).reshape(*bad.shape, -1).all(axis=-1)
    if bad.any():
        eta[bad] = 0.0
        lam[bad] = 0.0
    return bad


def means(eta: np.ndarray, lam: np.ndarray) -> np.ndarray:
    """Means of a stack of Gaussians in information form: solve lam mu = eta row by row."""
    if eta.shape[0] == 0:
        return np.zeros_like(eta)
    return _solve_rows(lam, eta[..., None])[..., 0]


def information_from_moments(mean: np.ndarray, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal Gaussians from means (n, d) and standard deviations (d,) or (n, d)."""
    precision = np.broadcast_to(np.asarray(sigma, dtype=float) ** -2.0, mean.shape)
    lam = np.zeros(mean.shape + (mean.shape[-1],))
    idx = np.arange(mean.shape[-1])
    lam[..., idx, idx] = precision
    return precision * mean, lam
