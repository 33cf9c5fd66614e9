"""Information layer I: the robot's copy of the global field, one variable per cell.

The paper's variable is x_m = [p_x, p_y, psi_m, zeta_m]. Every precision of its factors is
diagonal (priors, sensor and consensus factors), so its components never mix, and every factor
on the position measures the cell's centre, which its belief therefore always shows: the
layer holds x_m = [psi_m, zeta_m]. Sensor factors are unary and linear, so all the
measurements of a cell sum into one potential. Consensus factors tie a cell to the same cell
of each neighbour. Only diagonals are kept, (n, 2), beliefs and consensus messages are
computed elementwise, and only diagonals travel.

There is no prior by default (`InformationParams.prior_precision` 0): a cell nobody measured
has zero precision, its messages are exactly zero and are not sent, and its belief shows
[1, 0]. A belief left with no information shows its last mean, as the reference's
variables do (they take a mean only from an invertible precision). A prior, however weak, is
echoed around the loops of the consensus graph until every robot is sure of a value nobody
measured, and a real measurement arriving over one link is then outvoted.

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
again its new message replaces the old one. The paper and its reference delete the factor when
the neighbour goes, and what came through it with it: a cell the robot knew only through that
neighbour keeps showing its last mean but carries no information any more.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np

from ..config import InformationParams
from ..gbp.factors import ConsensusFactor, SensorFactor
from ..gbp.graph import KEY_BITS, RowTable, pair_of, row_key, scatter_messages, sorted_lookup, split_key
from ..gbp.kernels import compiled
from .shared import Outgoing

if TYPE_CHECKING:
    from ..messages import RoundMessages

NAME = "information"
DIM = 2
PSI, ZETA = 0, 1
# A precision that remains of a belief once a message is taken out of it, below this fraction of
# the belief's, is the running sum's rounding (`InformationLayers`), not information.
ROUNDING = 1e-9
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

    def cells_of(self, points: np.ndarray) -> np.ndarray:
        """The cell each of `points` (k, 2), inside the world, stands in."""
        columns, rows = np.minimum(np.floor(points / self.cell_m).astype(np.int64), self.side - 1).T
        return rows * self.side + columns

    def cells_within(self, position: np.ndarray, radius: float) -> np.ndarray:
        """Sorted indices of the cells whose centre is within `radius` of `position`."""
        return self.near_pairs(position[None], radius)[1]

    def near_pairs(self, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """(point, cell): each cell whose centre is within `radius` of each of `points` (k, 2),
        in point then cell order; a point that is not finite has none. Only the cells of the
        square window around each point that can be are measured, so a large world costs what
        the windows do."""
        side, cell_m = self.side, self.cell_m
        reach = int(np.ceil(radius / cell_m)) + 1
        offsets = np.arange(-reach, reach + 1)
        placed = np.flatnonzero(np.isfinite(points).all(axis=1))
        points = points[placed]
        columns = np.floor(points[:, 0] / cell_m).astype(np.int64)[:, None] + offsets
        rows = np.floor(points[:, 1] / cell_m).astype(np.int64)[:, None] + offsets
        inside = ((columns >= 0) & (columns < side))[:, None, :] & ((rows >= 0) & (rows < side))[:, :, None]
        cells = rows[:, :, None] * side + columns[:, None, :]
        point, _, _ = np.nonzero(inside)
        cell = cells[inside]
        delta = self._centres[cell] - points[point]
        within = delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1] <= radius**2
        return placed[point[within]], cell[within]


def visited(zeta: np.ndarray) -> np.ndarray:
    """A cell counts as visited when its zeta belief is above zero (docs/design.md section 2)."""
    return zeta > 0.0


class ConsensusLevel(RowTable):
    """Consensus rows sorted by key, each its key, the owner's update in which its neighbour's
    side last came (`heard`; -1: let go, `ConsensusRows`) and its last message to the owner's
    cell (diagonal precisions, (m, 2)): a level of `ConsensusRows`."""

    FIELDS = {"key": ((), np.int64), "heard": ((), np.int64), "msg_eta": ((DIM,), np.float64), "msg_lam": ((DIM,), np.float64)}


class ConsensusRows:
    """The consensus factors of every robot of a process, one row per (owner, neighbour, cell).
    A row holds the owner's half: its last message to the owner's cell. A consensus message
    reads only the neighbour's side, so a row needs that side only until its message is
    computed: the sides that came since are pending (sorted by key) until the owner's next
    iteration takes them (`take_pending`), and a dormant row is its key and message alone.

    The rows are two sorted levels, `main` and `recent`: new rows go into the recent one, which
    goes into the main one once it holds more than an eighth as many rows (`RECENT_FRACTION`).
    A new row then moves a few times on average instead of every row moving for it, and a
    large swarm keeps meeting new neighbours, each link bringing a whole map. A row is in
    exactly one level; whatever reads them reads them in key order across both, so no result
    depends on where a row is.

    A row let go (`InformationLayers` keeps a few a cell) stays in its place with no message
    and `heard` -1, as if it were not held, until the rows let go are more than an eighth of the
    main level and a merge drops them all; a row let go whose neighbour's side comes again is
    taken back as a new one. Where they are dropped changes no result either."""

    RECENT_FRACTION = 8
    RECENT_ROWS = 1 << 14

    def __init__(self):
        self.main = ConsensusLevel()
        self.recent = ConsensusLevel()
        self.pending_key = np.zeros(0, dtype=np.int64)
        self.pending_eta = np.zeros((0, DIM))
        self.pending_lam = np.zeros((0, DIM))
        self.let_go = 0
        # Changes of the main level, and where the pending keys were found in it (found, row)
        # at a count of them, when they all came in one `take_remote`: the usual round, in which
        # they are taken next, need not be searched for again.
        self._main_changes = 0
        self._pending_in_main: tuple[int, np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.main) + len(self.recent)

    def merged(self) -> ConsensusLevel:
        """Every row in the main level (the recent one empty): for reading or changing them
        all, in key order."""
        self._merge_recent()
        if self.let_go * self.RECENT_FRACTION > len(self.main):
            self.keep(self.main.heard >= 0)
        return self.main

    def _merge_recent(self) -> None:
        recent = self.recent
        if len(recent):
            self._main_changes += 1
            self.main.insert(np.searchsorted(self.main.key, recent.key), {name: getattr(recent, name) for name in ConsensusLevel.FIELDS})
            self.recent = ConsensusLevel()

    @property
    def key(self) -> np.ndarray:
        return self.merged().key

    @property
    def msg_eta(self) -> np.ndarray:
        return self.merged().msg_eta

    @property
    def msg_lam(self) -> np.ndarray:
        return self.merged().msg_lam

    @property
    def heard(self) -> np.ndarray:
        return self.merged().heard

    @property
    def owner(self) -> np.ndarray:
        return split_key(self.key)[0]

    @property
    def neighbour(self) -> np.ndarray:
        return split_key(self.key)[1]

    @property
    def cell(self) -> np.ndarray:
        return split_key(self.key)[2]

    def take_remote(self, key: np.ndarray, remote_eta: np.ndarray, remote_lam: np.ndarray) -> np.ndarray:
        """New remote sides for the rows `key` (sorted, distinct), pending until taken, each
        replacing one still pending for its row; rows not held go into the recent level, with
        no message to the owner's cell yet, and rows let go are taken back. Returns the keys of
        both, the rows new to their owners (sorted)."""
        if not len(key):
            return key
        searched = (self._main_changes, *sorted_lookup(self.main.key, key))
        found, at_main = searched[1:]
        back = at_main[found][self.main.heard[at_main[found]] < 0]
        rest = key[~found]
        in_recent, at_recent = sorted_lookup(self.recent.key, rest)
        back_recent = at_recent[in_recent][self.recent.heard[at_recent[in_recent]] < 0]
        new = rest[~in_recent]
        taken_back = np.concatenate([self.main.key[back], self.recent.key[back_recent]])
        if len(taken_back):
            self.main.heard[back] = 0
            self.recent.heard[back_recent] = 0
            self.let_go -= len(taken_back)
        if len(new):
            self.recent.insert(np.searchsorted(self.recent.key, new), {"key": new, "heard": 0, "msg_eta": 0.0, "msg_lam": 0.0})
            if len(self.recent) > max(self.RECENT_ROWS, len(self.main) // self.RECENT_FRACTION):
                self.merged()
        taken = np.sort(np.concatenate([new, taken_back]))
        if not len(self.pending_key):
            self.pending_key, self.pending_eta, self.pending_lam = key, remote_eta, remote_lam
            self._pending_in_main = searched
            return taken
        self._pending_in_main = None
        every_key = np.concatenate([self.pending_key, key])
        order = np.argsort(every_key, kind="stable")
        ordered = every_key[order]
        newest = order[np.append(ordered[1:] != ordered[:-1], True)]
        self.pending_key = every_key[newest]
        self.pending_eta = np.concatenate([self.pending_eta, remote_eta])[newest]
        self.pending_lam = np.concatenate([self.pending_lam, remote_lam])[newest]
        return taken

    def take_pending(self, robots: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(key, in recent level, row in its level, remote eta, remote lam) of the pending sides
        of `robots` (None: every robot's), in key order; they are pending no more."""
        taking = slice(None) if robots is None else np.isin(self.pending_key >> (2 * KEY_BITS), robots)
        key, eta, lam = self.pending_key[taking], self.pending_eta[taking], self.pending_lam[taking]
        found, self._pending_in_main = self._pending_in_main, None
        if robots is None and found is not None and found[0] == self._main_changes:
            in_main, at_main = found[1:]
        else:
            in_main, at_main = sorted_lookup(self.main.key, key)
        if robots is None:
            self.pending_key, self.pending_eta, self.pending_lam = self.pending_key[:0], self.pending_eta[:0], self.pending_lam[:0]
        else:
            self._keep_pending(~taking)
        at = np.where(in_main, at_main, np.searchsorted(self.recent.key, key))
        return key, ~in_main, at, eta, lam

    def keep(self, kept: np.ndarray) -> None:
        """Keep only the rows marked `kept` (in key order), and the pending sides of those."""
        self._merge_recent()
        main = self.main
        main.keep(kept)
        self.let_go = int(np.count_nonzero(main.heard < 0))
        self._main_changes += 1
        self._keep_pending(sorted_lookup(main.key, self.pending_key)[0])

    def _keep_pending(self, kept: np.ndarray) -> None:
        self.pending_key, self.pending_eta, self.pending_lam = self.pending_key[kept], self.pending_eta[kept], self.pending_lam[kept]
        self._pending_in_main = None


class InformationLayers:
    """The Information layers of every robot of a process, in process-wide arrays: sensor
    sums, consensus sums and beliefs (robots, cells, 2), the prior every robot has alike
    (cells, 2), one table of consensus rows
    (`ConsensusRows`), and each robot's sharing state. A robot is an index into them; each
    operation takes the robots it is for, so robots due together are computed together.

    A belief is its prior, plus its sensor sum, plus the sum of its consensus rows' messages;
    that last sum is kept up to date as rows change (`iterate` adds each new message less the
    one it replaces), so an iteration costs what the rows that came cost, not what every row
    ever made costs. Every robot's arithmetic is its own, in the order of its rows, so a robot
    gets the same numbers whichever robots share its process."""

    def __init__(self, grid: CellGrid, params: InformationParams, comm_radius_m: float, n_robots: int):
        self.kernels = compiled(f"{__package__}.information_kernels")
        self.grid = grid
        self.params = params
        self.comm_radius_m = comm_radius_m
        self.centres = grid.centres()
        n = grid.n_cells
        if n >= 1 << KEY_BITS:
            raise ValueError(f"{n} cells: at most {(1 << KEY_BITS) - 1} fit a consensus row key")
        # What a belief shows of a component nothing is known of (zero precision).
        self.uninformed = np.column_stack([np.ones(n), np.zeros(n)])
        self.consensus = ConsensusFactor(params.sigma_consensus, DIM)
        shape = (n_robots, n, DIM)
        # The prior is every robot's alike: one row a cell.
        self.prior_eta = params.prior_precision * self.uninformed
        self.prior_lam = np.full((n, DIM), params.prior_precision)
        self.sensor_eta = np.zeros(shape)
        self.sensor_lam = np.zeros(shape)
        self.sum_eta = np.zeros(shape)
        self.sum_lam = np.zeros(shape)
        self.rows = ConsensusRows()
        # How many consensus rows each robot holds for each cell (`InformationParams.links_per_cell`).
        self.rows_held = np.zeros((n_robots, n), dtype=np.int16)
        # Where each robot began its latest update (NaN: none since its reset).
        self.update_at = np.full((n_robots, 2), np.nan)
        # The beliefs are not held: each is its prior, plus its sensor sum, plus its consensus
        # sum (`beliefs`), and only the means, which must stay where nothing is known, are.
        self.mean = np.zeros(shape)
        self.updates = np.zeros(n_robots, dtype=np.int64)
        self.non_finite = np.zeros(n_robots, dtype=np.int64)
        # With "news": each robot's psi precisions at the start of its previous and its latest update.
        self.psi_precision_at_starts = np.zeros((2, n_robots, n))
        self.first_update: list[dict[int, tuple[int, int]]] = [{} for _ in range(n_robots)]
        self.mean[:] = self.uninformed

    def reset(self, robot: int) -> None:
        """The robot's layer as new: its prior only, no rows, nothing shared yet."""
        for array in (self.sensor_eta, self.sensor_lam, self.sum_eta, self.sum_lam):
            array[robot] = 0.0
        self.rows.keep(self.rows.owner != robot)
        self.rows_held[robot] = 0
        self.update_at[robot] = np.nan
        self.updates[robot] = 0
        self.non_finite[robot] = 0
        self.psi_precision_at_starts[:, robot] = 0.0
        self.first_update[robot] = {}
        self.mean[robot] = self.uninformed

    def beliefs(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The diagonal beliefs (eta, lam), each (k, 2), of the cells `flat` (robot * n_cells +
        cell): prior, plus sensor sum, plus consensus sum, added as the kernels add them."""
        cells = flat % self.grid.n_cells
        eta = self.prior_eta[cells] + self.sensor_eta.reshape(-1, DIM)[flat] + self.sum_eta.reshape(-1, DIM)[flat]
        lam = self.prior_lam[cells] + self.sensor_lam.reshape(-1, DIM)[flat] + self.sum_lam.reshape(-1, DIM)[flat]
        return eta, lam

    def psi_and_zeta(self, robots: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """The psi and zeta beliefs of `robots`, (n, cells) each."""
        return self.mean[robots, :, PSI], self.mean[robots, :, ZETA]

    def _refresh_cells(self, flat: np.ndarray) -> None:
        """The means of the cells `flat` (robot * n_cells + cell, any order, repeats allowed)
        from their priors and sums; callers name the cells whose inputs changed, and a belief
        is a cell's own sum, so the others stay as they are. Where nothing is known, the mean
        stays what it was."""
        views = [array.reshape(-1, DIM) for array in (
            self.prior_eta, self.prior_lam, self.sensor_eta, self.sensor_lam, self.sum_eta, self.sum_lam, self.mean
        )]
        self.kernels.refresh_means(flat, *views)

    def measure(self, robot: int, cells: np.ndarray, values: np.ndarray) -> None:
        """Add sensor factors z = [psi_m + noise, 1] for the cells the robot measured."""
        if cells.size == 0:
            return
        observed = np.column_stack([values, np.ones(cells.size)])
        sensor = SensorFactor(observed, (self.params.sigma_psi, self.params.sigma_zeta))
        eta, lam = sensor.potential(observed)
        scatter_messages(self.sensor_eta[robot], self.sensor_lam[robot], cells, eta, np.diagonal(lam, axis1=1, axis2=2))
        self._refresh_cells(robot * self.grid.n_cells + cells)

    def begin_update(self, robot: int, position: np.ndarray) -> None:
        """Start an update of the robot's layer where it stands: the cells within r_C of it are
        the ones it shares (with the "link" and "news" rules, together with those near each
        neighbour)."""
        self.update_at[robot] = position
        self.updates[robot] += 1
        if self.params.shared_cells == "news":
            self.psi_precision_at_starts[0, robot] = self.psi_precision_at_starts[1, robot]
            self.psi_precision_at_starts[1, robot] = self.prior_lam[:, PSI] + self.sensor_lam[robot, :, PSI] + self.sum_lam[robot, :, PSI]

    def receive(self, robots: list[int], round_messages: RoundMessages, heard: list[np.ndarray]) -> None:
        """Load the neighbours' latest messages (the robots' `round_messages`) into the rows of
        `robots`, each with the neighbours it heard this round on any layer (`heard`).

        A consensus factor, once made, is kept (`InformationParams.keep_dormant`): a neighbour's
        rows for cells it no longer sends, or of a neighbour silent this round, keep their last
        remote side. Without it (the reference) a neighbour's rows are exactly the cells it
        sent; the rows of a neighbour that addressed this robot with nothing, or was not heard,
        are deleted with what they had contributed."""
        at = np.array(robots, dtype=np.int64)
        key, eta, lam, _ = round_messages.rows(at, np.ones(len(at), dtype=bool), DIM, diagonal=True)
        if len(key) > 1 and not np.all(key[1:] > key[:-1]):
            order = np.argsort(key, kind="stable")
            key, eta, lam = key[order], eta[order], lam[order]
        if not self.params.keep_dormant:
            self._forget(at, round_messages.unaddressed(at, heard), key)
        owner, _, cell = split_key(self.rows.take_remote(key, eta, lam))
        flat, new_rows = np.unique(owner * self.grid.n_cells + cell, return_counts=True)
        self.rows_held.reshape(-1)[flat] += new_rows.astype(np.int16)

    def _forget(self, robots: np.ndarray, unaddressed: np.ndarray, sent: np.ndarray) -> None:
        """Without `keep_dormant`: delete the rows of `robots` that this round's messages do not
        keep, and their last messages with them. `unaddressed` are the `pair_key`s of (robot,
        neighbour) heard this round without a message to the robot (`RoundMessages.unaddressed`),
        `sent` the keys of the rows the messages brought (sorted). A neighbour that sent cells
        keeps the rows of those; one heard that addressed this robot with nothing keeps none;
        one heard that did not address it keeps them all (its message went to others); the
        rest go.

        A sum is kept running, so taking out a row whose message was all of a belief leaves
        rounding, of either sign; where what remains is below `ROUNDING` of the belief before,
        the cell's sum is made again from the rows that remain, so that it stays the sum of its
        rows (exactly zero when none remain)."""
        rows = self.rows
        row_owner, _, row_cell = split_key(rows.key)
        member = np.zeros(self.mean.shape[0], dtype=bool)
        member[robots] = True
        pair = pair_of(rows.key)
        held = np.isin(pair, unaddressed)
        kept = ~member[row_owner] | held | sorted_lookup(sent, rows.key)[0]
        removed = ~kept
        if removed.any():
            flat = row_owner[removed] * self.grid.n_cells + row_cell[removed]
            held_cells, held_rows = np.unique(flat[rows.heard[removed] >= 0], return_counts=True)
            self.rows_held.reshape(-1)[held_cells] -= held_rows.astype(np.int16)
            cells = np.unique(flat)
            sum_eta, sum_lam = self.sum_eta.reshape(-1, DIM), self.sum_lam.reshape(-1, DIM)
            before = self.beliefs(cells)[1]
            compiled().scatter_add(sum_eta, flat, -rows.msg_eta[removed])
            compiled().scatter_add(sum_lam, flat, -rows.msg_lam[removed])
            remaining = self.prior_lam[cells % self.grid.n_cells] + self.sensor_lam.reshape(-1, DIM)[cells] + sum_lam[cells]
            rows.keep(kept)
            lost = cells[np.any(remaining <= ROUNDING * before, axis=1)]
            if len(lost):
                sum_eta[lost] = 0.0
                sum_lam[lost] = 0.0
                row_owner, _, row_cell = split_key(rows.key)
                flat_rows = row_owner * self.grid.n_cells + row_cell
                left = np.flatnonzero(np.isin(flat_rows, lost))
                scatter_messages(sum_eta, sum_lam, flat_rows[left], rows.msg_eta[left], rows.msg_lam[left])
            self._refresh_cells(cells)

    def iterate(self, robots: np.ndarray) -> None:
        """One GBP iteration of the layers of `robots`: the messages of their rows whose
        neighbour's side came since (`ConsensusRows.take_pending`; a consensus message to the
        owner's cell reads only that side, elementwise, one potential for every row), each added
        to its owner's sum less the one it replaces; then the beliefs of the cells whose sums
        changed. The other rows, dormant or of silent neighbours, keep their messages, but a cell
        keeps at most `InformationParams.links_per_cell` rows besides those heard in this update
        or the last: where a new row makes more, those whose message is the least precise on psi
        go, with their messages (`information_kernels.let_go_dormant`)."""
        rows = self.rows
        key, in_recent, at, remote_eta, remote_lam = rows.take_pending(robots if len(robots) < len(self.updates) else None)
        if len(at):
            owner, _, cell = split_key(key)
            flat = owner * self.grid.n_cells + cell
            eta_f, lam_f = self.consensus.uniform_potential
            main, recent = rows.main, rows.recent
            sum_eta, sum_lam = self.sum_eta.reshape(-1, DIM), self.sum_lam.reshape(-1, DIM)
            self.kernels.consensus_update(
                in_recent, at, flat, owner, remote_eta, remote_lam, eta_f[0], lam_f[0], main.msg_eta, main.msg_lam,
                recent.msg_eta, recent.msg_lam, sum_eta, sum_lam, self.non_finite,
            )
            # A row never heard before (heard 0: updates count from 1) may make its cell's rows too many.
            new = np.empty(len(at), dtype=bool)
            for level, in_level in ((main, ~in_recent), (recent, in_recent)):
                new[in_level] = level.heard[at[in_level]] == 0
                level.heard[at[in_level]] = self.updates[owner[in_level]]
            held = self.rows_held.reshape(-1)
            over = self.kernels.cells_over(flat, new, held, self.params.links_per_cell, self.grid.n_cells)
            if len(over):
                let_go = self.kernels.let_go_dormant(
                    over, self.updates - 1, self.params.links_per_cell, PSI, self.grid.n_cells, main.key, main.heard, main.msg_eta,
                    main.msg_lam, recent.key, recent.heard, recent.msg_eta, recent.msg_lam, sum_eta, sum_lam, held,
                )
                rows.let_go += len(let_go)
                flat = np.concatenate([flat, let_go])
            self._refresh_cells(flat)

    def outgoing(
        self, robots: list[int], recipients: list[np.ndarray], positions: list[np.ndarray], links_formed: list[list[int]]
    ) -> list[Outgoing]:
        """Each robot's message (variables, means, carried, eta, lam) towards its `recipients`
        (sorted ids, at least one), at `positions` (r, 2), whose links with it formed at the
        rounds `links_formed`; one computation over every (robot, recipient) pair and the cells
        shared between them.

        Each recipient gets the cells the sharing rule gives it (`InformationParams.shared_cells`),
        less those whose message is exactly zero: a flat message carries nothing, and a factor
        that receives none keeps its last message, which for a new row is the same zero.
        Towards a recipient, a cell sends its belief less what the robot's row with that
        recipient last sent it (`remaining_beliefs`); the belief is a running sum, so where the
        row's message is all of it what remains is rounding, of either sign, and goes as zero
        (`ROUNDING`). Consensus is linear, so no means travel."""
        counts = [len(to) for to in recipients]
        owner = np.repeat(np.array(robots, dtype=np.int64), counts)
        pair_key = row_key(owner, np.concatenate(recipients), 0)
        rows = self.rows
        main, recent = rows.main, rows.recent
        pair, cell, eta, lam = self.kernels.remaining_beliefs(
            *self._shared_cells(robots, counts, positions, links_formed, recipients), owner, pair_key, self.prior_eta, self.prior_lam,
            self.sensor_eta, self.sensor_lam, self.sum_eta, self.sum_lam,
            main.key, main.heard, main.msg_eta, main.msg_lam, recent.key, recent.heard, recent.msg_eta, recent.msg_lam, ROUNDING,
        )
        firsts = np.cumsum([0, *counts])
        variables, variable_starts, carried, carried_starts, bounds = self.kernels.message_layout(pair, cell, firsts, self.grid.n_cells)
        variable_starts, carried_starts, bounds = variable_starts.tolist(), carried_starts.tolist(), bounds.tolist()
        return [
            (
                variables[variable_starts[index] : variable_starts[index + 1]], np.zeros((0, DIM)),
                carried[carried_starts[index] : carried_starts[index + 1]].reshape(count, -1),
                eta[bounds[index] : bounds[index + 1]], lam[bounds[index] : bounds[index + 1]],
            )
            for index, count in enumerate(counts)
        ]

    def forget_links(self, robot: int, neighbours: list[int]) -> None:
        """Let go of what the robot noted of its links with `neighbours`, which are gone."""
        known = self.first_update[robot]
        for neighbour in neighbours:
            known.pop(neighbour, None)

    def _first_updates(self, robot: int, recipients: np.ndarray, links_formed: list[int]) -> np.ndarray:
        """Which recipients' links are in their first update, in which two robots that meet
        swap whole maps: the update of the first exchange since the link (re)formed."""
        first = []
        updates = int(self.updates[robot])
        known = self.first_update[robot]
        for recipient, formed in zip(recipients.tolist(), links_formed):
            entry = known.get(recipient)
            if entry is None or entry[0] != formed:
                entry = known[recipient] = (formed, updates)
            first.append(entry[1] == updates)
        return np.array(first, dtype=bool)

    def _shared_cells(
        self, robots: list[int], counts: list[int], positions: list[np.ndarray], links_formed: list[list[int]],
        recipients: list[np.ndarray],
    ) -> tuple[np.ndarray, ...]:
        """What each (owner, recipient) pair may send, as the sharing rule gives it
        (`InformationParams.shared_cells`), in the form `remaining_beliefs` takes: whether the
        pair swaps whole maps (its link's first update), the cells each owner names for all its
        pairs (near where it began its update; with "news", its news) and the cells named for
        the pair (near the recipient), as sorted lists: never a (pairs, cells) table."""
        radius = self.comm_radius_m
        n_pairs = sum(counts)
        at, cell = self.grid.near_pairs(self.update_at[robots], radius)
        if self.params.shared_cells == "sender":
            whole = np.zeros(n_pairs, dtype=bool)
            pair_start, pair_cell = np.zeros(n_pairs + 1, dtype=np.int64), np.zeros(0, dtype=np.int64)
        else:
            whole = np.concatenate([self._first_updates(*args) for args in zip(robots, recipients, links_formed)])
            pair, pair_cell = self.grid.near_pairs(np.concatenate(positions), radius)
            pair_start = np.searchsorted(pair, np.arange(n_pairs + 1))
        own_start = np.searchsorted(at, np.arange(len(robots) + 1))
        if self.params.shared_cells == "news":
            own_start, cell = self.kernels.with_news(
                np.asarray(robots, dtype=np.int64), own_start, cell, self.prior_lam[:, PSI], self.sensor_lam[:, :, PSI],
                self.sum_lam[:, :, PSI], self.psi_precision_at_starts[0], NEWS_GROWTH,
            )
        return whole, np.repeat(np.arange(len(robots)), counts), own_start, cell, pair_start, pair_cell
