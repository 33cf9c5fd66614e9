"""The in-memory transport, key expressions, the codec and the mailroom's checks."""

from __future__ import annotations

import asyncio
import dataclasses
import re

import msgpack
import numpy as np
import pytest

from conftest import message_part
from transport import keys
from transport.codec import CodecError, LayerMessage, LayerShape, check, decode, encode, encoded_size
from transport.link import MAX_ROUNDS_AHEAD, Mailroom, RobotLink, publish_together, take_together
from transport.memory import MemoryHub, MemoryTransport
from transport.radio import Faults, Radio

SHAPES = {"information": LayerShape(10, 4, diagonal=True), "planning": LayerShape(8, 4, diagonal=False)}


def message(sender=1, recipients=(0, 2), n=3, layer="information", round_index=5, dim=4, carried=None):
    """A message of n variables to `recipients`, each getting all of them unless `carried` (r, n)
    says otherwise; its precisions diagonals or whole, as the layer sends them."""
    rng = np.random.default_rng(sender)
    r = len(recipients)
    carried = np.ones((r, n), dtype=bool) if carried is None else np.asarray(carried, dtype=bool)
    m = int(carried.sum())
    lam = np.full((m, dim), 2.0) if SHAPES[layer].diagonal else np.broadcast_to(np.eye(dim) * 2.0, (m, dim, dim)).copy()
    return LayerMessage(
        sender, layer, round_index, np.array([1.0, 2.0]), np.array(recipients, dtype=np.int64),
        np.arange(n, dtype=np.int64) * 2, np.zeros((0, dim)), carried, rng.normal(size=(m, dim)), lam,
    )


def test_codec_round_trip_is_exact():
    original = message()
    decoded = decode(encode(original), SHAPES)
    assert decoded.sender == 1 and decoded.layer == "information" and decoded.round == 5
    np.testing.assert_array_equal(decoded.eta, original.eta)
    np.testing.assert_array_equal(decoded.lam, original.lam)
    np.testing.assert_array_equal(decoded.variables, original.variables)
    np.testing.assert_array_equal(decoded.carried, original.carried)
    np.testing.assert_array_equal(decoded.recipients, original.recipients)


def test_each_recipient_gets_its_own_variables():
    """Recipient 0 gets variables 0 and 4, recipient 2 only 2: each part has its own variables
    and its own rows of the messages, the first recipient's first, through the codec too."""
    original = message(carried=[[True, False, True], [False, True, False]])
    for sent in (original, decode(encode(original), SHAPES)):
        first, second = message_part(sent, 0), message_part(sent, 2)
        assert first.variables.tolist() == [0, 4] and second.variables.tolist() == [2]
        np.testing.assert_array_equal(first.eta, original.eta[:2])
        np.testing.assert_array_equal(second.eta, original.eta[2:])
        assert first.mean is None and message_part(sent, 1) is None


def _tampered(field, value):
    body = msgpack.unpackb(encode(message()), raw=False)
    body[field] = value
    return msgpack.packb(body, use_bin_type=True)


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\x93garbage",
        encode(message())[:-7],
        _tampered("v", 99),
        _tampered("l", "nonsense"),
        _tampered("l", [1, 2]),
        _tampered("r", 1.5),
        _tampered("s", -1),
        _tampered("x", {"t": "<i8", "s": [3], "b": np.array([0, 2, 99], dtype="<i8").tobytes()}),
        _tampered("e", {"t": "<f8", "s": [6, 4], "b": np.full((6, 4), np.nan).tobytes()}),
        _tampered("e", {"t": "<f8", "s": [4, 4], "b": np.zeros((4, 4)).tobytes()}),
        _tampered("L", {"t": "<f8", "s": [6, 4], "b": (-np.ones((6, 4))).tobytes()}),
        _tampered("p", {"t": "|O", "s": [2], "b": b"x" * 16}),
        _tampered("x", {"t": "<i8", "s": [3], "b": np.array([0, 4, 2], dtype="<i8").tobytes()}),
        _tampered("to", {"t": "<i8", "s": [2], "b": np.array([-3, 2], dtype="<i8").tobytes()}),
        _tampered("to", {"t": "<i8", "s": [2], "b": np.array([2, 2], dtype="<i8").tobytes()}),
        _tampered("L", {"t": "<f8", "s": [6, 4], "b": np.tile([1.0, 1.0, -1.0, 1.0], (6, 1)).tobytes()}),
        _tampered("L", {"t": "<f8", "s": [6, 4, 4], "b": np.tile(np.eye(4), (6, 1, 1)).tobytes()}),
        _tampered("c", {"t": "|u1", "s": [2, 3], "b": bytes([1, 1, 1, 1, 1, 2])}),
        _tampered("c", {"t": "|u1", "s": [2, 3], "b": bytes([1, 1, 1, 1, 1, 0])}),
        _tampered("c", {"t": "<i8", "s": [2, 3], "b": np.ones((2, 3), dtype="<i8").tobytes()}),
        _tampered("e", {"t": "|u1", "s": [6, 4], "b": bytes(24)}),
    ],
    ids=["empty", "garbage", "truncated", "version", "layer", "unhashable-layer", "fractional-round", "sender", "index", "nan", "shape", "negative", "dtype",
         "unsorted", "negative-recipient", "repeated-recipient", "one-negative-diagonal", "whole-precisions-of-a-diagonal-layer", "carried-not-a-flag",
         "carried-fewer-than-rows", "carried-wide", "eta-bytes"],
)
def test_codec_rejects_bad_payloads(payload):
    with pytest.raises(CodecError):
        decode(payload, SHAPES)


WRONG_TYPES = [None, 1.5, -1, True, [1, 2], {"a": 1}, b"xx", "s", {"t": [1], "s": [2], "b": b"x" * 16},
               {"t": "<f8", "s": "ab", "b": b""}, {"t": "<f8", "s": [2.5], "b": b""}, {"t": "<f8", "s": [[1]], "b": b""}]


@pytest.mark.parametrize("field", sorted(msgpack.unpackb(encode(message()), raw=False)))
def test_codec_refuses_a_value_of_the_wrong_type_in_any_field(field):
    """Only CodecError comes out of decode, whatever type a field holds (an unhashable array
    dtype once raised TypeError)."""
    for value in WRONG_TYPES:
        with pytest.raises(CodecError):
            decode(_tampered(field, value), SHAPES)


def test_key_expressions_match_like_zenoh():
    key = keys.robot_key("runA", 3, "planning")
    assert keys.matches(keys.robot_messages("runA"), key)
    assert not keys.matches(keys.robot_messages("runB"), key)
    assert keys.matches("gbpswarm/**", key)
    assert keys.parse_robot_key(key) == ("runA", 3, "planning")
    assert keys.parse_robot_key("gbpswarm/runA/clock") is None
    with pytest.raises(ValueError):
        keys.check_run_name("a/b")


def test_an_in_memory_subscriber_of_another_transport_is_heard_elsewhere_while_it_is_declared():
    """Whether a key is heard elsewhere follows the hub's subscriptions: another transport's
    matching subscription makes the key heard, its undeclaring makes it unheard again, and a
    transport's own subscription never counts."""
    hub = MemoryHub()
    sender, other = MemoryTransport(hub), MemoryTransport(hub)
    key = keys.robot_key("run", 3, "planning")
    sender.subscribe(keys.robot_messages("run"), lambda *_: None)
    assert not sender.heard_elsewhere(key)
    subscription = other.subscribe(keys.robot_messages("run"), lambda *_: None)
    assert sender.heard_elsewhere(key) and not sender.heard_elsewhere(keys.robot_key("other", 3, "planning"))
    subscription.undeclare()
    assert not sender.heard_elsewhere(key)


def test_mailroom_hands_out_a_round_by_sender_and_applies_range():
    hub = MemoryHub()
    radio = Radio(comm_radius_m=10.0, alpha=0.0, n_robots=3, seed=0)
    mailroom = Mailroom(MemoryTransport(hub), "run", SHAPES, n_robots=3)
    near, far = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 2, radio)
    other = Mailroom(MemoryTransport(hub), "other-run", SHAPES, n_robots=10)
    RobotLink(other, 9, radio)
    sender = RobotLink(mailroom, 1, radio)
    publish_together([sender], [message(sender=1, round_index=4)])
    assert [m.sender for m in near.take(4, np.array([1.0, 5.0]))] == [1]
    assert far.take(4, np.array([50.0, 50.0])) == []
    assert near.take(3, np.array([1.0, 5.0])) == []
    assert other.round(9, 4)[0] == []
    assert sender.counters.messages_sent == 1 and sender.counters.bytes_sent > 0


@pytest.mark.parametrize("faults", [Faults(), Faults(drop=0.5), Faults(latency_rounds=1, held_rounds=2)])
def test_takes_together_give_what_each_take_alone_gives(faults):
    """One range test for every robot of a process (`take_together`) hands each what its own
    take would, message loss and delays (which take on their own) included."""
    def swarm():
        radio = Radio(comm_radius_m=10.0, alpha=0.0, n_robots=6, seed=3, faults=faults)
        mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=6)
        return [RobotLink(mailroom, robot, radio) for robot in range(6)]

    positions = np.array([[0.0, 0.0], [6.0, 0.0], [12.0, 0.0], [0.0, 9.9], [30.0, 30.0], [6.0, 8.0]])
    alone, together = swarm(), swarm()
    for round_index in range(4):
        for links in (alone, together):
            for link in links:
                publish_together([link], [message(sender=link.robot_id, recipients=(), round_index=round_index, layer="planning")])
        one_by_one = [link.take(round_index, positions[i]) for i, link in enumerate(alone)]
        at_once = take_together(together, round_index, positions)
        assert [[(m.sender, m.round) for m in taken] for taken in at_once] == [[(m.sender, m.round) for m in taken] for taken in one_by_one]
        assert [link.counters.deliveries_dropped for link in together] == [link.counters.deliveries_dropped for link in alone]
    reach = alone[0].radio.reach(positions, positions)
    assert len(reach) == 6 and reach[0].tolist() == [0, 1, 3, 5]
    assert all(np.array_equal(reach[i], alone[0].radio.reach(positions, positions[i][None])[0]) for i in range(6))
    assert sum(link.counters.deliveries for link in alone) > 0


def test_a_flood_of_far_future_messages_is_refused_and_kept_nowhere():
    """A sender may be a round or so ahead; one that publishes rounds far ahead of this host's
    clock is counted and dropped, so the process's memory stays bounded; a message within
    reach of the clock is kept."""
    hub = MemoryHub()
    mailroom = Mailroom(MemoryTransport(hub), "run", SHAPES, n_robots=3)
    mailroom.register(0)
    attacker = MemoryTransport(hub)
    for round_index in range(MAX_ROUNDS_AHEAD + 1, MAX_ROUNDS_AHEAD + 20001):
        attacker.publish(keys.robot_key("run", 1, "planning"), encode(message(sender=1, layer="planning", round_index=round_index)))
    assert mailroom.messages_rejected == 20000
    mailroom.at_round(100)
    within = 100 + MAX_ROUNDS_AHEAD
    attacker.publish(keys.robot_key("run", 1, "planning"), encode(message(sender=1, layer="planning", round_index=within)))
    assert mailroom.messages_rejected == 20000
    assert mailroom.round(0, within - 1)[0] == [], "the flooded rounds were kept"
    assert [m.round for m in mailroom.round(0, within)[0]] == [within]


def test_mailroom_counts_and_drops_bad_traffic():
    hub = MemoryHub()
    mailroom = Mailroom(MemoryTransport(hub), "run", SHAPES, n_robots=3)
    attacker = MemoryTransport(hub)
    attacker.publish(keys.robot_key("run", 1, "information"), b"\x00\x01")
    attacker.publish(keys.robot_key("run", 2, "information"), encode(message(sender=1)))
    good = encode(message(sender=1))
    attacker.publish(keys.robot_key("run", 1, "information"), good)
    attacker.publish(keys.robot_key("run", 1, "information"), good)
    assert mailroom.messages_rejected == 3
    messages, positions = mailroom.round(0, 5)
    assert [m.sender for m in messages] == [1] and positions.shape == (1, 2)


def test_alpha_failures_depend_only_on_seed_and_step():
    radio = Radio(comm_radius_m=10.0, alpha=0.25, n_robots=20, seed=4)
    again = Radio(comm_radius_m=10.0, alpha=0.25, n_robots=20, seed=4)
    assert len(radio.failing(7)) == 5
    np.testing.assert_array_equal(radio.failing(7), again.failing(7))
    assert not np.array_equal(radio.failing(7), radio.failing(8))
    assert Radio(10.0, 1.0, 20, 4).failing(3).tolist() == list(range(20))
    assert Radio(10.0, 0.0, 20, 4).failing(3).size == 0


def test_message_loss_is_seeded_per_message_and_layer_at_the_rate_asked():
    """Each loss is a hash of (seed, round, sender, receiver, layer): the same in every call
    and process, independent between messages, at the rate of `drop` (or of its layer's)."""
    senders, rounds = np.arange(20).repeat(1000), np.tile(np.arange(1000), 20)
    radio = Radio(10.0, 0.0, 20, seed=5, faults=Faults(drop=0.3, drop_by_layer=(("information", 0.5),)))
    planning = radio.passes(senders, 3, ["planning"] * len(senders), rounds)
    assert abs(planning.mean() - 0.7) < 0.01
    assert np.array_equal(planning, radio.passes(senders, 3, ["planning"] * len(senders), rounds))
    information = radio.passes(senders, 3, ["information"] * len(senders), rounds)
    assert abs(information.mean() - 0.35) < 0.01 and abs((planning & information).mean() - 0.7 * 0.35) < 0.01
    other_seed = Radio(10.0, 0.0, 20, seed=6, faults=radio.faults).passes(senders, 3, ["planning"] * len(senders), rounds)
    assert abs((planning == other_seed).mean() - (0.7**2 + 0.3**2)) < 0.01
    assert radio.passes([1], 3, ["planning"], [7]).tolist() == [planning[1000 + 7]]
    assert not Faults().loses_messages and not Faults(latency_rounds=2).loses_messages
    assert Faults(drop_by_layer=(("goal", 0.1),)).loses_messages and Faults(partition_split=2).loses_messages
    split = Radio(10.0, 0.0, 4, seed=5, faults=Faults(partition_split=2, partition_start=10, partition_end=20))
    assert split.passes([0, 1, 3, 0], 2, ["goal"] * 4, [15, 15, 15, 20]).tolist() == [False, False, True, True]


def test_lockstep_latency_hands_out_the_message_sent_that_many_rounds_earlier():
    hub = MemoryHub()
    radio = Radio(10.0, 0.0, 3, seed=0, faults=Faults(latency_rounds=5, held_rounds=5))
    mailroom = Mailroom(MemoryTransport(hub), "run", SHAPES, n_robots=3)
    receiver, sender = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 1, radio)
    here = np.array([1.0, 5.0])
    for round_index in range(12):
        publish_together([sender], [message(sender=1, round_index=round_index)])
        taken = receiver.take(round_index, here)
        expected = [round_index - 5] if round_index >= 5 else []
        assert [m.round for m in taken] == expected


def test_lockstep_jitter_is_seeded_and_never_hands_out_an_unarrived_message():
    def rounds_seen(seed):
        radio = Radio(10.0, 0.0, 3, seed=seed, faults=Faults(latency_rounds=2, jitter_rounds=3, held_rounds=5))
        mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=3)
        receiver, sender = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 1, radio)
        seen = []
        for round_index in range(40):
            publish_together([sender], [message(sender=1, round_index=round_index)])
            taken = receiver.take(round_index, np.array([1.0, 5.0]))
            for m in taken:
                assert round_index - 5 <= m.round <= round_index - 2
                assert m.round + radio.delay_rounds(1, 0, m.layer, m.round) <= round_index
            seen.append(taken[0].round if taken else None)
        return seen

    first = rounds_seen(3)
    assert first == rounds_seen(3)
    delays = {r - s for r, s in enumerate(first) if s is not None}
    assert len(delays) > 1 and first != rounds_seen(4)


@pytest.mark.asyncio
async def test_realtime_latency_holds_arrivals_back():
    radio = Radio(10.0, 0.0, 3, seed=0, faults=Faults(latency_s=0.05, held_rounds=5))
    mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=3, hold=lambda m: 0.05)
    receiver, sender = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 1, radio)
    publish_together([sender], [message(sender=1, round_index=4)])
    assert receiver.take(4, np.array([1.0, 5.0]), oldest=4) == []
    await asyncio.sleep(0.1)
    assert [m.round for m in receiver.take(10, np.array([1.0, 5.0]), oldest=5)] == [4]


def test_the_real_time_view_of_newest_messages_takes_in_every_new_arrival():
    """Robots asking for the same rounds share a view of the newest messages; a message stored
    in between, or another window of rounds, is never answered from an old view."""
    radio = Radio(10.0, 0.0, 3, seed=0)
    mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=3)
    first, second, sender = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 2, radio), RobotLink(mailroom, 1, radio)
    here = np.array([1.0, 5.0])
    publish_together([sender], [message(sender=1, round_index=4)])
    assert [m.round for m in first.take(4, here, oldest=3)] == [4] == [m.round for m in second.take(4, here, oldest=3)]
    publish_together([sender], [message(sender=1, round_index=5)])
    assert [m.round for m in first.take(5, here, oldest=4)] == [5]
    # The sender is past round 4 for this robot: it takes the sender's round 4, not its newest.
    assert [m.round for m in second.take(4, here, oldest=3)] == [4]
    assert [m.round for m in second.take(3, here, oldest=2)] == []


def test_the_real_time_view_takes_a_sender_ahead_at_the_round_asked_for_and_one_behind_at_its_newest():
    """A late robot hears a neighbour that is ahead as it was in the round the robot is at (the
    mailroom keeps the rounds its robots have not passed), and one that is behind by its newest
    message as long as that is within the window."""
    radio = Radio(10.0, 0.0, 3, seed=0)
    mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=3)
    late, ahead, behind = RobotLink(mailroom, 0, radio), RobotLink(mailroom, 1, radio), RobotLink(mailroom, 2, radio)
    for round_index in range(3, 12):
        publish_together([ahead], [message(sender=1, round_index=round_index)])
    publish_together([behind], [message(sender=2, round_index=2)])
    assert [(m.sender, m.round) for m in late.take(6, np.array([1.0, 5.0]), oldest=2)] == [(1, 6), (2, 2)]
    assert [(m.sender, m.round) for m in late.take(7, np.array([1.0, 5.0]), oldest=3)] == [(1, 7)]


def test_codec_takes_each_layers_precisions_in_its_shape_only():
    """Information's precisions travel as diagonals, Planning's whole; either in the other's
    shape is refused, and so is a negative diagonal in either."""
    for layer, other_shape in (("information", lambda lam: np.stack([np.diag(row) for row in lam])),
                               ("planning", lambda lam: np.diagonal(lam, axis1=-2, axis2=-1).copy())):
        original = message(layer=layer)
        np.testing.assert_array_equal(decode(encode(original), SHAPES).lam, original.lam)
        fields = ("sender", "layer", "round", "position", "recipients", "variables", "mean", "carried", "eta")
        with pytest.raises(CodecError, match="do not fit"):
            decode(encode(LayerMessage(*[getattr(original, f) for f in fields], other_shape(original.lam))), SHAPES)
        original.lam.reshape(len(original.lam), -1)[0, 0] = -1.0
        with pytest.raises(CodecError, match="negative precision"):
            decode(encode(original), SHAPES)
    whole = message(layer="planning")
    whole.lam[:, 0, 1] = whole.lam[:, 1, 0] = -1.0
    assert check(whole, SHAPES) is whole
    whole.lam[-1, 3, 3] = -1e-300
    with pytest.raises(CodecError, match="negative precision"):
        check(whole, SHAPES)


@pytest.mark.parametrize("count", [0, 127, 128, 255, 256, 65535, 65536, 2**32 - 1, 2**32])
def test_a_messages_size_is_counted_to_the_byte_without_encoding_it(count):
    """Every width msgpack gives an integer (sender, round, an array's dimension) and a bytes
    field (8 bit, 16 bit, 32 bit lengths), in both shapes of precisions."""
    rng = np.random.default_rng(7)
    for layer, n, recipients in (("information", 0, ()), ("information", 300, range(12)), ("planning", 5000, range(3)), ("planning", 130, range(200))):
        dim = 4
        carried = rng.random((len(recipients), n)) < 0.5
        m = int(carried.sum())
        lam = rng.random((m, dim)) if SHAPES[layer].diagonal else rng.random((m, dim, dim))
        sent = LayerMessage(
            count, layer, count, np.zeros(2), np.array(recipients, dtype=np.int64), np.arange(n, dtype=np.int64),
            np.zeros((n if layer == "planning" else 0, dim)), carried, rng.random((m, dim)), lam,
        )
        assert encoded_size(sent) == len(encode(sent)), (layer, n, count)


def test_a_process_hosting_every_robot_counts_the_bytes_it_would_have_sent():
    """A mailroom hosting all the run's robots sends nothing while no other transport listens
    (a subscriber of its own transport hears nothing), yet counts the payload's size; once
    another transport listens, it gets exactly that payload."""
    hub = MemoryHub()
    radio = Radio(comm_radius_m=100.0, alpha=0.0, n_robots=3, seed=0)
    transport = MemoryTransport(hub)
    mailroom = Mailroom(transport, "run", SHAPES, 3)
    links = [RobotLink(mailroom, robot, radio) for robot in range(3)]
    sent = []
    transport.subscribe(keys.robot_messages("run"), lambda key, payload: sent.append(payload))
    alone = message(sender=1, round_index=5)
    publish_together([links[1]], [alone])
    assert sent == []
    assert links[1].counters.bytes_sent == len(encode(alone))
    heard = []
    MemoryTransport(hub).subscribe(keys.robot_messages("run"), lambda key, payload: heard.append(payload))
    observed = message(sender=1, round_index=6, n=4)
    publish_together([links[1]], [observed])
    assert heard == sent == [encode(observed)]
    assert links[1].counters.bytes_sent == len(encode(alone)) + len(encode(observed))
    assert [m is alone for m in mailroom.round(0, 5)[0]] == [True]


def test_variables_and_recipients_must_be_strictly_increasing_ids_in_range():
    good = message(n=5)
    assert check(good, SHAPES) is good
    repeated = good.variables.copy()
    repeated[3] = repeated[2]
    beyond = good.variables + (SHAPES["information"].variables - good.variables[-1])
    for variables in (repeated, beyond, good.variables - good.variables[0] - 1):
        with pytest.raises(CodecError, match="variables out of range or not strictly increasing"):
            check(dataclasses.replace(good, variables=variables), SHAPES)
    with pytest.raises(CodecError, match="recipients not strictly increasing"):
        check(dataclasses.replace(good, recipients=good.recipients[::-1].copy()), SHAPES)
    with pytest.raises(CodecError, match="variables: int32 where int64 belongs"):
        check(dataclasses.replace(good, variables=good.variables.astype(np.int32)), SHAPES)


def test_a_message_published_here_is_checked_like_a_decoded_one():
    """The mailroom keeps a message its own robot published without decoding it, so it must
    refuse the same bad messages decode refuses: publishing one raises, naming the robot, and
    it reaches neither this mailroom nor a second one on the hub, which decodes and must end up
    with the same messages."""
    hub = MemoryHub()
    radio = Radio(comm_radius_m=100.0, alpha=0.0, n_robots=3, seed=0)
    here, there = Mailroom(MemoryTransport(hub), "run", SHAPES, 3), Mailroom(MemoryTransport(hub), "run", SHAPES, 3)
    sender = RobotLink(here, 1, radio)
    bad_eta = message(sender=1, round_index=6)
    bad_eta.eta[0, 0] = np.nan
    out_of_range = message(sender=1, round_index=7, n=6)  # variables 0..10, above the 10 cells
    for bad in (bad_eta, out_of_range):
        with pytest.raises(CodecError, match="robot 1 published an invalid information message"):
            publish_together([sender], [bad])
        with pytest.raises(CodecError):
            decode(encode(bad), SHAPES)
    assert here.round(0, 6)[0] == here.round(0, 7)[0] == there.round(0, 7)[0] == []
    assert here.messages_rejected == there.messages_rejected == 0
    good = message(sender=1, round_index=5)
    publish_together([sender], [good])
    kept, heard = here.round(0, 5)[0], there.round(0, 5)[0]
    assert kept[0] is good and heard[0] is not good
    for name in ("position", "recipients", "variables", "mean", "carried", "eta", "lam"):
        np.testing.assert_array_equal(getattr(kept[0], name), getattr(heard[0], name))


def test_a_bad_message_in_a_batch_stops_the_whole_batch():
    """The robots of a process publish together, every message checked before any goes out: a
    bad one among good ones raises naming its robot, and none of the batch is kept here, sent,
    or counted."""
    hub = MemoryHub()
    radio = Radio(comm_radius_m=100.0, alpha=0.0, n_robots=3, seed=0)
    here, there = Mailroom(MemoryTransport(hub), "run", SHAPES, 3), Mailroom(MemoryTransport(hub), "run", SHAPES, 3)
    links = [RobotLink(here, 0, radio), RobotLink(here, 1, radio)]
    bad = message(sender=1, round_index=5)
    bad.eta[0, 0] = np.inf
    with pytest.raises(CodecError, match="robot 1 published an invalid information message"):
        publish_together(links, [message(sender=0, round_index=5), bad])
    assert here.round(2, 5)[0] == there.round(2, 5)[0] == []
    assert [link.counters.messages_sent for link in links] == [0, 0]
    publish_together(links, [message(sender=0, round_index=6), message(sender=1, round_index=6)])
    assert [m.sender for m in here.round(2, 6)[0]] == [0, 1] == [m.sender for m in there.round(2, 6)[0]]
    assert [link.counters.messages_sent for link in links] == [1, 1]


@pytest.mark.parametrize("layer", ["information", "planning"])
@pytest.mark.parametrize("field", ["position", "mean", "eta", "lam"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_a_number_that_is_not_finite_anywhere_is_refused(layer, field, bad):
    """Published here or decoded, in either shape of precisions."""
    good = message(layer=layer, dim=4)
    if field == "mean":
        good = dataclasses.replace(good, mean=np.ones((len(good.variables), 4)))
    assert check(good, SHAPES) is good
    broken = dataclasses.replace(good, **{field: getattr(good, field).copy()})
    getattr(broken, field).reshape(-1)[-1] = bad
    with pytest.raises(CodecError, match="not finite"):
        check(broken, SHAPES)
    with pytest.raises(CodecError, match="not finite"):
        decode(encode(broken), SHAPES)


def test_a_message_of_numbers_other_than_float64_is_refused_naming_the_field():
    good = message()
    with pytest.raises(CodecError, match="eta: float32 where float64 belongs"):
        check(dataclasses.replace(good, eta=good.eta.astype(np.float32)), SHAPES)



def _record_of_size(size: int) -> bytes:
    """An encoded control record of exactly `size` bytes: a float64 array and a string that
    makes up the last few bytes."""
    from transport.codec import encode_record

    floats = (size - 64) // 8
    for pad in range(64):
        payload = encode_record({"beliefs": np.zeros(floats), "pad": "x" * pad})
        if len(payload) == size:
            return payload
    raise AssertionError(f"no record of {size} bytes")


def test_a_payload_over_the_limit_is_refused_before_it_is_read():
    """16 MiB is the most a payload may carry, a robot message or a control record: one byte
    more is refused unread, whatever it holds, a record of the limit itself decodes, and a
    record over it is refused where it is made."""
    from transport.codec import MAX_PAYLOAD_BYTES, decode_record

    assert MAX_PAYLOAD_BYTES == 16 * 1024 * 1024
    at_limit = _record_of_size(MAX_PAYLOAD_BYTES)
    assert decode_record(at_limit)["beliefs"].shape == ((MAX_PAYLOAD_BYTES - 64) // 8,)
    with pytest.raises(CodecError, match=f"payload of {MAX_PAYLOAD_BYTES + 1} bytes exceeds"):
        decode_record(at_limit + b"\x00")
    with pytest.raises(CodecError, match="exceeds the payload limit"):
        _record_of_size(MAX_PAYLOAD_BYTES + 1)
    valid = encode(message())
    with pytest.raises(CodecError, match="exceeds"):
        decode(valid + b"\x00" * (MAX_PAYLOAD_BYTES + 1 - len(valid)), SHAPES)


@pytest.mark.parametrize("radius", [0.0, 5.0, 17.3, 1e6, np.inf])
def test_pairs_within_a_radius_are_every_pair_the_full_comparison_finds(radius):
    """The pairs, compared all (few) or found in the grid (more than DENSE_PAIRS), are exactly
    those of comparing every centre with every point (squared distance at most radius^2, as the
    radio's range test computes it), in the same order, for scattered points, points on top of
    centres, and centres far outside the points' spread."""
    from transport.radio import pairs_within

    rng = np.random.default_rng(5)
    for n, m in ((0, 5), (5, 0), (1, 1), (30, 40), (40, 7), (300, 300), (400, 200)):  # the last two in the grid
        centres, points = rng.uniform(-50, 150, (n, 2)), rng.uniform(-50, 150, (m, 2))
        points[: min(n, m) // 2] = centres[: min(n, m) // 2]
        if n:
            centres[0] = (1e4, -1e4)
        delta = points[None, :, :] - centres[:, None, :]
        want = np.nonzero(delta[..., 0] * delta[..., 0] + delta[..., 1] * delta[..., 1] <= radius * radius)
        got = pairs_within(centres, points, radius)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])


def _without(field):
    body = msgpack.unpackb(encode(message()), raw=False)
    del body[field]
    return msgpack.packb(body, use_bin_type=True)


def _array(dtype, shape, data):
    return {"t": dtype, "s": list(shape), "b": data}


def _exactly(text):
    """A `match` pattern for an error message that is `text` and nothing more."""
    return f"^{re.escape(text)}$"


# What decode says of each bad payload, word for word. The payloads alter `message()`: sender 1,
# round 5, information (10 variables of dimension 4, diagonal precisions), recipients [0, 2],
# variables [0, 2, 4], carried all 2 x 3, so eta and lam are 6 x 4, and mean is 0 x 4.
REFUSALS = {
    "size": (b"\x00" * (16 * 1024 * 1024 + 1), "payload of 16777217 bytes exceeds 16777216"),
    "no-version": (_without("v"), "not a payload of schema version 2"),
    "float-version": (_tampered("v", 2.0), "not a payload of schema version 2"),
    "other-version": (_tampered("v", 3), "not a payload of schema version 2"),
    "not-a-map": (msgpack.packb([2, 1, 5]), "not a payload of schema version 2"),
    "extra-field": (_tampered("z", 1), "unexpected fields"),
    "integer-key": (_tampered(7, 1), "unexpected fields"),
    "missing-field": (_without("e"), "unexpected fields"),
    "number-for-array": (_tampered("x", 5), "variables: not an array"),
    "array-without-bytes": (_tampered("x", {"t": "<i8", "s": [3]}), "variables: not an array"),
    "object-dtype": (_tampered("p", _array("|O", [2], b"x" * 16)), "position: dtype '|O' not allowed"),
    "integer-shape": (_tampered("p", _array("<f8", [], b"x" * 16) | {"s": 2}), "position: bad shape 2"),
    "fractional-shape": (_tampered("p", _array("<f8", [2.5], bytes(20))), "position: bad shape [2.5]"),
    "negative-shape": (_tampered("p", _array("<f8", [-2], bytes(16))), "position: bad shape [-2]"),
    "short-bytes": (_tampered("p", _array("<f8", [3], bytes(16))), "position: 16 bytes do not fill shape [3]"),
    "carried-of-int64": (_tampered("c", _array("<i8", [2, 3], np.ones(6, dtype="<i8").tobytes())), "carried: int64 where uint8 belongs"),
    "eta-of-bytes": (_tampered("e", _array("|u1", [6, 4], bytes(24))), "eta: uint8 where float64 belongs"),
    "variables-of-floats": (_tampered("x", _array("<f8", [3], np.array([0.0, 2.0, 4.0]).tobytes())), "variables: float64 where int64 belongs"),
    "carried-two": (_tampered("c", _array("|u1", [2, 3], bytes([1, 1, 1, 1, 1, 2]))), "carried: bytes other than 0 and 1"),
    "negative-sender": (_tampered("s", -1), "sender and round must be non-negative integers"),
    "boolean-sender": (_tampered("s", True), "sender and round must be non-negative integers"),
    "negative-round": (_tampered("r", -1), "sender and round must be non-negative integers"),
    "fractional-round": (_tampered("r", 1.5), "sender and round must be non-negative integers"),
    "unknown-layer": (_tampered("l", "nonsense"), "unknown layer 'nonsense'"),
    "number-layer": (_tampered("l", 3), "unknown layer 3"),
    "position-of-three": (_tampered("p", _array("<f8", [3], bytes(24))), "bad position, variables or recipients shape"),
    "unsorted-variables": (_tampered("x", _array("<i8", [3], np.array([0, 4, 2], dtype="<i8").tobytes())),
                           "variables out of range or not strictly increasing"),
    "repeated-recipient": (_tampered("to", _array("<i8", [2], np.array([2, 2], dtype="<i8").tobytes())), "recipients not strictly increasing"),
    "mean-of-two-rows": (_tampered("m", _array("<f8", [2, 4], bytes(64))), "mean shape (2, 4) does not fit 3 variables of dimension 4"),
    "carried-transposed": (_tampered("c", _array("|u1", [3, 2], bytes([1] * 6))), "carried must be 2 x 3 booleans, not bool (3, 2)"),
    "eta-too-short": (_tampered("e", _array("<f8", [4, 4], bytes(128))),
                      "message shapes (4, 4), (6, 4) do not fit 6 rows of dimension 4 (precisions (6, 4))"),
    "one-not-carried": (_tampered("c", _array("|u1", [2, 3], bytes([1, 1, 1, 1, 1, 0]))),
                        "message shapes (6, 4), (6, 4) do not fit 5 rows of dimension 4 (precisions (5, 4))"),
    "nan-eta": (_tampered("e", _array("<f8", [6, 4], np.full(24, np.nan).tobytes())), "position, mean, eta or lam: numbers that are not finite"),
    "negative-lam": (_tampered("L", _array("<f8", [6, 4], np.full(24, -1.0).tobytes())), "negative precision on a diagonal"),
}


@pytest.mark.parametrize("payload, error", REFUSALS.values(), ids=REFUSALS.keys())
def test_a_refused_payload_is_named_for_what_is_wrong_with_it(payload, error):
    """Each refusal says which field is wrong and how, in exactly these words (the link logs
    them): the field's name as the message spells it out, the shape or count that does not fit.
    One carried flag cleared (5 of 6) leaves 6 rows of eta for 5; a nan in eta is the check's
    refusal, not the array's, like any number in a message that is not finite."""
    with pytest.raises(CodecError, match=_exactly(error)):
        decode(payload, SHAPES)


def test_garbage_is_refused_as_not_msgpack():
    """Bytes msgpack cannot read, or that hold more than one object, say so first."""
    for payload in (b"", b"\x93garbage", encode(message()) + b"\x00", encode(message())[:-7]):
        with pytest.raises(CodecError, match="^not msgpack: "):
            decode(payload, SHAPES)


def test_array_bytes_that_are_not_bytes_are_refused_naming_the_field():
    """The refusal names the field and what is wrong: its data, not its dtype, which is fine."""
    with pytest.raises(CodecError, match=_exactly("position: its data are not bytes")):
        decode(_tampered("p", _array("<f8", [2], "x" * 16)), SHAPES)


def test_rows_of_the_wrong_shape_are_told_against_the_rows_carried_says():
    """eta flattened to (24,) in a message whose carried flags say 6 rows (2 recipients x 3
    variables): the refusal says 6 rows, as carried holds, not 0."""
    with pytest.raises(CodecError, match=_exactly("message shapes (24,), (6, 4) do not fit 6 rows of dimension 4 (precisions (6, 4))")):
        check(dataclasses.replace(message(), eta=np.zeros(24)), SHAPES)


def test_check_names_the_field_of_a_wrong_dtype():
    """Each float field must be float64 and each id array int64, and the refusal names it."""
    good = message(n=3)
    for name, wrong in (("position", np.float32), ("mean", np.float32), ("eta", np.float32), ("lam", np.float16),
                        ("variables", np.int32), ("recipients", np.uint64)):
        bad = dataclasses.replace(good, **{name: getattr(good, name).astype(wrong)})
        belongs = "float64" if name in ("position", "mean", "eta", "lam") else "int64"
        with pytest.raises(CodecError, match=_exactly(f"{name}: {np.dtype(wrong)} where {belongs} belongs")):
            check(bad, SHAPES)


def test_check_refuses_arrays_of_the_wrong_number_of_dimensions():
    """A position of 3 numbers or of 2 x 1, ids in 2-D, carried of another dtype or shape, a
    mean that fits neither 0 nor n rows or has another dimension, eta or lam of other ranks:
    each refused with the shapes it has and those it should have. `message(n=3)`: recipients
    [0, 2], variables [0, 2, 4], so carried is 2 x 3, m = 6 rows, dimension 4."""
    good = message(n=3)
    cases = [
        (dict(position=np.zeros(3)), "bad position, variables or recipients shape"),
        (dict(position=np.zeros((2, 1))), "bad position, variables or recipients shape"),
        (dict(variables=good.variables[None, :]), "bad position, variables or recipients shape"),
        (dict(recipients=good.recipients[:, None]), "bad position, variables or recipients shape"),
        (dict(carried=good.carried.astype(np.uint8)), "carried must be 2 x 3 booleans, not uint8 (2, 3)"),
        (dict(carried=np.ones((2, 2), dtype=bool)), "carried must be 2 x 3 booleans, not bool (2, 2)"),
        (dict(carried=np.ones(6, dtype=bool)), "carried must be 2 x 3 booleans, not bool (6,)"),
        (dict(mean=np.zeros((1, 4))), "mean shape (1, 4) does not fit 3 variables of dimension 4"),
        (dict(mean=np.zeros((4, 4))), "mean shape (4, 4) does not fit 3 variables of dimension 4"),
        (dict(mean=np.zeros((3, 3))), "mean shape (3, 3) does not fit 3 variables of dimension 4"),
        (dict(mean=np.zeros(12)), "mean shape (12,) does not fit 3 variables of dimension 4"),
        (dict(eta=good.eta[:5]), "message shapes (5, 4), (6, 4) do not fit 6 rows of dimension 4 (precisions (6, 4))"),
        (dict(eta=np.zeros((6, 3))), "message shapes (6, 3), (6, 4) do not fit 6 rows of dimension 4 (precisions (6, 4))"),
        (dict(lam=np.ones((6, 5))), "message shapes (6, 4), (6, 5) do not fit 6 rows of dimension 4 (precisions (6, 4))"),
    ]
    for fields, error in cases:
        with pytest.raises(CodecError, match=_exactly(error)):
            check(dataclasses.replace(good, **fields), SHAPES)
    for mean in (np.zeros((0, 4)), np.ones((3, 4))):
        accepted = dataclasses.replace(good, mean=mean)
        assert check(accepted, SHAPES) is accepted


def test_a_message_that_carries_nothing_needs_empty_rows_of_its_dimension():
    """No recipient, or none carried: zero rows of eta and lam, 0 x 4, are right and decode;
    eta of rank 1 (0,) is refused, its precisions expected as (0, 4) diagonals or (0, 4, 4)."""
    for layer, precisions in (("information", "(0, 4)"), ("planning", "(0, 4, 4)")):
        for recipients in ((), (0, 2)):
            empty = message(recipients=recipients, layer=layer, carried=np.zeros((len(recipients), 3)))
            assert empty.eta.shape == (0, 4)
            assert check(empty, SHAPES) is empty
            decoded = decode(encode(empty), SHAPES)
            assert decoded.carried.shape == (len(recipients), 3) and decoded.lam.shape == empty.lam.shape
            flat = dataclasses.replace(empty, eta=np.zeros(0))
            with pytest.raises(CodecError, match=_exactly(f"message shapes (0,), {empty.lam.shape} do not fit 0 rows of dimension 4 (precisions {precisions})")):
                check(flat, SHAPES)
            with pytest.raises(CodecError, match=_exactly(f"message shapes (0,), {empty.lam.shape} do not fit 0 rows of dimension 4 (precisions {precisions})")):
                decode(encode(flat), SHAPES)


def test_sender_and_round_may_be_numpy_integers_and_zero_but_not_negative_or_booleans():
    good = message()
    for sender, round_index in ((0, 0), (np.int64(3), np.int64(7)), (np.uint8(2), 9)):
        accepted = dataclasses.replace(good, sender=sender, round=round_index)
        assert check(accepted, SHAPES) is accepted
    for sender, round_index in ((-1, 5), (1, -1), (True, 5), (1, False), (np.int64(-2), 5), (1, 5.0), ("1", 5)):
        with pytest.raises(CodecError, match=_exactly("sender and round must be non-negative integers")):
            check(dataclasses.replace(good, sender=sender, round=round_index), SHAPES)


@pytest.mark.parametrize("layer", ["information", "planning"])
def test_each_diagonal_precision_is_checked_and_only_those(layer):
    """A precision row of dimension 4 has its diagonal at flat indices 0, 1, 2, 3 (diagonals,
    information) or 0, 5, 10, 15 (whole, planning: i * (4 + 1)). Every other entry negative is
    a valid message; any one diagonal negative, in any row, is refused."""
    good = message(layer=layer, n=3)
    rows = good.lam.reshape(len(good.lam), -1)
    diagonal = [0, 1, 2, 3] if layer == "information" else [0, 5, 10, 15]
    if layer == "planning":
        off = np.full((4, 4), -0.5)
        np.fill_diagonal(off, 3.0)
        anti = dataclasses.replace(good, lam=np.broadcast_to(off, good.lam.shape).copy())
        assert check(anti, SHAPES) is anti
    for row in (0, 3, len(rows) - 1):
        for index in diagonal:
            bad = good.lam.copy()
            bad.reshape(len(rows), -1)[row, index] = -0.25
            with pytest.raises(CodecError, match=_exactly("negative precision on a diagonal")):
                check(dataclasses.replace(good, lam=bad), SHAPES)


def test_a_record_keeps_its_values_and_its_arrays_in_three_dtypes():
    """Bytes stay uint8; other whole numbers (int32, uint16, booleans) travel as int64, the
    rest (float32, big-endian float64) as float64, values unchanged; nested maps keep their
    values under string keys; plain values come back as they went."""
    from transport.codec import decode_record, encode_record

    record = {
        "bytes": np.array([0, 7, 255], dtype=np.uint8),
        "ints": np.array([[1, -2], [3, 40000]], dtype=np.int32),
        "shorts": np.array([65535], dtype=np.uint16),
        "flags": np.array([True, False]),
        "halves": np.array([0.5, -1.25], dtype=np.float32),
        "swapped": np.array([2.5, -3.0], dtype=">f8"),
        "nested": {"inner": {"depth": np.array([1.5])}, 3: "three"},
        "count": 7, "rate": 0.25, "name": "host", "done": True, "empty": None,
    }
    decoded = decode_record(encode_record(record))
    assert sorted(decoded) == sorted(record)
    for name, dtype, values in (("bytes", np.uint8, [0, 7, 255]), ("ints", np.int64, [[1, -2], [3, 40000]]),
                                ("shorts", np.int64, [65535]), ("flags", np.int64, [1, 0]),
                                ("halves", np.float64, [0.5, -1.25]), ("swapped", np.float64, [2.5, -3.0])):
        assert decoded[name].dtype == dtype, name
        assert decoded[name].tolist() == values, name
    assert decoded["nested"].keys() == {"inner", "3"} and decoded["nested"]["3"] == "three"
    assert decoded["nested"]["inner"]["depth"].tolist() == [1.5]
    assert (decoded["count"], decoded["rate"], decoded["name"], decoded["done"], decoded["empty"]) == (7, 0.25, "host", True, None)


def test_a_record_with_numbers_that_are_not_finite_is_refused_naming_the_field():
    """A float array of a control record is checked as it is read (a layer message's arrays
    are checked later, by `check`); whole numbers are finite. The name is the path in the
    record, nested maps joined by dots."""
    from transport.codec import decode_record, encode_record

    assert decode_record(encode_record({"steps": np.array([1, 2])}))["steps"].tolist() == [1, 2]
    for record, error in (({"beliefs": np.array([0.0, np.inf])}, "beliefs: numbers that are not finite"),
                          ({"figures": {"coverage": {"mean": np.array([np.nan])}}}, "figures.coverage.mean: numbers that are not finite")):
        with pytest.raises(CodecError, match=_exactly(error)):
            decode_record(encode_record(record))


def test_a_record_field_that_is_neither_a_value_a_map_nor_an_array_is_refused_naming_it():
    """A map other than {"map": {...}} must be an array; a "map" whose value is no map is not a
    nested map but an array that is not one."""
    from transport.codec import decode_record

    for field, error in (({"map": 5}, "outer: not an array"), ({"map": {}, "x": 1}, "outer: not an array"),
                         ({"map": {"inner": {"t": "<f8"}}}, "outer.inner: not an array"),
                         ({"t": "<f8", "s": [1], "b": b"\x00"}, "outer: 1 bytes do not fill shape [1]")):
        with pytest.raises(CodecError, match=_exactly(error)):
            decode_record(msgpack.packb({"v": 2, "outer": field}, use_bin_type=True))
    assert decode_record(msgpack.packb({"v": 2, "outer": {"map": {}}})) == {"outer": {}}


@pytest.mark.asyncio
async def test_a_host_waits_for_a_sender_behind_until_it_catches_up_or_falls_silent():
    """The real-time bound on a host's lead: it waits for a sender whose newest round is behind
    the one asked for, and goes on once that round comes (having waited); one that is silent
    for `silent_s` is not waited for any more; nothing to wait for, and it returns at once."""
    mailroom = Mailroom(MemoryTransport(MemoryHub()), "run", SHAPES, n_robots=3)
    radio = Radio(10.0, 0.0, 3, seed=0)
    behind, silent = RobotLink(mailroom, 1, radio), RobotLink(mailroom, 2, radio)
    publish_together([behind], [message(sender=1, round_index=3)])
    publish_together([silent], [message(sender=2, round_index=3)])
    assert await mailroom.wait_for_senders({1}, 3, 1.0, lambda: False) == (3, False)
    loop = asyncio.get_running_loop()
    loop.call_later(0.05, publish_together, [behind], [message(sender=1, round_index=4)])
    started = loop.time()
    assert await mailroom.wait_for_senders({1}, 4, 1.0, lambda: False) == (4, True)
    assert 0.04 < loop.time() - started < 0.5
    started = loop.time()
    assert await mailroom.wait_for_senders({2}, 5, 0.2, lambda: False) == (None, True)
    assert 0.1 < loop.time() - started < 0.5
    assert await mailroom.wait_for_senders({1}, 9, 5.0, lambda: True) == (4, False)
