"""Factor stacks: the rows of one factor kind with their variables and last messages.

A variable's belief is its prior plus every incoming factor message (`Beliefs`); a stack turns
beliefs into new factor-to-variable messages in one batched call. `InterRobotStack` holds a
robot's halves of the factors it shares with neighbours, one row per (neighbour, variable): the
neighbour's side of each row is the variable-to-factor message that neighbour last sent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .factors import FactorKind
from .kernels import compiled, factor_to_variable, means, zero_non_finite_rows


@dataclass
class Beliefs:
    """Beliefs of n variables of dimension d in information form, with their means; `lam` is
    (n, d, d)."""

    eta: np.ndarray
    lam: np.ndarray
    mean: np.ndarray

    @classmethod
    def of(cls, eta: np.ndarray, lam: np.ndarray) -> "Beliefs":
        """Beliefs with whole precisions (n, d, d), their means by a solve."""
        return cls(eta, lam, means(eta, lam))


def scatter_messages(
    eta: np.ndarray, lam: np.ndarray, variables: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray
) -> None:
    """Add messages into per-variable sums in place (several rows may hit one variable)."""
    if variables.size:
        kernels = compiled()
        kernels.scatter_add(eta, variables, msg_eta)
        kernels.scatter_add(lam, variables, msg_lam)


class InterRobotStack:
    """This robot's halves of the factors of one kind it shares with neighbours.

    Rows are keyed by (neighbour, variable) and sorted by that key. Slot 0 of the factor is the
    own variable, slot 1 the neighbour's copy of the same quantity.
    """

    def __init__(self, kind: FactorKind):
        self.kind = kind
        d = kind.dim
        self.neighbour = np.zeros(0, dtype=np.int64)
        self.variable = np.zeros(0, dtype=np.int64)
        self.msg_eta = np.zeros((0, d))
        self.msg_lam = np.zeros((0, d, d))
        self.remote_eta = np.zeros((0, d))
        self.remote_lam = np.zeros((0, d, d))
        self.remote_mean = np.zeros((0, d))
        self._ids: set[int] = set()

    def __len__(self) -> int:
        return self.neighbour.shape[0]

    def receive(
        self,
        neighbour: np.ndarray,
        variable: np.ndarray,
        remote_eta: np.ndarray,
        remote_lam: np.ndarray,
        remote_mean: np.ndarray,
        keep: np.ndarray,
    ) -> None:
        """Replace the rows of the neighbours that sent messages, and drop unknown neighbours.

        The new rows (neighbour, variable) bring the neighbours' latest variable-to-factor
        messages; rows of neighbours in `keep` that sent nothing keep their old remote side;
        rows of any other neighbour are deleted. A surviving row keeps its last message to the
        own variable.
        """
        d = self.kind.dim
        if not len(neighbour) and not len(self.neighbour):
            return
        if np.array_equal(neighbour, self.neighbour) and np.array_equal(variable, self.variable):
            # The very rows held came again (the usual round once neighbours stay near): only
            # their remote sides change.
            self.remote_eta, self.remote_lam, self.remote_mean = remote_eta, remote_lam, remote_mean
            return
        span = np.int64(max(int(self.variable.max(initial=0)), int(variable.max(initial=0))) + 1)
        old_key = self.neighbour * span + self.variable
        held_ids = (self._ids & set(keep.tolist())) - set(neighbour.tolist())
        if held_ids:
            held = _among(self.neighbour, held_ids)
            neighbour = np.concatenate([self.neighbour[held], neighbour])
            variable = np.concatenate([self.variable[held], variable])
            remote_eta = np.concatenate([self.remote_eta[held], remote_eta])
            remote_lam = np.concatenate([self.remote_lam[held], remote_lam])
            remote_mean = np.concatenate([self.remote_mean[held], remote_mean])
        new_key = neighbour * span + variable
        if not np.all(new_key[1:] > new_key[:-1]):
            order = np.argsort(new_key, kind="stable")
            new_key, neighbour, variable = new_key[order], neighbour[order], variable[order]
            remote_eta, remote_lam, remote_mean = remote_eta[order], remote_lam[order], remote_mean[order]
        self.remote_eta, self.remote_lam, self.remote_mean = remote_eta, remote_lam, remote_mean
        if np.array_equal(old_key, new_key):
            return
        found, position = sorted_lookup(old_key, new_key)
        msg_eta = np.zeros((len(new_key), d))
        msg_lam = np.zeros((len(new_key), d, d))
        msg_eta[found] = self.msg_eta[position[found]]
        msg_lam[found] = self.msg_lam[position[found]]
        self.neighbour, self.variable = neighbour, variable
        self.msg_eta, self.msg_lam = msg_eta, msg_lam
        self._ids = set(neighbour.tolist())

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        scatter_messages(eta, lam, self.variable, self.msg_eta, self.msg_lam)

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
        returns (len(neighbours), len(variables), d) and (..., d, d).
        """
        r = len(neighbours)
        if r == 0:  # a robot with nobody within reach still publishes, for the round barrier
            n, d = len(variables), self.kind.dim
            return np.zeros((0, n, d)), np.zeros((0, n, d, d))
        eta = np.repeat(beliefs.eta[variables][None], r, axis=0)
        lam = np.repeat(beliefs.lam[variables][None], r, axis=0)
        n = len(variables)
        if len(self.neighbour) == r * n and self._is_grid(neighbours, variables):
            # A row for every (neighbour, variable), sorted as the output is (Planning, once
            # its neighbours have sent their plans): subtract the whole of them at once.
            eta -= self.msg_eta.reshape(eta.shape)
            lam -= self.msg_lam.reshape(lam.shape)
            return eta, lam
        # Rows are sorted by neighbour, so each neighbour's rows are one run of them.
        first = np.searchsorted(self.neighbour, neighbours, side="left")
        counts = np.searchsorted(self.neighbour, neighbours, side="right") - first
        rows, flat = rows_of_runs(first, counts, self.variable, variables)
        eta.reshape(r * n, -1)[flat] -= self.msg_eta[rows]
        lam.reshape(r * n, *lam.shape[2:])[flat] -= self.msg_lam[rows]
        return eta, lam


# Bits of a row key given to the neighbour's id and to the variable: 2^21 robots, 2^21 variables.
KEY_BITS = 21
VARIABLE_MASK = (1 << KEY_BITS) - 1


def row_key(owner, neighbour, variable):
    """The sort key of the rows (owner, neighbour, variable) of a process's factors shared with
    neighbours: by owner, then neighbour, then variable."""
    return (np.asarray(owner, dtype=np.int64) << (2 * KEY_BITS)) | (np.asarray(neighbour, dtype=np.int64) << KEY_BITS) | variable


def pair_key(owner: int, neighbour: int) -> int:
    """`row_key` of (owner, neighbour, variable 0); variable v's row has the key plus v. Plain
    integers: a robot's few neighbours cost less so than as numpy scalars."""
    return (owner << (2 * KEY_BITS)) | (neighbour << KEY_BITS)


def pair_of(key: np.ndarray) -> np.ndarray:
    """The `pair_key` of row keys: their (owner, neighbour), variable 0."""
    return key & ~VARIABLE_MASK


def split_key(key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(owner, neighbour, variable) of row keys."""
    return key >> (2 * KEY_BITS), (key >> KEY_BITS) & VARIABLE_MASK, key & VARIABLE_MASK


class RowTable:
    """Rows of a process's factors of one kind shared with neighbours, one per (owner,
    neighbour, variable), sorted by `row_key`, so each owner's rows, and within them each
    neighbour's, are one run. `FIELDS` names the arrays that hold a value per row, each with
    the shape of one row's value and its dtype; a table starts with no rows."""

    FIELDS: dict[str, tuple[tuple[int, ...], type]] = {}

    def __init__(self):
        for name, (shape, dtype) in self.FIELDS.items():
            setattr(self, name, np.zeros((0, *shape), dtype=dtype))

    def __len__(self) -> int:
        return self.key.shape[0]

    def keep(self, kept: np.ndarray) -> None:
        """Keep only the rows marked `kept`."""
        for name in self.FIELDS:
            setattr(self, name, getattr(self, name)[kept])

    def insert(self, before: np.ndarray, incoming: dict) -> None:
        """Insert rows: row i of `incoming` (a value or an array per field) goes before the held
        row `before[i]` (non-decreasing), where np.insert would put it; one compiled pass per
        field (`insert_rows`), each field's old array let go before the next is made."""
        kernels = compiled()
        n, k = len(self), len(before)
        for name, (shape, dtype) in self.FIELDS.items():
            held = getattr(self, name)
            added = np.broadcast_to(np.asarray(incoming[name], dtype=dtype), (k, *shape))
            merged = np.empty((n + k, *shape), dtype=dtype)
            width = int(np.prod(shape))
            kernels.insert_rows(merged.reshape(n + k, width), held.reshape(n, width), before, added.reshape(k, width))
            setattr(self, name, merged)


def rows_of_runs(
    first: np.ndarray, counts: np.ndarray, row_variables: np.ndarray, variables: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The rows held for an outgoing message and where each goes in it. Recipient i's rows are
    the run of `counts[i]` rows from `first[i]`, each for the variable `row_variables` gives;
    the message is laid out (recipient, variable) over the sorted `variables`. Returns the rows
    whose variable is among them and each one's flat index, recipient * len(variables) +
    variable's place; only the recipients' runs are looked at, not every row held."""
    starts = np.cumsum(counts) - counts
    candidates = np.repeat(first - starts, counts) + np.arange(int(counts.sum()))
    found, at_variable = sorted_lookup(variables, row_variables[candidates])
    flat = np.repeat(np.arange(len(counts)), counts)[found] * len(variables) + at_variable[found]
    return candidates[found], flat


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


def update_inter_together(stacks: list[InterRobotStack], beliefs: list[Beliefs]) -> list[int]:
    """`inter_robot_messages` of several robots' stacks of one kind built with the same
    parameters (the robots of one process: their Goal diversity rows), as one batched
    computation over all their rows; returns each stack's non-finite count. Each row's
    arithmetic is the same as alone, so each stack gets the numbers its own update would give."""
    busy = [index for index, stack in enumerate(stacks) if len(stack)]
    if not busy:
        return [0] * len(stacks)
    members = [stacks[index] for index in busy]
    own = [(beliefs[index], stack.variable) for index, stack in zip(busy, members)]
    msg_eta, msg_lam, bad = inter_robot_messages(
        members[0].kind,
        np.concatenate([b.eta[variable] for b, variable in own]),
        np.concatenate([b.lam[variable] for b, variable in own]),
        np.concatenate([b.mean[variable] for b, variable in own]),
        np.concatenate([stack.msg_eta for stack in members]),
        np.concatenate([stack.msg_lam for stack in members]),
        np.concatenate([stack.remote_eta for stack in members]),
        np.concatenate([stack.remote_lam for stack in members]),
        np.concatenate([stack.remote_mean for stack in members]),
    )
    counts = [0] * len(stacks)
    ends = np.cumsum([len(stack) for stack in members])
    for index, stack, low, high in zip(busy, members, [0, *ends[:-1].tolist()], ends.tolist()):
        stack.msg_eta, stack.msg_lam = msg_eta[low:high], msg_lam[low:high]
        counts[index] = int(bad[low:high].sum())
    return counts


def inter_robot_messages(
    kind: FactorKind,
    own_eta: np.ndarray,
    own_lam: np.ndarray,
    own_mean: np.ndarray,
    msg_eta: np.ndarray,
    msg_lam: np.ndarray,
    remote_eta: np.ndarray,
    remote_lam: np.ndarray,
    remote_mean: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """New messages to the own variables of rows of inter-robot factors (slot 0 the own
    variable, slot 1 the neighbour's copy), from the own beliefs at the rows' variables, the
    rows' last messages (updated in place) and the neighbours' sides; a row whose factor is
    inactive at the means gets a zero message. Returns (msg_eta, msg_lam, which were not finite
    and are zeroed)."""
    x0 = np.hstack([own_mean, remote_mean])
    rows = kind.active(x0)
    if rows is None:
        rows = np.ones(len(x0), dtype=bool)
    msg_eta[~rows] = 0.0
    msg_lam[~rows] = 0.0
    if rows.any():
        eta_in = np.stack([own_eta[rows] - msg_eta[rows], remote_eta[rows]], axis=1)
        lam_in = np.stack([own_lam[rows] - msg_lam[rows], remote_lam[rows]], axis=1)
        eta_f, lam_f = kind.potential(x0[rows])
        out_eta, out_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
        msg_eta[rows], msg_lam[rows] = out_eta[:, 0], out_lam[:, 0]
    return msg_eta, msg_lam, zero_non_finite_rows(msg_eta, msg_lam)
