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
from ..gbp.graph import Beliefs, InterRobotStack, update_inter_together
from ..gbp.kernels import information_from_moments, means
from .information import InformationLayer, visited
from .shared import to_every_recipient

NAME = "goal"
DIM = 2
GOAL = np.array([0], dtype=np.int64)
# Cells whose squared distances from a robot differ by less than this (m^2) are equally near,
# and the lowest index wins: a formation on a grid puts robots exactly halfway between cells,
# and round-off in where a robot is must not choose between them.
EQUALLY_NEAR_M2 = 1e-6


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
        self.beliefs = Beliefs.of(self.prior_eta.copy(), self.prior_lam.copy())

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray) -> None:
        """Load the neighbours' goals into the diversity rows: a neighbour that addressed this
        robot with nothing, or is no longer heard, loses its rows; one heard that sent nothing
        this round keeps them."""
        parts = [(m.sender, part) for m in messages if (part := m.part(robot_id)) is not None]
        gone = {sender for sender, part in parts if not len(part.variables)}
        if gone:
            neighbours = np.array([n for n in neighbours.tolist() if n not in gone], dtype=np.int64)
        parts = [(sender, part) for sender, part in parts if len(part.variables)]
        if parts:
            neighbour = np.repeat([sender for sender, _ in parts], [p.variables.shape[0] for _, p in parts])
            variable = np.concatenate([p.variables for _, p in parts])
            eta = np.concatenate([p.eta for _, p in parts])
            lam = np.concatenate([p.lam for _, p in parts])
            mean = np.concatenate([p.mean if p.mean is not None else np.zeros((p.variables.shape[0], DIM)) for _, p in parts])
        else:
            neighbour = variable = np.zeros(0, dtype=np.int64)
            eta, mean, lam = np.zeros((0, DIM)), np.zeros((0, DIM)), np.zeros((0, DIM, DIM))
        self.diversity.receive(neighbour, variable, eta, lam, mean, keep=neighbours)

    def outgoing(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(variables, means, carried, eta, lam): the goal, to every neighbour."""
        eta, lam = self.diversity.outgoing(self.beliefs, neighbours, GOAL)
        return to_every_recipient(GOAL, self.beliefs.mean[GOAL], eta.reshape(-1, DIM), lam.reshape(-1, DIM, DIM))

    @property
    def goal(self) -> np.ndarray:
        return self.beliefs.mean[0]


def retarget_together(layers: list[GoalLayer], informations: list[InformationLayer], positions: np.ndarray) -> None:
    """Recompute the signal and exploration factors of several robots' Goal layers (same
    parameters: the robots of one process) from their Information layers' beliefs and their
    positions (n, 2), in one computation over the robots and the cells; each layer gets the
    numbers a retarget of its own would give.

    The signal target is the cell believed lowest, weighted by u = 1 - psi there; the
    exploration target the nearest unvisited cell, kept while unvisited (`keep_target`), or,
    once every cell is visited, a random cell redrawn on arrival."""
    psi = np.stack([information.psi for information in informations])
    unvisited = ~visited(np.stack([information.zeta for information in informations]))
    centres = informations[0].centres
    rows = np.arange(len(layers))
    lowest = np.argmin(psi, axis=1)
    weights = 1.0 - psi[rows, lowest]
    p = layers[0].params
    exploring = unvisited.any(axis=1)
    picking = [
        index for index, layer in enumerate(layers)
        if exploring[index] and not (p.keep_target and layer.exploration_cell is not None and unvisited[index, layer.exploration_cell])
    ]
    if picking:
        delta = centres[None, :, :] - positions[picking, None, :]
        distance = np.where(unvisited[picking], np.einsum("rni,rni->rn", delta, delta), np.inf)
        nearest = np.argmax(distance <= distance.min(axis=1, keepdims=True) + EQUALLY_NEAR_M2, axis=1)
        for index, cell in zip(picking, nearest.tolist()):
            layers[index].exploration_cell = cell
    for index, layer in enumerate(layers):
        layer.signal_target = centres[lowest[index]]
        if exploring[index]:
            layer.random_target = None
            layer.exploration_target = centres[layer.exploration_cell]
        else:
            layer.exploration_cell = None
            target = layer.random_target
            if target is None or np.linalg.norm(target - positions[index]) <= p.arrival_m:
                layer.random_target = centres[layer.rng.integers(len(centres))]
            layer.exploration_target = layer.random_target
    targets = GoalTargetFactor(
        np.stack([np.stack([layer.signal_target, layer.exploration_target]) for layer in layers]).reshape(-1, DIM),
        np.column_stack([weights, np.ones(len(layers))]).ravel(),
        np.tile([p.sigma_signal, p.sigma_exploration], len(layers)),
    )
    eta, lam = targets.potential(np.zeros((2 * len(layers), DIM)))
    eta_sum = eta.reshape(len(layers), 2, DIM).sum(axis=1)
    lam_sum = lam.reshape(len(layers), 2, DIM, DIM).sum(axis=1)
    for layer, layer_eta, layer_lam in zip(layers, eta_sum, lam_sum):
        layer.prior_eta = layer.base_eta + layer_eta
        layer.prior_lam = layer.base_lam + layer_lam
    beliefs_together(layers)


def beliefs_together(layers: list[GoalLayer]) -> None:
    """Each layer's belief from its prior and its diversity rows' last messages, the means of
    all of them by one solve."""
    eta = np.stack([layer.prior_eta for layer in layers])
    lam = np.stack([layer.prior_lam for layer in layers])
    for layer, layer_eta, layer_lam in zip(layers, eta, lam):
        if len(layer.diversity):
            layer.diversity.add_to(layer_eta, layer_lam)
    mean = means(eta.reshape(-1, DIM), lam.reshape(-1, DIM, DIM)).reshape(eta.shape)
    for layer, layer_eta, layer_lam, layer_mean in zip(layers, eta, lam, mean):
        layer.beliefs = Beliefs(layer_eta, layer_lam, layer_mean)


def iterate_together(layers: list[GoalLayer]) -> None:
    """One GBP iteration of the Goal layers of several robots: their diversity messages in one
    batched computation (`update_inter_together`), then their beliefs."""
    counts = update_inter_together([layer.diversity for layer in layers], [layer.beliefs for layer in layers])
    for layer, count in zip(layers, counts):
        layer.non_finite += count
    beliefs_together(layers)
