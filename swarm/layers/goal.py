"""Goal layer G: where the robot should go next, one 2-D variable per robot.

Two unary factors pull the goal: the signal factor towards the cell the robot believes lowest
(weighted by u = 1 - psi there) and the exploration factor towards the nearest unvisited cell
(a random cell, redrawn on arrival, once nothing is unvisited). Goal-diversity factors between
connected robots push their goals at least a cell apart.

The exploration target is kept until it is visited (`GoalParams.keep_target`). Re-picking the
nearest unvisited cell at every update, as DESIGN reads, traps a robot that stands halfway between
two unvisited cells: it turns to one, its plan's inertia carries it a little past the midpoint,
the other becomes the nearer, and so on for good (a lone robot in exploration.toml stopped at
14 s, its target flipping every second). Only consensus from another robot visiting one of the
two cells frees it, and under alpha = 1 nothing does.
"""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from ..config import GoalParams
from ..gbp.factors import DistanceFactor, GoalTargetFactor
from ..gbp.graph import Beliefs, InterRobotStack
from ..gbp.kernels import information_from_moments
from .information import InformationLayer, visited
from .shared import iterate_inter_together, receive_messages, to_every_recipient

NAME = "goal"
DIM = 2
GOAL = np.array([0], dtype=np.int64)


class GoalLayer:
    def __init__(self, params: GoalParams, cell_m: float, start: np.ndarray, rng: np.random.Generator):
        self.params = params
        self.rng = rng
        self.base_eta, self.base_lam = information_from_moments(start[None, :], params.sigma_prior)
        self.prior_eta, self.prior_lam = self.base_eta, self.base_lam
        self.diversity = InterRobotStack(DistanceFactor(DIM, cell_m, params.sigma_diversity))
        self.random_target: np.ndarray | None = None
        self.exploration_cell: int | None = None
        self.exploration_target = start.copy()
        self.signal_target = start.copy()
        self.non_finite = 0
        self.beliefs = self._beliefs()

    def _beliefs(self) -> Beliefs:
        eta = self.prior_eta.copy()
        lam = self.prior_lam.copy()
        self.diversity.add_to(eta, lam)
        return Beliefs.of(eta, lam)

    def retarget(self, information: InformationLayer, position: np.ndarray) -> None:
        """Recompute the signal and exploration factors from the Information layer's beliefs."""
        psi = information.psi
        lowest = int(np.argmin(psi))
        self.signal_target = information.centres[lowest]
        weight = 1.0 - psi[lowest]
        unvisited_mask = ~visited(information.zeta)
        if unvisited_mask.any():
            self.random_target = None
            kept = self.params.keep_target and self.exploration_cell is not None and unvisited_mask[self.exploration_cell]
            if not kept:
                unvisited = np.flatnonzero(unvisited_mask)
                delta = information.centres[unvisited] - position
                self.exploration_cell = int(unvisited[int(np.argmin(np.einsum("ni,ni->n", delta, delta)))])
            self.exploration_target = information.centres[self.exploration_cell]
        else:
            self.exploration_cell = None
            arrived = self.random_target is not None and np.linalg.norm(self.random_target - position) <= self.params.arrival_m
            if self.random_target is None or arrived:
                self.random_target = information.centres[self.rng.integers(information.grid.n_cells)]
            self.exploration_target = self.random_target
        p = self.params
        targets = GoalTargetFactor(
            np.vstack([self.signal_target, self.exploration_target]),
            np.array([weight, 1.0]),
            np.array([p.sigma_signal, p.sigma_exploration]),
        )
        eta, lam = targets.potential(np.zeros((2, DIM)))
        self.prior_eta = self.base_eta + eta.sum(axis=0)
        self.prior_lam = self.base_lam + lam.sum(axis=0)
        self.beliefs = self._beliefs()

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray) -> None:
        receive_messages(self.diversity, robot_id, messages, neighbours)

    def outgoing(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(variables, means, carried, eta, lam): the goal, to every neighbour."""
        eta, lam = self.diversity.outgoing(self.beliefs, neighbours, GOAL)
        return to_every_recipient(GOAL, self.beliefs.mean[GOAL], eta, lam)

    @property
    def goal(self) -> np.ndarray:
        return self.beliefs.mean[0]


def iterate_together(layers: list[GoalLayer]) -> None:
    """One GBP iteration of the Goal layers of several robots (`iterate_inter_together`)."""
    iterate_inter_together(layers, [layer.diversity for layer in layers])
