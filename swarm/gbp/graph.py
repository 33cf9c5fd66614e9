"""Factor stacks: the rows of one factor kind with their variables and last messages.

A variable's belief is its prior plus every incoming factor message (`Beliefs`); a stack turns
beliefs into new factor-to-variable messages in one batched call. `FactorStack` holds factors
whose variables all belong to this robot; `InterRobotStack` holds this robot's halves of the
factors it shares with neighbours, one row per (neighbour, variable): the neighbour's side of
each row is the variable-to-factor message that neighbour last sent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .factors import FactorKind
from .kernels import (
    PairwisePotential,
    diagonal_means,
    factor_to_variable,
    means,
    pairwise_to_first_diagonal,
    zero_non_finite,
    zero_non_finite_rows,
)


@dataclass
class Beliefs:
    """Beliefs of n variables of dimension d in information form, with their means. `lam` is
    (n, d, d), or (n, d) for a layer whose precisions are all diagonal (Information): only the
    diagonals are kept, as nothing else is ever non-zero."""

    eta: np.ndarray
    lam: np.ndarray
    mean: np.ndarray

    @classmethod
    def of(cls, eta: np.ndarray, lam: np.ndarray) -> "Beliefs":
        """Beliefs with whole precisions (n, d, d), their means by a solve."""
        return cls(eta, lam, means(eta, lam))

    @classmethod
    def of_diagonal(cls, eta: np.ndarray, lam: np.ndarray, uninformed: np.ndarray) -> "Beliefs":
        """Beliefs with diagonal precisions (n, d), their means without a solve; a component
        whose precision is zero (nothing known of it) has `uninformed`'s mean."""
        return cls(eta, lam, diagonal_means(eta, lam, uninformed))

    @property
    def lam_diagonals(self) -> np.ndarray:
        """The diagonals of the precisions, (n, d), whichever form they are kept in."""
        return self.lam if self.lam.ndim == self.eta.ndim else np.diagonal(self.lam, axis1=1, axis2=2)


def scatter_messages(
    eta: np.ndarray, lam: np.ndarray, variables: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray
) -> None:
    """Add messages into per-variable sums in place (several rows may hit one variable)."""
    if variables.size:
        np.add.at(eta, variables, msg_eta)
        np.add.at(lam, variables, msg_lam)


@dataclass(frozen=True)
class BlockLayout:
    """Where rows that come in blocks go, for `scatter_diagonal_messages`: each row's block
    (0, 1, ... in order; a block hits a variable at most once), the distinct variables the rows
    hit, sorted, and each row's index among them."""

    block: np.ndarray
    variables: np.ndarray
    local: np.ndarray

    @classmethod
    def of(cls, block: np.ndarray, variables: np.ndarray) -> "BlockLayout":
        distinct, local = np.unique(variables, return_inverse=True)
        return cls(block, distinct, local)


def scatter_diagonal_messages(
    eta: np.ndarray, lam: np.ndarray, layout: BlockLayout, msg_eta: np.ndarray, msg_diagonals: np.ndarray
) -> None:
    """`scatter_messages` for messages whose precisions are diagonal, given as diagonals (n, d),
    and whose rows come in blocks (`layout`). Each block is spread over the variables the rows
    hit (zero where it does not hit) and added whole: the additions are those of np.add.at, in
    its order, at a fraction of its cost on the thousands of rows of the Information layer, and
    the variables no row hits are left alone, as np.add.at leaves them. `lam` is (n_vars, d)
    diagonals, added in place, or whole (n_vars, d, d) precisions."""
    block = layout.block
    if not len(block):
        return
    hit = layout.variables
    diagonal = np.arange(eta.shape[1])
    hit_eta = eta[hit]
    hit_lam = lam[hit[:, None], diagonal, diagonal] if lam.ndim == 3 else lam[hit]
    n_blocks = int(block[-1]) + 1
    spread_eta = np.zeros((n_blocks, *hit_eta.shape))
    spread_lam = np.zeros((n_blocks, *hit_eta.shape))
    spread_eta[block, layout.local] = msg_eta
    spread_lam[block, layout.local] = msg_diagonals
    for block_eta, block_lam in zip(spread_eta, spread_lam):
        hit_eta += block_eta
        hit_lam += block_lam
    eta[hit] = hit_eta
    if lam.ndim == 3:
        lam[hit[:, None], diagonal, diagonal] = hit_lam
    else:
        lam[hit] = hit_lam


class FactorStack:
    """Factors of one kind between this robot's own variables."""

    def __init__(self, kind: FactorKind, variables: np.ndarray):
        self.kind = kind
        self.variables = np.asarray(variables, dtype=np.int64).reshape(-1, kind.arity)
        n, k, d = self.variables.shape[0], kind.arity, kind.dim
        self.msg_eta = np.zeros((n, k, d))
        self.msg_lam = np.zeros((n, k, d, d))
        self._potential = None
        self._pairwise: PairwisePotential | None = None

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        scatter_messages(eta, lam, self.variables, self.msg_eta, self.msg_lam)

    def potential(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The linearised potential; a linear kind's is the same at every x0, so it is kept."""
        if not self.kind.linear:
            return self.kind.potential(x0)
        if self._potential is None:
            self._potential = self.kind.potential(x0)
        return self._potential

    def update(self, beliefs: Beliefs) -> int:
        """New factor-to-variable messages from the current beliefs; returns non-finite count.

        Pairwise factors of a linear kind (Planning's dynamics) keep their potential laid out
        for the solve (`PairwisePotential`), as `factor_to_variable` would lay it out each time."""
        n, k = self.variables.shape
        d = self.kind.dim
        eta_in = beliefs.eta[self.variables] - self.msg_eta
        lam_in = beliefs.lam[self.variables] - self.msg_lam
        if self._pairwise is not None:
            self.msg_eta, self.msg_lam = self._pairwise.messages(eta_in, lam_in)
            return zero_non_finite(self.msg_eta, self.msg_lam)
        x0 = beliefs.mean[self.variables].reshape(n, k * d)
        eta_f, lam_f = self.potential(x0)
        if self.kind.linear and k == 2 and n and np.all(np.any(lam_f.reshape(n, -1) != 0.0, axis=1)):
            self._pairwise = PairwisePotential(eta_f, lam_f)
        self.msg_eta, self.msg_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in)
        return zero_non_finite(self.msg_eta, self.msg_lam)


class InterRobotStack:
    """This robot's halves of the factors of one kind it shares with neighbours.

    Rows are keyed by (neighbour, variable) and sorted by that key. Slot 0 of the factor is the
    own variable, slot 1 the neighbour's copy of the same quantity. A diagonal kind keeps every
    precision (`msg_lam`, `remote_lam`) as its diagonal, (n, d), and updates only the rows
    marked `fresh`: those whose remote side came since their message was last computed.
    """

    def __init__(self, kind: FactorKind):
        self.kind = kind
        d = kind.dim
        self.lam_shape = (d,) if kind.diagonal else (d, d)
        self.neighbour = np.zeros(0, dtype=np.int64)
        self.variable = np.zeros(0, dtype=np.int64)
        self.msg_eta = np.zeros((0, d))
        self.msg_lam = np.zeros((0, *self.lam_shape))
        self.remote_eta = np.zeros((0, d))
        self.remote_lam = np.zeros((0, *self.lam_shape))
        self.remote_mean = np.zeros((0, d))
        self.fresh = np.zeros(0, dtype=bool)
        self._ids: set[int] = set()
        self._layout: BlockLayout | None = None  # of the rows, for `add_to`; made again when they change

    def __len__(self) -> int:
        return self.neighbour.shape[0]

    @property
    def neighbour_ids(self) -> np.ndarray:
        """The neighbours that have rows, sorted."""
        return np.array(sorted(self._ids), dtype=np.int64)

    def receive(
        self,
        neighbour: np.ndarray,
        variable: np.ndarray,
        remote_eta: np.ndarray,
        remote_lam: np.ndarray,
        remote_mean: np.ndarray,
        keep: np.ndarray,
        keep_unsent: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Replace the rows of the neighbours that sent messages, and drop unknown neighbours.

        The new rows (neighbour, variable) bring the neighbours' latest variable-to-factor
        messages; rows of neighbours in `keep` that sent nothing keep their old remote side;
        rows of any other neighbour are deleted. With `keep_unsent`, a row of a neighbour in
        `keep` whose variable that neighbour left out this time is kept too (the factor lies
        dormant instead of being deleted). A surviving row keeps its last message to the own
        variable. Returns the deleted rows' (variable, msg_eta, msg_lam), so a layer can decide
        what becomes of what they had contributed. `remote_lam` comes in the stack's form (a
        diagonal kind's as diagonals, (n, d), as `outgoing` sends them).
        """
        d = self.kind.dim
        nothing = np.zeros(0, dtype=np.int64), np.zeros((0, d)), np.zeros((0, *self.lam_shape))
        if not len(neighbour) and not len(self.neighbour):
            return nothing
        if np.array_equal(neighbour, self.neighbour) and np.array_equal(variable, self.variable):
            # The very rows held came again (the usual round once neighbours stay near): only
            # their remote sides change.
            self.remote_eta, self.remote_lam, self.remote_mean = remote_eta, remote_lam, remote_mean
            self.fresh = np.ones(len(neighbour), dtype=bool)
            return nothing
        span = np.int64(max(int(self.variable.max(initial=0)), int(variable.max(initial=0))) + 1)
        old_key = self.neighbour * span + self.variable
        if keep_unsent:
            kept_ids = self._ids & set(keep.tolist())
            sent_key = neighbour * span + variable
            found, position = sorted_lookup(old_key, sent_key)
            if len(kept_ids) == len(self._ids) and np.all(sent_key[1:] > sent_key[:-1]):
                # Every row stays (always, once a dormant row is never deleted): the rows that
                # came and are held take their new remote sides in place, and the new ones go in
                # at their places in the order, without sorting thousands of rows again.
                at = position[found]
                self.remote_eta[at] = remote_eta[found]
                self.remote_lam[at] = remote_lam[found]
                self.remote_mean[at] = remote_mean[found]
                self.fresh[at] = True
                if not found.all():
                    self._insert(np.searchsorted(old_key, sent_key[~found]), ~found, neighbour, variable, remote_eta, remote_lam, remote_mean)
                return nothing
            resent = np.zeros(len(old_key), dtype=bool)
            resent[position[found]] = True
            held = _among(self.neighbour, kept_ids) & ~resent
        else:
            held_ids = (self._ids & set(keep.tolist())) - _id_set(neighbour)
            held = _among(self.neighbour, held_ids) if held_ids else None
        came = np.ones(len(neighbour), dtype=bool)
        if held is not None and held.any():
            came = np.concatenate([np.zeros(np.count_nonzero(held), dtype=bool), came])
            neighbour = np.concatenate([self.neighbour[held], neighbour])
            variable = np.concatenate([self.variable[held], variable])
            remote_eta = np.concatenate([self.remote_eta[held], remote_eta])
            remote_lam = np.concatenate([self.remote_lam[held], remote_lam])
            remote_mean = np.concatenate([self.remote_mean[held], remote_mean])
        new_key = neighbour * span + variable
        if not np.all(new_key[1:] > new_key[:-1]):
            order = np.argsort(new_key, kind="stable")
            new_key, neighbour, variable, came = new_key[order], neighbour[order], variable[order], came[order]
            remote_eta, remote_lam, remote_mean = remote_eta[order], remote_lam[order], remote_mean[order]
        self.remote_eta, self.remote_lam, self.remote_mean = remote_eta, remote_lam, remote_mean
        if np.array_equal(old_key, new_key):
            self.fresh = came | self.fresh
            return nothing
        found, position = sorted_lookup(old_key, new_key)
        fresh = came | ~found
        fresh[found] |= self.fresh[position[found]]
        self.fresh = fresh
        msg_eta = np.zeros((len(new_key), d))
        msg_lam = np.zeros((len(new_key), *self.lam_shape))
        msg_eta[found] = self.msg_eta[position[found]]
        msg_lam[found] = self.msg_lam[position[found]]
        survived = np.zeros(len(old_key), dtype=bool)
        survived[position[found]] = True
        removed = (self.variable[~survived], self.msg_eta[~survived], self.msg_lam[~survived])
        self.neighbour, self.variable = neighbour, variable
        self._layout = None
        self.msg_eta, self.msg_lam = msg_eta, msg_lam
        self._ids = _id_set(neighbour)
        return removed

    def _insert(self, at: np.ndarray, new: np.ndarray, neighbour, variable, remote_eta, remote_lam, remote_mean) -> None:
        """Merge in the rows that came and are `new`, each before the held row at its place in
        `at` (sorted, as the rows are): fresh, with no message to the own variable yet."""
        destination = at + np.arange(len(at))
        held = np.ones(len(self) + len(at), dtype=bool)
        held[destination] = False

        def merged(rows: np.ndarray, incoming) -> np.ndarray:
            out = np.empty((len(held), *rows.shape[1:]), dtype=rows.dtype)
            out[held] = rows
            out[destination] = incoming
            return out

        self.neighbour = merged(self.neighbour, neighbour[new])
        self.variable = merged(self.variable, variable[new])
        self.msg_eta = merged(self.msg_eta, 0.0)
        self.msg_lam = merged(self.msg_lam, 0.0)
        self.remote_eta = merged(self.remote_eta, remote_eta[new])
        self.remote_lam = merged(self.remote_lam, remote_lam[new])
        self.remote_mean = merged(self.remote_mean, remote_mean[new])
        self.fresh = merged(self.fresh, True)
        self._ids |= _id_set(neighbour[new])
        self._layout = None

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        if not self.kind.diagonal:
            scatter_messages(eta, lam, self.variable, self.msg_eta, self.msg_lam)
            return
        if self._layout is None:
            # Rows are sorted by (neighbour, variable): a neighbour's rows hit each variable once.
            block = np.concatenate([[0], np.cumsum(self.neighbour[1:] != self.neighbour[:-1])]) if len(self) else self.neighbour
            self._layout = BlockLayout.of(block, self.variable)
        scatter_diagonal_messages(eta, lam, self._layout, self.msg_eta, self.msg_lam)

    def update(self, beliefs: Beliefs) -> int:
        """New messages to the own variables; the neighbour's side is its last message. A
        message to the own variable marginalises out the neighbour's copy, so it depends on
        the neighbour's side only (and, for a nonlinear kind, on where it is linearised)."""
        return update_inter_together([self], [beliefs])[0]

    def _is_grid(self, neighbours: np.ndarray, variables: np.ndarray) -> bool:
        """Whether the rows are every (neighbour, variable) of the two, in their order."""
        shape = (len(neighbours), len(variables))
        return (
            np.count_nonzero(self.neighbour.reshape(shape) != neighbours[:, None]) == 0
            and np.count_nonzero(self.variable.reshape(shape) != variables) == 0
        )

    def outgoing(
        self, beliefs: Beliefs, neighbours: np.ndarray, variables: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Variable-to-factor messages of `variables` towards each of `neighbours`' halves.

        Belief minus what this robot's half of the same factor last sent to the variable; a
        variable with no row for that neighbour sends its whole belief. Both inputs are sorted;
        returns (len(neighbours), len(variables), d) and (..., d, d), or for a diagonal kind
        only the diagonals of the precisions, (..., d): the rest is zero and need not travel.
        """
        r = len(neighbours)
        if r == 0:  # a robot with nobody within reach still publishes, for the round barrier
            n, d = len(variables), self.kind.dim
            return np.zeros((0, n, d)), np.zeros((0, n, d) if self.kind.diagonal else (0, n, d, d))
        eta = np.repeat(beliefs.eta[variables][None], r, axis=0)
        lam = beliefs.lam_diagonals if self.kind.diagonal else beliefs.lam
        lam = np.repeat(lam[variables][None], r, axis=0)
        n = len(variables)
        if len(self.neighbour) == r * n and self._is_grid(neighbours, variables):
            # A row for every (neighbour, variable), sorted as the output is (Planning, once
            # its neighbours have sent their plans): subtract the whole of them at once.
            eta -= self.msg_eta.reshape(eta.shape)
            lam -= self.msg_lam.reshape(lam.shape)
            return eta, lam
        # Rows are sorted by neighbour, so each neighbour's rows are one run of them: only those
        # of `neighbours` are looked at, not the dormant rows of every robot ever met.
        first = np.searchsorted(self.neighbour, neighbours, side="left")
        counts = np.searchsorted(self.neighbour, neighbours, side="right") - first
        starts = np.cumsum(counts) - counts
        candidates = np.repeat(first - starts, counts) + np.arange(int(counts.sum()))
        by_variable, at_variable = sorted_lookup(variables, self.variable[candidates])
        rows = candidates[by_variable]
        flat = np.repeat(np.arange(r), counts)[by_variable] * n + at_variable[by_variable]
        eta.reshape(r * n, -1)[flat] -= self.msg_eta[rows]
        lam.reshape(r * n, *self.lam_shape)[flat] -= self.msg_lam[rows]
        return eta, lam


def _id_set(ids: np.ndarray) -> set[int]:
    """The distinct ids, as a set: straight from the list when short, after np.unique when long
    (the Information layer's thousands of rows)."""
    return set(ids.tolist()) if len(ids) <= 64 else set(np.unique(ids).tolist())


def _among(ids: np.ndarray, wanted: set[int]) -> np.ndarray:
    """Which of `ids` are in `wanted`: a comparison per wanted id beats np.isin's sort for the
    few neighbours a robot holds rows of."""
    if len(wanted) > 8:
        return np.isin(ids, list(wanted))
    among = np.zeros(len(ids), dtype=bool)
    for wanted_id in wanted:
        among |= ids == wanted_id
    return among


def sorted_lookup(sorted_keys: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each query stands in sorted_keys: (found mask, index, valid where found)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(queries), dtype=bool), np.zeros(len(queries), dtype=np.int64)
    position = np.minimum(np.searchsorted(sorted_keys, queries), len(sorted_keys) - 1)
    return sorted_keys[position] == queries, position


def update_together(stacks: list[FactorStack], beliefs: list[Beliefs]) -> list[int]:
    """`FactorStack.update` of several robots' copies of the same factors (same kind, potential
    and variables, as every robot's Planning dynamics are), as one batched computation once
    their potentials are laid out; returns each stack's non-finite count. Each copy gets the
    numbers its own update would give."""
    first = stacks[0]
    if len(stacks) == 1 or any(stack._pairwise is None for stack in stacks):
        return [stack.update(b) for stack, b in zip(stacks, beliefs)]
    variables = first.variables
    eta_in = np.stack([b.eta for b in beliefs])[:, variables] - np.stack([stack.msg_eta for stack in stacks])
    lam_in = np.stack([b.lam for b in beliefs])[:, variables] - np.stack([stack.msg_lam for stack in stacks])
    msg_eta, msg_lam = first._pairwise.messages(eta_in, lam_in)
    bad = zero_non_finite_rows(msg_eta, msg_lam)
    for stack, eta, lam in zip(stacks, msg_eta, msg_lam):
        stack.msg_eta, stack.msg_lam = eta, lam
    return bad.reshape(len(stacks), -1).sum(axis=1).tolist()


def update_inter_together(stacks: list[InterRobotStack], beliefs: list[Beliefs]) -> list[int]:
    """`InterRobotStack.update` of several robots' stacks of one kind built with the same
    parameters (the robots of one process: their Planning collision, Goal diversity or
    Information consensus rows), as one batched computation over all their rows; returns each
    stack's non-finite count. Each row's arithmetic is the same as alone, so each stack gets the
    numbers its own update would give; a stack alone is updated by this too."""
    busy = [index for index, stack in enumerate(stacks) if len(stack)]
    if not busy:
        return [0] * len(stacks)
    kind = stacks[busy[0]].kind
    if kind.diagonal:
        return _update_diagonal(stacks, busy)
    members = [stacks[index] for index in busy]
    variables = [stack.variable for stack in members]
    own_mean = np.concatenate([beliefs[index].mean[variable] for index, variable in zip(busy, variables)])
    x0 = np.hstack([own_mean, np.concatenate([stack.remote_mean for stack in members])])
    msg_eta = np.concatenate([stack.msg_eta for stack in members])
    msg_lam = np.concatenate([stack.msg_lam for stack in members])
    rows = kind.active(x0)
    if rows is None:
        rows = np.ones(len(x0), dtype=bool)
    msg_eta[~rows] = 0.0
    msg_lam[~rows] = 0.0
    if rows.any():
        own_eta = np.concatenate([beliefs[index].eta[variable] for index, variable in zip(busy, variables)])
        own_lam = np.concatenate([beliefs[index].lam[variable] for index, variable in zip(busy, variables)])
        remote_eta = np.concatenate([stack.remote_eta for stack in members])
        remote_lam = np.concatenate([stack.remote_lam for stack in members])
        eta_in = np.stack([own_eta[rows] - msg_eta[rows], remote_eta[rows]], axis=1)
        lam_in = np.stack([own_lam[rows] - msg_lam[rows], remote_lam[rows]], axis=1)
        eta_f, lam_f = kind.potential(x0[rows])
        out_eta, out_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
        msg_eta[rows], msg_lam[rows] = out_eta[:, 0], out_lam[:, 0]
    bad = zero_non_finite_rows(msg_eta, msg_lam)
    counts = [0] * len(stacks)
    ends = np.cumsum([len(stack) for stack in members])
    for index, stack, low, high in zip(busy, members, [0, *ends[:-1].tolist()], ends.tolist()):
        stack.msg_eta, stack.msg_lam = msg_eta[low:high], msg_lam[low:high]
        counts[index] = int(bad[low:high].sum())
    return counts


def _update_diagonal(stacks: list[InterRobotStack], busy: list[int]) -> list[int]:
    """`update_inter_together` of a diagonal kind. A row's message to the own variable reads
    only the neighbour's side, with one potential for every row, elementwise: only the rows
    whose side came since their last update (`fresh`) are computed; the others, dormant or
    silent neighbours' rows (most, late in a run), keep their messages, the same numbers."""
    counts = [0] * len(stacks)
    updating = [index for index in busy if stacks[index].fresh.any()]
    if not updating:
        return counts
    members = [stacks[index] for index in updating]
    remote_eta = np.concatenate([stack.remote_eta[stack.fresh] for stack in members])
    remote_lam = np.concatenate([stack.remote_lam[stack.fresh] for stack in members])
    eta_f, lam_f = members[0].kind.uniform_potential
    msg_eta, msg_lam = pairwise_to_first_diagonal(eta_f, lam_f, remote_eta, remote_lam)
    bad = zero_non_finite_rows(msg_eta, msg_lam)
    ends = np.cumsum([np.count_nonzero(stack.fresh) for stack in members]).tolist()
    for index, stack, low, high in zip(updating, members, [0, *ends[:-1]], ends):
        stack.msg_eta[stack.fresh] = msg_eta[low:high]
        stack.msg_lam[stack.fresh] = msg_lam[low:high]
        stack.fresh = np.zeros(len(stack), dtype=bool)
        counts[index] = int(bad[low:high].sum())
    return counts


def beliefs_of(prior_eta: np.ndarray, prior_lam: np.ndarray, stacks) -> Beliefs:
    """Prior plus the last messages of every stack."""
    eta = prior_eta.copy()
    lam = prior_lam.copy()
    for stack in stacks:
        stack.add_to(eta, lam)
    return Beliefs.of(eta, lam)


def iterate(prior_eta: np.ndarray, prior_lam: np.ndarray, stacks, iterations: int) -> tuple[Beliefs, int]:
    """Synchronous (flooding) GBP: every stack updates from the same beliefs, then beliefs are
    recomputed. Returns the final beliefs and the number of non-finite messages zeroed."""
    non_finite = 0
    beliefs = beliefs_of(prior_eta, prior_lam, stacks)
    for _ in range(iterations):
        for stack in stacks:
            non_finite += stack.update(beliefs)
        beliefs = beliefs_of(prior_eta, prior_lam, stacks)
    return beliefs, non_finite
