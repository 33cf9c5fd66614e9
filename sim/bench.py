"""Benchmarks that print the numbers that matter: `gbpswarm bench transport`.

Each configuration runs the same scenario for a fixed simulated time; figures come from the
run's own summary (messages, wall time, wall time between steps), so what a user sees in a
summary.json is what the benchmark measures.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from .launch import run_distributed
from .runner import run_scenario
from .scenario import Scenario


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
