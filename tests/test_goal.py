"""The Goal layer's exploration target: nearest unvisited cell, kept until it is visited."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.scenario import load_scenario, with_overrides
from swarm.config import GoalParams, InformationParams
from swarm.layers.goal import GoalLayer, retarget_together
from conftest import lone_information_layer
from swarm.layers.information import CellGrid, visited

from test_swarm import Swarm


def _row_with_two_gaps():
    """A 30 m world whose cells are all visited but (5, 5) and (25, 5), 20 m apart."""
    information = lone_information_layer(CellGrid(30.0, 10.0), InformationParams(), comm_radius_m=30.0)
    seen = np.array([c for c in range(9) if c not in (0, 2)])
    information.measure(seen, np.full(seen.size, 0.5))
    assert visited(information.zeta).sum() == 7
    return information


@pytest.mark.parametrize("keep_target, second_target", [(True, [25.0, 5.0]), (False, [5.0, 5.0])])
def test_the_exploration_target_is_kept_while_unvisited(keep_target, second_target):
    information = _row_with_two_gaps()
    params = dataclasses.replace(GoalParams(), keep_target=keep_target)
    layer = GoalLayer(params, 10.0, np.array([15.1, 5.0]), np.random.default_rng(0))
    retarget_together([layer], [information], np.array([15.1, 5.0])[None])
    np.testing.assert_array_equal(layer.exploration_target, [25.0, 5.0])
    retarget_together([layer], [information], np.array([14.9, 5.0])[None])  # now (5, 5) is the nearer
    np.testing.assert_array_equal(layer.exploration_target, second_target)


@pytest.mark.parametrize("offset_m", [-1e-12, 0.0, 1e-12])
def test_round_off_does_not_choose_between_equally_near_cells(offset_m):
    """A robot halfway between (5, 5) and (25, 5), as robots of a grid formation stand between
    cells, goes to the lower-indexed one wherever round-off puts it."""
    information = _row_with_two_gaps()
    layer = GoalLayer(GoalParams(), 10.0, np.array([15.0, 5.0]), np.random.default_rng(0))
    retarget_together([layer], [information], np.array([15.0 + offset_m, 5.0])[None])
    np.testing.assert_array_equal(layer.exploration_target, [5.0, 5.0])


def test_a_visited_target_gives_way_to_the_nearest_unvisited_cell():
    information = _row_with_two_gaps()
    layer = GoalLayer(GoalParams(), 10.0, np.array([15.1, 5.0]), np.random.default_rng(0))
    retarget_together([layer], [information], np.array([15.1, 5.0])[None])
    information.measure(np.array([2]), np.array([0.5]))
    retarget_together([layer], [information], np.array([15.1, 5.0])[None])
    np.testing.assert_array_equal(layer.exploration_target, [5.0, 5.0])


def test_a_lone_robot_does_not_stall_between_two_unvisited_cells():
    """Alone (as every robot is under alpha = 1), the robot of exploration.toml with seed 1 once
    stopped at 14 s halfway between two unvisited cells, its target flipping every second."""
    scenario = with_overrides(load_scenario("scenarios/exploration.toml"), {"robots.count": 1})
    swarm = Swarm(scenario)
    counts = []
    for _ in range(4):
        swarm.run_steps(100)
        counts.append(int(visited(swarm.robots[0].information.zeta).sum()))
    assert counts[3] >= counts[1] + 8, f"cells visited at 10, 20, 30, 40 s: {counts}"
