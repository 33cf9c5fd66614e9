"""The radio model: which messages cross between robots.

It is applied by the receiving link, the same way over every transport. Every draw comes from
(seed, step, robot, ...) rather than from a shared generator's state, so robots in different
processes agree on it without talking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ALPHA_STREAM = 1


@dataclass(frozen=True)
class Radio:
    """Range r_C and the paper's communication failure: a fraction alpha of the robots, drawn
    afresh every step, neither measure nor exchange Goal and Information messages."""

    comm_radius_m: float
    alpha: float
    n_robots: int
    seed: int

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
