"""Factor kinds: Jacobians against finite differences, DynamicsFactor's noise model, and the
linearised potential of linear factors."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import LinearFactor
from swarm.gbp.factors import (
    ConsensusFactor,
    DistanceFactor,
    DynamicsFactor,
    FactorKind,
    GoalTargetFactor,
    SensorFactor,
    isotropic_precision,
)

N = 6  # rows per stack


def numeric_jacobian(kind: FactorKind, x: np.ndarray, step: float = 1e-6) -> np.ndarray:
    """Central finite differences of kind.measure, row by row: shape (n, size, D)."""
    n, dims = x.shape
    jac = np.zeros((n, kind.size, dims))
    for column in range(dims):
        offset = np.zeros_like(x)
        offset[:, column] = step
        jac[:, :, column] = (kind.measure(x + offset) - kind.measure(x - offset)) / (2 * step)
    return jac


def assert_jacobian_matches(kind: FactorKind, x: np.ndarray, tol: float = 1e-6) -> None:
    analytic = np.broadcast_to(kind.jacobian(x), (x.shape[0], kind.size, x.shape[1]))
    numeric = numeric_jacobian(kind, x)
    scale = max(1.0, float(np.abs(numeric).max()))
    np.testing.assert_allclose(analytic, numeric, rtol=0, atol=tol * scale)


class DistanceReference(DistanceFactor):
    """The tests' distance factor: h = 1 - d / threshold inside the threshold and 0 beyond,
    with its Jacobian written out, and the generic linearisation of them as its potential,
    which `DistanceFactor` computes in a compiled pass."""

    potential = FactorKind.potential

    def _offset(self, x):
        delta = x[:, 0:2] - x[:, self.dim : self.dim + 2]
        distance = np.sqrt(np.einsum("ni,ni->n", delta, delta))
        return delta, distance

    def measure(self, x):
        _, distance = self._offset(x)
        h = np.where(distance < self.threshold, 1.0 - distance / self.threshold, 0.0)
        return h[:, None]

    def jacobian(self, x):
        delta, distance = self._offset(x)
        active = (distance < self.threshold) & (distance > 0.0)
        scale = np.zeros_like(distance)
        scale[active] = -1.0 / (self.threshold * distance[active])
        jac = np.zeros((x.shape[0], 1, 2 * self.dim))
        jac[:, 0, 0:2] = scale[:, None] * delta
        jac[:, 0, self.dim : self.dim + 2] = -scale[:, None] * delta
        return jac

    def precision(self, n):
        return isotropic_precision(n, 1, self.sigma)


@pytest.fixture(params=[0, 1, 2])
def rng(request):
    return np.random.default_rng(request.param)


# --------------------------------------------------------------------------------------------
# Jacobians against central finite differences
# --------------------------------------------------------------------------------------------


def test_sensor_jacobian(rng):
    """SensorFactor: h = x, J = I; the measurement is the observed rows."""
    observed = rng.normal(size=(N, 2))
    kind = SensorFactor(observed, (0.1, 1e-5))
    x = rng.normal(size=(N, 2)) * 20
    np.testing.assert_array_equal(kind.measure(x), x)
    assert_jacobian_matches(kind, x)
    np.testing.assert_array_equal(kind.measurement(N), observed)
    np.testing.assert_allclose(
        kind.precision(N), np.broadcast_to(np.diag([100.0, 1e10]), (N, 2, 2))
    )


def test_consensus_jacobian(rng):
    """ConsensusFactor: h = x^1 - x^2, precision s_c^-2 I."""
    kind = ConsensusFactor(2.0, 2)
    x = rng.normal(size=(N, 4)) * 10
    np.testing.assert_allclose(kind.measure(x), x[:, :2] - x[:, 2:])
    assert_jacobian_matches(kind, x)
    np.testing.assert_allclose(kind.precision(N), np.broadcast_to(np.eye(2) / 4.0, (N, 2, 2)))


def test_goal_target_jacobian(rng):
    """GoalTargetFactor: h = u (x - p) with a weight u and sigma per row."""
    target = rng.uniform(0, 100, size=(N, 2))
    weight = rng.uniform(0, 1, size=N)
    sigma = rng.uniform(0.1, 10, size=N)
    kind = GoalTargetFactor(target, weight, sigma)
    x = rng.uniform(0, 100, size=(N, 2))
    np.testing.assert_allclose(kind.measure(x), weight[:, None] * (x - target))
    assert_jacobian_matches(kind, x)
    np.testing.assert_allclose(kind.precision(N), np.eye(2) / sigma[:, None, None] ** 2)


def _distance_points(rng, dim, distance):
    """Joint states of two variables of `dim` whose positions are `distance` apart."""
    x = rng.normal(size=(len(distance), 2 * dim)) * 5
    angle = rng.uniform(0, 2 * np.pi, size=len(distance))
    x[:, dim : dim + 2] = x[:, 0:2] - distance[:, None] * np.stack([np.cos(angle), np.sin(angle)], 1)
    return x


@pytest.mark.parametrize("dim", [2, 4])
def test_distance_jacobian_inside_threshold(rng, dim):
    """The distance factor within the threshold: h = 1 - d / r and J matches finite
    differences; velocity components (dim 4) have zero derivative."""
    threshold = 2.2
    distance = rng.uniform(0.05, 0.95, size=N) * threshold
    kind = DistanceReference(dim, threshold, 0.01)
    x = _distance_points(rng, dim, distance)
    np.testing.assert_allclose(kind.measure(x)[:, 0], 1.0 - distance / threshold, atol=1e-12)
    assert_jacobian_matches(kind, x)
    jac = kind.jacobian(x)
    assert np.abs(jac[:, 0, 0:2]).max() > 0.0
    if dim == 4:
        np.testing.assert_array_equal(jac[:, :, [2, 3, 6, 7]], 0.0)
    np.testing.assert_allclose(kind.precision(N), np.full((N, 1, 1), 1e4))


@pytest.mark.parametrize("dim", [2, 4])
def test_distance_outside_threshold_is_inactive(rng, dim):
    """The distance factor at or beyond the threshold: h = 0, J = 0, and finite differences
    agree; DistanceFactor's potential there is zero."""
    threshold = 10.0
    distance = np.concatenate([[threshold], rng.uniform(1.01, 5.0, size=N - 1) * threshold])
    kind = DistanceReference(dim, threshold, 0.01)
    x = _distance_points(rng, dim, distance)
    x[0, dim : dim + 2] = x[0, 0:2] - np.array([threshold, 0.0])  # exactly at the threshold
    np.testing.assert_array_equal(kind.measure(x), 0.0)
    np.testing.assert_array_equal(kind.jacobian(x), 0.0)
    np.testing.assert_array_equal(numeric_jacobian(kind, x[1:]), 0.0)
    eta, lam = DistanceFactor(dim, threshold, 0.01).potential(x)
    np.testing.assert_array_equal(eta, 0.0)
    np.testing.assert_array_equal(lam, 0.0)


def test_distance_mixed_rows(rng):
    """Inside and outside rows in one stack are each handled on their own."""
    threshold = 2.0
    distance = np.array([0.5, 3.0, 1.5, 10.0])
    kind = DistanceReference(2, threshold, 0.01)
    x = _distance_points(rng, 2, distance)
    h = kind.measure(x)[:, 0]
    np.testing.assert_allclose(h, [0.75, 0.0, 0.25, 0.0], atol=1e-12)
    jac = kind.jacobian(x)
    assert np.abs(jac[[0, 2]]).max() > 0 and not jac[[1, 3]].any()
    assert_jacobian_matches(kind, x)


@pytest.mark.parametrize("dim", [2, 4])
def test_distance_potential_is_the_linearisation_of_its_h_and_jacobian(rng, dim):
    """DistanceFactor's compiled potential equals the generic linearisation
    (`FactorKind.potential`) of the reference h and J for rows inside, at and beyond the
    threshold and at one place."""
    threshold = 2.2
    distance = np.concatenate([[0.0, threshold], rng.uniform(0.02, 1.6, size=N - 2) * threshold])
    kind = DistanceFactor(dim, threshold, 0.05)
    x = _distance_points(rng, dim, distance)
    x[1, 0:2], x[1, dim : dim + 2] = [1.0, 3.0], [1.0 - threshold, 3.0]
    eta, lam = kind.potential(x)
    want_eta, want_lam = DistanceReference(dim, threshold, 0.05).potential(x)
    np.testing.assert_allclose(eta, want_eta, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(lam, want_lam, rtol=1e-12, atol=1e-9)
    assert not eta[:2].any() and not lam[:2].any()
    assert np.abs(lam[distance < threshold][2:]).max() > 0.0


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.25, 1.0, 3.0])
def test_dynamics_jacobian(rng, dt):
    """DynamicsFactor: h = [x_k + dt v_k - x_k+1 ; v_k - v_k+1] and its Jacobian, per-row dt."""
    dts = np.full(N, dt) * rng.uniform(0.5, 2.0, size=N)
    kind = DynamicsFactor(dts, 0.1)
    x = rng.normal(size=(N, 8)) * 5
    want = np.hstack([x[:, 0:2] + dts[:, None] * x[:, 2:4] - x[:, 4:6], x[:, 2:4] - x[:, 6:8]])
    np.testing.assert_allclose(kind.measure(x), want, rtol=1e-12)
    assert_jacobian_matches(kind, x)


# --------------------------------------------------------------------------------------------
# DynamicsFactor noise model
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma", [0.1, 1.0])
def test_dynamics_precision_is_inverse_of_constant_velocity_noise(sigma):
    """Precision = inv(Q kron s^2 I2), Q = [[dt^3/3, dt^2/2], [dt^2/2, dt]], order [x,y,vx,vy]."""
    dts = np.array([0.01, 0.1, 0.2, 0.5, 1.0, 2.5])
    kind = DynamicsFactor(dts, sigma)
    precision = kind.precision(len(dts))
    assert precision.shape == (len(dts), 4, 4)
    for row, dt in enumerate(dts):
        q = np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        covariance = np.kron(q, sigma**2 * np.eye(2))
        np.testing.assert_allclose(precision[row], np.linalg.inv(covariance), rtol=1e-9)
        np.testing.assert_allclose(precision[row] @ covariance, np.eye(4), atol=1e-9)
        np.testing.assert_allclose(precision[row], precision[row].T)


# --------------------------------------------------------------------------------------------
# Linearised potential of linear factors
# --------------------------------------------------------------------------------------------


def _expected_potential(J, L, z):
    jt_l = np.swapaxes(J, 1, 2) @ L
    return np.einsum("ndm,nm->nd", jt_l, z), jt_l @ J


def _assert_potential_independent_of_x0(kind, rng, z_effective, spread=100.0):
    """potential(x0) = (J^T L z, J^T L J) for several random x0 (z: measurement minus h(0))."""
    n, dims = z_effective.shape[0], kind.arity * kind.dim
    J = np.broadcast_to(kind.jacobian(np.zeros((n, dims))), (n, kind.size, dims))
    L = np.broadcast_to(kind.precision(n), (n, kind.size, kind.size))
    want_eta, want_lam = _expected_potential(J, L, z_effective)
    for _ in range(3):
        x0 = rng.normal(size=(n, dims)) * spread
        eta, lam = kind.potential(x0)
        # eta = J^T L (J x0 + z - h(x0)) cancels J x0 - h(x0): allow rounding of |lam| |x0|.
        scale = np.abs(want_eta).max() + np.abs(want_lam).max() * np.abs(x0).max()
        np.testing.assert_allclose(eta, want_eta, rtol=1e-9, atol=1e-13 * scale)
        np.testing.assert_allclose(lam, want_lam, rtol=1e-12, atol=1e-12 * np.abs(want_lam).max())


@pytest.mark.parametrize("arity,dim,size", [(1, 1, 1), (1, 3, 2), (2, 2, 3), (3, 2, 1)])
def test_linear_potential_is_independent_of_linearisation_point(rng, arity, dim, size):
    """A generic linear factor's potential is J^T L z and J^T L J at any x0."""
    J = rng.normal(size=(N, size, arity * dim))
    a = rng.normal(size=(N, size, size))
    L = a @ np.swapaxes(a, 1, 2) + np.eye(size)
    z = rng.normal(size=(N, size))
    _assert_potential_independent_of_x0(LinearFactor(J, z, L, arity, dim), rng, z)


def test_sensor_potential(rng):
    """SensorFactor is linear: potential = (L z, L) wherever it is linearised."""
    observed = rng.normal(size=(N, 2)) * 10
    kind = SensorFactor(observed, (0.1, 2.0))
    _assert_potential_independent_of_x0(kind, rng, observed)


def test_consensus_potential(rng):
    """ConsensusFactor is linear with z = 0: eta = 0, lam = L_c [[I, -I], [-I, I]]."""
    kind = ConsensusFactor(0.5, 2)
    _assert_potential_independent_of_x0(kind, rng, np.zeros((N, 2)))
    _, lam = kind.potential(rng.normal(size=(N, 4)))
    np.testing.assert_allclose(lam[0], 4.0 * np.block([[np.eye(2), -np.eye(2)], [-np.eye(2), np.eye(2)]]))


def test_dynamics_potential(rng):
    """DynamicsFactor is linear with z = 0: eta = 0 and lam = J^T Q^-1 J at any x0."""
    kind = DynamicsFactor(rng.uniform(0.05, 1.0, size=N), 0.1)
    _assert_potential_independent_of_x0(kind, rng, np.zeros((N, 4)), spread=10.0)


def test_goal_target_potential(rng):
    """GoalTargetFactor is affine, h = u x - u p: eta = J^T L u p, lam = u^2 L at any x0."""
    target = rng.uniform(0, 100, size=(N, 2))
    weight = rng.uniform(0.1, 1, size=N)
    kind = GoalTargetFactor(target, weight, rng.uniform(0.1, 2.0, size=N))
    _assert_potential_independent_of_x0(kind, rng, weight[:, None] * target)


@pytest.mark.parametrize("distance, active", [(2.4, True), (2.6, False)])
def test_the_planning_collision_factor_acts_within_safety_factor_robot_radii(distance, active):
    """The Planning layers' collision factor has r_s = planning.safety_factor r_R = 2.5 m for
    r_R = 1 m. Two states `distance` apart along x: within r_s, J = [1/r_s, 0, 0, 0, -1/r_s, 0,
    0, 0] and h = 1 - d / r_s, so lam_f[0, 0] = 1 / (r_s s_r)^2 = 1 / (2.5 * 0.005)^2 = 6400, and
    eta_f = J^T s_r^-2 (J x0 - h) with J x0 = -d / r_s, J x0 - h = -1: eta_f[0] = -1 / (r_s s_r^2)
    = -16000, eta_f[4] = +16000. Beyond r_s the potential is zero."""
    from swarm.config import PlanningParams
    from swarm.layers.planning import PlanningLayers

    layers = PlanningLayers(PlanningParams(), radius_m=1.0, max_speed_mps=5.0, dt_s=0.1, n_robots=2)
    eta, lam = layers.collision.potential(np.array([[0.0, 0.0, 1.0, 0.0, distance, 0.0, -1.0, 0.0]]))
    want_eta, want_lam = np.zeros(8), np.zeros((8, 8))
    if active:
        want_lam[np.ix_([0, 4], [0, 4])] = np.array([[1.0, -1.0], [-1.0, 1.0]]) * 6400.0
        want_eta[[0, 4]] = [-16000.0, 16000.0]
    np.testing.assert_allclose(lam[0], want_lam, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(eta[0], want_eta, rtol=1e-12, atol=1e-9)
