"""A robot host: the robots of a run that live in this process, kept in lockstep with every
other host through the messages themselves.

Who publishes what in a round is known to everyone (every live robot sends its Planning
message every round, and its Goal and Information messages in the rounds those layers are due
unless the radio's seeded draw makes it fail that step), so a host starts round g as soon as
its mailroom holds every message of round g - 1. No central barrier is needed, and the result
does not depend on how the robots are spread over processes or in what order messages arrive.

After every step the host publishes telemetry for the launcher: its robots' positions; at
every metric sample the figures the metrics need of their beliefs (`BeliefFigures`), so that
numbers travel instead of maps; at the replay's cadence the beliefs of those of its robots the
replay keeps, in a byte a cell; after the last step, its counters.
"""

from __future__ import annotations

import asyncio
import os
import resource
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from swarm.config import RobotParams
from swarm.engine import Batcher, load_kernels, robots_of_process, run_robot
from swarm.layers import information, planning
from swarm.layers.information import PSI, visited
from swarm.robot import Robot, Tick, due_layers, layer_periods, layer_shapes
from transport.base import Transport
from transport.codec import MAX_PAYLOAD_BYTES, CodecError, compile_check, decode_record, encode_record
from transport.keys import clock_key, telemetry_key
from transport.link import Mailroom, RobotLink
from transport.radio import Faults, Radio

from .clock import Lateness, LockstepClock, RealtimeClock
from .metrics import BeliefFigures
from .records import CLOCK, RecordError, clock_record, figure_fields
from .replay import to_u8
from .scenario import Scenario, ScenarioError, clock_offsets_s, information_periods_s, parse_ids
from .world import World


# Robots whose beliefs a host gathers at once for the metric figures.
FIGURE_BLOCK = 64
# Real time: wall seconds a neighbour in another process may be silent and still be waited for.
SILENT_S = 1.0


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


def peak_rss_kib() -> int:
    """This process's peak resident memory so far, in KiB (macOS reports bytes)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak // 1024 if sys.platform == "darwin" else peak


def process_name() -> str:
    """Names this process among every host of a run, so the launcher counts each process's
    memory once however many robot hosts share it (in memory, all of them share one)."""
    return f"{socket.gethostname()}/{os.getpid()}"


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


def belief_bytes(psi: np.ndarray, zeta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beliefs as the replay keeps them: psi in the page's 256 levels (`replay.to_u8`) and the
    visited flags packed eight cells to a byte along the last axis."""
    return to_u8(psi), np.packbits(visited(zeta), axis=-1)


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



class RobotHost:
    def __init__(
        self,
        scenario: Scenario,
        robot_ids,
        transport: Transport,
        run_name: str,
        host_id: int = 0,
        realtime_speed: float | None = None,
    ):
        """`realtime_speed` None: lockstep; a number X: rounds follow the wall clock, the world
        running X times faster than real time."""
        self.scenario = scenario
        self.transport = transport
        self.run_name = run_name
        self.host_id = host_id
        self.world = World(scenario)
        params = robot_params(scenario)
        n = scenario.robots.count
        self.radio = radio_for(scenario)
        check_clock(scenario, realtime_speed is not None)
        check_reports(scenario, [list(robot_ids)])
        radio = self.radio
        delayed = realtime_speed is not None and (radio.faults.latency_s or radio.faults.jitter_s)
        self.mailroom = Mailroom(
            transport, run_name, layer_shapes(params), n,
            (lambda message: radio.delay_s(message.sender, message.layer, message.round) / realtime_speed) if delayed else None,
        )
        ids = sorted(robot_ids)
        # Before any round: a compile mid-run would stall this host's robots for seconds.
        started = time.perf_counter()
        load_kernels()
        compile_check()
        self.compile_s = time.perf_counter() - started
        periods_s = information_periods_s(scenario)
        self.periods = robot_periods(scenario)
        self.robots = robots_of_process(
            ids, params, self.world.positions[ids].copy(), [self.world.body(i) for i in ids],
            [RobotLink(self.mailroom, i, self.radio) for i in ids], scenario.scenario.seed, [periods_s[i] for i in ids],
        )
        self.live = set(range(n))
        self.rounds = params.gbp.iterations
        self.n_steps, self.sample_every = schedule(scenario)
        self.record_every = record_every(scenario)
        self.beliefs_every = beliefs_every(scenario)
        kept = set(replay_robot_ids(scenario).tolist())
        self.replay_members = [index for index, robot in enumerate(self.robots) if robot.robot_id in kept]
        self.stop_after: int | None = None
        self.failure: Exception | None = None
        self.launcher_done = asyncio.Event()
        self.realtime_speed = realtime_speed
        self.crashes = CrashSchedule.of(scenario)
        self.hosted = set(ids)
        stalled = parse_ids(scenario.faults.stall_robots)
        self.stall_s = scenario.faults.stall_ms / 1000.0 if not stalled or self.hosted.intersection(stalled) else 0.0
        if realtime_speed is not None:
            # A neighbour silent for this long (wall seconds; ten rounds at least) is not waited for.
            self.silent_s = max(SILENT_S, 10 * scenario.run.dt_s / self.rounds / realtime_speed)
        self._expected_key: tuple[int, int] | None = None
        self._expected: set[tuple[int, str]] = set()
        self._steps_done: Counter[int] = Counter()
        self.records_rejected: Counter[str] = Counter()
        self._control = transport.subscribe(clock_key(run_name), self._on_control)

    def _on_control(self, key: str, payload: bytes) -> None:
        try:
            record = clock_record(decode_record(payload))
        except (CodecError, RecordError):
            self.records_rejected[CLOCK] += 1
            return
        if "done" in record:
            self.launcher_done.set()
        else:
            stop = record["stop_after"]
            self.stop_after = stop if self.stop_after is None else min(self.stop_after, stop)
            self.mailroom.changed.set()

    def launcher_gone(self) -> None:
        """The launcher is gone, whatever stopped it: nobody records the run any more; stop."""
        self.stop_after = -1
        self.launcher_done.set()
        self.mailroom.changed.set()

    def fail(self, error: Exception) -> None:
        """Something this host cannot make up happened (its link to the run closed): its robots
        stop and `run` raises `error`."""
        if self.failure is None:
            self.failure = error
        self.stop_after = -1
        self.mailroom.changed.set()

    def robot_left(self, robot_id: int) -> None:
        """Stop waiting for a robot that is gone."""
        self.live.discard(robot_id)
        self.mailroom.changed.set()

    def expected(self, round_index: int) -> set[tuple[int, str]]:
        """Every (sender, layer) that round `round_index` holds; kept per round and per set of
        live robots, since the mailroom asks again at every arrival."""
        key = (round_index, len(self.live))
        if self._expected_key != key:
            step = round_index // self.rounds
            failing = set(self.radio.failing(step).tolist())
            self._expected = {
                (robot, layer)
                for robot in self.live
                for layer in due_layers(self.periods[robot], step)
                if (layer == planning.NAME or robot not in failing) and not self.crashes.down(robot, step)
            }
            self._expected_key = key
        return self._expected

    def _stopped_before(self, step: int) -> bool:
        return self.stop_after is not None and step > self.stop_after

    def may_start(self, round_index: int) -> bool:
        """Whether the run goes on to round `round_index` (it ends at the last step, or where
        the launcher stopped it)."""
        step = round_index // self.rounds
        return step < self.n_steps and not self._stopped_before(step)

    async def open_round(self, round_index: int) -> bool:
        """The lockstep clock's gate of round `round_index`: True once this host holds every
        message of the round before; False if the run ends first."""
        if not self.may_start(round_index):
            return False
        if round_index == 0:
            return True
        step = round_index // self.rounds
        return await self.mailroom.wait_complete(round_index - 1, self.expected, lambda: self._stopped_before(step))

    async def neighbours_reach(self, round_index: int) -> int | None:
        """The real-time clock's bound on this host's lead (`RealtimeClock`): wait for the
        robots of other processes that this host's robots heard in their last round to send
        round `round_index`, each as long as it keeps talking (silent for `silent_s`: down, gone
        or cut off), or until the run ends. Returns the newest round of the furthest behind of
        them still talking (None: none is)."""
        remote = set(np.concatenate([robot.neighbours for robot in self.robots]).tolist()) - self.hosted
        if not remote:
            return None
        step = round_index // self.rounds
        return await self.mailroom.wait_for_senders(remote, round_index, self.silent_s, lambda: self._stopped_before(step))

    def tick_of(self, robot: Robot, round_index: int, reach_back_rounds: int | None) -> Tick:
        """The robot's round `round_index`; at the first round of a step it crashes or comes
        back as the crash schedule says."""
        self.mailroom.at_round(round_index)
        step, round_in_step = divmod(round_index, self.rounds)
        if round_in_step == 0:
            down = self.crashes.down(robot.robot_id, step)
            if down and robot.powered:
                robot.power_off()
            elif not down and not robot.powered:
                robot.restart()
        return Tick(step, round_in_step, reach_back_rounds)

    def _batch_size(self, tick: Tick) -> int | None:
        """How many robots a batch waits for: every robot of the host in lockstep; in real time
        those that wake together (None)."""
        return None if tick.realtime else len(self.robots)

    def _round_done(self, tick: Tick, robots: list[Robot]) -> None:
        """A batch ran (with `faults.stall_ms`, that much later: a slower CPU); once every robot
        of the host has ended a step, report it."""
        if self.stall_s:
            time.sleep(self.stall_s)
        if tick.round == self.rounds - 1:
            self._steps_done[tick.step] += len(robots)
            if self._steps_done[tick.step] == len(self.robots):
                del self._steps_done[tick.step]
                self._publish_step(tick.step)

    async def run(self) -> None:
        """Every robot of the host as its own actor, until the run ends."""
        if self.realtime_speed is None:
            clock: LockstepClock | RealtimeClock = LockstepClock(self)
        else:
            round_s = self.scenario.run.dt_s / self.rounds
            lead_rounds = int(round(self.scenario.run.realtime_lead_s / round_s))
            clock = RealtimeClock(self, clock_offsets_s(self.scenario), round_s, self.realtime_speed, lead_rounds)
        batcher = Batcher(self._batch_size, self._round_done)
        self._publish_step(-1)
        actors = [asyncio.create_task(run_robot(robot, clock, batcher)) for robot in self.robots]
        try:
            await asyncio.gather(*actors)
        finally:
            for actor in actors:
                actor.cancel()
            await asyncio.gather(*actors, return_exceptions=True)
        if self.failure is not None:
            raise self.failure
        self._publish_final(clock.lateness)

    def _publish_step(self, step: int) -> None:
        """Positions after `step` (-1: the start), and beliefs when a metric sample is due."""
        record = {
            "host": self.host_id,
            "step": step,
            "robots": np.array([robot.robot_id for robot in self.robots], dtype=np.int64),
            "positions": np.array([robot.position for robot in self.robots]).reshape(-1, 2),
        }
        steps_done = step + 1
        if steps_done % self.record_every == 0 or step == -1:
            record["plans"] = np.array([robot.plan[:, :2] for robot in self.robots])
            record["goals"] = np.array([robot.goal for robot in self.robots]).reshape(-1, 2)
        last = steps_done == self.n_steps
        sampled = steps_done % self.sample_every == 0 or last
        kept = self.replay_members and (steps_done % self.beliefs_every == 0 or last)
        if sampled:
            record.update(figure_fields(self._belief_figures(record["robots"])))
        if kept:
            members = self.replay_members
            record["belief_robots"] = record["robots"][members]
            record["psi_levels"], record["visited_bits"] = belief_bytes(*self._psi_and_zeta([self.robots[m] for m in members]))
        self.transport.publish(telemetry_key(self.run_name, self.host_id), encode_record(record))

    def _belief_figures(self, robot_ids: np.ndarray) -> BeliefFigures:
        """The metric figures of the host's robots (sorted by id, as `robot_ids`), a block of
        robots at a time: every robot's maps gathered at once would be a second copy of them."""
        parts = []
        for start in range(0, len(self.robots), FIGURE_BLOCK):
            block = slice(start, start + FIGURE_BLOCK)
            psi, zeta = self._psi_and_zeta(self.robots[block])
            parts.append(BeliefFigures.of(robot_ids[block], psi, zeta, self.world.truth, self.scenario.world.source_threshold))
        return BeliefFigures.joined(parts, self.world.truth.size)

    @staticmethod
    def _psi_and_zeta(robots: list[Robot]) -> tuple[np.ndarray, np.ndarray]:
        """The psi and zeta beliefs of some of the host's robots, (n, cells) each."""
        return robots[0].stack.information.psi_and_zeta([robot.index for robot in robots])

    def _publish_final(self, lateness: Lateness) -> None:
        counters = {}
        for robot in self.robots:
            c = robot.link.counters
            counters[str(robot.robot_id)] = {
                "messages_sent": c.messages_sent,
                "bytes_sent": c.bytes_sent,
                "deliveries": c.deliveries,
                "deliveries_dropped": c.deliveries_dropped,
                "messages_withheld": c.messages_withheld,
                "non_finite_messages": robot.non_finite,
                "bytes_sent_by_layer": dict(c.bytes_sent_by_layer),
                "clock_rounds": lateness.rounds[robot.robot_id],
                "late_rounds": lateness.late_rounds[robot.robot_id],
                "longest_late_s": lateness.longest_s.get(robot.robot_id, 0.0),
                "longest_lead_s": lateness.longest_lead_s.get(robot.robot_id, 0.0),
            }
        seconds: dict[str, float] = {}
        for robot in self.robots:
            for layer, spent in robot.seconds.items():
                seconds[layer] = seconds.get(layer, 0.0) + spent
        record = {
            "host": self.host_id,
            "final": counters,
            "messages_rejected": self.mailroom.messages_rejected,
            "records_rejected": dict(self.records_rejected),
            "time_by_layer_s": seconds,
            "process": process_name(),
            "peak_rss_kib": peak_rss_kib(),
            "compile_s": self.compile_s,
        }
        self.transport.publish(telemetry_key(self.run_name, self.host_id), encode_record(record))

    def close(self) -> None:
        self._control.undeclare()
        for robot in self.robots:
            robot.link.close()
        self.mailroom.close()
