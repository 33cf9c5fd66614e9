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
import time
from collections import Counter

import numpy as np

from swarm.engine import Batcher, load_kernels, robots_of_process, run_robot
from swarm.layers import planning
from swarm.layers.information import visited
from swarm.robot import Robot, Tick, due_layers, layer_shapes
from transport.base import Transport
from transport.codec import CodecError, compile_check, decode_record, encode_record
from transport.keys import clock_key, telemetry_key
from transport.link import Mailroom, RobotLink, SendersReached

from .clock import Lateness, LockstepClock, RealtimeClock
from .records import CLOCK, RecordError, clock_record, figure_fields
from .settings import (
    CrashSchedule, beliefs_every, check_clock, check_reports, radio_for, record_every, replay_robot_ids, robot_params, robot_periods,
    schedule,
)
from .summary import peak_rss_kib, process_name
from ..field import to_u8
from ..scenario import Scenario, clock_offsets_s, information_periods_s, parse_ids
from ..world.metrics import BeliefFigures
from ..world.world import World


# Robots whose beliefs a host gathers at once for the metric figures.
FIGURE_BLOCK = 64


# Real time: wall seconds a neighbour in another process may be silent and still be waited for.
SILENT_S = 1.0


def belief_bytes(psi: np.ndarray, zeta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beliefs as the replay keeps them: psi in the page's 256 levels (`sim.field.to_u8`) and the
    visited flags packed eight cells to a byte along the last axis."""
    return to_u8(psi), np.packbits(visited(zeta), axis=-1)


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
        running X times faster than real time. The scenario is checked for this clock and
        this split first (ScenarioError), before anything is opened."""
        check_clock(scenario, realtime_speed is not None)
        check_reports(scenario, [list(robot_ids)])
        self.scenario = scenario
        self.transport = transport
        self.run_name = run_name
        self.host_id = host_id
        self.world = World(scenario)
        params = robot_params(scenario)
        n = scenario.robots.count
        self.radio = radio_for(scenario)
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

    async def neighbours_reach(self, round_index: int) -> SendersReached:
        """The real-time clock's bound on this host's lead (`RealtimeClock`): wait for the
        robots of other processes that this host's robots heard in their last round to send
        round `round_index`, each as long as it keeps talking (silent for `silent_s`: down, gone
        or cut off), or until the run ends."""
        remote = set(np.concatenate([robot.neighbours for robot in self.robots]).tolist()) - self.hosted
        if not remote:
            return SendersReached(None, False)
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
                "waited_rounds": lateness.waited_rounds[robot.robot_id],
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
