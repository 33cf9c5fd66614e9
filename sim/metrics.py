"""What a run measures (docs/design.md section 5): coverage, RMS_psi, the source found, collisions."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.layers.information import visited


@dataclass
class Sample:
    """One metric sample. `coverage` is DESIGN's: the fraction of cells visited, averaged over the
    robots; `swarm_coverage` the fraction that at least one robot has visited."""

    time_s: float
    coverage: float
    rms: float
    found_fraction: float
    rms_bound: float | None = None
    swarm_coverage: float | None = None


class CentralFusion:
    """RMS_psi of fusing every measurement of every robot in one place: the same prior and the
    same measurements as the robots, combined exactly. No distributed method can do better on
    average, so RMS / this bound tells how good the consensus is."""

    def __init__(self, truth: np.ndarray, prior_mean: float, prior_precision: float, sigma_psi: float):
        self.truth = truth
        self.prior_mean = np.full(truth.shape, prior_mean)
        self.precision = np.full(truth.shape, prior_precision)
        self.information = self.precision * prior_mean
        self.measurement_precision = sigma_psi**-2.0

    def add(self, cells: np.ndarray, values: np.ndarray) -> None:
        np.add.at(self.precision, cells, self.measurement_precision)
        np.add.at(self.information, cells, self.measurement_precision * values)

    def rms(self) -> float:
        """A cell nobody measured, with no prior, counts at the prior mean, as the robots show it."""
        mean = np.divide(self.information, self.precision, out=self.prior_mean.copy(), where=self.precision != 0.0)
        return float(np.sqrt(((mean - self.truth) ** 2).mean()))


@dataclass
class Metrics:
    """Records the time series and the safety figures of a run."""

    truth: np.ndarray
    threshold: float
    collision_distance_m: float
    n_robots: int
    samples: list[Sample] = field(default_factory=list)
    collisions: int = 0
    min_separation_m: float = float("inf")
    _touching: set = field(default_factory=set)

    def __post_init__(self):
        self._found = np.zeros(self.n_robots, dtype=bool)

    def sample(
        self, time_s: float, robots: np.ndarray, psi: np.ndarray, zeta: np.ndarray, rms_bound: float | None = None
    ) -> Sample:
        """psi and zeta are the belief means of the robots with ids `robots`, (len(robots), n_cells);
        robots that left no longer count."""
        seen = visited(zeta)
        coverage = float(seen.mean())
        rms = float(np.sqrt(((psi - self.truth) ** 2).mean(axis=1)).mean())
        knows = ((psi < self.threshold) & (self.truth < self.threshold)).any(axis=1)
        self._found[robots] |= knows
        entry = Sample(time_s, coverage, rms, float(self._found[robots].mean()), rms_bound, float(seen.any(axis=0).mean()))
        self.samples.append(entry)
        return entry

    def track(self, robots: np.ndarray, positions: np.ndarray) -> None:
        """Count pairs of the robots `robots` at `positions` (n, 2) that come closer than 2 r_R
        (once per contact) and the closest approach."""
        if robots.size < 2:
            return
        a, b = np.triu_indices(robots.size, 1)
        i, j = robots[a], robots[b]
        distance = np.hypot(*(positions[a] - positions[b]).T)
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
