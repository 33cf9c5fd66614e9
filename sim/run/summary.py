"""summary.json's keys that every method reports the same way (the peak memory of each process
among them), and how to compare two summaries."""

from __future__ import annotations

import math
import os
import resource
import socket
import sys

import numpy as np

from ..provenance import code_version
from ..scenario import Scenario
from ..world.metrics import Metrics

# summary.json keys that change from run to run of the same scenario and seed.
WALL_CLOCK_KEYS = (
    "wall_time_s", "sim_speed", "step_wall_p50_ms", "step_wall_p99_ms", "step_wall_first_ms", "step_wall_last_ms", "time_by_layer_s",
    "peak_rss_mib", "peak_rss_mib_by_process", "compile_s", "late_rounds_fraction", "waited_rounds_fraction",
    "longest_late_s", "longest_lead_s",
)


# Simulated seconds at either end of a run over which summary.json gives the mean wall time per step.
STEP_WINDOW_S = 100.0


def lateness_summary(robots: list[dict]) -> dict:
    """How far the robots fell behind a real-time clock: the fraction of their rounds that
    started more than a round late, and of those that were late after waiting for neighbours
    in other processes, the longest lateness in simulated seconds, and the most simulated seconds a
    robot ran ahead of a neighbour in another process (None for all under the lockstep clock,
    where nothing is late)."""
    rounds = sum(c["clock_rounds"] for c in robots)
    if not rounds:
        return {"late_rounds_fraction": None, "waited_rounds_fraction": None, "longest_late_s": None, "longest_lead_s": None}
    return {
        "late_rounds_fraction": sum(c["late_rounds"] for c in robots) / rounds,
        "waited_rounds_fraction": sum(c["waited_rounds"] for c in robots) / rounds,
        "longest_late_s": max(c["longest_late_s"] for c in robots),
        "longest_lead_s": max(c["longest_lead_s"] for c in robots),
    }


def common_summary(scenario: Scenario, method: str, metrics: Metrics, simulated: float, wall: float,
                   seeking: bool, step_ends: list[float]) -> dict:
    """The summary keys every method reports the same way; each adds its own traffic counters."""
    last = metrics.samples[-1]
    return {
        "scenario": scenario.to_dict(),
        "code": code_version(),
        "scenario_name": scenario.scenario.name,
        "task": scenario.scenario.task,
        "method": method,
        "seed": scenario.scenario.seed,
        "n_robots": scenario.robots.count,
        "formation": scenario.robots.formation,
        "comm_radius_m": scenario.radio.comm_radius_m,
        "alpha": scenario.faults.alpha,
        "duration_s": round(simulated, 10),
        "coverage_time_s": metrics.first_time("coverage", 1.0),
        "swarm_coverage_time_s": metrics.first_time("swarm_coverage", 1.0),
        "completion_time_s": metrics.first_time("found_fraction", 1.0) if seeking else None,
        "coverage_final": last.coverage,
        "rms_final": last.rms,
        "rms_bound_final": last.rms_bound,
        "rms_ratio_final": last.rms / last.rms_bound if last.rms_bound else None,
        "found_fraction_final": last.found_fraction,
        "collisions": metrics.collisions,
        "min_separation_m": metrics.min_separation_m if math.isfinite(metrics.min_separation_m) else None,
        "mean_speed_mps": metrics.mean_speed_mps,
        "fast_fraction": metrics.fast_fraction,
        "wall_time_s": wall,
        "sim_speed": simulated / wall if wall > 0 else None,
        **step_wall_figures(step_ends, int(round(STEP_WINDOW_S / scenario.run.dt_s))),
    }


def step_wall_figures(step_ends: list[float], window: int) -> dict:
    """Median and 99th percentile of the wall time between the ends of consecutive steps, and
    its mean over the first and the last `window` steps (None in a run shorter than two
    windows): whether a step late in a run costs what it cost early."""
    durations = np.diff(step_ends) * 1000.0
    figures = {"step_wall_p50_ms": None, "step_wall_p99_ms": None, "step_wall_first_ms": None, "step_wall_last_ms": None}
    if durations.size:
        figures["step_wall_p50_ms"] = float(np.percentile(durations, 50))
        figures["step_wall_p99_ms"] = float(np.percentile(durations, 99))
    if durations.size >= 2 * window:
        figures["step_wall_first_ms"] = float(durations[:window].mean())
        figures["step_wall_last_ms"] = float(durations[-window:].mean())
    return figures


def comparable(summary: dict) -> dict:
    """A summary without its wall-clock fields, for comparing two runs."""
    return {k: v for k, v in summary.items() if k not in WALL_CLOCK_KEYS}


def peak_rss_kib() -> int:
    """This process's peak resident memory so far, in KiB (macOS reports bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak // 1024 if sys.platform == "darwin" else peak



def process_name() -> str:
    """Names this process among every host of a run, so the launcher counts each process's
    memory once however many robot hosts share it (in memory, all of them share one)."""
    return f"{socket.gethostname()}/{os.getpid()}"
