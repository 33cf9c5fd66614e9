"""The radio model: which messages cross between robots.

It is applied by the receiving link, the same way over every transport. Every draw comes from
(seed, step, robot, ...) rather than from a shared generator's state, so robots in different
processes agree on it without talking.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

ALPHA_STREAM = 1
DROP_STREAM = 3
DELAY_STREAM = 4
LAYER_CODES = {"information": 0, "goal": 1, "planning": 2}


_MASK = (1 << 64) - 1


# Up to this many (centre, point) pairs, comparing every one costs less than binning them.
DENSE_PAIRS = 1 << 16


def pairs_within(centres: np.ndarray, points: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Every (centre, point) pair, as index arrays sorted by centre then point, whose squared
    distance dx * dx + dy * dy is at most radius^2. Few pairs are all compared; more are found
    with the points binned in a grid of cells of side `radius`, each centre looking in the nine
    cells around its own, so the cost grows with the pairs near each other, not with centres
    times points."""
    centres, points = np.asarray(centres, dtype=float).reshape(-1, 2), np.asarray(points, dtype=float).reshape(-1, 2)
    if len(centres) * len(points) <= DENSE_PAIRS or not 0.0 < radius < np.inf:
        delta = points[None, :, :] - centres[:, None, :]
        return np.nonzero(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1] <= radius * radius)
    side = radius
    point_cell = np.floor(points / side).astype(np.int64)
    centre_cell = np.floor(centres / side).astype(np.int64)
    low = np.minimum(point_cell.min(axis=0), centre_cell.min(axis=0)) - 1
    width = max(int(point_cell[:, 1].max()), int(centre_cell[:, 1].max())) - int(low[1]) + 3
    point_key = (point_cell[:, 0] - low[0]) * width + (point_cell[:, 1] - low[1])
    order = np.argsort(point_key, kind="stable")
    sorted_key = point_key[order]
    centre_key = (centre_cell[:, 0] - low[0]) * width + (centre_cell[:, 1] - low[1])
    found_centre, found_point = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            key = centre_key + dx * width + dy
            start = np.searchsorted(sorted_key, key, side="left")
            count = np.searchsorted(sorted_key, key, side="right") - start
            centre = np.repeat(np.arange(len(centres), dtype=np.int64), count)
            offset = np.arange(centre.size, dtype=np.int64) - np.repeat(np.cumsum(count) - count, count)
            found_centre.append(centre)
            found_point.append(order[np.repeat(start, count) + offset])
    centre, point = np.concatenate(found_centre), np.concatenate(found_point)
    delta = points[point] - centres[centre]
    near = delta[:, 0] * delta[:, 0] + delta[:, 1] * delta[:, 1] <= radius * radius
    centre, point = centre[near], point[near]
    ranked = np.lexsort((point, centre))
    return centre[ranked], point[ranked]


def _splitmix64(x):
    """splitmix64's finaliser, on a Python int or a uint64 array (which wraps silently)."""
    if isinstance(x, int):
        x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK
        return x ^ (x >> 31)
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


def keyed_uniforms(seed: int, stream: int, rounds: np.ndarray, senders: np.ndarray, receiver: int, layers: np.ndarray) -> np.ndarray:
    """Uniform draws in [0, 1), one per message, each a hash (splitmix64) of its keys: the same
    keys give the same draw in any process, in a few numpy operations over every message of a
    round instead of a generator seeded per message. Seeds below 2^32, rounds below 2^39 and
    robot ids below 2^16 are packed without overlap."""
    salt = _splitmix64(((seed & 0xFFFFFFFF) << 32 | (stream & 0xFF) << 16 | (receiver & 0xFFFF)) ^ 0x9E3779B97F4A7C15)
    packed = (np.asarray(rounds, dtype=np.int64) << 24 | (np.asarray(senders, dtype=np.int64) & 0xFFFF) << 8
              | (np.asarray(layers, dtype=np.int64) & 0xFF))
    state = _splitmix64(np.atleast_1d(packed).astype(np.uint64) ^ np.uint64(salt))
    return (state >> np.uint64(11)).astype(np.float64) * 2.0**-53


@dataclass(frozen=True)
class Faults:
    """Injected faults where messages cross: per-message loss; a partition of the robots into
    ids below `partition_split` and the rest, from round `partition_start` (inclusive) to
    `partition_end` (exclusive); and delays. A lockstep message waits `latency_rounds` plus a
    uniform 0..`jitter_rounds` more rounds, drawn per message and receiver; a real-time one
    `latency_s` plus a uniform 0..`jitter_s` simulated seconds, drawn per message. With delays, a
    receiver keeps each sender's newest arrived message of each layer for `held_rounds`.

    A lying robot (`lying`: its id, the layer it lies on, the component of every variable it
    lies about, the value it claims and at what precision) publishes messages of that layer
    claiming the value at that precision in that component of every variable it sends, whatever
    its layer computed: a robot whose code or host is compromised."""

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
    lying: frozenset[int] = frozenset()
    lie: tuple[str, int, float, float] = ("", 0, 0.0, 0.0)  # (layer, component, value, precision)

    @functools.cached_property
    def loses_messages(self) -> bool:
        """Whether any message can be lost (dropped, or cut off by the partition); asked at
        every take, so answered once."""
        return self.drop > 0.0 or any(p > 0.0 for _, p in self.drop_by_layer) or self.partition_split > 0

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

    def passes(self, senders: np.ndarray, receiver: int, layers: list[str], rounds: np.ndarray) -> np.ndarray:
        """Which messages in range (one per entry of `senders`, `layers`, `rounds`) get through
        the injected faults; each loss is drawn from the seed, the round, both robots and the
        layer, so every process draws the same."""
        f = self.faults
        passing = np.ones(len(senders), dtype=bool)
        senders, rounds = np.asarray(senders, dtype=np.int64), np.asarray(rounds, dtype=np.int64)
        if f.partition_split:
            across = (senders < f.partition_split) != (receiver < f.partition_split)
            passing &= ~(across & (f.partition_start <= rounds) & (rounds < f.partition_end))
        by_layer = {layer: f.drop_probability(layer) for layer in set(layers)}
        probability = np.array([by_layer[layer] for layer in layers])
        lossy = probability > 0.0
        if lossy.any():
            codes = np.array([LAYER_CODES.get(layer, 9) for layer in layers])
            draws = keyed_uniforms(self.seed, DROP_STREAM, rounds, senders, receiver, codes)
            passing &= ~lossy | (draws >= probability)
        return passing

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

    def reach(self, senders: np.ndarray, receivers: np.ndarray) -> list[np.ndarray]:
        """For each of the receivers at (r, 2), the sorted indices of the sender positions (n, 2)
        that reach it: those whose squared distance is at most r_C^2; every receiver of a
        process at once, by the arithmetic of one alone, in a grid (`pairs_within`)."""
        receiver, sender = pairs_within(receivers, senders, self.comm_radius_m)
        return np.split(sender, np.searchsorted(receiver, np.arange(1, len(np.asarray(receivers).reshape(-1, 2)))))

    def failing(self, step: int) -> np.ndarray:
        """Ids of the robots that fail to communicate at this step."""
        return np.array(sorted(self._failing(step)), dtype=np.int64)

    def is_failing(self, step: int, robot_id: int) -> bool:
        return robot_id in self._failing(step)

    def _failing(self, step: int) -> frozenset[int]:
        return _failing_ids(self.seed, self.n_robots, int(round(self.alpha * self.n_robots)), step)


@functools.lru_cache(maxsize=4)
def _failing_ids(seed: int, n_robots: int, count: int, step: int) -> frozenset[int]:
    """The `count` robots of `n_robots` that fail at `step`: every robot of a process asks at
    every step, and a generator costs more to seed than to draw from."""
    if count == 0:
        return frozenset()
    rng = np.random.default_rng([seed, ALPHA_STREAM, step])
    return frozenset(rng.permutation(n_robots)[:count].tolist())
