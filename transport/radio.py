"""The radio model: which messages cross between robots.

It is applied by the receiving link, the same way over every transport. Every draw comes from
(seed, step, robot, ...) rather than from a shared generator's state, so robots in different
processes agree on it without talking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALPHA_STREAM = 1
DROP_STREAM = 3
DELAY_STREAM = 4
LAYER_CODES = {"information": 0, "goal": 1, "planning": 2}


@dataclass(frozen=True)
class Faults:
    """Injected faults where messages cross: per-message loss; a partition of the robots into
    ids below `partition_split` and the rest, from round `partition_start` (inclusive) to
    `partition_end` (exclusive); and delays. A lockstep message waits `latency_rounds` plus a
    uniform 0..`jitter_rounds` more rounds, drawn per message and receiver; a real-time one
    `latency_s` plus a uniform 0..`jitter_s` simulated seconds, drawn per message. With delays, a
    receiver keeps each sender's newest arrived message of each layer for `held_rounds`."""

    drop: float = 0.0
    drop_by_layer: tuple[tuple[str, float], ...] = ()
    partition_split: int = 0
    partition_start: int = 0
    partition_end: int = 0
    latency_rounds: int = 0
    jitter_rounds: int = 0
    latency_s: float = 0.0
    jitter_s: float = 0.0
    held_rounds: int = 0  # with delays: how many rounds old a message may be and still count

    def drop_probability(self, layer: str) -> float:
        per_layer = dict(self.drop_by_layer).get(layer, 0.0)
        return 1.0 - (1.0 - self.drop) * (1.0 - per_layer)


@dataclass(frozen=True)
class Radio:
    """Range r_C, injected faults, and the paper's communication failure: a fraction alpha of
    the robots, drawn afresh every step, exchange no Goal or Information messages. They keep
    sensing: a radio failure does not blind a robot, and the paper's swarm still covers the
    whole field at alpha = 1, each robot on its own."""

    comm_radius_m: float
    alpha: float
    n_robots: int
    seed: int
    faults: Faults = Faults()

    def passes(self, sender: int, receiver: int, layer: str, round_index: int) -> bool:
        """Whether a message in range gets through the injected faults (drawn from the seed,
        the round, both robots and the layer)."""
        f = self.faults
        if f.partition_split and f.partition_start <= round_index < f.partition_end:
            if (sender < f.partition_split) != (receiver < f.partition_split):
                return False
        p = f.drop_probability(layer)
        if p <= 0.0:
            return True
        draw = np.random.default_rng([self.seed, DROP_STREAM, round_index, sender, receiver, LAYER_CODES.get(layer, 9)])
        return bool(draw.random() >= p)

    def delay_rounds(self, sender: int, receiver: int, layer: str, round_index: int) -> int:
        """Rounds a lockstep message waits beyond the next round, the same in every process."""
        f = self.faults
        if f.jitter_rounds == 0:
            return f.latency_rounds
        draw = np.random.default_rng([self.seed, DELAY_STREAM, round_index, sender, receiver, LAYER_CODES.get(layer, 9)])
        return f.latency_rounds + int(draw.integers(0, f.jitter_rounds + 1))

    def delay_s(self, sender: int, layer: str, round_index: int) -> float:
        """Simulated seconds a real-time message is held back on arrival."""
        f = self.faults
        if f.jitter_s == 0.0:
            return f.latency_s
        draw = np.random.default_rng([self.seed, DELAY_STREAM, round_index, sender, LAYER_CODES.get(layer, 9)])
        return f.latency_s + f.jitter_s * float(draw.random())

    def in_range(self, senders: np.ndarray, receiver: np.ndarray) -> np.ndarray:
        """Which of the sender positions (n, 2) reach a receiver at `receiver` (2,)."""
        delta = senders - receiver
        return np.einsum("ni,ni->n", delta, delta) <= self.comm_radius_m**2

    def failing(self, step: int) -> np.ndarray:
        """Ids of the robots that fail to communicate at this step."""
        count = int(round(self.alpha * self.n_robots))
        if count == 0:
            return np.zeros(0, dtype=np.int64)
        rng = np.random.default_rng([self.seed, ALPHA_STREAM, step])
        return np.sort(rng.permutation(self.n_robots)[:count])

    def is_failing(self, step: int, robot_id: int) -> bool:
        return bool(np.isin(robot_id, self.failing(step)))
