"""The launcher's side of a run: the `Recorder` hears the hosts' telemetry and makes the run's
result; a run stops cleanly on SIGINT or SIGTERM."""

from __future__ import annotations

import asyncio
import signal
import time
from collections import Counter
from contextlib import contextmanager
from typing import Callable

import numpy as np

from swarm.layers import information
from transport.base import Transport
from transport.codec import CodecError, decode_record, encode_record
from transport.keys import clock_key, telemetry_key

from .records import CLOCK, TELEMETRY, RecordError, clock_record, step_figures, step_rows, telemetry_record
from .results import Replay, RunResult
from .settings import beliefs_every, record_every, replay_robot_ids, robot_periods, schedule
from .summary import common_summary, lateness_summary, peak_rss_kib, process_name
from ..scenario import Scenario, format_ids
from ..world.metrics import BeliefFigures, CentralFusion, Metrics, Sample
from ..world.world import World

Progress = Callable[[float, Sample], None]
FINALS_TIMEOUT_S = 5.0


class RunInterrupted(Exception):
    """The run was stopped before it recorded anything."""


class HostLost(RuntimeError):
    """Robots were lost before the run recorded anything."""


class Recorder:
    """The launcher's view of a run: telemetry in, metrics, trajectories and summary out."""

    def __init__(self, scenario: Scenario, transport: Transport, run_name: str, host_robots: dict[int, set[int]] | None = None):
        """`host_robots`, when the hub authenticates its hosts: each host's id -> the robots it
        may report; a report of other robots is rejected."""
        self.scenario = scenario
        self.host_robots = host_robots
        self.transport = transport
        self.run_name = run_name
        self.robots = set(range(scenario.robots.count))
        self.robots_lost: set[int] = set()
        self._steps: dict[int, list[dict]] = {}
        self._step_robots: dict[int, set[int]] = {}
        self.unreported_step: int | None = None
        self._finals: dict[int, dict] = {}
        self._cells = round(scenario.world.size_m / scenario.world.cell_m) ** 2
        self._rejected: Counter[str] = Counter()
        self.other_clock_stop: int | None = None
        self.interrupted = False
        self.was_interrupted = False
        self.changed = asyncio.Event()
        self._subscriptions = [
            transport.subscribe(telemetry_key(run_name, "*"), self._on_telemetry),
            transport.subscribe(clock_key(run_name), self._on_other_clock, remote_only=True),
        ]

    def _on_telemetry(self, key: str, payload: bytes) -> None:
        try:
            record = telemetry_record(decode_record(payload), self.scenario.robots.count, self._cells)
        except (CodecError, RecordError):
            self._rejected[TELEMETRY] += 1
            return
        if not self._speaks_for(key, record):
            self._rejected[TELEMETRY] += 1
            return
        if "final" in record:
            self._finals[record["host"]] = record
        else:
            # The first report of a robot's step stands: a second one (on an open hub, anyone's)
            # can neither replace it nor take other robots' reports with it.
            reported = self._step_robots.setdefault(record["step"], set())
            new = np.array([robot not in reported for robot in record["robots"].tolist()], dtype=bool)
            if record["robots"].size and not new.any():
                self._rejected[TELEMETRY] += 1
                return
            if not new.all():
                self._rejected[TELEMETRY] += 1
                record = step_rows(record, new)
            reported.update(record["robots"].tolist())
            self._steps.setdefault(record["step"], []).append(record)
        self.changed.set()

    def _speaks_for(self, key: str, record: dict) -> bool:
        """A report comes on its host's own key and, on an authenticated hub, names only that
        host's robots."""
        if key.rsplit("/", 1)[-1] != str(record["host"]):
            return False
        if self.host_robots is None:
            return True
        robots = {int(robot) for robot in record["final"]} if "final" in record else set(record["robots"].tolist())
        return robots <= self.host_robots.get(record["host"], set())

    def _on_other_clock(self, key: str, payload: bytes) -> None:
        """Only this launcher keeps the run's clock. Another publisher's stop reaches the hosts
        all the same (without access control nothing keeps it out): end the run there, marked
        incomplete and saying why, rather than wait for steps that will never come."""
        self._rejected[CLOCK] += 1  # well-formed or not, it is not this launcher's
        try:
            record = clock_record(decode_record(payload))
        except (CodecError, RecordError):
            return
        if "stop_after" in record:
            stop = record["stop_after"]
            self.other_clock_stop = stop if self.other_clock_stop is None else min(self.other_clock_stop, stop)
            self.changed.set()

    def interrupt(self) -> None:
        """Ctrl-C or SIGTERM: end the run after the step being recorded, marked incomplete."""
        self.interrupted = self.was_interrupted = True
        self.changed.set()

    def robot_lost(self, robot: int) -> None:
        """A robot left before the end (its process died): the run stops at the step it did not
        report, keeping what came before, marked incomplete."""
        if robot not in self._finished():
            self.robots_lost.add(robot)
            self.changed.set()

    def _finished(self) -> set[int]:
        return {int(robot) for final in self._finals.values() for robot in final["final"]}

    async def _until(self, ready: Callable[[], bool], tasks, step: int | None = None) -> bool:
        """Wait until `ready()`; False if the run was interrupted first, or, waiting for `step`,
        if a host was lost (the run fails there) or another publisher's clock stopped the hosts
        before it."""
        while not ready():
            if self.interrupted or (step is not None and (self.robots_lost or self._stopped_by_other_clock(step))):
                return False
            if step is not None and self.robots <= self._finished():
                self.unreported_step = step  # every host has said its last word: the step will never come
                return False
            failed = [t for t in tasks if t.done() and not t.cancelled() and t.exception() is not None]
            if failed:
                raise failed[0].exception()
            self.changed.clear()
            waiters = [asyncio.ensure_future(self.changed.wait())]
            await asyncio.wait(waiters + [t for t in tasks if not t.done()], return_when=asyncio.FIRST_COMPLETED)
            waiters[0].cancel()
        return True

    def _stopped_by_other_clock(self, step: int) -> bool:
        return self.other_clock_stop is not None and step > self.other_clock_stop

    def _reported(self, step: int) -> bool:
        return self.robots <= self._step_robots.get(step, set())

    async def record(self, progress: Progress | None, started: float, tasks=()) -> RunResult:
        scenario = self.scenario
        n = scenario.robots.count
        world = World(scenario)
        metrics = Metrics(2.0 * scenario.robots.radius_m, n, scenario.run.dt_s, scenario.robots.max_speed_mps)
        info = scenario.information
        fusion = CentralFusion(world.truth, 1.0, info.prior_precision, info.sigma_psi)
        measure_every = np.array([periods[information.NAME] for periods in robot_periods(scenario)])
        n_steps = schedule(scenario)[0]
        dt = scenario.run.dt_s
        seeking = scenario.scenario.task == "source_seeking"
        positions = world.positions.copy()
        trajectories = []
        cells = world.truth.size
        replay = Replay(n_steps // record_every(scenario) + 2, n_steps // beliefs_every(scenario) + 2, replay_robot_ids(scenario), cells)
        steps_run = 0
        self.step_ends: list[float] = []
        for step in range(-1, n_steps):
            if not await self._until(lambda: self._reported(step), tasks, step):
                self.transport.publish(clock_key(self.run_name), encode_record({"stop_after": step - 1}))
                if step < 0 and self.robots_lost:
                    raise HostLost(f"robots {format_ids(self.robots_lost)} were lost before the first step (their hosts died; see their errors above)")
                if step < 0 and self.unreported_step is not None:
                    raise HostLost("the hosts ended without reporting where their robots start")
                if step < 0:
                    raise RunInterrupted("interrupted before the first step: nothing to keep")
                break
            self.step_ends.append(time.perf_counter())
            records = self._steps.pop(step, [])
            self._step_robots.pop(step, None)
            if step >= 0:
                self._fuse(fusion, world, step, positions, set(np.flatnonzero(step % measure_every == 0).tolist()))
            figures = [part for part in (step_figures(record, cells) for record in records) if part is not None]
            beliefs = [record for record in records if "belief_robots" in record]
            plans = goals = None
            for record in records:
                positions[record["robots"]] = record["positions"]
                if "plans" in record:
                    if plans is None:
                        plans = np.full((n,) + record["plans"].shape[1:], np.nan)
                        goals = np.full((n, 2), np.nan)
                    plans[record["robots"]], goals[record["robots"]] = record["plans"], record["goals"]
            if plans is not None:
                replay.add_frame(step + 1, plans, goals)
            if beliefs:
                replay.add_beliefs(step + 1, beliefs)
            live = np.sort(np.concatenate([record["robots"] for record in records] or [np.zeros(0, np.int64)]))
            trajectories.append(positions.copy())
            metrics.track(live, positions[live])
            steps_run = step + 1
            if figures:
                latest = metrics.sample(round(steps_run * dt, 10), BeliefFigures.joined(figures, cells), fusion.rms())
                if progress is not None and step >= 0:
                    progress(steps_run * dt, latest)
                if seeking and scenario.run.stop_when_done and latest.found_fraction >= 1.0:
                    self.transport.publish(clock_key(self.run_name), encode_record({"stop_after": step}))
                    break
        self.interrupted = False
        finals = asyncio.ensure_future(self._until(lambda: self.robots <= self._finished() | self.robots_lost, tasks))
        try:
            await asyncio.wait_for(finals, timeout=FINALS_TIMEOUT_S / (4 if self.was_interrupted else 1))
        except asyncio.TimeoutError:
            pass  # the counters of hosts that never reported are missing from the summary
        self.transport.publish(clock_key(self.run_name), encode_record({"done": True}))
        wall = time.perf_counter() - started
        summary = self._summary(metrics, steps_run * dt, wall, seeking)
        summary["complete"] = steps_run == n_steps or (seeking and metrics.samples[-1].found_fraction >= 1.0)
        return RunResult(summary, metrics.samples, np.array(trajectories), world.image, replay)

    def _fuse(self, fusion: CentralFusion, world: World, step: int, positions: np.ndarray, measuring: set[int]) -> None:
        """Make the measurements that the robots `measuring` made at `step` (from where they
        stood, with the same seeded noise) and fuse them centrally; robots failing under alpha
        sense too."""
        world.positions[:] = positions
        for robot in sorted((self.robots - self.robots_lost) & measuring):
            fusion.add(*world.sense(robot, step))

    def _summary(self, metrics: Metrics, simulated: float, wall: float, seeking: bool) -> dict:
        scenario = self.scenario
        by_process = self._peak_rss_by_process_mib()
        robots = [c for final in self._finals.values() for c in final["final"].values()]
        bytes_by_layer: dict[str, int] = {}
        for counters in robots:
            for layer, count in counters["bytes_sent_by_layer"].items():
                bytes_by_layer[layer] = bytes_by_layer.get(layer, 0) + count
        n = scenario.robots.count
        return {
            **common_summary(scenario, "gbp", metrics, simulated, wall, seeking, self.step_ends),
            "time_by_layer_s": self._time_by_layer(),
            "peak_rss_mib": sum(by_process.values()),
            "peak_rss_mib_by_process": by_process,
            "compile_s": max((final["compile_s"] for final in self._finals.values()), default=0.0),
            "robots_lost": sorted(self.robots_lost),
            "messages_sent": sum(c["messages_sent"] for c in robots),
            "bytes_sent": sum(c["bytes_sent"] for c in robots),
            "bytes_sent_per_robot_by_layer": {k: v / n for k, v in sorted(bytes_by_layer.items())},
            "information_bytes_per_robot_s": bytes_by_layer.get(information.NAME, 0) / n / simulated if simulated else None,
            "messages_withheld": sum(c["messages_withheld"] for c in robots),
            "deliveries": sum(c["deliveries"] for c in robots),
            "deliveries_dropped": sum(c["deliveries_dropped"] for c in robots),
            **lateness_summary(robots),
            "messages_rejected": sum(f["messages_rejected"] for f in self._finals.values()),
            "records_rejected": self._records_rejected(),
            "stopped_by_other_clock": self.other_clock_stop is not None,
            "unreported_step_s": None if self.unreported_step is None else round(self.unreported_step * scenario.run.dt_s, 10),
            "non_finite_messages": sum(c["non_finite_messages"] for c in robots),
        }

    def _records_rejected(self) -> dict[str, int]:
        """Control records dropped by this launcher and by every host that reported, by kind."""
        counts = Counter(self._rejected)
        for final in self._finals.values():
            counts.update(final["records_rejected"])
        return {kind: counts[kind] for kind in (TELEMETRY, CLOCK)}

    def _time_by_layer(self) -> dict[str, float]:
        """Wall seconds per layer (and in the transport), summed over the robots that reported."""
        seconds: dict[str, float] = {}
        for final in self._finals.values():
            for layer, spent in final["time_by_layer_s"].items():
                seconds[layer] = seconds.get(layer, 0.0) + spent
        return dict(sorted(seconds.items()))

    def _peak_rss_by_process_mib(self) -> dict[str, float]:
        """Peak resident memory of each of the run's processes: this launcher ("launcher") and
        every host process that reported ("host H", H its lowest host id), each process once (in
        memory every host shares the launcher's)."""
        launcher = process_name()
        names = {launcher: "launcher"}
        peaks = {launcher: peak_rss_kib()}
        for host, final in sorted(self._finals.items()):
            names.setdefault(final["process"], f"host {host}")
            peaks.setdefault(final["process"], final["peak_rss_kib"])
        return {names[process]: peak / 1024.0 for process, peak in peaks.items()}

    def close(self) -> None:
        for subscription in self._subscriptions:
            subscription.undeclare()


@contextmanager
def stop_on_signals(recorder: "Recorder"):
    """SIGINT and SIGTERM end the run cleanly (results kept, marked incomplete) instead of
    killing it; only possible in the main thread, elsewhere signals keep their default."""
    loop = asyncio.get_running_loop()
    installed = []
    for number in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(number, recorder.interrupt)
            installed.append(number)
        except (ValueError, RuntimeError, NotImplementedError):
            pass
    try:
        yield
    finally:
        for number in installed:
            loop.remove_signal_handler(number)
