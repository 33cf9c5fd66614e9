"""Authenticated runs over real Zenoh TLS on 127.0.0.1: certificates from `gbpswarm certs`, a
host publishes only on its robots' keys, clients without a certificate of the swarm's
authority are refused, and a run with --tls gives the results of an open one."""

from __future__ import annotations

import asyncio
import socket
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest
import zenoh

from sim.run.certs import WATCH, CertificateError, certificate_files, host_certificates, launch_certificates, make_certificates, robots_of
from sim.cli import main
from sim.run.launch import DEFAULT_TLS_LISTEN, run_distributed
from sim.run.summary import comparable
from sim.run.runner import run_scenario
from transport import keys
from transport.codec import encode, encode_record
from transport.zenoh import TransportError, ZenohTransport, _config, access_control, open_client, open_router

from conftest import announced_run
from test_transport import message


@pytest.fixture(scope="module")
def certificates(tmp_path_factory) -> Path:
    """A swarm's certificates: hosts of robots 2-3 and 4-6; another authority's host of 2-3."""
    directory = tmp_path_factory.mktemp("certs")
    make_certificates(directory, [[2, 3], [4, 5, 6]])
    make_certificates(directory / "other", [[2, 3]])
    return directory


def test_host_certificates_name_their_robots_and_local_ones_are_made_for_the_run(certificates):
    assert host_certificates(certificates) == {"robots-2-3": [2, 3], "robots-4-6": [4, 5, 6]}
    assert robots_of("robots-0-2,5") == [0, 1, 2, 5] and robots_of("watch") is None and robots_of("robots-x") is None
    launch = launch_certificates(certificates, [[0, 1], [2, 3]])
    minted = launch.local[(0, 1)].certificate
    assert launch.local[(2, 3)] == certificate_files(certificates, "robots-2-3")
    assert minted.exists() and minted.parent != certificates and minted.parent.stat().st_mode & 0o077 == 0
    assert set(launch.hosts) == {"robots-0-1", "robots-2-3", "robots-4-6"}
    launch.close()
    assert not minted.exists()
    with pytest.raises(CertificateError, match="robot 3 is named by two host certificates"):
        launch_certificates(certificates, [[3, 4]])


async def _heard_through_access_control(certificates: Path, publisher: str, puts: list[str], last: str) -> list[str]:
    """Keys the hub hears when the client with certificate `publisher` puts on each of `puts`,
    then on `last` as publisher `robots-2-3`, which is allowed and comes after them."""
    run = f"test-{uuid.uuid4().hex[:8]}"
    hosts = host_certificates(certificates)
    publishers = {name: keys.host_keys(run, robots, min(robots)) for name, robots in hosts.items()}
    session, endpoint = open_router(DEFAULT_TLS_LISTEN, certificate_files(certificates, "hub"), access_control(publishers, [WATCH], "gbpswarm/**"))
    heard: list[str] = []
    try:
        async with ZenohTransport(session) as hub:
            hub.subscribe(f"{keys.PREFIX}/{run}/**", lambda key, payload: heard.append(key))
            async with ZenohTransport(open_client(endpoint, certificate_files(certificates, publisher))) as client, ZenohTransport(
                open_client(endpoint, certificate_files(certificates, "robots-2-3"))
            ) as host:
                for key in puts:
                    client.publish(key.format(run=run), b"forged")
                deadline = time.monotonic() + 5.0
                while last.format(run=run) not in heard and time.monotonic() < deadline:
                    host.publish(last.format(run=run), b"sentinel")
                    await asyncio.sleep(0.05)
                await asyncio.sleep(0.2)
    finally:
        session.close()
    return sorted(set(heard))


@pytest.mark.asyncio
async def test_a_host_publishes_only_on_its_robots_keys_and_a_watcher_on_none(certificates):
    puts = ["gbpswarm/{run}/robot/0/planning", "gbpswarm/{run}/robot/2/planning", "gbpswarm/{run}/clock",
            "gbpswarm/{run}/telemetry/2", "gbpswarm/{run}/telemetry/4", "gbpswarm/{run}/robot/4/goal"]
    sentinel = "gbpswarm/{run}/robot/3/goal"
    host = await _heard_through_access_control(certificates, "robots-2-3", puts, sentinel)
    assert [key.split("/", 2)[2] for key in host] == ["robot/2/planning", "robot/3/goal", "telemetry/2"]
    watcher = await _heard_through_access_control(certificates, WATCH, puts, sentinel)
    assert [key.split("/", 2)[2] for key in watcher] == ["robot/3/goal"]


def test_clients_without_a_certificate_of_the_swarms_authority_are_refused(certificates):
    session, endpoint = open_router(DEFAULT_TLS_LISTEN, certificate_files(certificates, "hub"), access_control({}, [WATCH], "gbpswarm/**"))
    try:
        with pytest.raises(TransportError):
            open_client(endpoint, certificate_files(certificates / "other", "robots-2-3")).close()
        with pytest.raises(zenoh.ZError):
            settings = {"connect/endpoints": [endpoint], "transport/link/tls/root_ca_certificate": str(certificates / "ca.pem")}
            zenoh.open(_config("client", settings)).close()
        with pytest.raises(TransportError):
            open_client(endpoint.replace("tls/", "tcp/")).close()
        open_client(endpoint, certificate_files(certificates, WATCH)).close()
    finally:
        session.close()


def test_an_authenticated_run_gives_the_results_of_an_open_one(tiny_scenario, tmp_path):
    make_certificates(tmp_path, [])
    scenario = tiny_scenario()
    memory = run_scenario(scenario)
    secure = run_distributed(scenario, 2, listen=DEFAULT_TLS_LISTEN, tls=tmp_path)
    assert comparable(secure.summary) == comparable(memory.summary)
    np.testing.assert_array_equal(secure.trajectories, memory.trajectories)


def _forge(endpoint: str, files, stop: threading.Event, sent: list[int]) -> None:
    """With a certificate of the swarm for robots 4-6 (not in the run), publish well-formed
    Planning messages as robots 0-3, and reports of robot 0 on host 0's and on its own telemetry key."""

    async def main():
        async with announced_run(endpoint, stop, files) as (forger, run):
            if forger is None:
                return
            report = {"step": 1, "robots": np.array([0]), "positions": np.zeros((1, 2))}
            while not stop.is_set():
                for robot in range(4):
                    for round_index in range(1, 60):
                        forged = message(sender=robot, recipients=tuple(r for r in range(4) if r != robot), layer="planning",
                                         dim=4, round_index=round_index)
                        forger.publish(keys.robot_key(run, robot, "planning"), encode(forged))
                        sent[0] += 1
                forger.publish(keys.telemetry_key(run, 0), encode_record({**report, "host": 0}))
                forger.publish(keys.telemetry_key(run, 4), encode_record({**report, "host": 4}))
                await asyncio.sleep(0.05)

    asyncio.run(main())


def test_a_certified_host_cannot_speak_for_robots_it_does_not_host(tiny_scenario, tmp_path):
    """On an open hub the forger's messages reach the robots (and, not fitting, are rejected);
    with --tls the hub drops a host's puts on other robots' keys and the launcher its reports of
    other robots, and the run is the clean one."""
    make_certificates(tmp_path, [[4, 5, 6]])
    scenario = tiny_scenario()
    clean = run_scenario(scenario)

    def forged_run(protocol, files, tls):
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            endpoint = f"{protocol}/127.0.0.1:{probe.getsockname()[1]}"
        stop, sent = threading.Event(), [0]
        forger = threading.Thread(target=_forge, args=(endpoint, files, stop, sent))
        forger.start()
        try:
            return run_distributed(scenario, 2, listen=endpoint, tls=tls), sent[0]
        finally:
            stop.set()
            forger.join(30)

    open_hub, sent = forged_run("tcp", None, None)
    assert sent > 0 and open_hub.summary["messages_rejected"] > 0, "the forged messages did not reach an open hub's robots"
    assert open_hub.summary["complete"], "a forged report of robot 0 kept the open hub's run from its end"
    secure, sent = forged_run("tls", certificate_files(tmp_path, "robots-4-6"), tmp_path)
    assert sent > 0 and secure.summary["records_rejected"]["telemetry"] > 0
    assert secure.summary["messages_rejected"] == 0
    counters = ("records_rejected",)
    assert {k: v for k, v in comparable(secure.summary).items() if k not in counters} == {
        k: v for k, v in comparable(clean.summary).items() if k not in counters}
    np.testing.assert_array_equal(secure.trajectories, clean.trajectories)


def test_tls_options_that_do_not_fit_exit_2_before_anything_runs(certificates, tmp_path, capsys):
    out = tmp_path / "out"
    base = ["run", "scenarios/demo.toml", "--duration", "1", "--robots", "2", "--out", str(out), "--quiet"]
    assert main(base + ["--tls", str(certificates), "--listen", "tcp/127.0.0.1:0"]) == 2
    assert "not a tls/ endpoint" in capsys.readouterr().err
    assert main(base + ["--listen", "tls/127.0.0.1:0"]) == 2
    assert "--tls DIR" in capsys.readouterr().err
    assert main(base + ["--tls", str(certificates), "--transport", "memory"]) == 2
    assert main(base + ["--tls", str(tmp_path / "none")]) == 2
    assert "has no ca.pem" in capsys.readouterr().err
    assert main(["join", "--connect", "tls/127.0.0.1:9", "--robots", "2-4", "--tls", str(certificates)]) == 2
    assert "robots-2-4.pem" in capsys.readouterr().err
    assert not (out / "summary.json").exists()
