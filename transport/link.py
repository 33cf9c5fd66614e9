"""Robots' ends of the radio.

A process hosts one `Mailroom`: one subscription for every robot message of the run that other
processes publish, each payload decoded and checked once, then kept by round for the robots
hosted there, with the messages of those robots themselves, kept as they are published (a host
never waits for its own messages to come back through the transport). The robots of a process
publish their messages together (`publish_together`), and a robot's `RobotLink` takes those of
the previous round that reach it.
Messages published in round g are handed out in round g + 1 whatever order the transport
delivered them in, so a lockstep run depends only on its scenario and seed.
"""

from __future__ import annotations

import asyncio
import time
from collections import defaultdict
from dataclasses import dataclass, field, replace
from typing import Callable, NamedTuple

import numpy as np

from .base import Transport
from .codec import CodecError, LayerMessage, LayerShape, check, decode, encode, encoded_size
from .keys import parse_robot_key, robot_key, robot_messages
from .radio import Radio


# How many rounds ahead of the host's clock (`Mailroom.at_round`) a message may be and still be
# kept: hosts wait for each other round by round, so a real sender is a round or so ahead at
# most; anything further is refused, so no sender can grow a process's memory (5 s at 50
# rounds/s).
MAX_ROUNDS_AHEAD = 250


class SendersReached(NamedTuple):
    """What `Mailroom.wait_for_senders` found: the newest round of the furthest behind of the
    senders still talking (None: none is), and whether it had to wait for any."""

    slowest: int | None
    waited: bool


class Mailroom:
    """Decodes, checks and keeps the layer messages of a run for the robots of one process."""

    def __init__(
        self,
        transport: Transport,
        run: str,
        shapes: dict[str, LayerShape],
        n_robots: int,
        hold: Callable[[LayerMessage], float] | None = None,
    ):
        """`hold(message)`: wall seconds to keep an arrived message back before robots see it
        (the real-time clock's injected latency); None: none."""
        self.transport = transport
        self.hold = hold
        self.run = run
        self.shapes = shapes
        self.n_robots = n_robots
        self.messages_rejected = 0
        self._by_round: dict[int, dict[tuple[int, str], LayerMessage]] = defaultdict(dict)
        self._taken: dict[int, int] = {}
        self._sorted: dict[int, tuple[list[LayerMessage], np.ndarray]] = {}
        self._newest: dict[tuple[int, str], LayerMessage] = {}
        # When (time.monotonic) each sender was last heard.
        self._heard_at: dict[int, float] = {}
        self._stored = 0
        self._newest_view: tuple[tuple[int, int, int], tuple[list[LayerMessage], np.ndarray]] | None = None
        self._clock_round = 0
        self.changed = asyncio.Event()
        self._subscription = transport.subscribe(robot_messages(run), self._on_sample, remote_only=True)

    def publish(self, keys: list[str], messages: list[LayerMessage]) -> list[int]:
        """Check messages of robots hosted here (one on each of `keys`), and keep them for the
        robots hosted here as they are: the same messages, checked as `decode` checks what
        arrives, without decoding them and without waiting for them to come back. Encode and
        publish each unless this process hosts every robot of the run and no other process is
        known to listen on its key (an observer): then nobody needs the bytes. Returns each
        payload's size, sent or not, so the bytes counted do not depend on how the robots are
        split over processes.

        Whether robots elsewhere need a message is decided by which robots are hosted here,
        never by what the transport knows of subscribers: a subscription of another process
        can reach this one after its first messages should have gone out.

        A message that fails the check raises CodecError, naming the robot and the layer, and
        none of them goes anywhere: every host would wait for it for ever, so the robot's bug
        ends the run."""
        for message in messages:
            try:
                check(message, self.shapes)
            except CodecError as error:
                raise CodecError(f"robot {message.sender} published an invalid {message.layer} message: {error}") from None
        elsewhere = not self._hosts_every_robot()
        sizes = []
        for key, message in zip(keys, messages):
            if elsewhere or self.transport.heard_elsewhere(key):
                payload = encode(message)
                self.transport.publish(key, payload)
                sizes.append(len(payload))
            else:
                sizes.append(encoded_size(message))
            self._keep(message)
        return sizes

    def _hosts_every_robot(self) -> bool:
        """Whether every robot of the run is registered here (a lost robot counts as elsewhere)."""
        return len(self._taken) == self.n_robots

    def _on_sample(self, key: str, payload: bytes) -> None:
        """Keep a message another process published on `key` if it is a valid message of this
        run; count it rejected otherwise."""
        parsed = parse_robot_key(key)
        if parsed is None:
            self.messages_rejected += 1
            return
        try:
            message = decode(payload, self.shapes)
        except CodecError:
            self.messages_rejected += 1
            return
        if parsed != (self.run, message.sender, message.layer) or message.sender >= self.n_robots:
            self.messages_rejected += 1
            return
        if message.round > self._clock_round + MAX_ROUNDS_AHEAD:
            self.messages_rejected += 1
            return
        self._keep(message)

    def _keep(self, message: LayerMessage) -> None:
        """Store a valid message for the robots hosted here, after the injected hold if any."""
        delay = self.hold(message) if self.hold is not None else 0.0
        if delay > 0.0:
            asyncio.get_running_loop().call_later(delay, self._store, message)
        else:
            self._store(message)

    def _store(self, message: LayerMessage) -> None:
        slot = self._by_round[message.round]
        self._sorted.pop(message.round, None)
        if (message.sender, message.layer) in slot:
            self.messages_rejected += 1
            return
        slot[(message.sender, message.layer)] = message
        self._stored += 1
        newest = self._newest.get((message.sender, message.layer))
        if newest is None or newest.round < message.round:
            self._newest[(message.sender, message.layer)] = message
        self._heard_at[message.sender] = time.monotonic()
        self.changed.set()

    async def wait_complete(
        self, round_index: int, expected: Callable[[int], set], stopped: Callable[[], bool]
    ) -> bool:
        """Wait until every (sender, layer) that `expected(round_index)` names has arrived for
        that round; False if `stopped()` turns true first. Whoever changes what either callable
        answers sets `changed` to have it looked at again."""
        while True:
            if stopped():
                return False
            if expected(round_index) <= self._by_round.get(round_index, {}).keys():
                return True
            self.changed.clear()
            await self.changed.wait()

    async def wait_for_senders(
        self, senders: set[int], round_index: int, silent_s: float, stopped: Callable[[], bool]
    ) -> SendersReached:
        """The real-time clock's bound on how far ahead a host runs: wait until each of
        `senders` has a message of round `round_index` or later here, or has been silent for
        `silent_s` wall seconds (down, gone or cut off: nothing to wait for), or `stopped()`
        turns true. Whoever changes what `stopped` answers sets `changed`."""
        waited = False
        while True:
            now = time.monotonic()
            talking = [
                (self._newest_round(sender), left)
                for sender in senders
                if (left := self._heard_at.get(sender, -silent_s) + silent_s - now) > 0
            ]
            waits = [left for newest, left in talking if newest < round_index]
            if not waits or stopped():
                return SendersReached(min((newest for newest, _ in talking), default=None), waited)
            waited = True
            self.changed.clear()
            try:
                await asyncio.wait_for(self.changed.wait(), min(waits))
            except TimeoutError:
                pass

    def _newest_round(self, sender: int) -> int:
        """The newest round of any layer's message of `sender` stored here."""
        return max(message.round for layer in self.shapes if (message := self._newest.get((sender, layer))) is not None)

    def at_round(self, round_index: int) -> None:
        """One of the host's robots is at `round_index` (whether or not it is running): the
        host's clock is at the furthest of them."""
        self._clock_round = max(self._clock_round, round_index)

    def register(self, robot_id: int) -> None:
        self._taken[robot_id] = -1

    def unregister(self, robot_id: int) -> None:
        self._taken.pop(robot_id, None)

    def round(self, robot_id: int, round_index: int) -> tuple[list[LayerMessage], np.ndarray]:
        """Every message of a round in (sender, layer) order and the senders' positions (n, 2);
        rounds that every robot hosted here has moved past are forgotten."""
        return self.round_for([robot_id], round_index)

    def round_for(self, robot_ids: list[int], round_index: int) -> tuple[list[LayerMessage], np.ndarray]:
        """`round` for several robots hosted here at once."""
        self._forget_before(robot_ids, round_index)
        return self._sorted_round(round_index)

    def _sorted_round(self, round_index: int) -> tuple[list[LayerMessage], np.ndarray]:
        if round_index not in self._sorted:
            slot = self._by_round.get(round_index, {})
            messages = [slot[key] for key in sorted(slot)]
            positions = np.array([m.position for m in messages]).reshape(-1, 2)
            self._sorted[round_index] = (messages, positions)
        return self._sorted[round_index]

    def rounds(self, robot_id: int, first: int, last: int) -> list[tuple[int, list[LayerMessage]]]:
        """(round, messages) of rounds `last` down to `first`, for delayed lockstep messages."""
        self._forget_before([robot_id], first)
        return [(r, self._sorted_round(r)[0]) for r in range(last, max(first, 0) - 1, -1)]

    def newest(self, robot_id: int, round_index: int, oldest: int) -> tuple[list[LayerMessage], np.ndarray]:
        """The real-time clock's view: each sender's message of each layer of the newest round
        from `oldest` to `round_index` (of `round_index` itself from a sender already past
        it), as `round` gives them; robots that ask for the same rounds with no message stored
        in between (those woken together) share one view."""
        self._forget_before([robot_id], oldest)
        key = (round_index, oldest, self._stored)
        if self._newest_view is None or self._newest_view[0] != key:
            chosen = []
            for sender_layer, message in sorted(self._newest.items()):
                if message.round > round_index:
                    message = next(
                        (m for r in range(round_index, oldest - 1, -1) if (m := self._by_round.get(r, {}).get(sender_layer)) is not None),
                        None,
                    )
                if message is not None and message.round >= oldest:
                    chosen.append(message)
            self._newest_view = (key, (chosen, np.array([m.position for m in chosen]).reshape(-1, 2)))
        return self._newest_view[1]

    def _forget_before(self, robot_ids: list[int], round_index: int) -> None:
        """Drop rounds that every robot hosted here has moved past."""
        self._taken.update(dict.fromkeys(robot_ids, round_index))
        oldest = min(self._taken.values())
        for stale in [r for r in self._by_round if r < oldest]:
            del self._by_round[stale]
            self._sorted.pop(stale, None)

    def close(self) -> None:
        self._subscription.undeclare()


@dataclass
class LinkCounters:
    """A robot's traffic. Messages: one per layer and round it publishes (`messages_sent`), or
    did not, failing under alpha (`messages_withheld`). Deliveries: one per message of another
    robot within range, handed to this robot (`deliveries`) or lost to injected loss or a
    partition (`deliveries_dropped`)."""

    messages_sent: int = 0
    bytes_sent: int = 0
    bytes_sent_by_layer: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    deliveries: int = 0
    deliveries_dropped: int = 0
    messages_withheld: int = 0


class RobotLink:
    """One robot's publish side and its view of the mailroom through the radio model."""

    def __init__(self, mailroom: Mailroom, robot_id: int, radio: Radio):
        self.mailroom = mailroom
        self.robot_id = robot_id
        self.radio = radio
        self.counters = LinkCounters()
        self._held: dict[tuple[int, str], LayerMessage] = {}
        self._last_take = -1
        self._keys: dict[str, str] = {}
        mailroom.register(robot_id)

    def key(self, layer: str) -> str:
        """The key expression of this robot's messages of `layer`."""
        key = self._keys.get(layer)
        if key is None:
            key = self._keys[layer] = robot_key(self.mailroom.run, self.robot_id, layer)
        return key

    def take(self, round_index: int, position: np.ndarray, oldest: int | None = None) -> list[LayerMessage]:
        """The messages of `round_index` from other robots within radio range of `position`; with
        `oldest`, each sender's of the newest round of `oldest`..`round_index` (real-time
        clock, `Mailroom.newest`)."""
        faults = self.radio.faults
        if oldest is not None:
            messages, positions = self.mailroom.newest(self.robot_id, round_index, oldest - faults.held_rounds)
        elif not self.takes_whole_rounds:
            messages, positions = self._arrived(round_index)
        else:
            messages, positions = self.mailroom.round(self.robot_id, round_index)
        return self._deliver(messages, self.radio.reach(positions, position[None])[0].tolist())

    def _deliver(self, messages: list[LayerMessage], near: list[int]) -> list[LayerMessage]:
        """The messages at the indices `near` (those in range) that another robot sent and the
        injected faults let through, counted. Only the messages in range are looked at, so a
        take costs what its neighbours bring, not what the whole swarm sent."""
        faults = self.radio.faults
        heard = [m for i in near if (m := messages[i]).sender != self.robot_id]
        if heard and faults.loses_messages:
            passing = self.radio.passes([m.sender for m in heard], self.robot_id, [m.layer for m in heard], [m.round for m in heard])
            delivered = [m for m, ok in zip(heard, passing.tolist()) if ok]
        else:
            delivered = heard
        self.counters.deliveries_dropped += len(heard) - len(delivered)
        self.counters.deliveries += len(delivered)
        return delivered

    @property
    def takes_whole_rounds(self) -> bool:
        """Whether a lockstep take is exactly the round's messages in range (no injected delay),
        which `take_together` can find for several links at once."""
        faults = self.radio.faults
        return not (faults.latency_rounds or faults.jitter_rounds)

    def _arrived(self, round_index: int) -> tuple[list[LayerMessage], np.ndarray]:
        """Lockstep with injected delays: each sender's newest message of each layer that has
        arrived by the end of `round_index` (sent in round g, it arrives after g + delay), as
        long as it is at most `held_rounds` old, so a layer updated every second still gets the
        messages of its previous update."""
        f = self.radio.faults
        newest_sent = round_index - f.latency_rounds
        for sent, messages in self.mailroom.rounds(self.robot_id, newest_sent - f.jitter_rounds, newest_sent):
            for m in messages:
                key = (m.sender, m.layer)
                held = self._held.get(key)
                if held is not None and held.round >= sent:
                    continue
                arrival = sent + self.radio.delay_rounds(m.sender, self.robot_id, m.layer, sent)
                if self._last_take < arrival <= round_index:
                    self._held[key] = m
        self._last_take = round_index
        oldest = round_index - f.held_rounds
        messages = [m for key, m in sorted(self._held.items()) if m.round >= oldest]
        return messages, np.array([m.position for m in messages]).reshape(-1, 2)

    def close(self) -> None:
        self.mailroom.unregister(self.robot_id)


def _lied(message: LayerMessage, lie: tuple[str, int, float, float]) -> LayerMessage:
    """`message` claiming `value` at `precision` in component `component` of every variable it
    carries, if it is of the lie's layer (diagonal precisions, as the Information layer's)."""
    layer, component, value, precision = lie
    if message.layer != layer:
        return message
    eta, lam = message.eta.copy(), message.lam.copy()
    eta[:, component] = precision * value
    lam[:, component] = precision
    return replace(message, eta=eta, lam=lam)


def take_together(links: list[RobotLink], round_index: int, positions: np.ndarray) -> list[list[LayerMessage]]:
    """`take(round_index, position)` of the links of one process (one mailroom, one radio), the
    robots at `positions` (n, 2), with one range test for all of them; each gets what its own
    take would give. With injected delays (`takes_whole_rounds` false) each takes on its own."""
    first = links[0]
    if not first.takes_whole_rounds:
        return [link.take(round_index, position) for link, position in zip(links, positions)]
    messages, senders = first.mailroom.round_for([link.robot_id for link in links], round_index)
    return [link._deliver(messages, near.tolist()) for link, near in zip(links, first.radio.reach(senders, positions))]


def publish_together(links: list[RobotLink], messages: list[LayerMessage]) -> None:
    """Each link's robot publishes its message (links of one process, one mailroom), all
    checked before any goes out (`Mailroom.publish`), each counted on its own link. A lying
    robot's message says what its lie says (`Faults.lying`)."""
    if not links:
        return
    faults = links[0].radio.faults
    if faults.lying:
        messages = [_lied(message, faults.lie) if message.sender in faults.lying else message for message in messages]
    sizes = links[0].mailroom.publish([link.key(message.layer) for link, message in zip(links, messages)], messages)
    for link, message, size in zip(links, messages, sizes):
        counters = link.counters
        counters.messages_sent += 1
        counters.bytes_sent += size
        counters.bytes_sent_by_layer[message.layer] += size
