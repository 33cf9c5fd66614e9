"""The Information layer's consensus over cells that come and go from a neighbour's active set."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from swarm.config import InformationParams
from swarm.layers.information import NAME, InformationLayer, CellGrid
from transport.codec import LayerMessage


def _message(layer: InformationLayer, sender: int, recipient: int) -> LayerMessage:
    variables, mean, eta, lam = layer.outgoing(np.array([recipient]))
    return LayerMessage(sender, NAME, 0, np.zeros(2), variables, mean, np.array([recipient]), eta, lam)


def _exchange(a: InformationLayer, b: InformationLayer, rounds: int) -> None:
    for _ in range(rounds):
        to_b, to_a = _message(a, 0, 1), _message(b, 1, 0)
        a.receive(0, [to_a], np.array([1]))
        b.receive(1, [to_b], np.array([0]))
        a.iterate()
        b.iterate()


def _robot_1_learnt_cell_0(keep_dormant: bool) -> tuple[InformationLayer, InformationLayer]:
    """Two robots in range; robot 0 measured cell 0 and robot 1 learnt it by consensus."""
    params = dataclasses.replace(InformationParams(), keep_dormant=keep_dormant)
    a, b = (InformationLayer(CellGrid(30.0, 10.0), params, comm_radius_m=50.0) for _ in range(2))
    a.measure(np.array([0]), np.array([0.3]))
    a.activate(np.array([15.0, 15.0]))
    b.activate(np.array([15.0, 15.0]))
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
    """Robot 1 learns cell 0 from robot 0, which measured it. Cell 0 then leaves robot 0's active
    set and comes back, five times. Kept dormant, robot 1's precision on psi there stays what one
    exchange gave; deleted and made anew, it grows at every return (the same information again)."""
    a, b = _robot_1_learnt_cell_0(keep_dormant)
    learnt = b.beliefs.lam[0, 2]
    all_cells = a.active
    for _ in range(5):
        a.active = all_cells[all_cells != 0]
        _exchange(a, b, 3)
        a.active = all_cells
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
