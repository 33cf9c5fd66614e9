"""Run a scenario: start the robot hosts, record what they report, write the results.

The launcher never touches a robot: it hears the hosts' telemetry over the same transport the
robots use, so a run gives the same results whether its robots share this process or not.

The Python API behind the CLI:

    from sim.scenario import load_scenario, with_overrides
    from sim.run.runner import run_scenario
    result = run_scenario(with_overrides(load_scenario("scenarios/demo.toml"), {"robots.count": 4}))
    result.summary["coverage_final"], result.timeseries[-1]
"""

from __future__ import annotations

import asyncio
import re
import sys
import time
import traceback
import uuid

from transport.keys import check_run_name
from transport.memory import MemoryHub, MemoryTransport

from .host import RobotHost
from .recorder import Progress, Recorder, stop_on_signals
from .results import RunResult
from ..scenario import Scenario, format_ids

def split_robots(n_robots: int, n_hosts: int) -> list[list[int]]:
    """Robots spread evenly over hosts: host h gets robots h, h + n_hosts, ..."""
    return [list(range(h, n_robots, n_hosts)) for h in range(n_hosts)]


def new_run_name(scenario: Scenario) -> str:
    """Unique per run, so two runs on one network never hear each other; one key chunk, whatever
    the scenario's name (a space, '*' or '/' in it would break the key expressions)."""
    base = re.sub(r"[^A-Za-z0-9_.-]+", "_", scenario.scenario.name) or "run"
    return check_run_name(f"{base}-{uuid.uuid4().hex[:8]}")


def run_scenario(
    scenario: Scenario, progress: Progress | None = None, hosts: int = 1, realtime_speed: float | None = None
) -> RunResult:
    """Run to the scenario's duration (or until every robot found the source, if asked), all
    robots in this process over the in-memory transport, spread over `hosts` robot hosts.

    `progress(simulated_seconds, latest_sample)` is called after every metric sample.
    `realtime_speed` X runs on the wall clock, X times faster than real time (None: lockstep).
    A scenario the hosts refuse (`RobotHost`) raises ScenarioError before anything runs.
    """
    return asyncio.run(_run_in_memory(scenario, progress, hosts, realtime_speed))


async def _run_in_memory(scenario: Scenario, progress: Progress | None, n_hosts: int, realtime_speed) -> RunResult:
    started = time.perf_counter()
    hub = MemoryHub()
    run_name = new_run_name(scenario)
    hosts = [
        RobotHost(scenario, ids, MemoryTransport(hub), run_name, host_id, realtime_speed)
        for host_id, ids in enumerate(split_robots(scenario.robots.count, n_hosts))
    ]
    recorder = Recorder(scenario, MemoryTransport(hub), run_name)
    tasks = [asyncio.create_task(_host_in_memory(host, recorder)) for host in hosts]
    try:
        with stop_on_signals(recorder):
            return await recorder.record(progress, started, tasks)
    finally:
        for host in hosts:
            host.stop_after = -1
            host.mailroom.changed.set()
        await asyncio.gather(*tasks, return_exceptions=True)
        for host in hosts:
            host.close()
        recorder.close()


async def _host_in_memory(host: RobotHost, recorder: "Recorder") -> None:
    """A robot host of a run in this process. An error in its robots' code loses them, as a
    host process that dies loses its robots over Zenoh: the error is shown, and the run stops
    at the last step they reported, keeping its results, marked incomplete."""
    try:
        await host.run()
    except Exception:
        traceback.print_exc()
        ids = [robot.robot_id for robot in host.robots]
        print(f"gbpswarm: robots {format_ids(ids)} stopped: their code raised the error above", file=sys.stderr)
        for robot in ids:
            recorder.robot_lost(robot)
