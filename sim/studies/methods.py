"""The methods a scenario can name (`scenario.method`), run in this process: the GBP stack in
memory, or the Hybrid PSO baseline with its default parameters."""

from __future__ import annotations

from ..baselines.hybrid_pso import HybridPSOParams, check_faults, run_hybrid_pso
from ..run.recorder import Progress
from ..run.results import RunResult
from ..run.runner import run_scenario
from ..scenario import Scenario


def check_method(scenario: Scenario) -> None:
    """Refuse, before anything runs, what the scenario's method cannot run (ScenarioError)."""
    if scenario.scenario.method == "hybrid-pso":
        check_faults(scenario)


def run_method(scenario: Scenario, progress: Progress | None = None) -> RunResult:
    if scenario.scenario.method == "hybrid-pso":
        params = HybridPSOParams.for_world(scenario.world.size_m, scenario.robots.max_speed_mps)
        return run_hybrid_pso(scenario, params, progress)
    return run_scenario(scenario, progress)
