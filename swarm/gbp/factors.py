"""The factor kinds of the three layers (docs/design.md section 2), each batched over rows.

A kind gives the measurement function h, its Jacobian, the measurement z and the noise
precision, all for a stack of rows at once; `potential` linearises it at the current means.
Per-row data (a dt, a target point, a measured value) lives on the kind as arrays of rows.
"""

from __future__ import annotations

import numpy as np

from .kernels import compiled, linearised_potential


class FactorKind:
    """Base of a factor kind: `arity` variables of dimension `dim`, measurement of size `size`."""

    arity: int
    dim: int
    size: int
    linear = False

    def measure(self, x: np.ndarray) -> np.ndarray:
        """h(x) for stacked joint states x of shape (n, arity * dim)."""
        raise NotImplementedError

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        """dh/dx, shape (n, size, arity * dim)."""
        raise NotImplementedError

    def measurement(self, n: int) -> np.ndarray:
        return np.zeros((n, self.size))

    def precision(self, n: int) -> np.ndarray:
        raise NotImplementedError

    def potential(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linearised (eta_f, lam_f) at x0, shape (n, arity * dim) and (n, D, D)."""
        n = x0.shape[0]
        residual = self.measurement(n) - self.measure(x0)
        return linearised_potential(self.jacobian(x0), self.precision(n), x0, residual)


def isotropic_precision(n: int, size: int, sigma: float) -> np.ndarray:
    """n copies of the precision of `size` independent components of standard deviation `sigma`."""
    return np.broadcast_to(np.eye(size) / sigma**2, (n, size, size))


class SensorFactor(FactorKind):
    """Information layer: a cell observed directly, z = `observed` (the Information layer's
    [psi_m + noise, 1]), one std per component."""

    arity = 1
    linear = True

    def __init__(self, observed: np.ndarray, sigmas: tuple[float, ...]):
        self.observed = observed
        self.sigma = np.array(sigmas)
        self.dim = self.size = len(sigmas)

    def measure(self, x):
        return x

    def jacobian(self, x):
        return np.broadcast_to(np.eye(self.dim), (x.shape[0], self.dim, self.dim))

    def measurement(self, n):
        return self.observed

    def precision(self, n):
        return np.broadcast_to(np.diag(self.sigma**-2.0), (n, self.dim, self.dim))


class ConsensusFactor(FactorKind):
    """Information layer: the same cell held by two robots should agree, h = x^1 - x^2."""

    arity = 2
    linear = True

    def __init__(self, sigma: float, dim: int):
        """Every block of the potential is diagonal, so diagonal incoming messages give diagonal
        outgoing ones (`swarm.layers.information_kernels.consensus_update`); the potential is the same for every row
        and every x0, and `uniform_potential` gives it as one row, (1, 2 dim), (1, 2 dim, 2 dim)."""
        self.sigma = sigma
        self.dim = self.size = dim
        self._jacobian = np.hstack([np.eye(dim), -np.eye(dim)])
        self.uniform_potential = FactorKind.potential(self, np.zeros((1, 2 * dim)))

    def potential(self, x0):
        """The same for every row and every x0, h being linear with z = 0: computed once."""
        eta, lam = self.uniform_potential
        n = x0.shape[0]
        return np.broadcast_to(eta, (n, 2 * self.dim)), np.broadcast_to(lam, (n, 2 * self.dim, 2 * self.dim))

    def measure(self, x):
        return x[:, : self.dim] - x[:, self.dim :]

    def jacobian(self, x):
        return np.broadcast_to(self._jacobian, (x.shape[0], self.dim, 2 * self.dim))

    def precision(self, n):
        return isotropic_precision(n, self.dim, self.sigma)


class GoalTargetFactor(FactorKind):
    """Goal layer signal and exploration factors: h = u (x^G - p), weighted by u per row."""

    arity, dim, size = 1, 2, 2
    linear = True

    def __init__(self, target: np.ndarray, weight: np.ndarray, sigma: np.ndarray):
        self.target = np.atleast_2d(target)
        self.weight = np.atleast_1d(weight)
        self.sigma = np.atleast_1d(sigma)

    def measure(self, x):
        return self.weight[:, None] * (x - self.target)

    def jacobian(self, x):
        return self.weight[:, None, None] * np.eye(2)

    def precision(self, n):
        return np.eye(2) / self.sigma[:, None, None] ** 2


class DistanceFactor(FactorKind):
    """Keeps two points at least `threshold` apart: h = 1 - d / threshold when d < threshold,
    with noise `sigma`.

    Serves as the goal-diversity factor (goal variables, threshold r_D) and as the inter-robot
    collision factor (planning states [x, y, vx, vy], threshold r_s); only the first two
    components of each variable are positions. Rows at or beyond the threshold are inactive:
    h = 0 and J = 0, so their potential is zero. The potential is linearised in one compiled
    pass (`compiled.distance_potentials`): as numpy calls, h, J and their products cost more
    than the arithmetic of the few rows a round has.
    """

    size = 1
    arity = 2

    def __init__(self, dim: int, threshold: float, sigma: float):
        self.dim = dim
        self.threshold = threshold
        self.sigma = sigma

    def potential(self, x0):
        n = x0.shape[0]
        eta, lam = np.empty((n, 2 * self.dim)), np.empty((n, 2 * self.dim, 2 * self.dim))
        compiled().distance_potentials(x0, self.dim, float(self.threshold), float(self.sigma), eta, lam)
        return eta, lam


class DynamicsFactor(FactorKind):
    """Planning layer constant-velocity model between consecutive states, one dt per row.

    h = [x_k + dt v_k - x_k+1 ; v_k - v_k+1], noise Q = [[dt^3/3, dt^2/2], [dt^2/2, dt]] kron s^2 I.
    """

    arity, dim, size = 2, 4, 4
    linear = True

    def __init__(self, dt: np.ndarray, sigma: float):
        self.dt = np.asarray(dt, dtype=float)
        eye = np.eye(2)
        n = self.dt.shape[0]
        self._jacobian = np.zeros((n, 4, 8))
        self._jacobian[:, 0:2, 0:2] = eye
        self._jacobian[:, 0:2, 2:4] = self.dt[:, None, None] * eye
        self._jacobian[:, 0:2, 4:6] = -eye
        self._jacobian[:, 2:4, 2:4] = eye
        self._jacobian[:, 2:4, 6:8] = -eye
        q_inv = np.empty((n, 2, 2))
        q_inv[:, 0, 0] = 12.0 / self.dt**3
        q_inv[:, 0, 1] = q_inv[:, 1, 0] = -6.0 / self.dt**2
        q_inv[:, 1, 1] = 4.0 / self.dt
        self._precision = np.einsum("nij,kl->nikjl", q_inv, eye).reshape(n, 4, 4) / sigma**2

    def measure(self, x):
        dt = self.dt[:, None]
        position = x[:, 0:2] + dt * x[:, 2:4] - x[:, 4:6]
        velocity = x[:, 2:4] - x[:, 6:8]
        return np.hstack([position, velocity])

    def jacobian(self, x):
        return self._jacobian

    def precision(self, n):
        return self._precision
