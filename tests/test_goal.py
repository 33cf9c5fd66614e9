"""The Goal layer's exploration target: nearest unvisited cell, kept until it is visited."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.scenario import load_scenario, with_overrides
from swarm.config import GoalParams, InformationParams
from swarm.layers.goal import GoalLayer, GoalLayers, iterate_together, outgoing_together, receive_together, retarget_together
from transport.codec import LayerMessage
from conftest import lone_information_layer
from swarm.layers.information import CellGrid, visited

from test_swarm import Swarm


def _lone_goal_layer(params, start):
    """The Goal layer of a robot alone in its process, in a world of 10 m cells."""
    return GoalLayer(GoalLayers(params, 10.0, 1), 0, np.array(start), np.random.default_rng(0))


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
    layer = _lone_goal_layer(params, [15.1, 5.0])
    retarget_together([layer], [information], np.array([15.1, 5.0])[None])
    np.testing.assert_array_equal(layer.exploration_target, [25.0, 5.0])
    retarget_together([layer], [information], np.array([14.9, 5.0])[None])  # now (5, 5) is the nearer
    np.testing.assert_array_equal(layer.exploration_target, second_target)


@pytest.mark.parametrize("offset_m", [-1e-12, 0.0, 1e-12])
def test_round_off_does_not_choose_between_equally_near_cells(offset_m):
    """A robot halfway between (5, 5) and (25, 5), as robots of a grid formation stand between
    cells, goes to the lower-indexed one wherever round-off puts it."""
    information = _row_with_two_gaps()
    layer = _lone_goal_layer(GoalParams(), [15.0, 5.0])
    retarget_together([layer], [information], np.array([15.0 + offset_m, 5.0])[None])
    np.testing.assert_array_equal(layer.exploration_target, [5.0, 5.0])


def test_a_visited_target_gives_way_to_the_nearest_unvisited_cell():
    information = _row_with_two_gaps()
    layer = _lone_goal_layer(GoalParams(), [15.1, 5.0])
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


def _goal_message(layer, recipients):
    recipients = np.array(recipients, dtype=np.int64)
    return LayerMessage(layer.robot, "goal", 0, layer.goal.copy(), recipients, *outgoing_together([layer], [recipients])[0])


def _diversity_rows(layer):
    """{neighbour: (remote eta, last message eta)} of a Goal layer's diversity rows."""
    table = layer.layers.diversity
    mine = np.flatnonzero(table.owner == layer.robot)
    return {int(table.neighbour[row]): (table.remote_eta[row].copy(), table.msg_eta[row].copy()) for row in mine}


def test_a_goal_message_replaces_its_row_and_silence_or_an_empty_one_removes_it():
    """Robot 0 has rows with robots 1 to 4 and its own messages in them. Then 1 sends again
    (its row takes the new remote side and keeps its message), 2 is heard addressing another
    robot only (its row stays as it was), 3 addresses robot 0 with nothing and 4 is not heard
    (both rows go); robot 1's rows with robot 0 stay as they were."""
    layers = GoalLayers(GoalParams(), 10.0, 5)
    goals = [GoalLayer(layers, robot, np.array([2.0 * robot, 0.0]), np.random.default_rng(robot)) for robot in range(5)]
    everyone = [np.array([n for n in range(5) if n != robot]) for robot in range(5)]
    sent = [_goal_message(layer, others) for layer, others in zip(goals, everyone)]
    receive_together(goals, list(range(5)), [[sent[n] for n in others] for others in everyone], everyone)
    iterate_together(goals)
    before, before_1 = _diversity_rows(goals[0]), _diversity_rows(goals[1])
    assert set(before) == {1, 2, 3, 4} and all(message.any() for _, message in before.values())
    layers.mean[1, 0] += 0.5
    layers.eta[1, 0] += 0.5
    nothing = LayerMessage(3, "goal", 0, goals[3].goal.copy(), np.array([0]), np.zeros(0, dtype=np.int64), np.zeros((0, 2)),
                           np.zeros((1, 0), dtype=bool), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    taken = [_goal_message(goals[1], [0]), _goal_message(goals[2], [4]), nothing]
    receive_together(goals[:1], [0], [taken], [np.array([1, 2, 3])])
    after = _diversity_rows(goals[0])
    assert set(after) == {1, 2}
    np.testing.assert_array_equal(after[1][1], before[1][1])
    assert not np.array_equal(after[1][0], before[1][0])
    np.testing.assert_array_equal(after[2][0], before[2][0])
    np.testing.assert_array_equal(after[2][1], before[2][1])
    assert {n: [side.tolist() for side in row] for n, row in _diversity_rows(goals[1]).items()} == {
        n: [side.tolist() for side in row] for n, row in before_1.items()
    }
