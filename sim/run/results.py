"""A run's results: its metrics, trajectories and replay frames, and the files it writes."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..world.metrics import Sample

class Replay:
    """What a viewer needs beyond the trajectories: frames of the planned paths and goals, and
    the beliefs of the robots it keeps (`belief_robots`) at its cadence, as the hosts send
    them: psi in a byte a cell, the visited flags eight cells to a byte. Each kind of frame
    goes into an array made, at its first frame, for as many as the run can have (`frames`,
    `samples`); its pages are touched only as frames arrive, so a long run of a large swarm
    holds each frame once and writing them copies none."""

    def __init__(self, frames: int, samples: int, belief_robots: np.ndarray, n_cells: int):
        self.frames, self.samples = frames, samples
        self.belief_robots, self.n_cells = belief_robots, n_cells
        self.frame_steps: list[int] = []
        self.belief_steps: list[int] = []
        self._plans = self._goals = self._psi = self._visited = None

    def add_frame(self, step: int, plans: np.ndarray, goals: np.ndarray) -> None:
        if self._plans is None:
            self._plans = np.empty((self.frames, *plans.shape), dtype=np.float32)
            self._goals = np.empty((self.frames, *goals.shape), dtype=np.float32)
        at = len(self.frame_steps)
        self._plans[at], self._goals[at] = plans, goals
        self.frame_steps.append(step)

    def add_beliefs(self, step: int, records: list[dict]) -> None:
        """The beliefs that the step reports `records` carry; a kept robot none of them names
        (lost) shows nothing known; a robot it does not keep is left out."""
        if not self.belief_robots.size:
            return
        if self._psi is None:
            kept = self.belief_robots.size
            self._psi = np.empty((self.samples, kept, self.n_cells), dtype=np.uint8)
            self._visited = np.empty((self.samples, kept, -(-self.n_cells // 8)), dtype=np.uint8)
        at = len(self.belief_steps)
        self._psi[at] = 255
        self._visited[at] = 0
        for record in records:
            rows = np.minimum(np.searchsorted(self.belief_robots, record["belief_robots"]), self.belief_robots.size - 1)
            kept = self.belief_robots[rows] == record["belief_robots"]
            self._psi[at, rows[kept]], self._visited[at, rows[kept]] = record["psi_levels"][kept], record["visited_bits"][kept]
        self.belief_steps.append(step)

    def write(self, path: Path, dt_s: float) -> None:
        partial = path.with_name(path.name + ".partial.npz")
        frames, samples = len(self.frame_steps), len(self.belief_steps)
        visited = None if self._visited is None else np.unpackbits(self._visited[:samples], axis=-1, count=self.n_cells).astype(bool)
        np.savez_compressed(
            partial,
            frame_time_s=np.array(self.frame_steps) * dt_s,
            plans=_filled(self._plans, frames),
            goals=_filled(self._goals, frames),
            belief_time_s=np.array(self.belief_steps) * dt_s,
            belief_robots=self.belief_robots,
            psi_uint8=_filled(self._psi, samples),
            visited=_filled(visited, samples),
        )
        os.replace(partial, path)


def _filled(frames: np.ndarray | None, count: int) -> np.ndarray:
    """The first `count` frames of a replay's array, or an empty array if none ever came."""
    return np.array([]) if frames is None else frames[:count]


@dataclass
class RunResult:
    summary: dict
    timeseries: list[Sample]
    trajectories: np.ndarray
    field: np.ndarray | None = None
    replay: Replay | None = None

    def write(self, directory: str | Path) -> Path:
        """timeseries.csv, trajectories.csv, field.npy, replay.npz and summary.json, each written
        whole then renamed; trajectories.csv a step at a time, since a long run of a large swarm
        has millions of its lines."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        rows = [["time_s", "coverage", "rms", "found_fraction", "rms_bound", "swarm_coverage"]]
        rows += [
            [repr(s.time_s), repr(s.coverage), repr(s.rms), repr(s.found_fraction),
             "" if s.rms_bound is None else repr(s.rms_bound), repr(s.swarm_coverage)]
            for s in self.timeseries
        ]
        _write_atomic(out / "timeseries.csv", _csv(rows))
        dt = self.summary["scenario"]["run"]["dt_s"]
        partial = out / "trajectories.csv.partial"
        with partial.open("w") as file:
            file.write("time_s,robot,x_m,y_m\n")
            for step, positions in enumerate(self.trajectories):
                time_s = repr(round(step * dt, 10))
                file.write("".join(f"{time_s},{robot},{x!r},{y!r}\n" for robot, (x, y) in enumerate(positions.tolist())))
        os.replace(partial, out / "trajectories.csv")
        if self.field is not None:
            partial = out / "field.partial.npy"
            np.save(partial, self.field.astype(np.float32))
            os.replace(partial, out / "field.npy")
        if self.replay is not None:
            self.replay.write(out / "replay.npz", dt)
        # Last, so that a summary.json present means the whole result is there.
        _write_atomic(out / "summary.json", json.dumps(self.summary, indent=2, sort_keys=True) + "\n")
        return out


def _csv(rows: list[list[str]]) -> str:
    return "\n".join(",".join(row) for row in rows) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)
