"""What a scenario sets for a run, as the robot hosts, the launcher and the baseline use it: the
robots' parameters and periods, the radio and its faults, the clock's checks, the step schedule,
which robots the replay keeps, and whether the step reports fit a message."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from swarm.config import RobotParams
from swarm.layers import information, planning
from swarm.layers.information import PSI
from swarm.robot import layer_periods
from transport.codec import MAX_PAYLOAD_BYTES
from transport.radio import Faults, Radio

from ..scenario import Scenario, ScenarioError, information_periods_s, parse_ids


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


def check_clock(scenario: Scenario, realtime: bool) -> None:
    """Delays are in steps for the lockstep clock and in milliseconds for the real-time one;
    refuse the other kind rather than silently ignore it."""
    f = scenario.faults
    wrong = ("latency_steps", "jitter_steps") if realtime else ("latency_ms", "jitter_ms", "stall_ms")
    for key in wrong:
        value = getattr(f, key)
        if value:
            clock = "real-time" if realtime else "lockstep"
            fix = (
                "leave it 0: a lockstep round waits for the one before, so nothing is late" if key == "stall_ms"
                else f"use faults.{key.replace('_steps', '_ms') if realtime else key.replace('_ms', '_steps')} instead"
            )
            raise ScenarioError(
                scenario.source, f"faults.{key}", value, f"0 with the {clock} clock",
                f"faults.{key} = {value} does not apply to the {clock} clock; {fix}",
            )


def robot_periods(scenario: Scenario) -> list[dict[str, int]]:
    """Each robot's steps between updates of each layer, by robot id (`layer_periods`)."""
    params = robot_params(scenario)
    return [layer_periods(params, period) for period in information_periods_s(scenario)]


def radio_for(scenario: Scenario) -> Radio:
    """The radio model of a run: range, alpha and the injected faults, with times in rounds."""
    f = scenario.faults
    rounds = scenario.gbp.iterations
    rounds_per_s = rounds / scenario.run.dt_s
    latency_s, jitter_s = f.latency_ms / 1000.0, f.jitter_ms / 1000.0
    delay_rounds = (f.latency_steps + f.jitter_steps) * rounds + int(np.ceil((latency_s + jitter_s) * rounds_per_s))
    # A delayed message must outlive the gap between two updates of the slowest layer.
    slowest = max(*information_periods_s(scenario), scenario.goal.period_s, scenario.run.dt_s)
    held_rounds = delay_rounds + int(round(slowest * rounds_per_s)) + rounds if delay_rounds else 0
    faults = Faults(
        drop=f.drop,
        drop_by_layer=(("information", f.drop_information), ("goal", f.drop_goal), ("planning", f.drop_planning)),
        partition_split=f.partition_split,
        partition_start=int(round(f.partition_start_s * rounds_per_s)),
        partition_end=int(round(f.partition_end_s * rounds_per_s)),
        latency_rounds=f.latency_steps * rounds,
        jitter_rounds=f.jitter_steps * rounds,
        latency_s=latency_s,
        jitter_s=jitter_s,
        held_rounds=held_rounds,
        lying=frozenset(parse_ids(f.lying_robots)),
        lie=(information.NAME, PSI, f.lie_psi, scenario.information.sigma_psi**-2.0),
    )
    return Radio(scenario.radio.comm_radius_m, scenario.faults.alpha, scenario.robots.count, scenario.scenario.seed, faults)


@dataclass(frozen=True)
class CrashSchedule:
    """Which robots are down at which step: from crash step (inclusive) to restart step
    (exclusive; None: never back)."""

    robots: frozenset[int]
    crash_step: int
    restart_step: int | None

    @classmethod
    def of(cls, scenario: Scenario) -> "CrashSchedule":
        f, dt = scenario.faults, scenario.run.dt_s
        crash = int(round(f.crash_at_s / dt))
        restart = crash + int(round(f.restart_after_s / dt)) if f.restart_after_s > 0 else None
        return cls(frozenset(parse_ids(f.crash_robots)), crash, restart)

    def down(self, robot: int, step: int) -> bool:
        if robot not in self.robots or step < self.crash_step:
            return False
        return self.restart_step is None or step < self.restart_step


def schedule(scenario: Scenario) -> tuple[int, int]:
    """(number of steps, steps between metric samples) of a run."""
    dt = scenario.run.dt_s
    return int(round(scenario.run.duration_s / dt)), max(1, int(round(scenario.run.metrics_period_s / dt)))


def record_every(scenario: Scenario) -> int:
    """Steps between replay frames."""
    return max(1, int(round(scenario.run.record_period_s / scenario.run.dt_s)))


def beliefs_every(scenario: Scenario) -> int:
    """Steps between the beliefs the replay keeps."""
    return max(1, int(round(scenario.run.replay_beliefs_period_s / scenario.run.dt_s)))


def replay_robot_ids(scenario: Scenario) -> np.ndarray:
    """The robots whose beliefs the replay keeps (`run.replay_robots`): every robot up to that
    many, else that many spread evenly over the ids, the first and the last among them."""
    n, kept = scenario.robots.count, scenario.run.replay_robots
    if n <= kept:
        return np.arange(n, dtype=np.int64)
    if kept == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, n - 1, kept)).astype(np.int64))


def step_report_bytes(scenario: Scenario, hosted: int, kept: int) -> int:
    """A bound on the bytes of a host's largest step report, for `hosted` robots of which
    `kept` have their beliefs in the replay: per robot its id, position, plan, goal and metric
    figures; the cells any of them visited; the kept robots' beliefs; each array's header."""
    cells = round(scenario.world.size_m / scenario.world.cell_m) ** 2
    states = planning.state_times(scenario.planning, scenario.robots.radius_m, scenario.robots.max_speed_mps).size
    per_robot = 8 + 16 + 16 * states + 16 + 3 * 8
    packed = -(-cells // 8)
    return hosted * per_robot + packed + kept * (8 + cells + packed) + 12 * 64 + 512


def check_reports(scenario: Scenario, hosts: list[list[int]]) -> None:
    """Refuse, before anything runs, a run whose step reports would not fit a payload: naming
    the setting that makes them too large."""
    kept = set(replay_robot_ids(scenario).tolist())
    for ids in hosts:
        kept_here = len(kept.intersection(ids))
        if step_report_bytes(scenario, len(ids), kept_here) <= MAX_PAYLOAD_BYTES:
            continue
        if step_report_bytes(scenario, len(ids), 0) <= MAX_PAYLOAD_BYTES:
            fits = next(k for k in range(kept_here, -1, -1) if step_report_bytes(scenario, len(ids), k) <= MAX_PAYLOAD_BYTES)
            raise ScenarioError(
                scenario.source, "run.replay_robots", scenario.run.replay_robots, f"at most {fits} robots' beliefs per host",
                f"run.replay_robots = {scenario.run.replay_robots}: the beliefs of {kept_here} robots of one host would not "
                f"fit one report ({MAX_PAYLOAD_BYTES >> 20} MiB), at most {fits} robots' beliefs per host do; lower "
                "run.replay_robots, or spread the robots over more processes",
            )
        raise ScenarioError(
            scenario.source, "robots.count", scenario.robots.count, "fewer robots per host process",
            f"robots.count = {scenario.robots.count}: a host of {len(ids)} robots would report more than a payload "
            f"holds ({MAX_PAYLOAD_BYTES >> 20} MiB) each step; spread them over more processes (--processes)",
        )
