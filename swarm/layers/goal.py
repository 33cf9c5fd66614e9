"""Goal layer G: where the robot should go next, one 2-D variable per robot.

Two unary factors pull the goal: the signal factor towards the cell the robot believes lowest
(weighted by u = 1 - psi there) and the exploration factor towards the nearest unvisited cell
(a random cell, redrawn on arrival, once nothing is unvisited). Goal-diversity factors between
connected robots push their goals at least a cell apart.

The exploration target is kept until it is visited (`GoalParams.keep_target`). Re-picking the
nearest unvisited cell at every update, as the paper reads literally, traps a robot that stands halfway between
two unvisited cells: it turns to one, its plan's inertia carries it a little past the midpoint,
the other becomes the nearer, and so on for good (a lone robot in exploration.toml stopped at
14 s, its target flipping every second). Only consensus from another robot visiting one of the
two cells frees it, and under alpha = 1 nothing does.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..config import GoalParams
from ..gbp.factors import DistanceFactor, GoalTargetFactor
from ..gbp.graph import InterRobotRows, pair_of
from ..gbp.kernels import compiled, information_from_moments, means
from .information import PSI, ZETA, InformationLayers
from .shared import Outgoing, to_every_recipient

if TYPE_CHECKING:
    from ..messages import RoundMessages

NAME = "goal"
DIM = 2
GOAL = np.array([0], dtype=np.int64)
# Cells whose squared distances from a robot differ by at most this (m^2) are equally near,
# and the lowest index wins: a formation on a grid puts robots exactly halfway between cells,
# and round-off in where a robot is must not choose between them.
EQUALLY_NEAR_M2 = 1e-6
# No cell: an exploration target not picked yet, or no random target drawn.
NO_CELL = -1


class GoalLayers:
    """The Goal layers of the robots of one process in process-wide arrays: the weak prior where
    each robot started, the prior with its target factors, the beliefs (robots, 1, 2), the
    exploration targets, and one table of goal-diversity rows (`InterRobotRows`, one per (owner,
    neighbour)). A robot is an index into them; each operation takes the robots it is for, so
    the robots due together are computed together, each getting the numbers it would alone.
    Each robot draws its random targets from its own generator."""

    def __init__(self, params: GoalParams, cell_m: float, n_robots: int):
        self.kernels = compiled(f"{__package__}.goal_kernels")
        self.params = params
        self.diversity = InterRobotRows(DistanceFactor(DIM, cell_m, params.sigma_diversity))
        self.base_eta = np.zeros((n_robots, 1, DIM))
        self.base_lam = np.zeros((n_robots, 1, DIM, DIM))
        self.prior_eta = np.zeros((n_robots, 1, DIM))
        self.prior_lam = np.zeros((n_robots, 1, DIM, DIM))
        self.eta = np.zeros((n_robots, 1, DIM))
        self.lam = np.zeros((n_robots, 1, DIM, DIM))
        self.mean = np.zeros((n_robots, 1, DIM))
        self.non_finite = np.zeros(n_robots, dtype=np.int64)
        self.exploration_cell = np.full(n_robots, NO_CELL, dtype=np.int64)
        self.random_cell = np.full(n_robots, NO_CELL, dtype=np.int64)
        self.exploration_target = np.zeros((n_robots, DIM))
        self.rngs: list[np.random.Generator | None] = [None] * n_robots

    def reset(self, robot: int, start: np.ndarray, rng: np.random.Generator) -> None:
        """The robot's rows as new: its goal where it stands, no target picked, no rows."""
        self.base_eta[robot], self.base_lam[robot] = information_from_moments(start[None, :], self.params.sigma_prior)
        self.prior_eta[robot], self.prior_lam[robot] = self.base_eta[robot], self.base_lam[robot]
        self.non_finite[robot] = 0
        self.exploration_cell[robot] = self.random_cell[robot] = NO_CELL
        self.exploration_target[robot] = start
        self.rngs[robot] = rng
        self.diversity.keep(self.diversity.owner != robot)
        self._beliefs(np.array([robot]))

    def receive(self, robots: list[int], round_messages: RoundMessages, heard: list[np.ndarray]) -> None:
        """Load the neighbours' goals (the robots' `round_messages`; `heard`, the neighbours each
        heard this round on any layer) into the robots' diversity rows, one table change for
        all of them: a neighbour whose message brings this robot's goal message has its row
        replaced; one that addressed it with nothing, or is no longer heard, loses its row; one
        heard that did not address it keeps its row as it was."""
        table = self.diversity
        at = np.array(robots, dtype=np.int64)
        kept = ~table.of(at, len(self.non_finite)) | np.isin(pair_of(table.key), round_messages.unaddressed(at, heard))
        table.replace(kept, *round_messages.remote_sides(at, np.ones(len(at), dtype=bool), DIM))

    def iterate(self, robots: np.ndarray) -> None:
        """One GBP iteration of the robots' layers: their diversity messages, then their beliefs."""
        self.non_finite += self.diversity.update(self.diversity.of(robots, len(self.non_finite)), self.mean)
        self._beliefs(robots)

    def retarget(self, robots: np.ndarray, information: InformationLayers, positions: np.ndarray) -> None:
        """Recompute the robots' signal and exploration factors from their Information beliefs
        (the same robots' rows of `information`) and their `positions` (n, 2), in one compiled
        pass over the robots and the cells (`goal_kernels.goal_targets`).

        The signal target is the cell believed lowest, weighted by u = 1 - psi there; the
        exploration target the nearest unvisited cell, kept while unvisited (`keep_target`), or,
        once every cell is visited, a random cell redrawn on arrival."""
        p = self.params
        centres = information.centres
        n = len(robots)
        cell = self.exploration_cell[robots]
        lowest, lowest_psi, exploring = np.empty(n, dtype=np.int64), np.empty(n), np.empty(n, dtype=bool)
        self.kernels.goal_targets(
            robots, information.mean, PSI, ZETA, p.keep_target, positions, centres, EQUALLY_NEAR_M2, cell, lowest, lowest_psi, exploring,
        )
        weights = 1.0 - lowest_psi
        random = self.random_cell[robots]
        random[exploring] = NO_CELL
        resting = np.flatnonzero(~exploring)
        if len(resting):
            arrived = np.linalg.norm(centres[np.maximum(random[resting], 0)] - positions[resting], axis=1) <= p.arrival_m
            for place in resting[(random[resting] == NO_CELL) | arrived].tolist():
                random[place] = self.rngs[int(robots[place])].integers(len(centres))
        self.exploration_cell[robots] = cell
        self.random_cell[robots] = random
        self.exploration_target[robots] = centres[np.where(exploring, cell, random)]
        targets = GoalTargetFactor(
            np.stack([centres[lowest], self.exploration_target[robots]], axis=1).reshape(-1, DIM),
            np.column_stack([weights, np.ones(len(robots))]).ravel(),
            np.tile([p.sigma_signal, p.sigma_exploration], len(robots)),
        )
        eta, lam = targets.potential(np.zeros((2 * len(robots), DIM)))
        self.prior_eta[robots] = self.base_eta[robots] + eta.reshape(len(robots), 2, 1, DIM).sum(axis=1)
        self.prior_lam[robots] = self.base_lam[robots] + lam.reshape(len(robots), 2, 1, DIM, DIM).sum(axis=1)
        self._beliefs(robots)

    def outgoing(self, robots: list[int], recipients: list[np.ndarray]) -> list[Outgoing]:
        """Each robot's message (variables, means, carried, eta, lam) to its `recipients` (sorted
        ids, at least one): the goal's belief less what the robot's diversity row with that
        recipient last sent it (the whole belief where there is no row)."""
        counts = [len(to) for to in recipients]
        owner = np.repeat(np.array(robots, dtype=np.int64), counts)
        eta, lam = self.diversity.to_recipients(owner, np.concatenate(recipients), self.eta, self.lam, 0)
        ends = np.cumsum(counts).tolist()
        return [
            to_every_recipient(GOAL, self.mean[robot, GOAL], eta[end - count : end], lam[end - count : end])
            for robot, count, end in zip(robots, counts, ends)
        ]

    def _beliefs(self, robots: np.ndarray) -> None:
        """The robots' beliefs from their priors and their diversity rows' last messages, the
        means by one solve."""
        self.eta[robots] = self.prior_eta[robots]
        self.lam[robots] = self.prior_lam[robots]
        self.diversity.add_to(self.diversity.of(robots, len(self.non_finite)), self.eta, self.lam)
        self.mean[robots] = means(self.eta[robots].reshape(-1, DIM), self.lam[robots].reshape(-1, DIM, DIM)).reshape(-1, 1, DIM)
