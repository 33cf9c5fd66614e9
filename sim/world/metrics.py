"""What a run measures (docs/design.md section 5): coverage, RMS_psi, the source found, collisions."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from swarm.layers.information import visited
from transport.radio import pairs_within


@dataclass(frozen=True)
class BeliefFigures:
    """What the metrics need of some robots' beliefs, computed where the beliefs are (a robot
    host), so that numbers travel instead of maps: per robot, in `robots` order, the cells it
    has visited, the mean over cells of its squared psi error, and whether it knows a source
    cell (its belief and the truth both below psi*); and which cells any of them visited."""

    robots: np.ndarray
    visited_cells: np.ndarray
    squared_error: np.ndarray
    knows_source: np.ndarray
    visited_by_any: np.ndarray

    @classmethod
    def of(cls, robots: np.ndarray, psi: np.ndarray, zeta: np.ndarray, truth: np.ndarray, threshold: float) -> "BeliefFigures":
        """The figures of the robots `robots` whose belief means are psi and zeta (len(robots), cells)."""
        seen = visited(zeta)
        return cls(
            np.asarray(robots),
            seen.sum(axis=1),
            ((psi - truth) ** 2).mean(axis=1),
            ((psi < threshold) & (truth < threshold)).any(axis=1),
            seen.any(axis=0),
        )

    @classmethod
    def joined(cls, parts: list["BeliefFigures"], n_cells: int) -> "BeliefFigures":
        """The figures of several hosts' robots (at least one host's) as one, by robot id."""
        robots = np.concatenate([part.robots for part in parts])
        order = np.argsort(robots)
        visited_by_any = np.zeros(n_cells, dtype=bool)
        for part in parts:
            visited_by_any |= part.visited_by_any
        per_robot = (np.concatenate([getattr(part, name) for part in parts])[order] for name in ("visited_cells", "squared_error", "knows_source"))
        return cls(robots[order], *per_robot, visited_by_any)


@dataclass
class Sample:
    """One metric sample (docs/design.md section 5.1). `coverage`: the fraction of cells
    visited, averaged over the robots; `swarm_coverage`: the fraction that at least one robot
    has visited."""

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


# A robot step at this fraction of V_max or faster counts as at full speed (`Metrics.fast_fraction`).
FAST_FRACTION_OF_MAX = 0.9


@dataclass
class Metrics:
    """Records the time series and the safety figures of a run; with `step_s` (the time
    between two `track` calls) and `max_speed_mps`, the robots' speeds too."""

    collision_distance_m: float
    n_robots: int
    step_s: float | None = None
    max_speed_mps: float | None = None
    samples: list[Sample] = field(default_factory=list)
    collisions: int = 0
    min_separation_m: float = float("inf")
    _touching: set = field(default_factory=set)

    def __post_init__(self):
        self._found = np.zeros(self.n_robots, dtype=bool)
        self._last_position = np.full((self.n_robots, 2), np.nan)
        self._speed_total = 0.0
        self._robot_steps = 0
        self._fast_steps = 0

    def sample(self, time_s: float, figures: BeliefFigures, rms_bound: float | None = None) -> Sample:
        """A sample from the figures of the robots still in the run; robots that left no
        longer count."""
        robots = figures.robots
        coverage = float(figures.visited_cells.sum() / (robots.size * figures.visited_by_any.size))
        rms = float(np.sqrt(figures.squared_error).mean())
        self._found[robots] |= figures.knows_source
        entry = Sample(time_s, coverage, rms, float(self._found[robots].mean()), rms_bound, float(figures.visited_by_any.mean()))
        self.samples.append(entry)
        return entry

    def track(self, robots: np.ndarray, positions: np.ndarray) -> None:
        """Count pairs of the robots `robots` at `positions` (n, 2) that come closer than 2 r_R
        (once per contact) and the closest approach. Only pairs near each other are looked at
        (`pairs_within`, over the mean spacing of the robots, at least the contact distance):
        the closest pair is among them whenever any pair is, else every pair is looked at."""
        if self.step_s is not None:
            self._track_speeds(robots, positions)
        if robots.size < 2:
            return
        low, high = positions.min(axis=0), positions.max(axis=0)
        spacing = 2.0 * float(np.sqrt(np.prod(high - low + 1.0) / robots.size))
        a, b = pairs_within(positions, positions, max(spacing, self.collision_distance_m))
        if not np.any(a < b):
            a, b = np.triu_indices(robots.size, 1)
        a, b = a[a < b], b[a < b]
        i, j = robots[a], robots[b]
        distance = np.hypot(*(positions[a] - positions[b]).T)
        self.min_separation_m = min(self.min_separation_m, float(distance.min()))
        close = distance < self.collision_distance_m
        touching = set(zip(i[close].tolist(), j[close].tolist()))
        self.collisions += len(touching - self._touching)
        self._touching = touching

    def _track_speeds(self, robots: np.ndarray, positions: np.ndarray) -> None:
        """Each robot's speed over the step since it was last tracked (a robot tracked for the
        first time has none yet)."""
        last = self._last_position[robots]
        seen = ~np.isnan(last[:, 0])
        speed = np.hypot(*(positions[seen] - last[seen]).T) / self.step_s
        self._speed_total += float(speed.sum())
        self._robot_steps += speed.size
        self._fast_steps += int(np.count_nonzero(speed >= FAST_FRACTION_OF_MAX * self.max_speed_mps))
        self._last_position[robots] = positions

    @property
    def mean_speed_mps(self) -> float | None:
        """The robots' mean speed over every step of every robot (None before a step)."""
        return self._speed_total / self._robot_steps if self._robot_steps else None

    @property
    def fast_fraction(self) -> float | None:
        """The fraction of robot steps at `FAST_FRACTION_OF_MAX` of V_max or faster."""
        return self._fast_steps / self._robot_steps if self._robot_steps else None

    def first_time(self, attribute: str, level: float) -> float | None:
        for entry in self.samples:
            if getattr(entry, attribute) >= level:
                return entry.time_s
        return None
