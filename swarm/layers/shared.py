"""What the layers share: a layer's outgoing message, the messages robots took in a round laid
out as arrays, and grouping robots' layers by the process-wide arrays that hold
them, to compute each group at once."""

from __future__ import annotations

from typing import Callable

import numpy as np

from transport.codec import LayerMessage

from ..gbp.graph import row_key

# A layer's message as its robot hands it to the link: (variables, means, carried, eta, lam).
Outgoing = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def to_every_recipient(variables: np.ndarray, mean: np.ndarray, eta: np.ndarray, lam: np.ndarray) -> Outgoing:
    """The outgoing form (variables, mean, carried, eta, lam) of a layer that sends every
    recipient the same n variables (at least one), from its messages recipient after recipient,
    (r * n, d) and (r * n, d, d)."""
    n = len(variables)
    return variables, mean, np.ones((len(eta) // n, n), dtype=bool), eta, lam


class RoundMessages:
    """The messages of one layer that the members of a batch (ids `robot_ids`) took in a round,
    `messages[place]` those of the member at `place`, as arrays: a pair per (member, message
    taken), and each message once, so that the rows the messages bring come out of all of them
    in a few numpy calls instead of a call per pair."""

    def __init__(self, robot_ids: list[int], messages: list[list[LayerMessage]]):
        index: dict[int, int] = {}
        self.distinct: list[LayerMessage] = []
        places, taken = [], []
        for place, taken_by in enumerate(messages):
            for m in taken_by:
                number = index.setdefault(id(m), len(self.distinct))
                if number == len(self.distinct):
                    self.distinct.append(m)
                places.append(place)
                taken.append(number)
        n_members, n_messages = len(robot_ids), len(self.distinct)
        self.places = np.array(places, dtype=np.int64)
        self.message = np.array(taken, dtype=np.int64)
        self.sender_of = np.array([m.sender for m in self.distinct], dtype=np.int64)
        self.sender = self.sender_of[self.message]
        recipients = [m.recipients for m in self.distinct]
        addressee = np.concatenate(recipients) if recipients else np.zeros(0, dtype=np.int64)
        self.place_of = np.full(1 + max(max(robot_ids), int(addressee.max(initial=-1))), -1, dtype=np.int64)
        self.place_of[robot_ids] = np.arange(n_members)
        self.took = np.zeros((n_members, n_messages), dtype=bool)
        self.took[self.places, self.message] = True
        to_member = self.place_of[addressee]
        addressed_message = np.repeat(np.arange(n_messages), [len(r) for r in recipients])
        addressed = np.zeros((n_members, n_messages), dtype=bool)
        addressed[to_member[to_member >= 0], addressed_message[to_member >= 0]] = True
        self.addressed = addressed[self.places, self.message]

    @property
    def position(self) -> np.ndarray:
        """Where the sender of each pair's message was (pairs, 2)."""
        return np.array([m.position for m in self.distinct]).reshape(-1, 2)[self.message]

    def rows(self, robots: np.ndarray, taking: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The rows of a table of inter-robot factors (`InterRobotRows`) that the messages bring
        the members `taking` (robots `robots` of the process): a row per variable each message
        carries to a member that took it. Returns their keys and remote sides (eta, lam, mean);
        a message without means brings zero means."""
        entries = [m.row_entries for m in self.distinct]
        if not sum(len(recipient) for recipient, _ in entries):
            return np.zeros(0, dtype=np.int64), np.zeros((0, d)), np.zeros((0, d, d)), np.zeros((0, d))
        recipient = np.concatenate([recipient for recipient, _ in entries])
        row_message = np.repeat(np.arange(len(entries)), [len(recipient) for recipient, _ in entries])
        row_place = self.place_of[recipient]
        delivered = np.flatnonzero(row_place >= 0)
        delivered = delivered[self.took[row_place[delivered], row_message[delivered]] & taking[row_place[delivered]]]
        variable = np.concatenate([m.variables[place] for m, (_, place) in zip(self.distinct, entries)])
        mean = np.concatenate([
            m.mean[place] if m.mean.shape[0] else np.zeros((len(place), d)) for m, (_, place) in zip(self.distinct, entries)
        ])
        key = row_key(robots[row_place[delivered]], self.sender_of[row_message[delivered]], variable[delivered])
        eta = np.concatenate([m.eta for m in self.distinct])[delivered]
        lam = np.concatenate([m.lam for m in self.distinct])[delivered]
        return key, eta, lam, mean[delivered]


def by_process(layers: list) -> list[tuple[object, list[int]]]:
    """The layers grouped by the process-wide arrays that hold them (each layer's `layers`):
    for each, those arrays and the places of its layers in the list, in order."""
    groups: dict[int, tuple[object, list[int]]] = {}
    for index, layer in enumerate(layers):
        groups.setdefault(id(layer.layers), (layer.layers, []))[1].append(index)
    return list(groups.values())


def per_process(layers: list, compute: Callable[[object, list[int]], list]) -> list:
    """`compute(arrays, places)` for each process-wide arrays that hold some of `layers`
    (`by_process`), which returns a result for each of its layers; the results in the layers'
    order."""
    results = [None] * len(layers)
    for batch, indices in by_process(layers):
        for index, result in zip(indices, compute(batch, indices)):
            results[index] = result
    return results
