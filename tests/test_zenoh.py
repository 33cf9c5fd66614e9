"""The Zenoh transport over real sessions on 127.0.0.1: delivery, order, presence, processes, closing."""

from __future__ import annotations

import asyncio
import multiprocessing
import socket
import threading
import time
import uuid

import numpy as np
import pytest
import pytest_asyncio

from transport import keys
from transport.codec import LayerMessage, LayerShape
from transport.link import Mailroom, RobotLink, publish_together
from transport.radio import Radio
from transport.zenoh import TransportError, ZenohTransport, open_client, open_router


@pytest.fixture
def router():
    """A router session on a free port: (session, endpoint)."""
    session, endpoint = open_router()
    try:
        yield session, endpoint
    finally:
        session.close()


@pytest_asyncio.fixture
async def hub(router):
    """The test's side of the router session, on this test's event loop."""
    async with ZenohTransport(router[0], owns_session=False) as transport:
        yield transport


@pytest_asyncio.fixture
async def client(router):
    async with ZenohTransport(open_client(router[1])) as transport:
        yield transport
    assert transport.session.is_closed()


@pytest.fixture
def run():
    return f"test-{uuid.uuid4().hex[:8]}"


async def eventually(predicate, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.005)


async def until_arrived(transport: ZenohTransport, predicate, timeout: float = 5.0) -> None:
    async with asyncio.timeout(timeout):
        while not predicate():
            await transport.arrived()


def numbered(i: int) -> bytes:
    """A 1 KB payload that carries its sequence number."""
    return i.to_bytes(4, "little") + bytes(1020)


def sequence(payload: bytes) -> int:
    return int.from_bytes(payload[:4], "little")


def unused_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@pytest.mark.asyncio
async def test_messages_cross_on_the_loop_thread_and_stay_in_their_run(hub, client, run):
    loop_thread = threading.get_ident()
    heard, other_run, back = [], [], []
    hub.subscribe(keys.robot_messages(run), lambda k, p: heard.append((k, p, threading.get_ident())))
    hub.subscribe(keys.robot_messages("another-run"), lambda k, p: other_run.append(k))
    client.subscribe(keys.clock_key(run), lambda k, p: back.append((k, p, threading.get_ident())))
    sent = {
        keys.robot_key(run, 1, "planning"): b"\x00plan\xff",
        keys.robot_key(run, 2, "information"): b"info",
    }
    await eventually(lambda: all(client.heard_elsewhere(key) for key in sent))
    await eventually(lambda: hub.heard_elsewhere(keys.clock_key(run)))

    for key, payload in sent.items():
        client.publish(key, payload)
    hub.publish(keys.clock_key(run), b"tick")
    await until_arrived(hub, lambda: len(heard) == 2)
    await until_arrived(client, lambda: len(back) == 1)
    await asyncio.sleep(0.1)

    assert {k: p for k, p, _ in heard} == sent
    assert back == [(keys.clock_key(run), b"tick", loop_thread)]
    assert {thread for _, _, thread in heard} == {loop_thread}
    assert other_run == [] and hub.callback_errors == 0


@pytest.mark.asyncio
async def test_many_messages_all_arrive_in_order_per_publisher(hub, client, run):
    count = 2000
    received: dict[str, list[int]] = {}
    hub.subscribe(keys.robot_messages(run), lambda k, p: received.setdefault(k, []).append(sequence(p)))
    publishers = [keys.robot_key(run, 1, "planning"), keys.robot_key(run, 2, "planning")]
    await eventually(lambda: all(client.heard_elsewhere(key) for key in publishers))

    for i in range(count):
        client.publish(publishers[i % 2], numbered(i))
    await until_arrived(hub, lambda: sum(map(len, received.values())) == count)

    assert received[publishers[0]] == list(range(0, count, 2))
    assert received[publishers[1]] == list(range(1, count, 2))


@pytest.mark.asyncio
async def test_a_subscriber_of_another_session_is_heard_elsewhere_and_ones_own_is_not(hub, client, run):
    key = keys.robot_key(run, 1, "planning")
    client.subscribe(keys.robot_messages(run), lambda k, p: None, remote_only=True)
    elsewhere = hub.subscribe(keys.robot_messages(run), lambda k, p: None)
    await eventually(lambda: client.heard_elsewhere(key))
    elsewhere.undeclare()
    await eventually(lambda: not client.heard_elsewhere(key))


def test_client_without_router_fails_fast():
    endpoint = f"tcp/127.0.0.1:{unused_port()}"
    started = time.monotonic()
    with pytest.raises(TransportError, match="start the swarm") as error:
        open_client(endpoint)
    assert time.monotonic() - started < 5.0
    assert endpoint in str(error.value)


@pytest.mark.asyncio
async def test_presence_shows_join_for_early_and_late_watchers_and_leave_on_close(hub, router, run):
    joined, left = [], []
    hub.watch_presence(f"{keys.PREFIX}/{run}/alive/*", joined.append, left.append)
    robot = ZenohTransport(open_client(router[1]))
    try:
        robot.declare_presence(keys.alive_key(run, 3))
        await until_arrived(hub, lambda: joined == [keys.alive_key(run, 3)])

        late_joined = []
        async with ZenohTransport(open_client(router[1])) as late:
            late.watch_presence(f"{keys.PREFIX}/{run}/alive/*", late_joined.append, lambda key: None)
            await until_arrived(late, lambda: late_joined == [keys.alive_key(run, 3)])
    finally:
        robot.close()
    closed_at = time.monotonic()
    await until_arrived(hub, lambda: left == [keys.alive_key(run, 3)], timeout=1.0)
    assert time.monotonic() - closed_at < 1.0


@pytest.mark.asyncio
async def test_a_client_is_told_when_its_link_to_the_router_closes(run):
    session, endpoint = open_router()
    router_zid = str(session.zid())
    lost = []
    try:
        async with ZenohTransport(open_client(endpoint)) as robot:
            robot.watch_links(lost.append)
            await asyncio.sleep(0.2)
            assert lost == []
            session.close()
            await until_arrived(robot, lambda: lost == [router_zid], timeout=10.0)
    finally:
        if not session.is_closed():
            session.close()


def _send_until(endpoint: str, key: str, stop: threading.Event, sent: list[int]) -> None:
    async def main():
        async with ZenohTransport(open_client(endpoint)) as sender:
            while not stop.is_set():
                sender.publish(key, b"x" * 1_000_000)
                sent[0] += 1

    asyncio.run(main())


def test_a_router_closes_while_a_sender_is_blocked_on_a_busy_receiver(run):
    """A receiver that takes no samples (busy) blocks the reliable sends to it; closing the router
    must still succeed and free the sender, not hold both for as long as a send may wait."""
    session, endpoint = open_router()
    key = keys.robot_key(run, 0, "planning")
    busy = open_client(endpoint)
    stop, sent, released = threading.Event(), [0], threading.Event()
    sender = threading.Thread(target=_send_until, args=(endpoint, key, stop, sent), daemon=True)
    try:
        busy.declare_subscriber(key, lambda sample: released.wait())
        sender.start()
        deadline = time.monotonic() + 10.0
        while sent[0] < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
        stop.set()
        session.close()
        sender.join(15.0)
        assert not sender.is_alive()
    finally:
        stop.set()
        released.set()
        if not session.is_closed():
            session.close()
        busy.close()
        sender.join(15.0)


def _publish_from_child(endpoint: str, run: str, count: int) -> None:
    asyncio.run(_child_publishes(endpoint, run, count))


async def _child_publishes(endpoint: str, run: str, count: int) -> None:
    async with ZenohTransport(open_client(endpoint)) as transport:
        key = keys.robot_key(run, 7, "planning")
        await eventually(lambda: transport.heard_elsewhere(key), timeout=10.0)
        for i in range(count):
            transport.publish(key, numbered(i))


@pytest.mark.asyncio
async def test_a_spawned_process_publishes_to_the_router(hub, router, run):
    count = 500
    received = []
    hub.subscribe(keys.robot_messages(run), lambda k, p: received.append(sequence(p)))
    spawn = multiprocessing.get_context("spawn")
    child = spawn.Process(target=_publish_from_child, args=(router[1], run, count))
    child.start()
    try:
        await until_arrived(hub, lambda: len(received) == count, timeout=15.0)
        await asyncio.to_thread(child.join, 10.0)
        assert child.exitcode == 0
    finally:
        if child.is_alive():
            child.kill()
        child.join()
    assert received == list(range(count))


@pytest.mark.asyncio
async def test_callback_errors_are_counted_and_delivery_goes_on(hub, client, run):
    good = []

    def fragile(key, payload):
        if payload == b"bad":
            raise ValueError("boom")
        good.append(payload)

    hub.subscribe(keys.robot_messages(run), fragile)
    key = keys.robot_key(run, 1, "planning")
    await eventually(lambda: client.heard_elsewhere(key))
    for payload in (b"bad", b"ok", b"bad", b"ok"):
        client.publish(key, payload)
    await until_arrived(hub, lambda: len(good) == 2)
    assert hub.callback_errors == 2


@pytest.mark.asyncio
async def test_close_is_final_idempotent_and_leaves_shared_sessions_open(run):
    session, endpoint = open_router()
    async with ZenohTransport(session) as owner:
        guest = ZenohTransport(session, owns_session=False)
        guest.subscribe(keys.robot_messages(run), lambda k, p: None)
        guest.declare_presence(keys.alive_key(run, 1))
        guest.close()
        guest.close()
        assert not session.is_closed()
        owner.publish(keys.robot_key(run, 1, "planning"), b"still open")
        with pytest.raises(TransportError):
            guest.publish(keys.robot_key(run, 1, "planning"), b"refused")
        await asyncio.wait_for(guest.arrived(), 0.1)
    owner.close()
    assert owner.closed and session.is_closed()
    with pytest.raises(TransportError):
        owner.publish(keys.robot_key(run, 1, "planning"), b"refused")
    with pytest.raises(TransportError):
        owner.subscribe(keys.robot_messages(run), lambda k, p: None)


@pytest.mark.asyncio
async def test_a_mailroom_keeps_its_robots_messages_at_once_and_hears_only_other_processes(router, run):
    """Two sessions stand for two host processes: a robot's message is in its own mailroom as
    soon as it is published, and only once (Zenoh does not send it back), and reaches the
    other process's mailroom through the router."""
    shapes = {"planning": LayerShape(8, 4, diagonal=False)}
    radio = Radio(comm_radius_m=100.0, alpha=0.0, n_robots=2, seed=0)
    async with ZenohTransport(open_client(router[1])) as here, ZenohTransport(open_client(router[1])) as there:
        mine, theirs = Mailroom(here, run, shapes, 2), Mailroom(there, run, shapes, 2)
        sender = RobotLink(mine, 0, radio)
        # The mailroom's own subscriber matches at once; wait until the router knows the other
        # process's: a probe it subscribed to after its mailroom gets through.
        probe, probed = f"{keys.PREFIX}/{run}/probe", []
        there.subscribe(probe, lambda k, p: probed.append(p))
        async with asyncio.timeout(10):
            while not probed:
                here.publish(probe, b"?")
                await asyncio.sleep(0.02)
        plan = LayerMessage(
            0, "planning", 3, np.zeros(2), np.zeros(0, dtype=np.int64), np.arange(1, 8), np.zeros((7, 4)),
            np.zeros((0, 7), dtype=bool), np.zeros((0, 4)), np.zeros((0, 4, 4)),
        )
        publish_together([sender], [plan])
        assert mine.round(1, 3)[0] == [plan]
        await until_arrived(there, lambda: len(theirs.round(1, 3)[0]) == 1)
        await asyncio.sleep(0.2)
        assert mine.round(1, 3)[0] == [plan] and mine.messages_rejected == 0
        assert theirs.round(1, 3)[0][0] is not plan and theirs.messages_rejected == 0
        mine.close()
        theirs.close()
