"""Run a scenario: start the robot hosts, record what they report, write the results.

The launcher never touches a robot: it hears the hosts' telemetry over the same transport the
robots use, so a run gives the same results whether its robots share this process or not.

The Python API behind the CLI:

    from sim.scenario import load_scenario, with_overrides
    from sim.runner import run_scenario
    result = run_scenario(with_overrides(load_scenario("scenarios/demo.toml"), {"robots.count": 4}))
    result.summary["coverage_final"], result.timeseries[-1]
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import re
import signal
import sys
import time
import traceback
from collections import Counter
from contextlib import contextmanager
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from transport.base import Transport
from transport.codec import CodecError, decode_record, encode_record
from transport.keys import check_run_name, clock_key, telemetry_key
from transport.memory import MemoryHub, MemoryTransport

from .host import (
    RobotHost, beliefs_every, check_clock, peak_rss_kib, process_name, record_every, replay_robot_ids, robot_params,
    robot_periods, schedule,
)
from swarm.layers import information

from .metrics import BeliefFigures, CentralFusion, Metrics, Sample
from .provenance import code_version
from .records import CLOCK, TELEMETRY, RecordError, clock_record, step_figures, step_rows, telemetry_record
from .scenario import Scenario, format_ids
from .world import World

# summary.json keys that change from run to run of the same scenario and seed.
WALL_CLOCK_KEYS = (
    "wall_time_s", "sim_speed", "step_wall_p50_ms", "step_wall_p99_ms", "step_wall_first_ms", "step_wall_last_ms", "time_by_layer_s",
    "peak_rss_mib", "peak_rss_mib_by_process", "compile_s", "late_rounds_fraction", "longest_late_s", "longest_lead_s",
)
# Simulated seconds at either end of a run over which summary.json gives the mean wall time per step.
STEP_WINDOW_S = 100.0
Progress = Callable[[float, Sample], None]
FINALS_TIMEOUT_S = 5.0


class Replay:
    """What a viewer needs beyond the trajectories: frames of the planned paths and goals, and
    the beliefs of the robots it keeps (`belief_robots`) at its cadence, as the hosts send
    them: psi in a byte a cell, the visited flags eight cells to a byte. Each kind of frame
    goes into an array made, at its first frame, for as many as the run can have (`frames`,
    `samples`); its pages are touched only as frames arrive, so a long run of a large swarm
    holds each frame once and writing them copies none."""

    def __init__(self, frames: int, samples: int, belief_robots: np.ndarray, n_cells: int):
        self.frames, self.samples = frames, samples
        self.belief_robots, self.n_cells = belief_robots, n_cells
        self.frame_steps: list[int] = []
        self.belief_steps: list[int] = []
        self._plans = self._goals = self._psi = self._visited = None

    def add_frame(self, step: int, plans: np.ndarray, goals: np.ndarray) -> None:
        if self._plans is None:
            self._plans = np.empty((self.frames, *plans.shape), dtype=np.float32)
            self._goals = np.empty((self.frames, *goals.shape), dtype=np.float32)
        at = len(self.frame_steps)
        self._plans[at], self._goals[at] = plans, goals
        self.frame_steps.append(step)

    def add_beliefs(self, step: int, records: list[dict]) -> None:
        """The beliefs that the step reports `records` carry; a kept robot none of them names
        (lost) shows nothing known; a robot it does not keep is left out."""
        if not self.belief_robots.size:
            return
        if self._psi is None:
            kept = self.belief_robots.size
            self._psi = np.empty((self.samples, kept, self.n_cells), dtype=np.uint8)
            self._visited = np.empty((self.samples, kept, -(-self.n_cells // 8)), dtype=np.uint8)
        at = len(self.belief_steps)
        self._psi[at] = 255
        self._visited[at] = 0
        for record in records:
            rows = np.minimum(np.searchsorted(self.belief_robots, record["belief_robots"]), self.belief_robots.size - 1)
            kept = self.belief_robots[rows] == record["belief_robots"]
            self._psi[at, rows[kept]], self._visited[at, rows[kept]] = record["psi_levels"][kept], record["visited_bits"][kept]
        self.belief_steps.append(step)

    def write(self, path: Path, dt_s: float) -> None:
        partial = path.with_name(path.name + ".partial.npz")
        frames, samples = len(self.frame_steps), len(self.belief_steps)
        visited = None if self._visited is None else np.unpackbits(self._visited[:samples], axis=-1, count=self.n_cells).astype(bool)
        np.savez_compressed(
            partial,
            frame_time_s=np.array(self.frame_steps) * dt_s,
            plans=_filled(self._plans, frames),
            goals=_filled(self._goals, frames),
            belief_time_s=np.array(self.belief_steps) * dt_s,
            belief_robots=self.belief_robots,
            psi_uint8=_filled(self._psi, samples),
            visited=_filled(visited, samples),
        )
        os.replace(partial, path)


def _filled(frames: np.ndarray | None, count: int) -> np.ndarray:
    """The first `count` frames of a replay's array, or an empty array if none ever came."""
    return np.array([]) if frames is None else frames[:count]


@dataclass
class RunResult:
    summary: dict
    timeseries: list[Sample]
    trajectories: np.ndarray
    field: np.ndarray | None = None
    replay: Replay | None = None

    def write(self, directory: str | Path) -> Path:
        """timeseries.csv, trajectories.csv, field.npy, replay.npz and summary.json, each written
        whole then renamed; trajectories.csv a step at a time, since a long run of a large swarm
        has millions of its lines."""
        out = Path(directory)
        out.mkdir(parents=True, exist_ok=True)
        rows = [["time_s", "coverage", "rms", "found_fraction", "rms_bound", "swarm_coverage"]]
        rows += [
            [repr(s.time_s), repr(s.coverage), repr(s.rms), repr(s.found_fraction),
             "" if s.rms_bound is None else repr(s.rms_bound), repr(s.swarm_coverage)]
            for s in self.timeseries
        ]
        _write_atomic(out / "timeseries.csv", _csv(rows))
        dt = self.summary["scenario"]["run"]["dt_s"]
        partial = out / "trajectories.csv.partial"
        with partial.open("w") as file:
            file.write("time_s,robot,x_m,y_m\n")
            for step, positions in enumerate(self.trajectories):
                time_s = repr(round(step * dt, 10))
                file.write("".join(f"{time_s},{robot},{x!r},{y!r}\n" for robot, (x, y) in enumerate(positions.tolist())))
        os.replace(partial, out / "trajectories.csv")
        if self.field is not None:
            partial = out / "field.partial.npy"
            np.save(partial, self.field.astype(np.float32))
            os.replace(partial, out / "field.npy")
        if self.replay is not None:
            self.replay.write(out / "replay.npz", dt)
        # Last, so that a summary.json present means the whole result is there.
        _write_atomic(out / "summary.json", json.dumps(self.summary, indent=2, sort_keys=True) + "\n")
        return out


def _csv(rows: list[list[str]]) -> str:
    return "\n".join(",".join(row) for row in rows) + "\n"


def _write_atomic(path: Path, text: str) -> None:
    partial = path.with_name(path.name + ".partial")
    partial.write_text(text)
    os.replace(partial, path)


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
    """
    check_clock(scenario, realtime_speed is not None)
    return asyncio.run(_run_in_memory(scenario, progress, hosts, realtime_speed))


async def _run_in_memory(scenario: Scenario, progress: Progress | None, n_hosts: int, realtime_speed) -> RunResult:
    started = time.perf_counter()
    hub = MemoryHub()
    run_name = new_run_name(scenario)
    recorder = Recorder(scenario, MemoryTransport(hub), run_name)
    hosts = [
        RobotHost(scenario, ids, MemoryTransport(hub), run_name, host_id, realtime_speed)
        for host_id, ids in enumerate(split_robots(scenario.robots.count, n_hosts))
    ]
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
        metrics = Metrics(2.0 * scenario.robots.radius_m, n)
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
            **_lateness(robots),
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


def _lateness(robots: list[dict]) -> dict:
    """How far the robots fell behind a real-time clock: the fraction of their rounds that
    started more than a round late, the longest lateness in simulated seconds, and the most
    simulated seconds a robot ran ahead of a neighbour in another process (None for all under
    the lockstep clock, where nothing is late)."""
    rounds = sum(c["clock_rounds"] for c in robots)
    if not rounds:
        return {"late_rounds_fraction": None, "longest_late_s": None, "longest_lead_s": None}
    return {
        "late_rounds_fraction": sum(c["late_rounds"] for c in robots) / rounds,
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
        "wall_time_s": wall,
        "sim_speed": simulated / wall if wall > 0 else None,
        **step_wall_figures(step_ends, int(round(STEP_WINDOW_S / scenario.run.dt_s))),
    }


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


__all__ = ["RunResult", "run_scenario", "robot_params", "comparable", "split_robots", "Recorder"]
