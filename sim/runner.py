"""Run a scenario: build the world and the robots, drive the lockstep clock, record metrics.

The Python API behind the CLI:

    from sim.scenario import load_scenario, with_overrides
    from sim.runner import run_scenario
    result = run_scenario(with_overrides(load_scenario("scenarios/demo.toml"), {"robots.count": 4}))
    result.summary["coverage_final"], result.timeseries[-1]
"""

from __future__ import annotations

import asyncio
import csv
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from swarm.config import RobotParams
from swarm.robot import Robot, Tick, layer_dims
from transport.link import Mailroom, RobotLink
from transport.memory import MemoryHub, MemoryTransport
from transport.radio import Radio

from .clock import LockstepClock
from .metrics import Metrics, Sample
from .scenario import Scenario
from .world import World

# summary.json keys that change from run to run of the same scenario and seed.
WALL_CLOCK_KEYS = ("wall_time_s", "sim_speed")


@dataclass
class RunResult:
    summary: dict
    timeseries: list[Sample]
    trajectories: np.ndarray

    def write(self, directory: str | Path) -> Path:
        """summary.json, timeseries.csv and trajectories.csv, each written whole then renamed."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        _write_atomic(out / "summary.json", json.dumps(self.summary, indent=2, sort_keys=True) + "\n")
        rows = [["time_s", "coverage", "rms", "found_fraction"]]
        rows += [[repr(s.time_s), repr(s.coverage), repr(s.rms), repr(s.found_fraction)] for s in self.timeseries]
        _write_atomic(out / "timeseries.csv", _csv(rows))
        dt = self.summary["scenario"]["run"]["dt_s"]
        steps, n_robots, _ = self.trajectories.shape
        rows = [["time_s", "robot", "x_m", "y_m"]]
        for step in range(steps):
            for robot in range(n_robots):
                x, y = self.trajectories[step, robot]
                rows.append([repr(round(step * dt, 10)), str(robot), repr(float(x)), repr(float(y))])
        _write_atomic(out / "trajectories.csv", _csv(rows))
        return out


def _csv(rows: list[list[str]]) -> str:
    return "\n".join(",".join(row) for row in rows) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)


def robot_params(scenario: Scenario) -> RobotParams:
    return RobotParams(
        world_size_m=scenario.world.size_m,
        cell_m=scenario.world.cell_m,
        radius_m=scenario.robots.radius_m,
        max_speed_mps=scenario.robots.max_speed_mps,
        comm_radius_m=scenario.radio.comm_radius_m,
        dt_s=scenario.run.dt_s,
        information=scenario.information,
        goal=scenario.goal,
        planning=scenario.planning,
        gbp=scenario.gbp,
    )


def run_scenario(scenario: Scenario, progress: Callable[[float, Sample], None] | None = None) -> RunResult:
    """Run to the scenario's duration (or until every robot found the source, if asked).

    `progress(simulated_seconds, latest_sample)` is called after every metric sample.
    """
    return asyncio.run(_run(scenario, progress))


async def _run(scenario: Scenario, progress) -> RunResult:
    started = time.perf_counter()
    world = World(scenario)
    params = robot_params(scenario)
    n = scenario.robots.count
    radio = Radio(scenario.radio.comm_radius_m, scenario.radio.alpha, n, scenario.scenario.seed)
    hub = MemoryHub()
    run_name = f"run{scenario.scenario.seed}"
    mailroom = Mailroom(MemoryTransport(hub), run_name, layer_dims(params))
    robots = [
        Robot(i, params, world.positions[i].copy(), world.body(i), RobotLink(mailroom, i, radio), scenario.scenario.seed)
        for i in range(n)
    ]
    metrics = Metrics(world.truth, scenario.world.source_threshold, 2.0 * scenario.robots.radius_m)
    clock = LockstepClock(range(n))
    tasks = [asyncio.create_task(robot.run(clock)) for robot in robots]
    for task in tasks:
        task.add_done_callback(lambda t: t.cancelled() or t.exception() is None or clock.fail(t.exception()))

    dt = scenario.run.dt_s
    n_steps = int(round(scenario.run.duration_s / dt))
    sample_every = max(1, int(round(scenario.run.metrics_period_s / dt)))
    seeking = scenario.scenario.task == "source_seeking"
    trajectories = [world.positions.copy()]
    metrics.track(world.positions)
    _sample(metrics, 0.0, robots)
    steps_run = 0
    try:
        for step in range(n_steps):
            world.step = step
            for round_in_step in range(params.gbp.iterations):
                await clock.run_round(Tick(step, round_in_step))
            steps_run = step + 1
            trajectories.append(world.positions.copy())
            metrics.track(world.positions)
            if steps_run % sample_every == 0 or steps_run == n_steps:
                latest = _sample(metrics, steps_run * dt, robots)
                if progress is not None:
                    progress(steps_run * dt, latest)
                if seeking and scenario.run.stop_when_done and latest.found_fraction >= 1.0:
                    break
    finally:
        clock.stop()
        await asyncio.gather(*tasks, return_exceptions=True)
        for robot in robots:
            robot.link.close()
        mailroom.close()
    wall = time.perf_counter() - started
    simulated = steps_run * dt
    summary = _summary(scenario, metrics, robots, mailroom, simulated, wall, seeking)
    return RunResult(summary, metrics.samples, np.array(trajectories))


def _sample(metrics: Metrics, time_s: float, robots: list[Robot]) -> Sample:
    psi = np.stack([robot.information.psi for robot in robots])
    zeta = np.stack([robot.information.zeta for robot in robots])
    return metrics.sample(round(time_s, 10), psi, zeta)


def _summary(scenario, metrics: Metrics, robots, mailroom, simulated, wall, seeking) -> dict:
    last = metrics.samples[-1]
    counters = [robot.link.counters for robot in robots]
    bytes_by_layer: dict[str, int] = {}
    for c in counters:
        for layer, count in c.bytes_sent_by_layer.items():
            bytes_by_layer[layer] = bytes_by_layer.get(layer, 0) + count
    return {
        "scenario": scenario.to_dict(),
        "scenario_name": scenario.scenario.name,
        "task": scenario.scenario.task,
        "seed": scenario.scenario.seed,
        "n_robots": scenario.robots.count,
        "formation": scenario.robots.formation,
        "comm_radius_m": scenario.radio.comm_radius_m,
        "alpha": scenario.radio.alpha,
        "duration_s": round(simulated, 10),
        "coverage_time_s": metrics.first_time("coverage", 1.0),
        "completion_time_s": metrics.first_time("found_fraction", 1.0) if seeking else None,
        "coverage_final": last.coverage,
        "rms_final": last.rms,
        "found_fraction_final": last.found_fraction,
        "collisions": metrics.collisions,
        "min_separation_m": metrics.min_separation_m if math.isfinite(metrics.min_separation_m) else None,
        "wall_time_s": wall,
        "sim_speed": simulated / wall if wall > 0 else None,
        "messages_sent": sum(c.messages_sent for c in counters),
        "bytes_sent": sum(c.bytes_sent for c in counters),
        "bytes_sent_per_robot_by_layer": {k: v / len(robots) for k, v in sorted(bytes_by_layer.items())},
        "messages_dropped": sum(c.messages_dropped for c in counters),
        "messages_rejected": mailroom.messages_rejected,
        "non_finite_messages": sum(robot.non_finite for robot in robots),
        "complete": True,
    }


def comparable(summary: dict) -> dict:
    """A summary without its wall-clock fields, for comparing two runs."""
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}


__all__ = ["RunResult", "run_scenario", "robot_params", "comparable"]
