"""GBP against exact linear-Gaussian inference, distributed GBP against centralised, and kernels.

The exactness tests run random linear graphs through the engine's own arithmetic (the compiled
linearisation, `InterRobotRows` and its kernels, as the layers run a round) and compare with an
independent dense computation: the joint precision and information vector are assembled
directly from each factor's J, z and precision (not through the code under test) and solved
with numpy.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from conftest import Beliefs, LinearFactor, factor_to_variable, zero_non_finite_rows
from swarm.gbp.factors import ConsensusFactor, FactorKind, SensorFactor
from swarm.gbp.graph import InterRobotRows, row_key, scatter_messages, split_key
from swarm.gbp.kernels import compiled, information_from_moments, means
from swarm.layers import information_kernels

SEEDS = [0, 1, 2, 3]
DIMS = [1, 2, 4]


# --------------------------------------------------------------------------------------------
# Random linear Gaussian factor graphs, and GBP on them through the engine
# --------------------------------------------------------------------------------------------


class LinearStack(NamedTuple):
    """Linear factors h(x) = J x of one arity and measurement size m: their `variables`
    (n, arity), J (n, m, arity * d), z (n, m) and precision L (n, m, m)."""

    variables: np.ndarray
    J: np.ndarray
    z: np.ndarray
    L: np.ndarray


def pairwise_rows(stack: LinearStack, d: int) -> InterRobotRows:
    """A stack of pairwise factors as the engine holds the factors robots share, each graph
    variable a robot with one variable (variable 0): the factor between i and j is the row
    (owner i, neighbour j, 0), J = [J_i, J_j], and the row (owner j, neighbour i, 0), its slots
    swapped, J = [J_j, J_i]; the kind's per-row J, z and L are in the table's row order. The
    rows start with zero messages and zero remote sides."""
    i, j = stack.variables.T
    owner, neighbour = np.concatenate([i, j]), np.concatenate([j, i])
    key = row_key(owner, neighbour, 0)
    assert len(np.unique(key)) == len(key), "one factor of a stack per pair of variables"
    order = np.argsort(key)
    swapped = np.concatenate([stack.J[:, :, d:], stack.J[:, :, :d]], axis=2)
    kind = LinearFactor(
        np.concatenate([stack.J, swapped])[order], np.concatenate([stack.z, stack.z])[order],
        np.concatenate([stack.L, stack.L])[order], 2, d,
    )
    rows = InterRobotRows(kind)
    n = len(key)
    rows.replace(np.zeros(0, dtype=bool), key, np.zeros((n, d)), np.zeros((n, d, d)), np.zeros((n, d)))
    np.testing.assert_array_equal(rows.key, key[order])
    return rows


def iterate(prior_eta: np.ndarray, prior_lam: np.ndarray, stacks, iterations: int) -> tuple[Beliefs, int]:
    """Synchronous (flooding) GBP on the graph of `stacks` (`LinearStack`s) through the engine,
    as the layers run a round, every graph variable a robot with one variable: the unary
    factors' potentials (the kind's compiled linearisation) are added into the priors, as the
    Goal layer adds its target factors'; each pairwise stack is an `InterRobotRows` table
    (`pairwise_rows`). An iteration: the beliefs, priors plus every row's last message
    (`add_to`); each row's remote side, what its neighbour sends its owner (`to_recipients`:
    the neighbour's belief less the last message of the neighbour's row with the owner), loaded
    by `replace`; then every row's new message (`update`, `messages_to_owner`). So each message
    is computed from the beliefs and messages of the iteration before, as in textbook flooding
    (the unary factors, being in the priors, count from the first). Returns the final beliefs
    and the number of non-finite messages zeroed."""
    n, d = prior_eta.shape
    base_eta, base_lam = prior_eta.reshape(n, 1, d).copy(), prior_lam.reshape(n, 1, d, d).copy()
    tables = []
    for stack in stacks:
        if stack.variables.shape[1] == 1:
            eta_f, lam_f = LinearFactor(stack.J, stack.z, stack.L, 1, d).potential(np.zeros((len(stack.J), d)))
            scatter_messages(base_eta.reshape(n, d), base_lam.reshape(n, d, d), stack.variables[:, 0], eta_f, lam_f)
        else:
            tables.append(pairwise_rows(stack, d))

    def beliefs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        eta, lam = base_eta.copy(), base_lam.copy()
        for rows in tables:
            rows.add_to(slice(None), eta, lam)
        return eta, lam, means(eta.reshape(n, d), lam.reshape(n, d, d)).reshape(n, 1, d)

    non_finite = 0
    eta, lam, mean = beliefs()
    for _ in range(iterations):
        for rows in tables:
            remote_eta, remote_lam = rows.to_recipients(rows.neighbour, rows.owner, eta, lam, 0)
            rows.replace(np.zeros(len(rows), dtype=bool), rows.key, remote_eta, remote_lam, mean[rows.neighbour, 0])
            non_finite += int(rows.update(slice(None), mean).sum())
        eta, lam, mean = beliefs()
    return Beliefs(eta.reshape(n, d), lam.reshape(n, d, d), mean.reshape(n, d)), non_finite


def _random_spd(rng, n, m, scale=1.0):
    a = rng.normal(size=(n, m, m))
    return scale * (a @ np.swapaxes(a, 1, 2) / m + 0.5 * np.eye(m))


class Problem:
    """A linear Gaussian factor graph: priors, factor stacks (`LinearStack`), and its dense joint."""

    def __init__(self, n_vars, dim):
        self.n = n_vars
        self.d = dim
        self.prior_eta = np.zeros((n_vars, dim))
        self.prior_lam = np.zeros((n_vars, dim, dim))
        self.stacks = []
        self.joint_lam = np.zeros((n_vars * dim, n_vars * dim))
        self.joint_eta = np.zeros(n_vars * dim)

    def block(self, v):
        return slice(v * self.d, (v + 1) * self.d)

    def set_priors(self, eta, lam):
        self.prior_eta[:] = eta
        self.prior_lam[:] = lam
        for v in range(self.n):
            self.joint_lam[self.block(v), self.block(v)] += lam[v]
            self.joint_eta[self.block(v)] += eta[v]

    def add_linear_stack(self, variables, J, z, L):
        """Add a stack of linear factors, and its J^T L J / J^T L z to the dense joint."""
        variables = np.asarray(variables, dtype=np.int64).reshape(len(J), -1)
        self.stacks.append(LinearStack(variables, J, z, L))
        self.add_dense(variables, J, z, L)

    def add_dense(self, variables, J, z, L):
        idx_rows = [np.concatenate([np.arange(v * self.d, (v + 1) * self.d) for v in row])
                    for row in variables]
        for idx, j, zz, ll in zip(idx_rows, J, z, L):
            self.joint_lam[np.ix_(idx, idx)] += j.T @ ll @ j
            self.joint_eta[idx] += j.T @ ll @ zz

    def exact_mean(self):
        return np.linalg.solve(self.joint_lam, self.joint_eta).reshape(self.n, self.d)

    def exact_marginal_covariances(self):
        cov = np.linalg.inv(self.joint_lam)
        return np.stack([cov[self.block(v), self.block(v)] for v in range(self.n)])

    def walk_sum_radius(self):
        """Spectral radius of |R|, R = I - W Lambda W, W the block-diagonal inverse square root
        of Lambda's diagonal blocks; below 1 means the graph is (block) walk-summable."""
        w = np.zeros_like(self.joint_lam)
        for v in range(self.n):
            b = self.block(v)
            values, vectors = np.linalg.eigh(self.joint_lam[b, b])
            w[b, b] = vectors @ np.diag(values**-0.5) @ vectors.T
        r = np.eye(len(w)) - w @ self.joint_lam @ w
        return float(np.max(np.abs(np.linalg.eigvals(np.abs(r)))))


def random_problem(rng, edges, n_vars, dim, prior_strength=10.0, coupling=0.25, smoothness=2.0):
    """Strong random priors, a mix of unary factors (full and partial measurements, some variables
    observed twice) and weak pairwise factors on `edges` (full and rank-one measurements)."""
    p = Problem(n_vars, dim)
    lam = _random_spd(rng, n_vars, dim, prior_strength)
    mean = rng.normal(size=(n_vars, dim)) + 2.0
    p.set_priors(np.einsum("nij,nj->ni", lam, mean), lam)

    # Unary factors: full-size ones on a random subset, and partial (m < d or m = 1) ones.
    for m in sorted({dim, max(1, dim // 2)}):
        count = int(rng.integers(n_vars // 2, n_vars + 3))
        variables = rng.integers(0, n_vars, size=count)
        J = rng.normal(size=(count, m, dim))
        z = rng.normal(size=(count, m)) * 3.0
        p.add_linear_stack(variables, J, z, _random_spd(rng, count, m, 1.0))

    # Pairwise factors, split over two stacks of different measurement size (d and 1).
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    rng.shuffle(edges)
    split = len(edges) // 2
    # The full-size ones are smoothness-like (h ~ x_i - x_j, attractive, so loops reinforce
    # rather than cancel); the rank-one ones are random.
    smooth = np.hstack([np.eye(dim), -np.eye(dim)])
    for part, m in ((edges[:split], dim), (edges[split:], 1)):
        if len(part) == 0:
            continue
        J = coupling * rng.normal(size=(len(part), m, 2 * dim))
        if m == dim:
            J = J * 0.2 + smoothness * smooth
        z = rng.normal(size=(len(part), m))
        p.add_linear_stack(part, J, z, _random_spd(rng, len(part), m, 1.0))
    return p


def chain_edges(n):
    return [(i, i + 1) for i in range(n - 1)]


def tree_edges(rng, n):
    """Random recursive tree; each edge is written in a random orientation."""
    edges = []
    for child in range(1, n):
        parent = int(rng.integers(0, child))
        edges.append((parent, child) if rng.random() < 0.5 else (child, parent))
    return edges


def grid_edges(side):
    edges = []
    for r in range(side):
        for c in range(side):
            v = r * side + c
            if c + 1 < side:
                edges.append((v, v + 1))
            if r + 1 < side:
                edges.append((v, v + side))
    return edges


def build(family, seed, dim):
    rng = np.random.default_rng(1000 * seed + dim)
    if family == "chain":
        n = 10
        return random_problem(rng, chain_edges(n), n, dim)
    if family == "tree":
        n = 14
        return random_problem(rng, tree_edges(rng, n), n, dim)
    if family == "grid":
        side = 4
        return random_problem(rng, grid_edges(side), side * side, dim)
    raise ValueError(family)


def relative_error(got, want):
    return float(np.linalg.norm(got - want) / np.linalg.norm(want))


ITERATIONS = {"chain": 40, "tree": 40, "grid": 80}


# --------------------------------------------------------------------------------------------
# GBP is exact on linear Gaussian graphs
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("family", ["chain", "tree", "grid"])
def test_gbp_means_match_dense_solution(family, dim, seed):
    """GBP means equal the exact joint solution (relative error < 1e-6) on chains, trees and
    walk-summable loopy grids, with unary and pairwise factors of several measurement sizes."""
    problem = build(family, seed, dim)
    if family == "grid":
        assert problem.walk_sum_radius() < 1.0, "test graph must be walk-summable"
    beliefs, non_finite = iterate(
        problem.prior_eta, problem.prior_lam, problem.stacks, ITERATIONS[family]
    )
    assert non_finite == 0
    assert relative_error(beliefs.mean, problem.exact_mean()) < 1e-6


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("dim", DIMS)
@pytest.mark.parametrize("family", ["chain", "tree"])
def test_gbp_marginal_covariances_exact_on_trees(family, dim, seed):
    """On chains and trees, inverse belief precisions equal the dense marginal covariances."""
    problem = build(family, seed, dim)
    beliefs, _ = iterate(problem.prior_eta, problem.prior_lam, problem.stacks, ITERATIONS[family])
    got = np.linalg.inv(beliefs.lam)
    want = problem.exact_marginal_covariances()
    errors = np.linalg.norm(got - want, axis=(1, 2)) / np.linalg.norm(want, axis=(1, 2))
    assert errors.max() < 1e-6


def test_comparison_detects_unconverged_gbp():
    """Sanity check of the harness itself: too few iterations, or a dropped factor, fail it."""
    problem = build("grid", 0, 2)
    beliefs, _ = iterate(problem.prior_eta, problem.prior_lam, problem.stacks, 2)
    assert relative_error(beliefs.mean, problem.exact_mean()) > 1e-4
    problem = build("grid", 0, 2)
    beliefs, _ = iterate(problem.prior_eta, problem.prior_lam, problem.stacks[:-1], 80)
    assert relative_error(beliefs.mean, problem.exact_mean()) > 1e-4


@pytest.mark.parametrize("seed", SEEDS[:2])
@pytest.mark.parametrize("dim", DIMS)
def test_grid_is_genuinely_loopy(dim, seed):
    """On the loopy grids GBP means are exact but its variances are not (as theory says): this
    shows the grid test exercises loops rather than a tree in disguise."""
    problem = build("grid", seed, dim)
    beliefs, _ = iterate(problem.prior_eta, problem.prior_lam, problem.stacks, ITERATIONS["grid"])
    got = np.linalg.inv(beliefs.lam)
    assert relative_error(got, problem.exact_marginal_covariances()) > 1e-6


def test_tree_converges_within_diameter_iterations():
    """On a chain of n variables flooding GBP is exact after n - 1 iterations (up to rounding)."""
    problem = build("chain", 5, 2)
    beliefs, _ = iterate(problem.prior_eta, problem.prior_lam, problem.stacks, problem.n - 1)
    assert relative_error(beliefs.mean, problem.exact_mean()) < 1e-10


# --------------------------------------------------------------------------------------------
# Distributed halves of inter-robot factors equal the centralised graph
# --------------------------------------------------------------------------------------------

CELLS = 5
D = 4
SENSOR_SIGMAS = (1e-5, 1e-5, 0.1, 1e-5)  # the paper's s_p, s_p, s_psi (exploration), s_z: its 4-D cell variable
CONSENSUS_SIGMA = 1.0


class FactorStack:
    """Factors of one kind between one graph's own variables, for the reference GBP of the
    distributed tests: each update the tests' Schur complement, `factor_to_variable`, on every
    row (the rows shared with neighbours go through the engine's own `InterRobotRows`)."""

    def __init__(self, kind: FactorKind, variables: np.ndarray):
        self.kind = kind
        self.variables = np.asarray(variables, dtype=np.int64).reshape(-1, kind.arity)
        n, k, d = self.variables.shape[0], kind.arity, kind.dim
        self.msg_eta = np.zeros((n, k, d))
        self.msg_lam = np.zeros((n, k, d, d))

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        d = self.kind.dim
        scatter_messages(eta, lam, self.variables.reshape(-1), self.msg_eta.reshape(-1, d), self.msg_lam.reshape(-1, d, d))

    def update(self, beliefs: Beliefs) -> int:
        n, k = self.variables.shape
        eta_in = beliefs.eta[self.variables] - self.msg_eta
        lam_in = beliefs.lam[self.variables] - self.msg_lam
        eta_f, lam_f = self.kind.potential(beliefs.mean[self.variables].reshape(n, k * self.kind.dim))
        self.msg_eta, self.msg_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in)
        return int(zero_non_finite_rows(self.msg_eta, self.msg_lam).sum())


def beliefs_of(prior_eta: np.ndarray, prior_lam: np.ndarray, stacks) -> Beliefs:
    """Prior plus the last messages of every stack (a robot's `InterRobotRows` as robot 0 of
    its process)."""
    eta = prior_eta.copy()
    lam = prior_lam.copy()
    for stack in stacks:
        if isinstance(stack, InterRobotRows):
            stack.add_to(slice(None), eta[None], lam[None])
        else:
            stack.add_to(eta, lam)
    return Beliefs.of(eta, lam)


def update(stack, beliefs: Beliefs) -> int:
    """A stack's new messages, by the update the layers run; returns the non-finite count."""
    if isinstance(stack, InterRobotRows):
        return int(stack.update(slice(None), beliefs.mean[None]).sum())
    return stack.update(beliefs)


def iterate_reference(prior_eta: np.ndarray, prior_lam: np.ndarray, stacks, iterations: int) -> tuple[Beliefs, int]:
    """Synchronous (flooding) GBP by the tests' reference arithmetic over `FactorStack`s (the
    centralised graph of the distributed tests): every stack updates from the same beliefs,
    then beliefs are recomputed. Returns the final beliefs and the number of non-finite
    messages zeroed."""
    non_finite = 0
    beliefs = beliefs_of(prior_eta, prior_lam, stacks)
    for _ in range(iterations):
        for stack in stacks:
            non_finite += update(stack, beliefs)
        beliefs = beliefs_of(prior_eta, prior_lam, stacks)
    return beliefs, non_finite


class Robot:
    """One robot of the distributed test: weak priors, sensor stack, inter-robot rows (the
    robot is robot 0 of its process)."""

    def __init__(self, rng, ident, observed_cells):
        self.ident = ident
        centres = rng.uniform(0, 50, size=(CELLS, 2))
        mean = np.hstack([centres, np.ones((CELLS, 1)), np.zeros((CELLS, 1))])
        mean += rng.normal(scale=0.5, size=mean.shape)
        self.prior_eta, self.prior_lam = information_from_moments(mean, np.array([10, 10, 3, 3.0]))
        observed = np.hstack([
            centres[observed_cells] + 0.0,
            rng.uniform(0, 1, size=(len(observed_cells), 1)),
            np.ones((len(observed_cells), 1)),
        ])
        self.sensor_kind = SensorFactor(observed, SENSOR_SIGMAS)
        self.sensor = FactorStack(self.sensor_kind, np.asarray(observed_cells))
        self.inter = InterRobotRows(ConsensusFactor(CONSENSUS_SIGMA, 4))

    def beliefs(self):
        return beliefs_of(self.prior_eta, self.prior_lam, [self.sensor, self.inter])


def _robots(seed):
    rng = np.random.default_rng(seed)
    a = Robot(rng, 7, [0, 1, 2, 2])  # cell 2 observed twice
    b = Robot(rng, 3, [2, 3, 4])
    return a, b


def _centralised(a, b, shared):
    """One graph with 2 * CELLS variables: A's are 0..4, B's are 5..9."""
    prior_eta = np.concatenate([a.prior_eta, b.prior_eta])
    prior_lam = np.concatenate([a.prior_lam, b.prior_lam])
    sensor_a = FactorStack(a.sensor_kind, a.sensor.variables)
    sensor_b = FactorStack(b.sensor_kind, b.sensor.variables + CELLS)
    pairs = np.stack([shared, shared + CELLS], axis=1)
    consensus = FactorStack(ConsensusFactor(CONSENSUS_SIGMA, 4), pairs)
    return prior_eta, prior_lam, [sensor_a, sensor_b, consensus]


def _dense(a, b, shared):
    n = 2 * CELLS * D
    lam = np.zeros((n, n))
    eta = np.zeros(n)
    for offset, robot in ((0, a), (CELLS, b)):
        for v in range(CELLS):
            s = slice((offset + v) * D, (offset + v + 1) * D)
            lam[s, s] += robot.prior_lam[v]
            eta[s] += robot.prior_eta[v]
        precision = np.diag(robot.sensor_kind.sigma ** -2.0)
        for row, v in enumerate(robot.sensor.variables[:, 0]):
            s = slice((offset + v) * D, (offset + v + 1) * D)
            lam[s, s] += precision
            eta[s] += precision @ robot.sensor_kind.observed[row]
    J = np.hstack([np.eye(D), -np.eye(D)])
    L = np.eye(D) / CONSENSUS_SIGMA**2
    for v in shared:
        idx = np.r_[v * D : (v + 1) * D, (CELLS + v) * D : (CELLS + v + 1) * D]
        lam[np.ix_(idx, idx)] += J.T @ L @ J
    return np.linalg.solve(lam, eta).reshape(2 * CELLS, D)


def _distributed_round(a, b, shared):
    """Both robots send variable-to-factor messages of every cell, each takes the other's of
    the shared cells as its rows' remote sides, recompute beliefs (prior + sensor +
    inter-robot rows), then update their stacks."""
    beliefs = {a.ident: a.beliefs(), b.ident: b.beliefs()}
    sent = {}
    for me, other in ((a, b), (b, a)):
        own = beliefs[me.ident]
        eta, lam = me.inter.to_recipients(np.array([0]), np.array([other.ident]), own.eta[None], own.lam[None], 0)
        sent[me.ident] = (eta[shared], lam[shared], own.mean[shared])
    for me, other in ((a, b), (b, a)):
        eta, lam, mean = sent[other.ident]
        me.inter.replace(np.zeros(len(me.inter), dtype=bool), row_key(0, other.ident, shared), eta, lam, mean)
    for me in (a, b):
        # Receiving only replaces remote sides: the own beliefs are unchanged by it.
        after = me.beliefs()
        np.testing.assert_array_equal(after.eta, beliefs[me.ident].eta)
        np.testing.assert_array_equal(after.lam, beliefs[me.ident].lam)
        me.sensor.update(after)
        assert update(me.inter, after) == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("shared", [[0, 1, 2, 3, 4], [1, 2, 4]], ids=["all", "subset"])
def test_distributed_halves_equal_centralised_and_exact(seed, shared):
    """Two robots exchanging inter-robot consensus messages reach the centralised GBP means and
    the dense exact solution (relative 1e-8)."""
    shared = np.asarray(shared, dtype=np.int64)
    a, b = _robots(seed)
    prior_eta, prior_lam, stacks = _centralised(a, b, shared)
    central, non_finite = iterate_reference(prior_eta, prior_lam, stacks, 20)
    assert non_finite == 0
    exact = _dense(a, b, shared)
    assert relative_error(central.mean, exact) < 1e-8

    for _ in range(20):
        _distributed_round(a, b, shared)
    distributed = np.concatenate([a.beliefs().mean, b.beliefs().mean])
    assert relative_error(distributed, central.mean) < 1e-8
    assert relative_error(distributed, exact) < 1e-8
    # The consensus actually pulls: the shared cells' psi differs from a no-consensus solve.
    alone = _dense(a, b, np.zeros(0, dtype=np.int64))
    assert relative_error(alone, exact) > 1e-6


def test_distributed_belief_precisions_equal_centralised():
    """The distributed robots' belief precisions equal those of the centralised graph."""
    shared = np.arange(CELLS)
    a, b = _robots(4)
    prior_eta, prior_lam, stacks = _centralised(a, b, shared)
    central, _ = iterate_reference(prior_eta, prior_lam, stacks, 20)
    for _ in range(20):
        _distributed_round(a, b, shared)
    lam = np.concatenate([a.beliefs().lam, b.beliefs().lam])
    assert relative_error(lam, central.lam) < 1e-10


# --------------------------------------------------------------------------------------------
# InterRobotRows bookkeeping
# --------------------------------------------------------------------------------------------


def _tag(owner, neighbour, variable):
    return 1000.0 * owner + 100.0 * neighbour + variable


def _remote_sides(owner, neighbour, variable, shift=0.0):
    """Remote (eta, lam, mean) rows whose values encode (owner, neighbour, variable); lam is the
    tag times the identity."""
    tags = _tag(np.asarray(owner), np.asarray(neighbour), np.asarray(variable)) + shift
    eta = np.repeat(tags[:, None], D, axis=1)
    return eta, tags[:, None, None] * np.eye(D), -eta


def _replace(rows, kept, owner, neighbour, variable, shift=0.0):
    owner, neighbour, variable = (np.asarray(x, dtype=np.int64) for x in (owner, neighbour, variable))
    rows.replace(np.asarray(kept, dtype=bool), row_key(owner, neighbour, variable), *_remote_sides(owner, neighbour, variable, shift))


def _rows(owner, neighbour, variable):
    """Rows of a consensus factor table, their last messages to the owners' variables tagged
    with minus each row's (owner, neighbour, variable)."""
    rows = InterRobotRows(ConsensusFactor(1.0, 4))
    _replace(rows, [], owner, neighbour, variable)
    tags = -_tag(rows.owner, rows.neighbour, rows.variable)
    rows.msg_eta[:] = tags[:, None]
    rows.msg_lam[:] = tags[:, None, None] * np.eye(D)
    return rows


def test_rows_come_sorted_by_owner_then_neighbour_then_variable():
    """New rows come out sorted by (owner, neighbour, variable), their remote sides with them
    and zero last messages."""
    rows = InterRobotRows(ConsensusFactor(1.0, 4))
    _replace(rows, [], [1, 0, 1, 0, 0, 1], [5, 2, 2, 9, 2, 5], [3, 4, 1, 2, 1, 0])
    np.testing.assert_array_equal(rows.owner, [0, 0, 0, 1, 1, 1])
    np.testing.assert_array_equal(rows.neighbour, [2, 2, 9, 2, 5, 5])
    np.testing.assert_array_equal(rows.variable, [1, 4, 2, 1, 0, 3])
    eta, lam, mean = _remote_sides(rows.owner, rows.neighbour, rows.variable)
    np.testing.assert_array_equal(rows.remote_eta, eta)
    np.testing.assert_array_equal(rows.remote_lam, lam)
    np.testing.assert_array_equal(rows.remote_mean, mean)
    assert not rows.msg_eta.any() and not rows.msg_lam.any()
    assert rows.run(1, 5) == slice(4, 6) and rows.run(0, 5) == slice(2, 2)


def test_replaced_rows_keep_their_messages_and_the_rest_go():
    """A row sent again keeps its last message and takes the new remote side; a kept row stays
    as it was; a new row has a zero message; a row neither kept nor sent again goes."""
    rows = _rows([0, 0, 0, 0, 1], [2, 2, 5, 9, 5], [1, 4, 3, 2, 0])
    # Owner 0: neighbour 2's rows kept, 5 re-sends variable 3 and adds 7, 9 goes; owner 1 keeps its row.
    _replace(rows, [True, True, False, False, True], [0, 0], [5, 5], [7, 3], shift=0.5)
    np.testing.assert_array_equal(rows.owner, [0, 0, 0, 0, 1])
    np.testing.assert_array_equal(rows.neighbour, [2, 2, 5, 5, 5])
    np.testing.assert_array_equal(rows.variable, [1, 4, 3, 7, 0])
    messages = np.array([-_tag(0, 2, 1), -_tag(0, 2, 4), -_tag(0, 5, 3), 0.0, -_tag(1, 5, 0)])
    np.testing.assert_array_equal(rows.msg_eta, np.repeat(messages[:, None], D, axis=1))
    np.testing.assert_array_equal(rows.msg_lam, messages[:, None, None] * np.eye(D))
    remote = np.array([_tag(0, 2, 1), _tag(0, 2, 4), _tag(0, 5, 3) + 0.5, _tag(0, 5, 7) + 0.5, _tag(1, 5, 0)])
    np.testing.assert_array_equal(rows.remote_eta, np.repeat(remote[:, None], D, axis=1))
    np.testing.assert_array_equal(rows.remote_lam, remote[:, None, None] * np.eye(D))
    np.testing.assert_array_equal(rows.remote_mean, -np.repeat(remote[:, None], D, axis=1))


def test_the_very_rows_held_coming_again_keep_their_messages_and_take_the_new_remote_sides():
    """A replace of exactly the rows held (the usual Planning round) changes only the remote
    sides: each row keeps its last message to the owner's variable."""
    rows = _rows([0, 0, 1], [2, 2, 5], [1, 4, 3])
    messages = rows.msg_eta.copy()
    _replace(rows, [False] * 3, [1, 0, 0], [5, 2, 2], [3, 4, 1], shift=0.5)
    np.testing.assert_array_equal(rows.msg_eta, messages)
    np.testing.assert_array_equal(rows.remote_eta[:, 0], [_tag(0, 2, 1) + 0.5, _tag(0, 2, 4) + 0.5, _tag(1, 5, 3) + 0.5])


@pytest.mark.parametrize("seed", range(4))
def test_a_replace_keeps_and_brings_rows_as_a_table_by_key_would(seed):
    """Random tables and rounds against a dictionary of rows by key: the rows kept stay whole,
    every row sent (again or new) takes its remote side and keeps the message its key had, if
    any, and the table comes out in key order."""
    rng = np.random.default_rng(seed)
    owner, neighbour, variable = (axis.ravel() for axis in np.meshgrid(np.arange(5), np.arange(7), np.arange(9), indexing="ij"))
    every = rng.permutation(row_key(owner, neighbour, variable))
    held = np.sort(every[: rng.integers(0, 60)])
    rows = _rows(*split_key(held))
    rows.remote_eta[:] = rng.normal(size=rows.remote_eta.shape)
    before = {int(k): (rows.msg_eta[i].copy(), rows.remote_eta[i].copy()) for i, k in enumerate(rows.key.tolist())}
    kept = rng.random(len(held)) < 0.5
    candidates = np.concatenate([held[~kept], every[60:]])
    sent = rng.permutation(candidates)[: rng.integers(0, 40)]
    owner, neighbour, variable = split_key(sent)
    eta, lam, mean = _remote_sides(owner, neighbour, variable, shift=0.25)
    rows.replace(kept, sent, eta, lam, mean)
    expected = {int(k): before[int(k)] for k in held[kept].tolist()}
    for k, e in zip(sent.tolist(), eta):
        expected[k] = (before[k][0] if k in before else np.zeros(D), e)
    assert rows.key.tolist() == sorted(expected)
    np.testing.assert_array_equal(rows.msg_eta, np.array([expected[k][0] for k in sorted(expected)]).reshape(-1, D))
    np.testing.assert_array_equal(rows.remote_eta, np.array([expected[k][1] for k in sorted(expected)]).reshape(-1, D))
    np.testing.assert_array_equal(np.column_stack(split_key(rows.key)), np.column_stack([rows.owner, rows.neighbour, rows.variable]))


def test_messages_to_recipients_subtract_only_the_rows_with_that_recipient():
    """What an owner sends a recipient: each variable from `first` on, its belief less the last
    message of the owner's row with that recipient for it; the whole belief without a row. The
    rows of other owners with that recipient change nothing."""
    rows = _rows([0, 0, 0, 1], [1, 1, 2, 1], [0, 3, 1, 2])
    rng = np.random.default_rng(0)
    eta = rng.normal(size=(2, CELLS, D))
    lam = rng.normal(size=(2, CELLS, D, D))
    owner, recipient = np.array([0, 0, 1, 1]), np.array([1, 2, 1, 2])
    out_eta, out_lam = rows.to_recipients(owner, recipient, eta, lam, 1)
    n = CELLS - 1
    assert out_eta.shape == (4 * n, D) and out_lam.shape == (4 * n, D, D)
    held = {(0, 1, 3): -_tag(0, 1, 3), (0, 2, 1): -_tag(0, 2, 1), (1, 1, 2): -_tag(1, 1, 2)}
    for pair, (o, r) in enumerate(zip(owner, recipient)):
        for place, v in enumerate(range(1, CELLS)):
            message = held.get((o, r, v), 0.0)
            np.testing.assert_array_equal(out_eta[pair * n + place], eta[o, v] - message)
            np.testing.assert_array_equal(out_lam[pair * n + place], lam[o, v] - message * np.eye(D))


def test_row_updates_and_sums_reach_only_the_rows_asked_for():
    """`update` and `add_to` of some rows leave the others' messages and sums alone: two owners
    of one table, each updated alone, get what a table of its own gives."""
    rng = np.random.default_rng(3)
    kind = ConsensusFactor(1.0, 4)
    mean = rng.normal(size=(2, CELLS, D))
    together = InterRobotRows(kind)
    _replace(together, [], [0, 0, 1], [4, 4, 3], [0, 2, 1])
    alone = [InterRobotRows(kind), InterRobotRows(kind)]
    _replace(alone[0], [], [0, 0], [4, 4], [0, 2])
    _replace(alone[1], [], [0], [3], [1])
    for side in ("remote_eta", "remote_lam", "remote_mean"):
        getattr(alone[1], side)[:] = getattr(together, side)[2:]
    counts = together.update(together.owner == 1, mean)
    np.testing.assert_array_equal(counts, [0, 0])
    assert not together.msg_eta[:2].any()
    alone[1].update(slice(None), mean[1:])
    np.testing.assert_array_equal(together.msg_eta[2:], alone[1].msg_eta)
    assert together.msg_eta[2].any()
    together.update(together.owner == 0, mean)
    alone[0].update(slice(None), mean[:1])
    np.testing.assert_array_equal(together.msg_lam[:2], alone[0].msg_lam)
    sums_eta, sums_lam = np.zeros((2, CELLS, D)), np.zeros((2, CELLS, D, D))
    together.add_to(together.owner == 1, sums_eta, sums_lam)
    assert not sums_eta[0].any() and not sums_lam[0].any()
    np.testing.assert_array_equal(sums_eta[1, 1], together.msg_eta[2])
    np.testing.assert_array_equal(sums_lam[1, 1], together.msg_lam[2])
    assert not np.delete(sums_eta[1], 1, axis=0).any()
    with pytest.raises(ValueError, match="C-contiguous"):
        together.add_to(slice(None), np.zeros((2, CELLS, 2 * D))[:, :, :D], sums_lam)


# --------------------------------------------------------------------------------------------
# Kernels
# --------------------------------------------------------------------------------------------


def _dense_factor_message(eta_f, lam_f, eta_in, lam_in, target):
    """Message to `target`: factor + other slots' incoming, marginalised by explicit inversion."""
    k, d = eta_in.shape
    lam = lam_f.copy()
    eta = eta_f.copy()
    for slot in range(k):
        if slot != target:
            s = slice(slot * d, (slot + 1) * d)
            lam[s, s] += lam_in[slot]
            eta[s] += eta_in[slot]
    a = np.arange(target * d, (target + 1) * d)
    b = np.setdiff1d(np.arange(k * d), a)
    inv_bb = np.linalg.inv(lam[np.ix_(b, b)])
    msg_lam = lam[np.ix_(a, a)] - lam[np.ix_(a, b)] @ inv_bb @ lam[np.ix_(b, a)]
    msg_eta = eta[a] - lam[np.ix_(a, b)] @ inv_bb @ eta[b]
    return msg_eta, msg_lam


def _messages_to_owner(eta_f, lam_f, remote_eta, remote_lam):
    """`compiled.messages_to_owner` into new arrays: (msg_eta, msg_lam, bad)."""
    m, d = remote_eta.shape
    msg_eta, msg_lam, bad = np.full((m, d), np.nan), np.full((m, d, d), np.nan), np.ones(m, dtype=bool)
    compiled().messages_to_owner(eta_f, lam_f, remote_eta, remote_lam, msg_eta, msg_lam, bad)
    return msg_eta, msg_lam, bad


@pytest.mark.parametrize("d", [1, 2, 4])
def test_messages_to_owner_match_dense_schur_complement(d):
    """The compiled message of a pairwise factor to its owner's variable equals an explicit
    marginalisation of the potential plus the neighbour's side onto slot 0, whatever the
    owner's side; a row whose potential is zero gets a zero message."""
    rng = np.random.default_rng(d)
    n = 5
    J = rng.normal(size=(n, d, 2 * d))
    lam_f = np.swapaxes(J, 1, 2) @ _random_spd(rng, n, d) @ J + 0.1 * np.eye(2 * d)
    eta_f = rng.normal(size=(n, 2 * d))
    lam_in = _random_spd(rng, n * 2, d).reshape(n, 2, d, d)
    eta_in = rng.normal(size=(n, 2, d))
    eta_f[1], lam_f[1] = 0.0, 0.0
    msg_eta, msg_lam, bad = _messages_to_owner(eta_f, lam_f, eta_in[:, 1], lam_in[:, 1])
    assert not bad.any()
    assert not msg_eta[1].any() and not msg_lam[1].any()
    for row in (0, 2, 3, 4):
        want_eta, want_lam = _dense_factor_message(eta_f[row], lam_f[row], eta_in[row], lam_in[row], 0)
        np.testing.assert_allclose(msg_eta[row], want_eta, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(msg_lam[row], want_lam, rtol=1e-10, atol=1e-12)
        other_eta, other_lam = eta_in[row].copy(), lam_in[row].copy()
        other_eta[0] += 5.0
        other_lam[0] *= 3.0
        other_want_eta, other_want_lam = _dense_factor_message(eta_f[row], lam_f[row], other_eta, other_lam, 0)
        np.testing.assert_allclose(msg_eta[row], other_want_eta, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(msg_lam[row], other_want_lam, rtol=1e-10, atol=1e-12)


def test_messages_to_owner_zero_potential_and_singular_rows_give_zero_messages():
    """A row whose potential is all zero gives a zero message without a solve, and is not bad;
    a row whose Schur solve is singular gives a zero message and is marked bad; the regular row
    between them is untouched by either."""
    d = 2
    lam_f = np.zeros((3, 2 * d, 2 * d))
    eta_f = np.ones((3, 2 * d))
    eta_f[0] = 0.0
    lam_f[1] = np.eye(2 * d)
    lam_f[2, :d, :d] = np.eye(d)  # only the own block: the neighbour's copy has nothing
    remote_eta, remote_lam = np.zeros((3, d)), np.zeros((3, d, d))
    with np.errstate(all="ignore"):
        msg_eta, msg_lam, bad = _messages_to_owner(eta_f, lam_f, remote_eta, remote_lam)
    np.testing.assert_array_equal(bad, [False, False, True])
    assert not msg_eta[0].any() and not msg_lam[0].any()
    assert not msg_eta[2].any() and not msg_lam[2].any()
    np.testing.assert_allclose(msg_lam[1], np.eye(d))
    np.testing.assert_allclose(msg_eta[1], np.ones(d))


def test_means_round_trip_information_from_moments():
    """means(information_from_moments(mu, sigma)) == mu, for shared and per-row sigmas."""
    rng = np.random.default_rng(11)
    mu = rng.normal(size=(6, 4)) * 10
    sigma = np.array([1e-5, 0.1, 3.0, 1000.0])
    eta, lam = information_from_moments(mu, sigma)
    np.testing.assert_allclose(means(eta, lam), mu, rtol=1e-12)
    np.testing.assert_allclose(np.diagonal(lam, axis1=1, axis2=2), np.broadcast_to(sigma**-2, mu.shape))
    per_row = rng.uniform(0.1, 5.0, size=mu.shape)
    eta, lam = information_from_moments(mu, per_row)
    np.testing.assert_allclose(means(eta, lam), mu, rtol=1e-12)
    np.testing.assert_allclose(np.diagonal(lam, axis1=1, axis2=2), per_row**-2)
    assert means(np.zeros((0, 4)), np.zeros((0, 4, 4))).shape == (0, 4)


def _consensus_messages(sigma: float, other_eta: np.ndarray, other_lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The messages of consensus rows, new (zero last messages), one per row of the
    neighbours' sides, through the Information layer's kernel: each row adds to a sum of its
    own, which is then its message."""
    n, d = other_eta.shape
    eta_f, lam_f = ConsensusFactor(sigma, 4).uniform_potential
    rows = np.arange(n)
    msg_eta, msg_lam, sum_eta, sum_lam = (np.zeros((n, d)) for _ in range(4))
    non_finite = np.zeros(n, dtype=np.int64)
    recent = np.zeros((0, d))
    information_kernels.consensus_update(
        np.zeros(n, dtype=bool), rows, rows, rows, other_eta, other_lam, eta_f[0], lam_f[0], msg_eta, msg_lam, recent, recent,
        sum_eta, sum_lam, non_finite,
    )
    np.testing.assert_array_equal(sum_eta, msg_eta)
    np.testing.assert_array_equal(sum_lam, msg_lam)
    return msg_eta, msg_lam


def _diagonal_means(eta: np.ndarray, lam: np.ndarray, before: np.ndarray) -> np.ndarray:
    """Means of diagonal beliefs (eta, lam) through the Information layer's kernel, each
    variable's belief its own sum, where the means were `before`."""
    zeros = np.zeros_like(eta)
    mean = before.copy()
    information_kernels.refresh_means(np.arange(len(eta)), zeros, zeros, zeros, zeros, eta, lam, mean)
    return mean


def test_diagonal_kernels_give_the_general_paths_numbers():
    """The Information layer's compiled consensus messages and diagonal means equal the general
    dense Schur complement and solve."""
    rng = np.random.default_rng(5)
    n, d = 300, 4
    kind = ConsensusFactor(0.7, 4)
    x0 = rng.normal(size=(n, 2 * d)) * 50.0
    eta_f, lam_f = kind.potential(x0)
    reference_eta, reference_lam = FactorKind.potential(kind, x0)
    np.testing.assert_array_equal(eta_f, reference_eta)
    np.testing.assert_array_equal(lam_f, reference_lam)
    eta_in = rng.normal(size=(n, 2, d))
    lam_in = np.zeros((n, 2, d, d))
    lam_in[:, :, range(d), range(d)] = rng.uniform(1e-4, 1e6, size=(n, 2, d))
    general_eta, general_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
    eta, diagonal = _consensus_messages(0.7, eta_in[:, 1], lam_in[:, 1][:, range(d), range(d)])
    np.testing.assert_allclose(eta, general_eta[:, 0], rtol=1e-14, atol=0)
    np.testing.assert_allclose(diagonal, general_lam[:, 0][:, range(d), range(d)], rtol=1e-14, atol=0)
    off_diagonal = general_lam[:, 0] * (1 - np.eye(d))
    assert not off_diagonal.any()
    beliefs_eta, beliefs_lam = eta_in[:, 0], lam_in[:, 0]
    beliefs_diagonals = beliefs_lam[:, range(d), range(d)]
    before = rng.normal(size=(n, d))
    np.testing.assert_allclose(_diagonal_means(beliefs_eta, beliefs_diagonals, before), means(beliefs_eta, beliefs_lam), rtol=1e-15, atol=0)


def test_a_non_finite_consensus_message_is_zeroed_and_counted():
    """A neighbour's side that gives a message that is not a number gives a zero message (here
    to a row of the recent level), counted against the row's owner, and adds nothing to the
    sum; the other rows (here of the main level) are untouched by it."""
    eta_f, lam_f = ConsensusFactor(1.0, 4).uniform_potential
    other_eta = np.array([[0.1, 0.2, 0.3, 0.4], [np.nan, 0.0, 0.0, 0.0]])
    other_lam = np.ones((2, 4))
    msg_eta, msg_lam, sums_eta, sums_lam = (np.zeros((2, 4)) for _ in range(4))
    non_finite = np.zeros(3, dtype=np.int64)
    recent_eta, recent_lam = np.zeros((1, 4)), np.zeros((1, 4))
    information_kernels.consensus_update(
        np.array([False, True]), np.array([0, 0]), np.array([0, 1]), np.array([0, 2]), other_eta, other_lam, eta_f[0], lam_f[0],
        msg_eta, msg_lam, recent_eta, recent_lam, sums_eta, sums_lam, non_finite,
    )
    assert non_finite.tolist() == [0, 0, 1]
    assert not recent_eta.any() and not recent_lam.any() and not sums_eta[1].any() and not sums_lam[1].any()
    assert not msg_eta[1].any() and not msg_lam[1].any()
    np.testing.assert_allclose(msg_eta[0], other_eta[0] / 2.0, rtol=1e-15)


@pytest.mark.parametrize("sigma", [1.0, 0.7, 0.3, 0.01])
def test_a_flat_message_through_a_consensus_factor_stays_exactly_flat(sigma):
    """Zero precision and zero eta on a component from the neighbour give exactly zero on that
    component of the message, whatever s_c (at s_c = 0.3 the general solve leaves a residue
    near 2e-15), and a belief of zero precision keeps the mean it showed, not 0 / 0."""
    other_eta = np.array([[0.0, 0.0, 0.3, 0.0], [1.0, 2.0, 0.0, 0.0]])
    other_lam = np.array([[0.0, 0.0, 5.0, 0.0], [1e10, 1e10, 0.0, 0.0]])
    eta, lam = _consensus_messages(sigma, other_eta, other_lam)
    flat = other_lam == 0.0
    assert np.all(eta[flat] == 0.0) and np.all(lam[flat] == 0.0) and np.all(lam[~flat] > 0.0)
    shown = np.array([[5.0, 5.0, 1.0, 0.0]] * 2)
    mean = _diagonal_means(eta, lam, shown)
    np.testing.assert_array_equal(mean[flat], shown[flat])
    np.testing.assert_allclose(mean[~flat], (other_eta / np.where(flat, 1.0, other_lam))[~flat], rtol=1e-12)


def _random_chain(rng, robots=3, states=5, d=4):
    """Beliefs, last messages and pairwise potentials of random dynamics chains: every system
    the kernel solves is positive definite."""
    def spd(*shape):
        a = rng.normal(size=shape + (d, d))
        return a @ np.swapaxes(a, -1, -2) + d * np.eye(d)
    factors = states - 1
    root = rng.normal(size=(factors, 2 * d, 2 * d))
    lam_f = root @ np.swapaxes(root, 1, 2)
    eta_f = rng.normal(size=(factors, 2 * d))
    eta, lam = rng.normal(size=(robots, states, d)), 10 * spd(robots, states)
    msg_eta, msg_lam = rng.normal(size=(robots, factors, 2, d)), spd(robots, factors, 2)
    return eta_f, lam_f, eta, lam, msg_eta, msg_lam


def test_compiled_chain_messages_are_the_dense_schur_complements():
    """Each dynamics factor's message to a state: the factor's potential plus the other state's
    belief less the factor's last message to it, marginalised onto this state, computed here
    with a dense inverse."""
    from swarm.gbp.compiled import chain_messages
    from swarm.gbp.kernels import PairwisePotential

    rng = np.random.default_rng(7)
    d = 4
    eta_f, lam_f, eta, lam, msg_eta, msg_lam = _random_chain(rng)
    expected_eta, expected_lam = np.empty_like(msg_eta), np.empty_like(msg_lam)
    for robot, f, target in np.ndindex(msg_eta.shape[0], msg_eta.shape[1], 2):
        other = 1 - target
        own, rest = slice(target * d, (target + 1) * d), slice(other * d, (other + 1) * d)
        a = lam_f[f, rest, rest] + lam[robot, f + other] - msg_lam[robot, f, other]
        b = eta_f[f, rest] + eta[robot, f + other] - msg_eta[robot, f, other]
        inverse = np.linalg.inv(a)
        expected_lam[robot, f, target] = lam_f[f, own, own] - lam_f[f, own, rest] @ inverse @ lam_f[f, rest, own]
        expected_eta[robot, f, target] = eta_f[f, own] - lam_f[f, own, rest] @ inverse @ b
    potential = PairwisePotential(eta_f, lam_f)
    robots = np.array([0, 2], dtype=np.int64)
    untouched_eta, untouched_lam = msg_eta[1].copy(), msg_lam[1].copy()
    non_finite = np.zeros(3, dtype=np.int64)
    chain_messages(robots, eta, lam, msg_eta, msg_lam, potential.own_eta, potential.own_lam, potential.other_eta,
                   potential.other_lam, potential.cross, non_finite)
    np.testing.assert_allclose(msg_eta[robots], expected_eta[robots], rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(msg_lam[robots], expected_lam[robots], rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(msg_eta[1], untouched_eta)
    np.testing.assert_array_equal(msg_lam[1], untouched_lam)
    assert not non_finite.any()


def test_compiled_chain_messages_zero_and_count_a_singular_system():
    """A message whose system is singular becomes a zero message, counted for its robot; the
    other messages are computed as usual."""
    from swarm.gbp.compiled import chain_messages
    from swarm.gbp.kernels import PairwisePotential

    rng = np.random.default_rng(8)
    eta_f, lam_f, eta, lam, msg_eta, msg_lam = _random_chain(rng, robots=2, states=3)
    # Robot 1's factor 0: the system of its message to slot 0 (the potential's slot 1 block plus
    # state 1's belief less the message to it) is exactly zero.
    msg_lam[1, 0, 1] = 0.0
    lam[1, 1] = -lam_f[0, 4:, 4:]
    potential = PairwisePotential(eta_f, lam_f)
    non_finite = np.zeros(2, dtype=np.int64)
    chain_messages(np.arange(2, dtype=np.int64), eta, lam, msg_eta, msg_lam, potential.own_eta, potential.own_lam,
                   potential.other_eta, potential.other_lam, potential.cross, non_finite)
    assert non_finite.tolist() == [0, 1]
    assert not msg_eta[1, 0, 0].any() and not msg_lam[1, 0, 0].any()
    assert np.isfinite(msg_eta).all() and msg_lam[1, 0, 1].any() and msg_lam[0].all(axis=(-2, -1)).any()


def test_compiled_chain_beliefs_sum_every_message_and_solve_for_the_means():
    """A state's belief: its prior, the messages of the dynamics factors on either side of it and
    the collision rows at it; its mean the dense solve."""
    from swarm.layers.planning_kernels import chain_beliefs

    rng = np.random.default_rng(9)
    robots, states, d = 3, 5, 4
    _, _, prior_eta, prior_lam, msg_eta, msg_lam = _random_chain(rng, robots, states, d)
    row_robot = np.array([0, 0, 2, 2, 2], dtype=np.int64)
    row_state = np.array([1, 4, 1, 1, 3], dtype=np.int64)
    row_eta, row_lam = rng.normal(size=(5, d)), np.tile(np.eye(d), (5, 1, 1))
    expected_eta, expected_lam = prior_eta.copy(), prior_lam.copy()
    expected_eta[:, 1:] += msg_eta[:, :, 1]
    expected_lam[:, 1:] += msg_lam[:, :, 1]
    expected_eta[:, :-1] += msg_eta[:, :, 0]
    expected_lam[:, :-1] += msg_lam[:, :, 0]
    for r, s, e, l in zip(row_robot, row_state, row_eta, row_lam):
        expected_eta[r, s] += e
        expected_lam[r, s] += l
    eta, lam, mean = np.zeros((robots, states, d)), np.zeros((robots, states, d, d)), np.zeros((robots, states, d))
    chosen = np.array([0, 2], dtype=np.int64)
    chain_beliefs(chosen, prior_eta, prior_lam, msg_eta, msg_lam, row_robot, row_state, row_eta, row_lam, eta, lam, mean)
    np.testing.assert_allclose(eta[chosen], expected_eta[chosen], rtol=1e-14)
    np.testing.assert_allclose(lam[chosen], expected_lam[chosen], rtol=1e-14)
    np.testing.assert_allclose(mean[chosen], np.linalg.solve(expected_lam[chosen], expected_eta[chosen][..., None])[..., 0], rtol=1e-10)
    assert not eta[1].any() and not mean[1].any()


def test_a_second_process_loads_the_compiled_kernels_from_the_cache():
    """What one run compiled, the next one loads: no kernel compiles again."""
    import subprocess
    import sys

    script = (
        "from swarm.gbp import compiled\n"
        "from swarm.layers import planning_kernels\n"
        "from transport import codec\n"
        "kernels = (compiled.chain_messages, planning_kernels.chain_beliefs, compiled.scatter_add, codec._number_faults_kernel())\n"
        "print(sum(sum(k.stats.cache_misses.values()) for k in kernels), sum(sum(k.stats.cache_hits.values()) for k in kernels))\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True)
    misses, hits = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True).stdout.split()
    assert (int(misses), int(hits)) == (0, 6)  # one per signature: scatter_add's and the codec's two each


def test_the_cache_holds_a_kernel_module_only_with_an_index_per_kernel_newer_than_its_source(tmp_path, monkeypatch):
    """An index file per `@njit` kernel, written since the source last changed; the older index
    files of kernels since moved or renamed do not count."""
    import os

    from swarm.gbp.kernels import kernels_cached

    package = tmp_path / "cached_kernels"
    (package / "__pycache__").mkdir(parents=True)
    (package / "__init__.py").write_text("")
    source = package / "module.py"
    source.write_text('"""Two kernels."""\n\n@njit(cache=True)\ndef one():\n    pass\n\n\n@njit(cache=True)\ndef two():\n    pass\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("NUMBA_CACHE_DIR", raising=False)
    changed = source.stat().st_mtime

    def index(name: str, age_s: float) -> None:
        path = package / "__pycache__" / f"module.{name}.py311.nbi"
        path.write_text("")
        os.utime(path, (changed - age_s, changed - age_s))

    index("moved_away-3", 60.0)
    index("one-3", 60.0)
    assert not kernels_cached("cached_kernels.module")
    index("one-3", -1.0)
    assert not kernels_cached("cached_kernels.module")
    index("two-8", -1.0)
    assert kernels_cached("cached_kernels.module")


def test_compiled_scatter_add_is_np_add_at_to_the_bit():
    """Rows hitting one target row are added in turn, as np.add.at adds them, into sums of
    vectors and of matrices, and into a strided view of a larger array."""
    from swarm.gbp.compiled import scatter_add

    rng = np.random.default_rng(10)
    index = rng.integers(0, 6, size=40)
    for shape in ((6, 4), (6, 4, 4)):
        values = rng.normal(size=(40, *shape[1:])) * 10.0 ** rng.integers(-8, 8, size=(40,) + (1,) * (len(shape) - 1))
        expected, got = rng.normal(size=shape), None
        got = expected.copy()
        np.add.at(expected, index, values)
        scatter_add(got, index, values)
        np.testing.assert_array_equal(got, expected)
    whole = np.zeros((6, 8))
    scatter_add(whole[:, ::2], index, np.ones((40, 4)))
    np.testing.assert_array_equal(whole[:, ::2].sum(axis=1), 4 * np.bincount(index, minlength=6))
    assert not whole[:, 1::2].any()
