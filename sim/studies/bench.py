"""Benchmarks that print the numbers that matter: `gbpswarm bench` (how a run scales with the
number of robots and the size of the world) and `gbpswarm bench transport`.

Each configuration runs the scenario for a fixed simulated time; figures come from the run's
own summary (messages, wall time, wall time between steps, time per layer, peak memory), so
what a user sees in a summary.json is what the benchmark measures.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from typing import Callable

from swarm.layers import goal, information, planning
from swarm.robot import TRANSPORT

from ..run.launch import run_distributed
from ..run.runner import run_scenario
from ..scenario import Scenario, with_overrides

DEFAULT_ROBOTS = (10, 20, 50, 100)
TRANSPORTS = ("memory", "zenoh")


@dataclass
class TransportFigures:
    transport: str
    processes: int
    robots: int
    sim_speed: float
    messages_per_s: float
    megabytes_per_s: float
    step_p50_ms: float
    step_p99_ms: float


def bench_transport(scenario: Scenario, processes: list[int], progress=None) -> list[TransportFigures]:
    """The scenario in memory, then over Zenoh with each number of robot-host processes."""
    configs = [("memory", 1)] + [("zenoh", p) for p in processes if p <= scenario.robots.count]
    figures = []
    for transport, count in configs:
        if progress is not None:
            progress(transport, count)
        result = run_scenario(scenario) if transport == "memory" else run_distributed(scenario, count)
        s = result.summary
        figures.append(
            TransportFigures(
                transport, count, scenario.robots.count, s["sim_speed"], s["messages_sent"] / s["wall_time_s"],
                s["bytes_sent"] / s["wall_time_s"] / 1e6, s["step_wall_p50_ms"], s["step_wall_p99_ms"],
            )
        )
    return figures


def transport_table(figures: list[TransportFigures]) -> str:
    header = f"{'transport':<9} {'procs':>5} {'robots':>6} {'sim speed':>9} {'msgs/s':>9} {'MB/s':>7} {'step p50 ms':>11} {'step p99 ms':>11}"
    rows = [header, "-" * len(header)]
    for f in figures:
        rows.append(
            f"{f.transport:<9} {f.processes:>5} {f.robots:>6} {f.sim_speed:>9.2f} {f.messages_per_s:>9.0f} "
            f"{f.megabytes_per_s:>7.2f} {f.step_p50_ms:>11.1f} {f.step_p99_ms:>11.1f}"
        )
    return "\n".join(rows)


def figures_json(figures: list[TransportFigures]) -> str:
    return json.dumps([asdict(f) for f in figures], indent=2) + "\n"


@dataclass(frozen=True)
class ScalingConfig:
    robots: int
    size_m: float
    transport: str
    processes: int
    scenario: Scenario


@dataclass
class ScalingRow:
    """One configuration's figures; the per-second ones are per simulated second, and the
    layer seconds are wall seconds summed over every robot of the run."""

    robots: int
    size_m: float
    cells: int
    transport: str
    processes: int
    duration_s: float
    wall_time_s: float
    sim_speed: float
    step_p50_ms: float
    step_p99_ms: float
    information_s_per_s: float
    goal_s_per_s: float
    planning_s_per_s: float
    transport_s_per_s: float
    messages_per_robot_s: float
    bytes_per_robot_s: float
    peak_rss_mib: float
    peak_rss_by_process: str
    compile_s: float


def fixed_density_size(scenario: Scenario, robots: int) -> float:
    """The world side that gives `robots` robots the scenario's robots per square metre
    (D grows as the square root of N), rounded to whole cells as a world must be."""
    cell = scenario.world.cell_m
    side = scenario.world.size_m * math.sqrt(robots / scenario.robots.count)
    return max(1, round(side / cell)) * cell


def scaling_configs(
    scenario: Scenario,
    robots: list[int] | None,
    sizes: list[float] | None,
    transports: list[str],
    processes: list[int],
    duration_s: float,
) -> list[ScalingConfig]:
    """Every configuration to run, each scenario built (and so checked) before any run starts.

    `robots` alone keeps the scenario's density, `sizes` alone its robot count, both give
    every combination, neither the default robot counts at fixed density. Processes apply to
    Zenoh only; a configuration with more processes than robots is skipped. They run from the
    lightest (robots times cells) to the heaviest: a process's peak memory is a high-water
    mark, and the in-memory runs and the launcher share this one, so each row's is its own.
    """
    counts = list(robots or ([scenario.robots.count] if sizes else DEFAULT_ROBOTS))
    configs = []
    for count in counts:
        for size in sizes or [fixed_density_size(scenario, count)]:
            built = with_overrides(scenario, {"robots.count": count, "world.size_m": float(size), "run.duration_s": duration_s})
            for transport in transports:
                for p in [1] if transport == "memory" else processes:
                    if p <= count:
                        configs.append(ScalingConfig(count, float(size), transport, p, built))
    return sorted(configs, key=lambda c: c.robots * (c.size_m / c.scenario.world.cell_m) ** 2)


def bench_scaling(
    configs: list[ScalingConfig], progress: Callable[[int, int, ScalingConfig], None] | None = None
) -> list[ScalingRow]:
    """Run each configuration, one row each; a run interrupted (Ctrl-C) ends the bench without
    a row, since its figures would cover only part of the duration."""
    rows = []
    for index, config in enumerate(configs):
        if progress is not None:
            progress(index, len(configs), config)
        if config.transport == "memory":
            result = run_scenario(config.scenario)
        else:
            result = run_distributed(config.scenario, config.processes)
        if not result.summary["complete"]:
            break
        rows.append(scaling_row(config, result.summary))
    return rows


def scaling_row(config: ScalingConfig, s: dict) -> ScalingRow:
    simulated = s["duration_s"]
    seconds = s["time_by_layer_s"]
    per_robot_s = config.robots * simulated
    world = config.scenario.world
    return ScalingRow(
        robots=config.robots,
        size_m=config.size_m,
        cells=round(world.size_m / world.cell_m) ** 2,
        transport=config.transport,
        processes=config.processes,
        duration_s=simulated,
        wall_time_s=s["wall_time_s"],
        sim_speed=s["sim_speed"],
        step_p50_ms=s["step_wall_p50_ms"],
        step_p99_ms=s["step_wall_p99_ms"],
        information_s_per_s=seconds.get(information.NAME, 0.0) / simulated,
        goal_s_per_s=seconds.get(goal.NAME, 0.0) / simulated,
        planning_s_per_s=seconds.get(planning.NAME, 0.0) / simulated,
        transport_s_per_s=seconds.get(TRANSPORT, 0.0) / simulated,
        messages_per_robot_s=s["messages_sent"] / per_robot_s,
        bytes_per_robot_s=s["bytes_sent"] / per_robot_s,
        peak_rss_mib=s["peak_rss_mib"],
        peak_rss_by_process=" + ".join(f"{mib:.0f}" for mib in s["peak_rss_mib_by_process"].values()),
        compile_s=s["compile_s"],
    )


SCALING_COLUMNS = (
    # (header, row attribute, format)
    ("robots", "robots", "d"),
    ("size m", "size_m", ".0f"),
    ("cells", "cells", "d"),
    ("transport", "transport", "s"),
    ("procs", "processes", "d"),
    ("sim speed", "sim_speed", ".3f"),
    ("step p50 ms", "step_p50_ms", ".1f"),
    ("step p99 ms", "step_p99_ms", ".1f"),
    ("info s/s", "information_s_per_s", ".3f"),
    ("goal s/s", "goal_s_per_s", ".3f"),
    ("plan s/s", "planning_s_per_s", ".3f"),
    ("transp s/s", "transport_s_per_s", ".3f"),
    ("msgs/robot/s", "messages_per_robot_s", ".0f"),
    ("bytes/robot/s", "bytes_per_robot_s", ".0f"),
    ("RSS MiB", "peak_rss_mib", ".0f"),
    ("RSS per process", "peak_rss_by_process", "s"),
    ("JIT s", "compile_s", ".2f"),
)


def scaling_table(rows: list[ScalingRow]) -> str:
    cells = [[format(getattr(row, name), spec) for _, name, spec in SCALING_COLUMNS] for row in rows]
    widths = [max([len(header)] + [len(line[i]) for line in cells]) for i, (header, _, _) in enumerate(SCALING_COLUMNS)]
    header = "  ".join(h.rjust(w) for (h, _, _), w in zip(SCALING_COLUMNS, widths))
    lines = [header, "-" * len(header)]
    lines += ["  ".join(c.rjust(w) for c, w in zip(line, widths)) for line in cells]
    lines.append("info, goal, plan s/s: wall seconds per simulated second in each layer, summed over the robots; transp s/s: in")
    lines.append("the transport. msgs, bytes: per robot per simulated second. RSS: peak resident memory summed over the launcher")
    lines.append("(this process, which in memory also runs the robots; a high-water mark since the bench started) and each host process;")
    lines.append("per process: the launcher's first, then each host process's.")
    lines.append("JIT s: the slowest process's time to compile the numba kernels, or to load them from the cache of an earlier run.")
    return "\n".join(lines)
