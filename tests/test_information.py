"""The Information layer's consensus: cells that come and go from what a neighbour shares, no
prior on cells nobody measured, and what robots that meet share."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarm.config import InformationParams
from swarm.layers.information import NAME, InformationLayer, CellGrid, visited
from transport.codec import LayerMessage


def _message(layer: InformationLayer, sender: int, recipients, position=(15.0, 15.0)) -> LayerMessage:
    """`layer`'s message to `recipients`, all standing at `position`, their links formed at round 0."""
    recipients = np.atleast_1d(np.asarray(recipients, dtype=np.int64))
    positions = np.tile(np.asarray(position, dtype=float), (len(recipients), 1))
    outgoing = layer.outgoing(recipients, positions, [0] * len(recipients))
    return LayerMessage(sender, NAME, 0, np.asarray(position, dtype=float), recipients, *outgoing)


def _exchange(a: InformationLayer, b: InformationLayer, rounds: int) -> None:
    for _ in range(rounds):
        to_b, to_a = _message(a, 0, 1), _message(b, 1, 0)
        a.receive(0, [to_a], np.array([1]))
        b.receive(1, [to_b], np.array([0]))
        a.iterate()
        b.iterate()


def _robot_1_learnt_cell_0(keep_dormant: bool) -> tuple[InformationLayer, InformationLayer]:
    """Two robots in range; robot 0 measured cell 0 and robot 1 learnt it by consensus."""
    params = dataclasses.replace(InformationParams(), keep_dormant=keep_dormant, shared_cells="sender")
    a, b = (InformationLayer(CellGrid(30.0, 10.0), params, comm_radius_m=50.0) for _ in range(2))
    a.measure(np.array([0]), np.array([0.3]))
    a.begin_update(np.array([15.0, 15.0]))
    b.begin_update(np.array([15.0, 15.0]))
    _exchange(a, b, 10)
    return a, b


def _assert_counted_once(learnt: float, after: float, keep_dormant: bool) -> None:
    """Kept dormant, robot 1's precision on psi stays what one exchange gave; deleted and made
    anew, it has grown past twice that."""
    if keep_dormant:
        assert after == pytest.approx(learnt, rel=1e-9)
    else:
        assert after > 2.0 * learnt


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_a_cell_leaving_and_rejoining_the_active_set_is_not_counted_twice(keep_dormant):
    """Robot 1 learns cell 0 from robot 0, which measured it. Cell 0 then leaves what robot 0
    shares and comes back, five times. Kept dormant, robot 1's precision on psi there stays what
    one exchange gave; deleted and made anew, it grows at every return (the same information
    again)."""
    a, b = _robot_1_learnt_cell_0(keep_dormant)
    learnt = b.beliefs.lam[0, 2]
    all_cells = a.near.copy()
    for _ in range(5):
        a.near = all_cells.copy()
        a.near[0] = False
        _exchange(a, b, 3)
        a.near = all_cells
        _exchange(a, b, 3)
    _assert_counted_once(learnt, b.beliefs.lam[0, 2], keep_dormant)


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_a_neighbour_silent_for_a_round_is_not_counted_twice(keep_dormant):
    """A round in which every message of robot 0 is lost (a drop, or out of range for a while):
    kept dormant, robot 1's factors keep robot 0's last message, and what it learnt is counted
    once; deleted and made anew, five such rounds count it again each time."""
    a, b = _robot_1_learnt_cell_0(keep_dormant)
    learnt = b.beliefs.lam[0, 2]
    for _ in range(5):
        b.receive(1, [], np.zeros(0, dtype=np.int64))
        b.iterate()
        _exchange(a, b, 3)
    _assert_counted_once(learnt, b.beliefs.lam[0, 2], keep_dormant)


def _all_in_range(n_robots: int, prior_precision: float) -> list[InformationLayer]:
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, prior_precision=prior_precision)
    layers = [InformationLayer(CellGrid(100.0, 10.0), params, comm_radius_m=100.0) for _ in range(n_robots)]
    for layer in layers:
        layer.begin_update(np.array([50.0, 50.0]))
    return layers


def _exchange_all(layers: list[InformationLayer], rounds: int) -> None:
    ids = np.arange(len(layers))
    for _ in range(rounds):
        sent = [_message(layer, i, ids[ids != i], position=(50.0, 50.0)) for i, layer in enumerate(layers)]
        for i, layer in enumerate(layers):
            layer.receive(i, [m for m in sent if m.sender != i], ids[ids != i])
        for layer in layers:
            layer.iterate()


@pytest.mark.parametrize("n_robots", [3, 10, 20])
def test_what_one_robot_measured_reaches_every_robot_in_range_within_an_update(n_robots):
    """N robots all in range of each other for two updates; then robot 0 measures the source
    cell (psi 0). With no prior on unmeasured cells, within one update (N_I = 5 exchanges)
    every other robot believes the measured value, far below the source threshold psi* = 10/255."""
    layers = _all_in_range(n_robots, prior_precision=0.0)
    _exchange_all(layers, 10)
    layers[0].measure(np.array([12]), np.array([0.0]))
    _exchange_all(layers, 5)
    for layer in layers[1:]:
        assert abs(layer.psi[12]) < 1e-9 and visited(layer.zeta)[12]
        assert not visited(layer.zeta)[np.arange(100) != 12].any(), "a cell nobody measured became known"
        np.testing.assert_array_equal(layer.psi[np.arange(100) != 12], 1.0)


def test_a_weak_prior_is_echoed_until_it_outvotes_a_measurement():
    """The same with the earlier weak prior (std 100) among 20 robots: the prior, passed around
    the loops of the consensus graph, makes every robot sure that an unmeasured cell is 1, and
    the one measurement cannot pull the others' beliefs below psi*: the test above would fail."""
    layers = _all_in_range(20, prior_precision=1e-4)
    _exchange_all(layers, 10)
    layers[0].measure(np.array([12]), np.array([0.0]))
    _exchange_all(layers, 5)
    assert min(layer.psi[12] for layer in layers[1:]) > 10 / 255
    assert min(layer.beliefs.lam[40, 2] for layer in layers[1:]) > 10.0, "an unmeasured cell's prior was not echoed"


def test_no_prior_keeps_unmeasured_cells_exactly_uninformed_and_unsent():
    """A cell nobody measured has zero precision in every belief, however long robots talk, and
    is never sent: only what a robot knows travels."""
    a, b = _all_in_range(2, prior_precision=0.0)
    a.measure(np.array([3, 4]), np.array([0.2, 0.6]))
    _exchange_all([a, b], 10)
    unmeasured = np.ones(100, dtype=bool)
    unmeasured[[3, 4]] = False
    assert not a.beliefs.lam[unmeasured].any() and not b.beliefs.lam[unmeasured].any()
    assert _message(a, 0, [1]).variables.tolist() == [3, 4]
    assert _message(b, 1, [0]).variables.size == 0, "robot 1 knows only what robot 0 told it"
    np.testing.assert_allclose(b.psi[[3, 4]], a.psi[[3, 4]], atol=1e-12)


def _chain(shared_cells: str, updates: int) -> tuple[list[InformationLayer], list[LayerMessage]]:
    """Four robots in a row 30 m apart with r_C 35: each hears only the next; robot 0 measures
    cell 0 (centre (5, 5)), 41 m from robot 1 and further from the others, in the second update,
    after each link's first update (the swap on meeting) is done. Returns the layers and the
    last messages sent."""
    params = dataclasses.replace(InformationParams(), sigma_psi=0.01, shared_cells=shared_cells)
    layers = [InformationLayer(CellGrid(200.0, 10.0), params, comm_radius_m=35.0) for _ in range(4)]
    positions = np.array([[15.0 + 30.0 * i, 15.0] for i in range(4)])
    for update in range(updates):
        if update == 1:
            layers[0].measure(np.array([0]), np.array([0.0]))
        for layer, position in zip(layers, positions):
            layer.begin_update(position)
        for _ in range(5):
            sent = []
            for i, layer in enumerate(layers):
                recipients = np.array([j for j in (i - 1, i + 1) if 0 <= j < 4], dtype=np.int64)
                outgoing = layer.outgoing(recipients, positions[recipients], [0] * len(recipients))
                sent.append(LayerMessage(i, NAME, 0, positions[i], recipients, *outgoing))
            for i, layer in enumerate(layers):
                neighbours = np.array([j for j in (i - 1, i + 1) if 0 <= j < 4], dtype=np.int64)
                layer.receive(i, [sent[j] for j in neighbours.tolist()], neighbours)
            for layer in layers:
                layer.iterate()
    return layers, sent


@pytest.mark.parametrize("shared_cells", ["link", "news"])
def test_news_crosses_a_chain_of_links_within_an_update(shared_cells):
    """With the "link" rule a cell far from a link's two robots does not cross it: only robot 0's
    neighbour learns what robot 0 measured. As news, the measurement crosses the whole chain
    (three links) within the update; two updates later it is no longer news, and robot 1 stops
    sending it to robot 2, as with the "link" rule."""
    layers, _ = _chain(shared_cells, updates=2)
    learnt = [bool(visited(layer.zeta)[0]) and abs(layer.psi[0]) < 1e-6 for layer in layers]
    assert learnt == ([True, True, True, True] if shared_cells == "news" else [True, True, False, False])
    _, sent = _chain(shared_cells, updates=4)
    assert 0 not in sent[1].part(2).variables.tolist()
