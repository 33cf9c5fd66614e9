"""The seam between the wire and the layers: the messages the robots of a process took in a
round (`LayerMessage`s, as the links deliver them) laid out as arrays for the layers' `receive`.
The engine builds them; no layer reads a wire message itself."""

from __future__ import annotations

import numpy as np

from transport.codec import LayerMessage

from .gbp.graph import row_key, sorted_lookup
from .gbp.kernels import compiled


class RoundMessages:
    """The messages of one layer that the members of a batch (ids `robot_ids`) took in a round,
    `messages[place]` those of the member at `place`, as arrays, so that the rows the messages
    bring come out of all of them in a fixed number of numpy calls, not calls per message or
    per pair. Each message is one of `distinct` (in the order first taken; its sender in
    `sender_of`); each (member, message taken) pair has its member's place (`places`), its
    message (`message`), the sender (`sender`) and whether the message addresses the member
    (`addressed`)."""

    def __init__(self, robot_ids: list[int], messages: list[list[LayerMessage]], rounds_per_step: int = 0, expected_round: int = 0):
        """`rounds_per_step` and `expected_round` (the round whose messages a lockstep take
        brings): each distinct message's age in steps beyond that round's (`steps_old`; more
        than 0 when late, less when its sender is ahead), none without them."""
        n_members = len(robot_ids)
        self.places = np.repeat(np.arange(n_members), [len(by_member) for by_member in messages])
        number: dict[int, int] = {}
        self.distinct: list[LayerMessage] = []
        message, sent_round = [], []
        for by_member in messages:
            for m in by_member:
                index = number.get(id(m))
                if index is None:
                    index = number[id(m)] = len(self.distinct)
                    self.distinct.append(m)
                    sent_round.append(m.round)
                message.append(index)
        self.message = np.array(message, dtype=np.int64)
        n_messages = len(self.distinct)
        self.sender_of = np.array([m.sender for m in self.distinct], dtype=np.int64)
        self.steps_old = np.zeros(n_messages, dtype=np.int64)
        if rounds_per_step:
            self.steps_old = expected_round // rounds_per_step - np.array(sent_round, dtype=np.int64) // rounds_per_step
        self.sender = self.sender_of[self.message]
        recipients = [m.recipients for m in self.distinct]
        self._addressee = np.concatenate(recipients) if recipients else np.zeros(0, dtype=np.int64)
        # A member's place by id (-1 for any other robot).
        place_of = np.full(1 + max(max(robot_ids), int(self._addressee.max(initial=-1))), -1, dtype=np.int64)
        place_of[robot_ids] = np.arange(n_members)
        self._robot_ids = np.asarray(robot_ids, dtype=np.int64)
        self._recipient_start = np.cumsum([0, *(len(to) for to in recipients)])
        # Each (member, message) pair once, in the order taken.
        taken = np.sort(np.unique(self.places * n_messages + self.message, return_index=True)[1])
        self._taken_places, self._taken_message = self.places[taken], self.message[taken]
        self._addressed_message = np.repeat(np.arange(n_messages), [len(to) for to in recipients])
        to_member = place_of[self._addressee]
        mine = to_member >= 0
        addressed = np.unique(to_member[mine] * n_messages + self._addressed_message[mine])
        self.addressed = sorted_lookup(addressed, self.places * n_messages + self.message)[0]

    def unaddressed(self, robots: np.ndarray, heard: list[np.ndarray]) -> np.ndarray:
        """The `pair_key`s (sorted) of each member (robots `robots` of the process) with each
        neighbour it heard this round (`heard`, sorted ids each, on any layer) that sent it no
        message of this layer addressed to it: the rows a member holds with such a neighbour
        stay as they are, as its message went to others or it said nothing of this layer."""
        heard_pairs = row_key(np.repeat(robots, [len(ids) for ids in heard]), np.concatenate(heard), 0)
        addressed = self.addressed
        return np.setdiff1d(heard_pairs, row_key(robots[self.places[addressed]], self.sender[addressed], 0))

    @property
    def position(self) -> np.ndarray:
        """Where the sender of each pair's message was (pairs, 2)."""
        return np.array([m.position for m in self.distinct]).reshape(-1, 2)[self.message]

    def rows(
        self, robots: np.ndarray, taking: np.ndarray, d: int, diagonal: bool = False,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The rows of a table of factors shared with neighbours that the messages bring the
        members `taking` (robots `robots` of the process): a row per variable each message
        carries to a member that took it. Returns their keys (`row_key`), their remote sides
        (eta, lam; `diagonal` precisions (rows, d), else (rows, d, d)), and where each row's
        variable stands among the messages' variables one after the other.

        Every message's `carried` (recipients, variables) flattened one after the other is an
        entry per (message, recipient, variable); its true entries, in order, are the rows of
        the messages' `eta` and `lam` one after the other. The rows come member after member,
        each member's in the order it took its messages (`compiled.delivered_rows`)."""
        distinct = self.distinct
        if not len(self._addressee):
            return np.zeros(0, dtype=np.int64), np.zeros((0, d)), np.zeros((0, d) if diagonal else (0, d, d)), np.zeros(0, dtype=np.int64)
        variable_start = np.cumsum([0, *(len(m.variables) for m in distinct)])
        carried_start = np.cumsum([0, *(m.carried.size for m in distinct)])
        key, entry, at_variable = compiled().delivered_rows(
            self._taken_places, self._taken_message, self._robot_ids, np.asarray(robots, dtype=np.int64), taking, self.sender_of,
            self._recipient_start, self._addressee, variable_start, carried_start, np.concatenate([m.variables for m in distinct]),
            np.concatenate([m.carried.reshape(-1) for m in distinct]),
        )
        eta, lam = np.concatenate([m.eta for m in distinct]), np.concatenate([m.lam for m in distinct])
        return key, eta[entry], lam[entry], at_variable

    def remote_sides(self, robots: np.ndarray, taking: np.ndarray, d: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`rows` of a table of inter-robot factors (`InterRobotRows.replace`): their keys and
        remote sides, eta, lam (rows, d, d) and mean (zero from a message without means)."""
        key, eta, lam, at_variable = self.rows(robots, taking, d)
        if not len(at_variable):
            return key, eta, lam, np.zeros((0, d))
        mean = np.concatenate([m.mean if m.mean.shape[0] else np.zeros((len(m.variables), d)) for m in self.distinct])
        return key, eta, lam, mean[at_variable]
