"""The rows of factors and the sums they make.

A variable's belief is its prior plus every incoming factor message. The factors
that the robots of a process share with neighbours are rows of one table per kind
(`RowTable`), ordered by owner robot, then neighbour, then variable (`row_key`); a row holds
the owner's half of its factor, and the neighbour's side of it is the variable-to-factor
message that neighbour last sent (`InterRobotRows`).
"""

from __future__ import annotations

import numpy as np

from .factors import FactorKind
from .kernels import compiled


def scatter_messages(
    eta: np.ndarray, lam: np.ndarray, variables: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray
) -> None:
    """Add messages into per-variable sums in place (several rows may hit one variable)."""
    if variables.size:
        kernels = compiled()
        kernels.scatter_add(eta, variables, msg_eta)
        kernels.scatter_add(lam, variables, msg_lam)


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


class InterRobotRows(RowTable):
    """The factors of one kind that the robots of a process share with neighbours, one row per
    (owner, neighbour, variable) (`RowTable`). Slot 0 of a factor is the owner's variable, slot 1
    the neighbour's copy of it. A row holds the owner's half: its last message to the owner's
    variable (`msg_*`) and the neighbour's last variable-to-factor message and mean
    (`remote_*`). The owners' beliefs are arrays (robots, variables, d) beside the table."""

    def __init__(self, kind: FactorKind):
        self.kind = kind
        d = kind.dim
        self.FIELDS = {
            "key": ((), np.int64), "owner": ((), np.int64), "neighbour": ((), np.int64), "variable": ((), np.int64),
            "msg_eta": ((d,), np.float64), "msg_lam": ((d, d), np.float64),
            "remote_eta": ((d,), np.float64), "remote_lam": ((d, d), np.float64), "remote_mean": ((d,), np.float64),
        }
        super().__init__()

    def run(self, owner: int, neighbour: int) -> slice:
        """The rows of `owner` with `neighbour`."""
        return slice(*np.searchsorted(self.key, [pair_key(owner, neighbour), pair_key(owner, neighbour + 1)]).tolist())

    def of(self, robots: np.ndarray, n_robots: int) -> np.ndarray:
        """Which rows belong to the robots `robots` of the `n_robots` of the process."""
        member = np.zeros(n_robots, dtype=bool)
        member[robots] = True
        return member[self.owner]

    def replace(self, kept: np.ndarray, key: np.ndarray, eta: np.ndarray, lam: np.ndarray, mean: np.ndarray) -> None:
        """The rows marked `kept` stay as they are; the rows `key` (distinct, none of them kept)
        come with their remote sides, each keeping its last message to the owner's variable if
        it was held, a zero message if new: one compiled merge (`compiled.replace_rows`)."""
        n, d = int(np.count_nonzero(kept)) + len(key), self.kind.dim
        merged_key = np.empty(n, dtype=np.int64)
        msg_eta, msg_lam = np.empty((n, d)), np.empty((n, d, d))
        remote_eta, remote_lam, remote_mean = np.empty((n, d)), np.empty((n, d, d)), np.empty((n, d))
        compiled().replace_rows(
            kept, self.key, self.msg_eta, self.msg_lam, self.remote_eta, self.remote_lam, self.remote_mean, key,
            np.argsort(key, kind="stable"), eta, lam, mean, merged_key, msg_eta, msg_lam, remote_eta, remote_lam, remote_mean,
        )
        self.key, self.msg_eta, self.msg_lam = merged_key, msg_eta, msg_lam
        self.remote_eta, self.remote_lam, self.remote_mean = remote_eta, remote_lam, remote_mean
        self.owner, self.neighbour, self.variable = split_key(merged_key)

    def update(self, rows: slice | np.ndarray, mean: np.ndarray) -> np.ndarray:
        """New messages of the rows `rows` to their owners' variables, linearised at the owners'
        means `mean` (robots, variables, d) and the neighbours' (`compiled.messages_to_owner`:
        a message to the owner's variable reads only the neighbour's side of the factor; a row
        whose potential is zero there, an inactive factor, gets a zero message); returns each
        robot's count of messages that were not finite and are zeroed."""
        owner = self.owner[rows]
        if not len(owner):
            return np.zeros(len(mean), dtype=np.int64)
        d = self.kind.dim
        eta_f, lam_f = self.kind.potential(np.hstack([mean[owner, self.variable[rows]], self.remote_mean[rows]]))
        msg_eta, msg_lam, bad = np.empty((len(owner), d)), np.empty((len(owner), d, d)), np.empty(len(owner), dtype=bool)
        compiled().messages_to_owner(eta_f, lam_f, self.remote_eta[rows], self.remote_lam[rows], msg_eta, msg_lam, bad)
        self.msg_eta[rows], self.msg_lam[rows] = msg_eta, msg_lam
        return np.bincount(owner[bad], minlength=len(mean))

    def add_to(self, rows: slice | np.ndarray, eta: np.ndarray, lam: np.ndarray) -> None:
        """Add the last messages of the rows `rows` into their owners' sums `eta`, `lam`
        (robots, variables, ...), in place, row after row. The sums are written through flat
        views of them, so they must be C-contiguous: a copy would take the messages instead."""
        if not (eta.flags.c_contiguous and lam.flags.c_contiguous):
            raise ValueError("add_to sums into C-contiguous arrays only (a flat view of any other is a copy)")
        n_variables = eta.shape[1]
        flat = self.owner[rows] * n_variables + self.variable[rows]
        scatter_messages(eta.reshape(-1, *eta.shape[2:]), lam.reshape(-1, *lam.shape[2:]), flat, self.msg_eta[rows], self.msg_lam[rows])

    def to_recipients(
        self, owner: np.ndarray, recipient: np.ndarray, eta: np.ndarray, lam: np.ndarray, first: int,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The variable-to-factor messages of each (owner, recipient) pair, pair after pair:
        every variable from `first` on of the owner's beliefs `eta` (robots, variables, d), `lam`,
        less what the owner's row with that recipient last sent it (the whole belief where there
        is no row); (pairs * n, d) and (pairs * n, d, d). One compiled pass (`pair_messages`)."""
        d = self.kind.dim
        n = eta.shape[1] - first
        out_eta = np.empty((len(owner) * n, d))
        out_lam = np.empty((len(owner) * n, d, d))
        compiled().pair_messages(
            owner, row_key(owner, recipient, 0), eta, lam, self.key, self.msg_eta, self.msg_lam, first, out_eta, out_lam,
        )
        return out_eta, out_lam


def sorted_lookup(sorted_keys: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each query stands in sorted_keys: (found mask, index, valid where found)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(queries), dtype=bool), np.zeros(len(queries), dtype=np.int64)
    position = np.minimum(np.searchsorted(sorted_keys, queries), len(sorted_keys) - 1)
    return sorted_keys[position] == queries, position
