"""What a run measures (DESIGN section 5): coverage, RMS_psi, the source found, collisions."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.layers.information import visited


@dataclass
class Sample:
    time_s: float
    coverage: float
    rms: float
    found_fraction: float


@dataclass
class Metrics:
    """Records the time series and the safety figures of a run."""

    truth: np.ndarray
    threshold: float
    collision_distance_m: float
    samples: list[Sample] = field(default_factory=list)
    collisions: int = 0
    min_separation_m: float = float("inf")
    _found: np.ndarray | None = None
    _touching: set = field(default_factory=set)

    def sample(self, time_s: float, psi: np.ndarray, zeta: np.ndarray) -> Sample:
        """psi and zeta are the robots' belief means, shape (n_robots, n_cells)."""
        coverage = float(visited(zeta).mean())
        rms = float(np.sqrt(((psi - self.truth) ** 2).mean(axis=1)).mean())
        knows = ((psi < self.threshold) & (self.truth < self.threshold)).any(axis=1)
        self._found = knows if self._found is None else (self._found | knows)
        entry = Sample(time_s, coverage, rms, float(self._found.mean()))
        self.samples.append(entry)
        return entry

    def track(self, positions: np.ndarray) -> None:
        """Count pairs that come closer than 2 r_R (once per contact) and the closest approach."""
        n = positions.shape[0]
        if n < 2:
            return
        i, j = np.triu_indices(n, 1)
        distance = np.hypot(*(positions[i] - positions[j]).T)
        self.min_separation_m = min(self.min_separation_m, float(distance.min()))
        close = distance < self.collision_distance_m
        touching = set(zip(i[close].tolist(), j[close].tolist()))
        self.collisions += len(touching - self._touching)
        self._touching = touching

    def first_time(self, attribute: str, level: float) -> float | None:
        for entry in self.samples:
            if getattr(entry, attribute) >= level:
                return entry.time_s
        return None
