"""Information layer I: the robot's copy of the global field, one 4-D variable per cell.

x_m = [p_x, p_y, psi_m, zeta_m]. Sensor factors are unary and linear, so all the measurements
of a cell sum into one potential. Consensus factors tie a cell to the same cell of each
neighbour. Every precision here is diagonal (priors, sensor and consensus factors), so only
diagonals are kept, (n, 4), beliefs and consensus messages are computed elementwise, and only
diagonals travel.

There is no prior by default (`InformationParams.prior_precision` 0): a cell nobody measured
has zero precision, its messages are exactly zero and are not sent, and its belief shows
[centre, 1, 0]. A prior, however weak, is echoed around the loops of the consensus graph until
every robot is sure of a value nobody measured, and a real measurement arriving over one link
is then outvoted.

Which cells a robot shares (`InformationParams.shared_cells`): with "link", as the reference
does, two robots whose link has just formed swap whole maps in its first update, and after
that share the cells within r_C of either of them; with "sender", the cells within r_C of the
sender only. With "link", what a robot learns of a far cell goes no further than its
neighbours near that cell; "news" adds, on every link, the cells whose belief has just become
much more certain (`NEWS_GROWTH`), so a measurement crosses the whole connected swarm within
an update or two while settled cells stay local.

A consensus factor, once made, is never deleted (`InformationParams.keep_dormant`). While its
cell is not shared, or the neighbour is silent (out of range, failing under alpha, or its
messages lost), it lies dormant with the neighbour's last message: the robot keeps what it
learnt, which is what lets knowledge outlive a meeting, and when the neighbour sends the cell
again its new message replaces the old one. DESIGN's reading deletes the factor and absorbs its
last message into the prior; the factor made anew at the next meeting then counts what came
through it once more, at every such turn, and beliefs grow confident without new measurements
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
from .shared import iterate_inter_together, receive_messages

NAME = "information"
DIM = 4
PSI, ZETA = 2, 3
# With shared_cells "news", a cell is news while its psi precision is more than this many times
# what it was at the start of the previous update (any precision, from none).
NEWS_GROWTH = 2.0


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
        return np.flatnonzero(self.near(position[None], radius)[0])

    def near(self, points: np.ndarray, radius: float) -> np.ndarray:
        """(k, n_cells): whether each cell's centre is within `radius` of each of `points` (k, 2)."""
        delta = self._centres[None, :, :] - points[:, None, :]
        return delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1] <= radius**2


def visited(zeta: np.ndarray) -> np.ndarray:
    """A cell counts as visited when its zeta belief is above zero (docs/design.md section 2)."""
    return zeta > 0.0


class InformationLayer:
    def __init__(self, grid: CellGrid, params: InformationParams, comm_radius_m: float):
        self.grid = grid
        self.params = params
        self.comm_radius_m = comm_radius_m
        self.centres = grid.centres()
        n = grid.n_cells
        # What a belief shows of a component nothing is known of (zero precision).
        self.uninformed = np.column_stack([self.centres, np.ones(n), np.zeros(n)])
        self.prior_eta = params.prior_precision * self.uninformed
        self.prior_lam = np.full((n, DIM), params.prior_precision)
        self.sensor_eta = np.zeros((n, DIM))
        self.sensor_lam = np.zeros((n, DIM))
        self.consensus = InterRobotStack(ConsensusFactor(params.sigma_consensus))
        self.near = np.zeros(n, dtype=bool)
        self._psi_precision_at_starts = (np.zeros(n), np.zeros(n))  # of the previous and this update
        self.updates = 0
        self._first_update: dict[int, tuple[int, int]] = {}
        self.non_finite = 0
        self.beliefs = self._beliefs()

    def _beliefs(self) -> Beliefs:
        eta = self.prior_eta + self.sensor_eta
        lam = self.prior_lam + self.sensor_lam
        self.consensus.add_to(eta, lam)
        return Beliefs.of_diagonal(eta, lam, self.uninformed)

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

    def begin_update(self, position: np.ndarray) -> None:
        """Start an update of the layer where the robot stands: the cells within r_C of it are
        the ones it shares (with the "link" and "news" rules, together with those near each
        neighbour)."""
        self.near = self.grid.near(position[None], self.comm_radius_m)[0]
        self.updates += 1
        if self.params.shared_cells == "news":
            self._psi_precision_at_starts = (self._psi_precision_at_starts[1], self.beliefs.lam[:, PSI].copy())

    def receive(self, robot_id: int, messages: list[LayerMessage], neighbours: np.ndarray) -> None:
        keep = self.params.keep_dormant
        if keep:
            neighbours = np.union1d(neighbours, self.consensus.neighbour_ids)
        variable, msg_eta, msg_lam = receive_messages(self.consensus, robot_id, messages, neighbours, keep_unsent=keep)
        scatter_messages(self.prior_eta, self.prior_lam, variable, msg_eta, msg_lam)

    def iterate(self) -> None:
        iterate_together([self])

    def outgoing(
        self, recipients: np.ndarray, positions: np.ndarray, links_formed: list[int]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(variables, means, carried, eta, lam) towards `recipients`, at `positions` (r, 2),
        whose links with this robot formed at the rounds `links_formed`.

        Each recipient gets the cells the sharing rule gives it (`InformationParams.shared_cells`),
        less those whose message is exactly zero: a flat message carries nothing, and a factor
        that receives none keeps its last message, which for a new row is the same zero.
        Consensus is linear, so no means travel."""
        if self.params.shared_cells == "sender":
            shared = np.broadcast_to(self.near, (len(recipients), self.near.size))
        else:
            shared = self.near | self.grid.near(positions, self.comm_radius_m)
            shared[self._first_updates(recipients, links_formed)] = True
            if self.params.shared_cells == "news":
                shared |= self.beliefs.lam[:, PSI] > NEWS_GROWTH * self._psi_precision_at_starts[0]
        candidates = np.flatnonzero(shared.any(axis=0))
        eta, lam = self.consensus.outgoing(self.beliefs, recipients, candidates)
        carried = shared[:, candidates] & (np.any(lam != 0.0, axis=2) | np.any(eta != 0.0, axis=2))
        sent = carried.any(axis=0)
        carried = carried[:, sent]
        return candidates[sent], np.zeros((0, DIM)), carried, eta[:, sent][carried], lam[:, sent][carried]

    def _first_updates(self, recipients: np.ndarray, links_formed: list[int]) -> np.ndarray:
        """Which recipients' links are in their first update, in which two robots that meet
        swap whole maps: the update of the first exchange since the link (re)formed."""
        first = []
        for recipient, formed in zip(recipients.tolist(), links_formed):
            entry = self._first_update.get(recipient)
            if entry is None or entry[0] != formed:
                entry = self._first_update[recipient] = (formed, self.updates)
            first.append(entry[1] == self.updates)
        return np.array(first, dtype=bool)

    @property
    def psi(self) -> np.ndarray:
        return self.beliefs.mean[:, PSI]

    @property
    def zeta(self) -> np.ndarray:
        return self.beliefs.mean[:, ZETA]


def iterate_together(layers: list[InformationLayer]) -> None:
    """One GBP iteration of the Information layers of several robots (`iterate_inter_together`)."""
    iterate_inter_together(layers, [layer.consensus for layer in layers])
