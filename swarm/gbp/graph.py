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
from .kernels import factor_to_variable, means, zero_non_finite


@dataclass
class Beliefs:
    """Beliefs of n variables of dimension d in information form, with their means."""

    eta: np.ndarray
    lam: np.ndarray
    mean: np.ndarray

    @classmethod
    def of(cls, eta: np.ndarray, lam: np.ndarray) -> "Beliefs":
        return cls(eta, lam, means(eta, lam))


def scatter_messages(
    eta: np.ndarray, lam: np.ndarray, variables: np.ndarray, msg_eta: np.ndarray, msg_lam: np.ndarray
) -> None:
    """Add messages into per-variable sums in place (several rows may hit one variable)."""
    if variables.size:
        np.add.at(eta, variables, msg_eta)
        np.add.at(lam, variables, msg_lam)


class FactorStack:
    """Factors of one kind between this robot's own variables."""

    def __init__(self, kind: FactorKind, variables: np.ndarray):
        self.kind = kind
        self.variables = np.asarray(variables, dtype=np.int64).reshape(-1, kind.arity)
        n, k, d = self.variables.shape[0], kind.arity, kind.dim
        self.msg_eta = np.zeros((n, k, d))
        self.msg_lam = np.zeros((n, k, d, d))

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        scatter_messages(eta, lam, self.variables, self.msg_eta, self.msg_lam)

    def update(self, beliefs: Beliefs) -> int:
        """New factor-to-variable messages from the current beliefs; returns non-finite count."""
        n, k = self.variables.shape
        d = self.kind.dim
        eta_in = beliefs.eta[self.variables] - self.msg_eta
        lam_in = beliefs.lam[self.variables] - self.msg_lam
        x0 = beliefs.mean[self.variables].reshape(n, k * d)
        eta_f, lam_f = self.kind.potential(x0)
        self.msg_eta, self.msg_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in)
        return zero_non_finite(self.msg_eta, self.msg_lam)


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

    def __len__(self) -> int:
        return self.neighbour.shape[0]

    def neighbours(self) -> np.ndarray:
        return np.unique(self.neighbour)

    def receive(
        self,
        neighbour: np.ndarray,
        variable: np.ndarray,
        remote_eta: np.ndarray,
        remote_lam: np.ndarray,
        remote_mean: np.ndarray,
        keep: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Replace the rows of the neighbours that sent messages, and drop unknown neighbours.

        The new rows (neighbour, variable) bring the neighbours' latest variable-to-factor
        messages; rows of neighbours in `keep` that sent nothing keep their old remote side;
        rows of any other neighbour are deleted. A surviving row keeps its last message to the
        own variable. Returns the deleted rows' (variable, msg_eta, msg_lam), so a layer can
        decide what becomes of what they had contributed.
        """
        d = self.kind.dim
        senders = np.unique(neighbour)
        held = np.isin(self.neighbour, keep) & ~np.isin(self.neighbour, senders)
        new_neighbour = np.concatenate([self.neighbour[held], neighbour])
        new_variable = np.concatenate([self.variable[held], variable])
        new_remote_eta = np.concatenate([self.remote_eta[held], remote_eta])
        new_remote_lam = np.concatenate([self.remote_lam[held], remote_lam])
        new_remote_mean = np.concatenate([self.remote_mean[held], remote_mean])
        span = np.int64(max(int(self.variable.max(initial=0)), int(new_variable.max(initial=0))) + 1)
        old_key = self.neighbour * span + self.variable
        new_key = new_neighbour * span + new_variable
        order = np.argsort(new_key, kind="stable")
        new_key = new_key[order]
        found, position = sorted_lookup(old_key, new_key)
        msg_eta = np.zeros((len(new_key), d))
        msg_lam = np.zeros((len(new_key), d, d))
        msg_eta[found] = self.msg_eta[position[found]]
        msg_lam[found] = self.msg_lam[position[found]]
        survived = np.zeros(len(old_key), dtype=bool)
        survived[position[found]] = True
        removed = (self.variable[~survived], self.msg_eta[~survived], self.msg_lam[~survived])
        self.neighbour = new_neighbour[order]
        self.variable = new_variable[order]
        self.remote_eta = new_remote_eta[order]
        self.remote_lam = new_remote_lam[order]
        self.remote_mean = new_remote_mean[order]
        self.msg_eta = msg_eta
        self.msg_lam = msg_lam
        return removed

    def add_to(self, eta: np.ndarray, lam: np.ndarray) -> None:
        scatter_messages(eta, lam, self.variable, self.msg_eta, self.msg_lam)

    def update(self, beliefs: Beliefs) -> int:
        """New messages to the own variables; the neighbour's side is its last message."""
        if len(self) == 0:
            return 0
        eta_in = np.stack([beliefs.eta[self.variable] - self.msg_eta, self.remote_eta], axis=1)
        lam_in = np.stack([beliefs.lam[self.variable] - self.msg_lam, self.remote_lam], axis=1)
        x0 = np.hstack([beliefs.mean[self.variable], self.remote_mean])
        eta_f, lam_f = self.kind.potential(x0)
        out_eta, out_lam = factor_to_variable(eta_f, lam_f, eta_in, lam_in, targets=(0,))
        self.msg_eta, self.msg_lam = out_eta[:, 0], out_lam[:, 0]
        return zero_non_finite(self.msg_eta, self.msg_lam)

    def outgoing(
        self, beliefs: Beliefs, neighbour: int, variables: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Variable-to-factor messages of `variables` towards `neighbour`'s halves.

        Belief minus what this robot's half of the same factor last sent to the variable; a
        variable with no row for that neighbour sends its whole belief. `variables` is sorted.
        """
        eta = beliefs.eta[variables]
        lam = beliefs.lam[variables]
        rows = np.flatnonzero(self.neighbour == neighbour)
        found, position = sorted_lookup(variables, self.variable[rows])
        eta[position[found]] -= self.msg_eta[rows[found]]
        lam[position[found]] -= self.msg_lam[rows[found]]
        return eta, lam


def sorted_lookup(sorted_keys: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where each query stands in sorted_keys: (found mask, index, valid where found)."""
    if len(sorted_keys) == 0:
        return np.zeros(len(queries), dtype=bool), np.zeros(len(queries), dtype=np.int64)
    position = np.minimum(np.searchsorted(sorted_keys, queries), len(sorted_keys) - 1)
    return sorted_keys[position] == queries, position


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
