"""A swarm over Zenoh across processes: same results as in one process, robust to bad traffic
and to a robot host that is killed, and nothing left running afterwards."""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import re
import signal
import threading
import time

import msgpack
import numpy as np

from sim.run.launch import LAUNCHER_TIMEOUT_S, HostSpec, run_distributed, serve_host, spec_key
from sim.run.summary import comparable
from sim.run.runner import run_scenario
from sim.scenario import format_ids
from transport.codec import decode_record, encode, encode_record
from transport.keys import clock_key, robot_key, telemetry_key
from transport.zenoh import TransportError, ZenohTransport, open_client, open_router

from conftest import announced_run, free_endpoint
from test_transport import message


def without_transport_counters(summary):
    return {k: v for k, v in comparable(summary).items() if k not in ("messages_rejected", "records_rejected")}


def test_memory_and_zenoh_over_one_and_four_processes_give_identical_results(tiny_scenario):
    scenario = tiny_scenario()
    memory = run_scenario(scenario)
    for processes in (1, 4):
        zenoh = run_distributed(scenario, processes)
        assert comparable(zenoh.summary) == comparable(memory.summary), f"{processes} processes"
        np.testing.assert_array_equal(zenoh.trajectories, memory.trajectories)


def test_two_runs_at_once_do_not_hear_each_other(tiny_scenario):
    scenarios = [tiny_scenario(**{"scenario.seed": seed}) for seed in (5, 6)]
    results = {}
    threads = [threading.Thread(target=lambda s=s: results.__setitem__(s.scenario.seed, run_distributed(s, 2))) for s in scenarios]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(120)
    for scenario in scenarios:
        alone = run_scenario(scenario)
        assert comparable(results[scenario.scenario.seed].summary) == comparable(alone.summary)


def _bad_control_records(run: str) -> list[tuple[str, bytes]]:
    """(key, payload) of control records that are not what their key carries: telemetry without
    robots, with robots out of range, with wrong-shaped positions, a final report without
    counters; clock records of another form; announcements of a run that is no key chunk."""
    step = {"host": 0, "step": 3, "robots": np.array([0, 1]), "positions": np.zeros((2, 2))}
    telemetry = [
        {k: v for k, v in step.items() if k != "robots"},
        {**step, "robots": np.array([0, 99])},
        {**step, "positions": np.zeros((3, 2))},
        {**step, "positions": np.full((2, 2), np.nan)},
        {**step, "visited_cells": np.zeros(3, dtype=np.int64)},
        {"host": 0, "final": {"0": {"messages_sent": 1}}},
    ]
    clock = [{"stop_after": 2, "done": True}, {"stop_after": "soon"}, {"done": False}]
    spec = [{"run": "a/b", "source": "x", "scenario": {}, "realtime_speed": 0.0}, {"run": run}]
    return ([(telemetry_key(run, 0), encode_record(r)) for r in telemetry] + [(clock_key(run), encode_record(r)) for r in clock]
            + [(spec_key(run), encode_record(r)) for r in spec])


def _attack(endpoint: str, stop: threading.Event, sent: list[int]) -> None:
    """Publish every kind of bad payload on the robots' keys of whatever run the hub announces,
    and bad control records on its telemetry, clock and announcement keys; an oversize payload
    once per robot (a stream of them tests only Zenoh's congestion control, not the checks)."""

    async def main():
        async with announced_run(endpoint, stop) as (attacker, run):
            if attacker is None:
                return
            good = encode(message(sender=0, recipients=(1,), layer="planning", dim=4))
            body = msgpack.unpackb(good, raw=False)
            wrong_version = msgpack.packb({**body, "v": 7}, use_bin_type=True)
            nan = msgpack.packb({**body, "e": {**body["e"], "b": np.full(len(body["e"]["b"]) // 8, np.nan).tobytes()}}, use_bin_type=True)
            inf = msgpack.packb({**body, "L": {**body["L"], "b": np.full(len(body["L"]["b"]) // 8, np.inf).tobytes()}}, use_bin_type=True)
            bad_shape = msgpack.packb({**body, "e": {**body["e"], "s": [1, 1, 4]}}, use_bin_type=True)
            payloads = [os.urandom(200), good[: len(good) // 2], wrong_version, nan, inf, bad_shape]
            control = _bad_control_records(run)
            for robot in range(4):
                attacker.publish(robot_key(run, robot, "planning"), b"\x00" * (17 * 1024 * 1024))
                sent[0] += 1
            while not stop.is_set():
                for robot in range(4):
                    for layer in ("planning", "information", "goal"):
                        for payload in payloads:
                            attacker.publish(robot_key(run, robot, layer), payload)
                            sent[0] += 1
                for key, payload in control:
                    attacker.publish(key, payload)
                await asyncio.sleep(0.05)

    asyncio.run(main())


def test_bad_traffic_is_rejected_and_changes_nothing(tiny_scenario):
    scenario = tiny_scenario()
    clean = run_scenario(scenario)
    endpoint = free_endpoint()
    stop, sent = threading.Event(), [0]
    attacker = threading.Thread(target=_attack, args=(endpoint, stop, sent))
    attacker.start()
    try:
        attacked = run_distributed(scenario, 2, listen=endpoint)
    finally:
        stop.set()
        attacker.join(30)
    assert not attacker.is_alive(), "the attacker's sends were still blocked 30 s after the run"
    assert sent[0] > 0
    assert attacked.summary["messages_rejected"] > 0
    rejected = attacked.summary["records_rejected"]
    assert rejected["telemetry"] > 0 and rejected["clock"] > 0, rejected
    assert attacked.summary["complete"] and not attacked.summary["stopped_by_other_clock"]
    assert without_transport_counters(attacked.summary) == without_transport_counters(clean.summary)
    np.testing.assert_array_equal(attacked.trajectories, clean.trajectories)


def test_a_stop_from_another_publisher_ends_the_run_incomplete_instead_of_hanging(tiny_scenario):
    """Without access control a client can tell the hosts to stop; the launcher, which alone
    keeps the clock, ends the run where they stopped, marked incomplete and saying why."""
    scenario = tiny_scenario(**{"run.duration_s": 30.0})
    endpoint = free_endpoint()

    async def stop_the_hosts():
        session = None
        while session is None:
            try:
                session = open_client(endpoint)
            except TransportError:
                await asyncio.sleep(0.02)
        with ZenohTransport(session) as attacker:
            runs = []
            attacker.subscribe(spec_key("*"), lambda key, payload: runs.append(decode_record(payload)["run"]))
            while not runs:
                await asyncio.sleep(0.01)
            attacker.publish(clock_key(runs[0]), encode_record({"stop_after": 20}))

    attacker = threading.Thread(target=asyncio.run, args=(stop_the_hosts(),))
    attacker.start()
    result = run_distributed(scenario, 2, listen=endpoint)
    attacker.join(30)
    summary = result.summary
    assert summary["stopped_by_other_clock"] and not summary["complete"]
    assert summary["duration_s"] <= 2.1 and summary["records_rejected"]["clock"] == 1


def test_killing_a_robot_host_stops_the_run_where_it_died(tiny_scenario):
    """The lost robots are named, what was recorded before is kept, marked incomplete; no step
    after the loss is made up from the survivors."""
    scenario = tiny_scenario(**{"run.duration_s": 12.0})
    killed = []

    def kill_one(time_s, sample):
        if time_s >= 2.0 and not killed:
            victim = multiprocessing.active_children()[0]
            os.kill(victim.pid, signal.SIGKILL)
            killed.append(time_s)

    result = run_distributed(scenario, 2, progress=kill_one)
    assert killed
    summary = result.summary
    assert summary["robots_lost"] in ([0, 2], [1, 3]) and not summary["complete"]
    assert killed[0] <= summary["duration_s"] < 12.0
    assert len(result.trajectories) == round(summary["duration_s"] / 0.1) + 1


def _processes_tagged(tag: str, command_part: str = "") -> list[int]:
    """Pids of live processes whose environment carries `tag` (the children inherit it) and
    whose command line contains `command_part`."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/environ", "rb") as handle:
                    tagged = tag.encode() in handle.read()
                with open(f"/proc/{entry}/cmdline", "rb") as handle:
                    matches = command_part.encode() in handle.read()
            except OSError:
                continue
            if tagged and matches:
                found.append(int(entry))
    return found


def _cli_run_under_way(out, tag):
    """`gbpswarm run` of the demo over two host processes into `out`, its children tagged with
    `tag` in their environment, once it has simulated 2 s: (process, its stderr so far, the
    thread reading it)."""
    import subprocess
    import sys

    env = {**os.environ, tag.split("=")[0]: tag.split("=")[1]}
    command = [sys.executable, "-m", "sim.cli", "run", "scenarios/demo.toml", "--processes", "2", "--duration", "300",
               "--out", str(out)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    seen = bytearray()
    reader = threading.Thread(target=lambda: [seen.extend(chunk) for chunk in iter(lambda: process.stderr.read1(4096), b"")])
    reader.start()
    deadline = time.monotonic() + 60
    while not re.search(rb"\| *[2-9]\d*/300 sim s", bytes(seen)) and time.monotonic() < deadline:
        time.sleep(0.1)
    if not re.search(rb"\| *[2-9]\d*/300 sim s", bytes(seen)):
        process.kill()
        raise AssertionError(seen.decode(errors="replace")[-500:])
    return process, seen, reader


def test_sigint_stops_a_multi_process_run_keeping_its_results(tmp_path):
    import json
    import uuid

    tag = f"GBPSWARM_TEST_TAG={uuid.uuid4().hex}"
    out = tmp_path / "run"
    process, seen, reader = _cli_run_under_way(out, tag)
    try:
        process.send_signal(signal.SIGINT)
        stopped = time.monotonic()
        while _processes_tagged(tag, "spawn_main") and time.monotonic() - stopped < 10:
            time.sleep(0.05)
        hosts_gone = time.monotonic() - stopped
        process.wait(timeout=30)
        launcher_gone = time.monotonic() - stopped
    finally:
        if process.poll() is None:
            process.kill()
    assert hosts_gone < 5.0, f"robot hosts still running {hosts_gone:.1f} s after SIGINT"
    assert launcher_gone < 15.0, f"the launcher took {launcher_gone:.1f} s to write its results and exit"
    reader.join(10)
    assert process.returncode == 130, seen.decode(errors="replace")[-500:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and 0 < summary["duration_s"] < 300
    assert len((out / "timeseries.csv").read_text().splitlines()) >= 2
    deadline = time.monotonic() + 5
    while _processes_tagged(tag) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_tagged(tag) == []


def test_a_host_killed_mid_run_fails_the_run_with_exit_3(tmp_path):
    """SIGKILL of one of two host processes: the launcher says which robots were lost and when,
    stops, keeps what it recorded marked incomplete, and exits 3; nothing is left running."""
    import json
    import uuid

    tag = f"GBPSWARM_TEST_TAG={uuid.uuid4().hex}"
    out = tmp_path / "run"
    process, seen, reader = _cli_run_under_way(out, tag)
    try:
        os.kill(_processes_tagged(tag, "spawn_main")[0], signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    reader.join(10)
    error = seen.decode(errors="replace")
    assert process.returncode == 3, error[-500:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["robots_lost"] and 2 <= summary["duration_s"] < 300
    assert f"robots {format_ids(summary['robots_lost'])} were lost" in error
    deadline = time.monotonic() + 5
    while _processes_tagged(tag) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_tagged(tag) == []


def test_hosts_leave_within_seconds_when_their_launcher_is_killed(tmp_path):
    """SIGKILL of the launcher (no chance to tell its hosts): the hosts see its presence go and
    stop."""
    import uuid

    tag = f"GBPSWARM_TEST_TAG={uuid.uuid4().hex}"
    process, seen, reader = _cli_run_under_way(tmp_path / "run", tag)
    try:
        assert len(_processes_tagged(tag, "spawn_main")) == 2
        process.kill()
        killed = time.monotonic()
        while _processes_tagged(tag, "spawn_main") and time.monotonic() - killed < 15:
            time.sleep(0.05)
        hosts_gone = time.monotonic() - killed
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(timeout=30)
        reader.join(10)
    assert hosts_gone < 5.0, f"robot hosts still running {hosts_gone:.1f} s after their launcher was killed"


def test_a_launcher_whose_joiners_never_come_gives_up_after_its_timeout(tmp_path):
    """Robots 3-5 are never joined: after --join-timeout the run fails saying which robots to
    start and how, without a traceback, and its local host leaves with it."""
    import subprocess
    import sys
    import uuid

    tag = f"GBPSWARM_TEST_TAG={uuid.uuid4().hex}"
    env = {**os.environ, tag.split("=")[0]: tag.split("=")[1]}
    command = [sys.executable, "-m", "sim.cli", "launch", "scenarios/demo.toml", "--listen", free_endpoint(),
               "--local", "3", "--join-timeout", "2", "--out", str(tmp_path / "run")]
    started = time.monotonic()
    process = subprocess.run(command, env=env, capture_output=True, text=True, timeout=60)
    assert process.returncode == 1 and time.monotonic() - started < 30, process.stderr[-500:]
    assert "robots 3-5 never joined" in process.stderr and "gbpswarm join --connect" in process.stderr
    assert "Traceback" not in process.stderr, process.stderr[-1500:]
    deadline = time.monotonic() + 5
    while _processes_tagged(tag) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _processes_tagged(tag) == []


def test_a_host_whose_launcher_is_already_gone_leaves(tiny_scenario):
    """A host that starts after its launcher died finds no launcher token that could vanish: it
    leaves after LAUNCHER_TIMEOUT_S instead of waiting for the run for ever."""
    scenario = tiny_scenario()
    session, endpoint = open_router()
    try:
        spec = HostSpec(scenario.to_dict(), scenario.source, (0, 1), endpoint, "run-without-launcher")
        started = time.monotonic()
        asyncio.run(asyncio.wait_for(serve_host(spec), LAUNCHER_TIMEOUT_S + 30))
        assert time.monotonic() - started < LAUNCHER_TIMEOUT_S + 10
    finally:
        session.close()


def _listen_to_robots(endpoint: str, stop: threading.Event, heard: list[tuple[float, int, str, int]]) -> None:
    """Note (arrival time, sender, layer, round) of every robot message of the run the hub
    announces, as an outsider on the network hears them."""
    from transport.keys import parse_robot_key, robot_messages

    async def main():
        async with announced_run(endpoint, stop) as (listener, run):
            if listener is None:
                return

            def note(key, payload):
                _, sender, layer = parse_robot_key(key)
                heard.append((time.monotonic(), sender, layer, msgpack.unpackb(payload, raw=False)["r"]))

            listener.subscribe(robot_messages(run), note)
            while not stop.is_set():
                await asyncio.sleep(0.02)

    asyncio.run(main())


def test_a_mixed_swarm_in_real_time_publishes_at_each_robots_own_cadence(tiny_scenario):
    """Robots 0 and 2 update their Information layers every 0.5 s, robots 1 and 3 every 2 s; the
    clocks of robots 2 and 3 run 0.25 s behind. Heard over Zenoh, each robot's Information
    updates begin its own period apart, and a late robot's messages of a round come a quarter
    of a second after those of the same round of the others (a lead of 0.5 s lets them)."""
    scenario = tiny_scenario(**{
        "run.duration_s": 5.0, "robots.information_periods_s": "0.5,2", "robots.clock_offsets_s": "0,0,0.25,0.25",
        "run.realtime_lead_s": 0.5,
    })
    endpoint = free_endpoint()
    stop, heard = threading.Event(), []
    listener = threading.Thread(target=_listen_to_robots, args=(endpoint, stop, heard))
    listener.start()
    try:
        result = run_distributed(scenario, 2, listen=endpoint, realtime_speed=1.0)
    finally:
        stop.set()
        listener.join(30)
    assert result.summary["complete"]
    rounds = scenario.gbp.iterations
    for robot, period in ((0, 0.5), (1, 2.0), (2, 0.5), (3, 2.0)):
        updates = {}
        for at, sender, layer, round_index in heard:
            if sender == robot and layer == "information":
                updates.setdefault(round_index // rounds, at)  # the first message heard of each update
        steps = sorted(updates)
        assert len(steps) >= int(4.0 / period), (robot, steps)
        assert np.diff(steps).tolist() == [round(period / scenario.run.dt_s)] * (len(steps) - 1), (robot, steps)
        gaps = np.diff([updates[step] for step in steps])
        assert abs(np.median(gaps) - period) < 0.1, (robot, gaps)
    plans = {(sender, round_index): at for at, sender, layer, round_index in heard if layer == "planning"}
    for late, early in ((2, 0), (3, 1)):
        lags = [plans[(late, g)] - plans[(early, g)] for g in range(rounds, int(4.5 / scenario.run.dt_s) * rounds) if (late, g) in plans and (early, g) in plans]
        assert len(lags) > 100 and abs(np.median(lags) - 0.25) < 0.08, (late, np.median(lags))


def test_a_host_on_a_slower_cpu_holds_the_others_back_to_the_lead(tiny_scenario):
    """The host of robot 0 takes 30 ms longer over each batch of rounds (a round is 20 ms at
    speed 1), so it falls seconds behind its clock; the other host waits for it and stays at
    most `run.realtime_lead_s` (and a round) ahead of it, waiting, which the warning names,
    while with a lead of 5 s the other host never waits, runs on, and its robots get further
    ahead of their neighbours than 0.5 s."""
    from sim.cli import lateness_text

    for lead_s, bound in ((0.2, lambda lead: lead <= 0.2 + 0.021), (5.0, lambda lead: lead > 0.5)):
        scenario = tiny_scenario(**{
            "run.duration_s": 4.0, "faults.stall_ms": 30.0, "faults.stall_robots": "0", "run.realtime_lead_s": lead_s,
        })
        summary = run_distributed(scenario, 2, realtime_speed=1.0).summary
        assert summary["complete"] and summary["longest_late_s"] > 1.0, lead_s
        assert bound(summary["longest_lead_s"]), (lead_s, summary["longest_lead_s"])
        assert summary["collisions"] == 0, lead_s
        if lead_s < 1.0:
            assert summary["waited_rounds_fraction"] > 0.1 and "after waiting for neighbours in other processes" in lateness_text(summary)
        else:
            assert summary["waited_rounds_fraction"] == 0.0 and "waited" not in lateness_text(summary)
