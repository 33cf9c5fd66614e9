"""Information layer I: the robot's copy of the global field, one 4-D variable per cell.

x_m = [p_x, p_y, psi_m, zeta_m]. Sensor factors are unary and linear, so all the measurements
of a cell sum into one potential. Consensus factors tie a cell to the same cell of each
neighbour. Every precision here is diagonal (priors, sensor and consensus factors), so only
diagonals are kept, (n, 4), beliefs and consensus messages are computed elementwise, and only
diagonals travel.

A consensus factor, once made, is never deleted (`InformationParams.keep_dormant`). While its
cell is outside the neighbour's active set, or the neighbour is silent (out of range, failing
under alpha, or its messages lost), it lies dormant with the neighbour's last message: the robot
keeps what it learnt, which is what lets knowledge outlive a meeting, and when the neighbour
sends the cell again its new message replaces the old one. DESIGN's reading deletes the factor
and absorbs its last message into the prior; the factor made anew at the next meeting then
counts what came through it once more, at every such turn, and beliefs grow confident without
new measurements. Among 20 robots in range of each other, one cell leaving and rejoining each
robot's active set at random (one round in ten) took the precision of a robot that had
measured the cell once from 118 to 447 in 200 rounds, against a steady 118 with the factor kept
(tests/test_information.py shows the effect).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from transport.codec import LayerMessage

from ..config import InformationParams
from ..gbp.factors import ConsensusFactor, SensorFactor
from ..gbp.graph import Beliefs, InterRobotStack, scatter_messages
from ..gbp.kernels import information_from_moments
from .shared import iterate_inter_together, receive_messages

NAME = "information"
DIM = 4
PSI, ZETA = 2, 3


@dataclass(frozen=True)
class CellGrid:
    """The square world cut into cells of side `cell_m`; cell index = row * side + column,
    row along y and column along x."""

    world_size_m: float
    cell_m: float

    @property
    def side(self) -> int:
        return int(round(self.world_size_m / self.cell_m))

    @property
    def n_cells(self) -> int:
        return self.side**2

    def centres(self) -> np.ndarray:
        return self._centres.copy()

    @cached_property
    def _centres(self) -> np.ndarray:
        """Computed once: every robot asks for the cells near it at every measurement."""
        offsets = (np.arange(self.side) + 0.5) * self.cell_m
        y, x = np.meshgrid(offsets, offsets, indexing="ij")
        return np.column_stack([x.ravel(), y.ravel()])

    def cells_within(self, position: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the cells whose centre is within `radius` of `position`."""
        delta = self._centres - position
        return np.flatnonzero(np.einsum("ni,ni->n", delta, delta) <= radius**2)


def visited(zeta: np.ndarray) -> np.ndarray:
    """A cell counts as visited when its zeta belief is above zero (DESIGN section 2)."""
    return zeta > 0.0


class InformationLayer:
    def __init__(self, grid: CellGrid, params: InformationParams, comm_radius_m: float):
        self.grid = grid
        self.params = params
        self.comm_radius_m = comm_radius_m
        self.centres = grid.centres()
        n = grid.n_cells
        initial = np.column_stack([self.centres, np.ones(n), np.zeros(n)])
        self.prior_eta, prior_lam = information_from_moments(initial, params.sigma_prior)
        self.prior_lam = np.diagonal(prior_lam, axis1=1, axis2=2).copy()
        self.sensor_eta = np.zeros((n, DIM))
        self.sensor_lam = np.zeros((n, DIM))
        self.consensus = InterRobotStack(ConsensusFactor(params.sigma_consensus))
        self.active = np.zeros(0, dtype=np.int64)
        self.non_finite = 0
        self.beliefs = self._beliefs()

    def _beliefs(self) -> Beliefs:
        eta = self.prior_eta + self.sensor_eta
        lam = self.prior_lam + self.sensor_lam
        self.consensus.add_to(eta, lam)
        return Beliefs.of(eta, lam)

    def measure(self, cells: np.ndarray, values: np.ndarray) -> None:
        """Add sensor factors z = [p_m, psi_m + noise, 1] for the measured cells."""
        if cells.size == 0:
            return
        observed = np.column_stack([self.centres[cells], values, np.ones(cells.size)])
        p = self.params
        sensor = SensorFactor(observed, (p.sigma_position, p.sigma_psi, p.sigma_zeta))
        eta, lam = sensor.potential(observed)
        scatter_messages(self.sensor_eta, self.sensor_lam, cells, eta, np.diagonal(lam, axis1=1, axis2=2))
        self.beliefs = self._beliefs()

    def activate(self, position: np.ndarray) -> None:
        """Only cells within r_C of the robot take part in inter-robot message passing."""
        self.active = self.grid.cells_within(position, self.comm_radius_m)

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray) -> None:
        keep = self.params.keep_dormant
        if keep:
            neighbours = np.union1d(neighbours, self.consensus.neighbour_ids)
        variable, msg_eta, msg_lam = receive_messages(self.consensus, robot_id, messages, neighbours, keep_unsent=keep)
        scatter_messages(self.prior_eta, self.prior_lam, variable, msg_eta, msg_lam)

    def iterate(self) -> None:
        iterate_together([self])

    def outgoing(self, neighbours: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(variables, means, eta, lam) for the neighbours; consensus is linear, so no means travel."""
        eta, lam = self.consensus.outgoing(self.beliefs, neighbours, self.active)
        return self.active, np.zeros((0, DIM)), eta, lam

    @property
    def psi(self) -> np.ndarray:
        return self.beliefs.mean[:, PSI]

    @property
    def zeta(self) -> np.ndarray:
        return self.beliefs.mean[:, ZETA]


def iterate_together(layers: list[InformationLayer]) -> None:
    """One GBP iteration of the Information layers of several robots (`iterate_inter_together`)."""
    iterate_inter_together(layers, [layer.consensus for layer in layers])
