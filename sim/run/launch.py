"""A swarm over Zenoh: robot hosts in their own processes (or on other machines), one launcher.

The launcher opens a router session (the hub), announces the run (its name and scenario) on
`gbpswarm/<run>/spec`, starts its local robot-host processes with the spawn method, records
their telemetry and writes the results. A host opens a client session to the hub, declares a
liveliness token per robot, waits until every robot of the run is present (so nobody publishes
before everyone listens), and runs its robots in lockstep with the others (sim.run.host). When a
host dies its tokens vanish: the launcher fails the run where their robots stopped reporting.
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from transport.codec import CodecError, decode_record, encode_record
from transport.keys import PREFIX, alive_key, host_keys, launcher_key
from transport.zenoh import TlsFiles, TransportError, ZenohTransport, access_control, open_client, open_router

from .certs import WATCH, LaunchCertificates, certificate_files, host_name, launch_certificates
from .host import RobotHost
from .settings import check_clock, check_reports
from .records import RecordError, spec_record
from .recorder import Progress, Recorder, stop_on_signals
from .results import RunResult
from .runner import new_run_name, split_robots
from ..scenario import Scenario, format_ids, scenario_from_dict

DEFAULT_LISTEN = "tcp/127.0.0.1:0"
DEFAULT_TLS_LISTEN = "tls/127.0.0.1:0"
ANNOUNCE_PERIOD_S = 0.25
# A joiner's first run on a machine compiles the numba kernels before its robots show up.
JOIN_TIMEOUT_S = 60.0
LOCAL_START_TIMEOUT_S = 120.0
LAUNCHER_TIMEOUT_S = 10.0


def spec_key(run: str) -> str:
    return f"{PREFIX}/{run}/spec"


def alive_robot(key: str) -> int | None:
    """The robot id of a presence key `gbpswarm/<run>/alive/<id>`."""
    tail = key.rsplit("/", 1)[-1]
    return int(tail) if tail.isdigit() else None


@dataclass(frozen=True)
class HostSpec:
    """Everything a robot-host process needs, picklable for the spawn start method."""

    scenario: dict
    source: str
    robots: tuple[int, ...]
    connect: str
    run_name: str
    realtime_speed: float | None = None
    tls: TlsFiles | None = None


def host_id(robots) -> int:
    """A Zenoh host's id, which names its telemetry key: its first robot."""
    return min(robots)


def host_process(spec: HostSpec) -> None:
    """Entry point of a spawned robot-host process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the launcher stops its hosts itself
    asyncio.run(serve_host(spec))


class Presence:
    """Which robots of a run are present (their liveliness tokens), with an event set whenever
    that changes; `on_left(robot)` is told of each robot that leaves."""

    def __init__(self, transport: ZenohTransport, run_name: str, on_left: Callable[[int], None]):
        self.present: set[int] = set()
        self.changed = asyncio.Event()
        self._on_left = on_left
        transport.watch_presence(alive_key(run_name, "*"), self._joined, self._left)

    def _joined(self, key: str) -> None:
        robot = alive_robot(key)
        if robot is not None:
            self.present.add(robot)
            self.changed.set()

    def _left(self, key: str) -> None:
        robot = alive_robot(key)
        if robot is not None:
            self.present.discard(robot)
            self.changed.set()
            self._on_left(robot)


async def serve_host(spec: HostSpec) -> None:
    scenario = scenario_from_dict(spec.scenario, source=spec.source)
    with ZenohTransport(open_client(spec.connect, spec.tls)) as transport:
        host = RobotHost(scenario, spec.robots, transport, spec.run_name, host_id(spec.robots), spec.realtime_speed)
        try:
            presence = Presence(transport, spec.run_name, host.robot_left)

            def link_lost(zid: str) -> None:
                if host.launcher_done.is_set():
                    return  # the launcher closed the run, and its router with it
                host.fail(
                    TransportError(
                        f"the host of robots {format_ids(spec.robots)} lost its Zenoh link to {zid}: the messages on it"
                        " are lost and a lockstep run cannot go on without them (a process stalled, or the network failed)"
                    )
                )

            transport.watch_links(link_lost)

            launcher_seen = []

            def launcher_joined(key: str) -> None:
                launcher_seen.append(key)
                presence.changed.set()

            def launcher_left(key: str) -> None:
                host.launcher_gone()
                presence.changed.set()

            transport.watch_presence(launcher_key(spec.run_name), launcher_joined, launcher_left)
            # A launcher that died before this host looked leaves no token to vanish.
            if not await _wait_for(lambda: bool(launcher_seen) or host.launcher_done.is_set(), presence.changed, LAUNCHER_TIMEOUT_S):
                host.launcher_gone()
                return
            for robot in spec.robots:
                transport.declare_presence(alive_key(spec.run_name, robot))
            everyone = set(range(scenario.robots.count))
            # The launcher decides how long to wait for joiners (and fails the run); a host
            # waits as long as its launcher is there.
            await _wait_for(lambda: everyone <= presence.present or host.launcher_done.is_set(), presence.changed, math.inf)
            if not host.launcher_done.is_set():
                await host.run()
                await asyncio.wait_for(host.launcher_done.wait(), timeout=JOIN_TIMEOUT_S)
        finally:
            host.close()


async def _wait_for(condition: Callable[[], bool], changed: asyncio.Event, timeout_s: float) -> bool:
    """Wait until `condition()` holds, looking again whenever `changed` is set; False on timeout."""
    deadline = time.monotonic() + timeout_s
    while True:
        changed.clear()
        if condition():
            return True
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return False
        try:
            await asyncio.wait_for(changed.wait(), timeout=None if math.isinf(remaining) else remaining)
        except asyncio.TimeoutError:
            pass


def run_distributed(
    scenario: Scenario,
    processes: int,
    progress: Progress | None = None,
    listen: str = DEFAULT_LISTEN,
    local_robots: int | None = None,
    announce: Callable[[str, str, list[int]], None] | None = None,
    realtime_speed: float | None = None,
    join_timeout_s: float = JOIN_TIMEOUT_S,
    tls: Path | None = None,
) -> RunResult:
    """Run with `processes` local robot-host processes over Zenoh.

    The local processes host the first `local_robots` robots (all by default); the others must
    join from elsewhere (`gbpswarm join`). `announce(endpoint, run_name, missing_robots)` is
    called once the hub listens, so a user can be told what to type in another terminal.
    `realtime_speed` X runs on the wall clock, X times faster than real time (None: lockstep).
    If a joining robot is not present `join_timeout_s` after the local ones, the run fails (TransportError).
    With `tls`, a directory of certificates (sim.run.certs), every link is TLS with client
    certificates and each host may publish only on the keys of its robots.
    """
    check_clock(scenario, realtime_speed is not None)
    n = scenario.robots.count
    local = n if local_robots is None else local_robots
    hosts = split_robots(local, processes) if local else []
    check_reports(scenario, hosts)
    certificates = launch_certificates(tls, hosts) if tls is not None else None
    try:
        return asyncio.run(_launch(scenario, hosts, progress, listen, announce, realtime_speed, join_timeout_s, certificates))
    finally:
        if certificates is not None:
            certificates.close()


def _open_hub(listen: str, run_name: str, certificates: LaunchCertificates | None):
    if certificates is None:
        return open_router(listen)
    publishers = {name: host_keys(run_name, robots, host_id(robots)) for name, robots in certificates.hosts.items()}
    return open_router(listen, certificates.hub, access_control(publishers, [WATCH], f"{PREFIX}/**"))


async def _launch(scenario, hosts, progress, listen, announce, realtime_speed, join_timeout_s, certificates) -> RunResult:
    started = time.perf_counter()
    n = scenario.robots.count
    local = sum(len(ids) for ids in hosts)
    run_name = new_run_name(scenario)
    session, endpoint = _open_hub(listen, run_name, certificates)
    context = multiprocessing.get_context("spawn")
    workers: list[tuple[multiprocessing.Process, list[int]]] = []
    with ZenohTransport(session) as transport:
        host_robots = None if certificates is None else {host_id(robots): set(robots) for robots in certificates.hosts.values()}
        recorder = Recorder(scenario, transport, run_name, host_robots)
        presence = Presence(transport, run_name, recorder.robot_lost)
        transport.declare_presence(launcher_key(run_name))
        spec_record = encode_record(
            {"run": run_name, "scenario": scenario.to_dict(), "source": scenario.source, "realtime_speed": realtime_speed or 0.0}
        )
        announcer = asyncio.create_task(_announce(transport, run_name, spec_record))
        if announce is not None:
            announce(endpoint, run_name, list(range(local, n)))
        try:
            for ids in hosts:
                tls = certificates.local[tuple(ids)] if certificates is not None else None
                spec = HostSpec(scenario.to_dict(), scenario.source, tuple(ids), endpoint, run_name, realtime_speed, tls)
                worker = context.Process(target=host_process, args=(spec,), daemon=True)
                worker.start()
                workers.append((worker, ids))
            watcher = asyncio.create_task(_watch_workers(workers, recorder))
            joining = asyncio.create_task(_all_join(presence, n, local, run_name, endpoint, join_timeout_s, certificates is not None))
            try:
                with stop_on_signals(recorder):
                    return await recorder.record(progress, started, [watcher, joining])
            finally:
                watcher.cancel()
                joining.cancel()
        finally:
            announcer.cancel()
            recorder.close()
            _stop(workers, grace_s=2.0 if recorder.was_interrupted else 5.0)


async def _all_join(presence: Presence, n: int, local: int, run_name: str, endpoint: str, timeout_s: float, tls: bool) -> None:
    """The local robots present (their processes start however loaded the machine is), then every
    other robot within `timeout_s`, or the run fails saying which to start."""
    if not await _wait_for(lambda: set(range(local)) <= presence.present, presence.changed, LOCAL_START_TIMEOUT_S):
        missing = sorted(set(range(local)) - presence.present)
        raise TransportError(f"the local hosts of robots {format_ids(missing)} did not start within {LOCAL_START_TIMEOUT_S:g} s")
    if not await _wait_for(lambda: len(presence.present) >= n, presence.changed, timeout_s):
        missing = sorted(set(range(n)) - presence.present)
        certificates = " --tls DIR" if tls else ""
        raise TransportError(
            f"robots {format_ids(missing)} never joined run {run_name} within {timeout_s:g} s: start"
            f" `gbpswarm join --connect {endpoint} --robots {format_ids(missing)}{certificates}` (or give --join-timeout more time)"
        )


async def _announce(transport: ZenohTransport, run_name: str, record: bytes) -> None:
    """Tell joining hosts which run this is, until the run ends."""
    while True:
        transport.publish(spec_key(run_name), record)
        await asyncio.sleep(ANNOUNCE_PERIOD_S)


async def _watch_workers(workers, recorder: Recorder) -> None:
    """A host that died before reporting (crashed on start, killed) loses its robots."""
    while True:
        await asyncio.sleep(0.2)
        for worker, robots in workers:
            if worker.exitcode not in (None, 0):
                for robot in robots:
                    recorder.robot_lost(robot)


def _stop(workers, grace_s: float = 5.0) -> None:
    """Join every host process; terminate, then kill, any that does not end in time."""
    deadline = time.monotonic() + grace_s
    for worker, _ in workers:
        worker.join(max(0.0, deadline - time.monotonic()))
    for worker, _ in workers:
        if worker.is_alive():
            worker.terminate()
            worker.join(1.0)
        if worker.is_alive():
            worker.kill()
            worker.join(1.0)


def join(connect: str, robots: list[int], timeout_s: float = JOIN_TIMEOUT_S, tls: Path | None = None) -> None:
    """Host `robots` of the run announced by the hub at `connect`, in this process; with `tls`,
    a directory holding the swarm's ca.pem and this host's certificate (sim.run.certs)."""
    files = certificate_files(tls, host_name(robots)) if tls is not None else None
    asyncio.run(_join(connect, robots, timeout_s, files))


async def _join(connect: str, robots: list[int], timeout_s: float, tls: TlsFiles | None) -> None:
    found: list[dict] = []
    announced = asyncio.Event()
    with ZenohTransport(open_client(connect, tls)) as transport:

        def on_spec(key: str, payload: bytes) -> None:
            try:
                found.append(spec_record(decode_record(payload)))
            except (CodecError, RecordError):
                return
            announced.set()

        subscription = transport.subscribe(spec_key("*"), on_spec)
        await _wait_for(lambda: bool(found), announced, timeout_s)
        subscription.undeclare()
    if not found:
        raise TransportError(f"no swarm announced itself at {connect} within {timeout_s:.0f} s: start `gbpswarm launch` first")
    record = found[0]
    speed = record.get("realtime_speed") or None
    await serve_host(HostSpec(record["scenario"], record["source"], tuple(robots), connect, record["run"], speed, tls))
