"""The Goal layer (docs/design.md section 2.4): its prior, signal and exploration factors summed
into the goal belief, the exploration target (nearest unvisited cell, kept until it is visited;
a random cell once all are), and the goal-diversity factor between robots."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sim.scenario import load_scenario, with_overrides
from swarm.config import GoalParams, InformationParams
from swarm.layers.goal import NO_CELL, GoalLayers
from swarm.layers.information import ZETA, CellGrid, InformationLayers, visited
from swarm.messages import RoundMessages
from transport.codec import LayerMessage
from conftest import lone_information_layer

from test_swarm import Swarm


def _lone_goal_layers(params, start):
    """The Goal layers of a process with one robot (index 0), in a world of 10 m cells, the robot
    started at `start`."""
    layers = GoalLayers(params, 10.0, 1)
    layers.reset(0, np.array(start), np.random.default_rng(0))
    return layers


def _row_with_two_gaps():
    """The Information layers of a process with one robot (index 0) in a 30 m world whose cells
    it has all visited but (5, 5) and (25, 5), 20 m apart."""
    information = lone_information_layer(CellGrid(30.0, 10.0), InformationParams(), comm_radius_m=30.0)
    seen = np.array([c for c in range(9) if c not in (0, 2)])
    information.measure(0, seen, np.full(seen.size, 0.5))
    assert visited(information.mean[0, :, ZETA]).sum() == 7
    return information


@pytest.mark.parametrize("keep_target, second_target", [(True, [25.0, 5.0]), (False, [5.0, 5.0])])
def test_the_exploration_target_is_kept_while_unvisited(keep_target, second_target):
    information = _row_with_two_gaps()
    params = dataclasses.replace(GoalParams(), keep_target=keep_target)
    layers = _lone_goal_layers(params, [15.1, 5.0])
    _retarget(layers, information, [[15.1, 5.0]])
    np.testing.assert_array_equal(layers.exploration_target[0], [25.0, 5.0])
    _retarget(layers, information, [[14.9, 5.0]])  # now (5, 5) is the nearer
    np.testing.assert_array_equal(layers.exploration_target[0], second_target)


@pytest.mark.parametrize("offset_m", [-1e-12, 0.0, 1e-12])
def test_round_off_does_not_choose_between_equally_near_cells(offset_m):
    """A robot halfway between (5, 5) and (25, 5), as robots of a grid formation stand between
    cells, goes to the lower-indexed one wherever round-off puts it."""
    information = _row_with_two_gaps()
    layers = _lone_goal_layers(GoalParams(), [15.0, 5.0])
    _retarget(layers, information, [[15.0 + offset_m, 5.0]])
    np.testing.assert_array_equal(layers.exploration_target[0], [5.0, 5.0])


def test_a_visited_target_gives_way_to_the_nearest_unvisited_cell():
    information = _row_with_two_gaps()
    layers = _lone_goal_layers(GoalParams(), [15.1, 5.0])
    _retarget(layers, information, [[15.1, 5.0]])
    information.measure(0, np.array([2]), np.array([0.5]))
    _retarget(layers, information, [[15.1, 5.0]])
    np.testing.assert_array_equal(layers.exploration_target[0], [5.0, 5.0])


def test_a_lone_robot_does_not_stall_between_two_unvisited_cells():
    """Alone (as every robot is under alpha = 1), the robot of exploration.toml with seed 1 once
    stopped at 14 s halfway between two unvisited cells, its target flipping every second."""
    scenario = with_overrides(load_scenario("scenarios/exploration.toml"), {"robots.count": 1})
    swarm = Swarm(scenario)
    counts = []
    for _ in range(4):
        swarm.run_steps(100)
        counts.append(int(visited(swarm.robots[0].zeta).sum()))
    assert counts[3] >= counts[1] + 8, f"cells visited at 10, 20, 30, 40 s: {counts}"


def _goal_message(layers, robot, recipients):
    """The Goal message of robot `robot` (its id is its index) to `recipients`."""
    recipients = np.array(recipients, dtype=np.int64)
    return LayerMessage(robot, "goal", 0, layers.mean[robot, 0].copy(), recipients, *layers.outgoing([robot], [recipients])[0])


def _diversity_rows(layers, robot):
    """{neighbour: (remote eta, last message eta)} of a robot's Goal diversity rows."""
    table = layers.diversity
    mine = np.flatnonzero(table.owner == robot)
    return {int(table.neighbour[row]): (table.remote_eta[row].copy(), table.msg_eta[row].copy()) for row in mine}


def test_a_goal_message_replaces_its_row_and_silence_or_an_empty_one_removes_it():
    """Robot 0 has rows with robots 1 to 4 and its own messages in them. Then 1 sends again
    (its row takes the new remote side and keeps its message), 2 is heard addressing another
    robot only (its row stays as it was), 3 addresses robot 0 with nothing and 4 is not heard
    (both rows go); robot 1's rows with robot 0 stay as they were."""
    layers = _goal_layers(GoalParams(), [[2.0 * robot, 0.0] for robot in range(5)])
    everyone = [np.array([n for n in range(5) if n != robot]) for robot in range(5)]
    sent = [_goal_message(layers, robot, others) for robot, others in enumerate(everyone)]
    layers.receive(list(range(5)), RoundMessages(list(range(5)), [[sent[n] for n in others] for others in everyone]), everyone)
    layers.iterate(np.arange(5, dtype=np.int64))
    before, before_1 = _diversity_rows(layers, 0), _diversity_rows(layers, 1)
    assert set(before) == {1, 2, 3, 4} and all(message.any() for _, message in before.values())
    layers.mean[1, 0] += 0.5
    layers.eta[1, 0] += 0.5
    nothing = LayerMessage(3, "goal", 0, layers.mean[3, 0].copy(), np.array([0]), np.zeros(0, dtype=np.int64), np.zeros((0, 2)),
                           np.zeros((1, 0), dtype=bool), np.zeros((0, 2)), np.zeros((0, 2, 2)))
    taken = [_goal_message(layers, 1, [0]), _goal_message(layers, 2, [4]), nothing]
    layers.receive([0], RoundMessages([0], [taken]), [np.array([1, 2, 3])])
    after = _diversity_rows(layers, 0)
    assert set(after) == {1, 2}
    np.testing.assert_array_equal(after[1][1], before[1][1])
    assert not np.array_equal(after[1][0], before[1][0])
    np.testing.assert_array_equal(after[2][0], before[2][0])
    np.testing.assert_array_equal(after[2][1], before[2][1])
    assert {n: [side.tolist() for side in row] for n, row in _diversity_rows(layers, 1).items()} == {
        n: [side.tolist() for side in row] for n, row in before_1.items()
    }


# A 30 m world of 10 m cells, cell = row * 3 + column, centres:
#   6 (5, 25)   7 (15, 25)   8 (25, 25)
#   3 (5, 15)   4 (15, 15)   5 (25, 15)
#   0 (5, 5)    1 (15, 5)    2 (25, 5)
# Six cells measured; 2, 6 and 8 stay unvisited and show psi = 1 (nothing known of them).
MEASURED = np.array([0, 1, 3, 4, 5, 7])
# Lowest believed psi 0.2 at cell 7 (15, 25), u = 0.8; highest measured 0.9 at cell 1 (15, 5).
PSI_LOWEST_AT_7 = np.array([0.5, 0.9, 0.6, 0.4, 0.7, 0.2])
# Lowest believed psi 0.1 at cell 3 (5, 15), u = 0.9; highest measured 0.9 at cell 1 (15, 5).
PSI_LOWEST_AT_3 = np.array([0.5, 0.9, 0.1, 0.4, 0.7, 0.8])
SOURCE_SEEKING = (InformationParams(sigma_psi=0.01), GoalParams(sigma_signal=0.5))
EXPLORATION = (InformationParams(), GoalParams())


def _measured_world(params, readings, cells=MEASURED):
    """The Information layers of len(readings) robots of one process in the 30 m world, robot r
    having measured `cells` once with the values readings[r]: each measured cell's psi belief is
    its reading (one sensor factor, no prior), its zeta belief 1."""
    information = InformationLayers(CellGrid(30.0, 10.0), params, 30.0, len(readings))
    for robot, values in enumerate(readings):
        information.measure(robot, cells, np.asarray(values, dtype=float))
    return information


def _goal_layers(params, starts, seeds=None):
    """The Goal layers of len(starts) robots of one process in a world of 10 m cells, robot r
    started at starts[r] with the generator of seed seeds[r] (r by default)."""
    layers = GoalLayers(params, 10.0, len(starts))
    for robot, start in enumerate(starts):
        layers.reset(robot, np.array(start, dtype=float), np.random.default_rng(robot if seeds is None else seeds[robot]))
    return layers


def _retarget(layers, information, positions):
    """Retarget robots 0 to len(positions) - 1 of `layers` together, each from the same robot's
    Information beliefs in `information`, at `positions`."""
    robots = np.arange(len(positions), dtype=np.int64)
    layers.retarget(robots, information, np.array(positions, dtype=float))


def test_the_signal_factor_pulls_each_robot_to_the_cell_it_believes_lowest():
    """Source seeking (s_i = 0.5), with the exploration factor made negligible (s_e = 1e6 m) so the
    signal alone moves the goal. Robot 0 believes cell 7 (15, 25) lowest (psi 0.2, u = 0.8),
    robot 1 cell 3 (5, 15) (psi 0.1, u = 0.9); both believe cell 1 (15, 5) highest of what they
    measured, and the unvisited cells show psi = 1. The signal potential of h = u (x - p) with
    precision s_i^-2 is precision u^2 / s_i^2 about p: 0.64 * 4 = 2.56 for robot 0 and
    0.81 * 4 = 3.24 for robot 1, so with the prior 1e-4 (s_prior = 100 m) about the start (3, 27)
    the goal is p + 1e-4 (start - p) / (2.56 + 1e-4): within 1e-3 m of the lowest cell, 20 m or more
    from the highest."""
    information_params, goal_params = SOURCE_SEEKING
    information = _measured_world(information_params, [PSI_LOWEST_AT_7, PSI_LOWEST_AT_3])
    layers = _goal_layers(dataclasses.replace(goal_params, sigma_exploration=1e6), [[3.0, 27.0], [3.0, 27.0]])
    _retarget(layers, information, [[12.0, 8.0], [12.0, 8.0]])
    layers.iterate(np.array([0, 1]))
    np.testing.assert_allclose(layers.lam[:, 0], [np.eye(2) * (2.56 + 1e-4 + 1e-12), np.eye(2) * (3.24 + 1e-4 + 1e-12)], rtol=1e-9)
    np.testing.assert_allclose(layers.mean[0, 0], [15.0, 25.0], atol=1e-3)
    np.testing.assert_allclose(layers.mean[1, 0], [5.0, 15.0], atol=1e-3)
    assert np.linalg.norm(layers.mean[:, 0] - [15.0, 5.0], axis=1).min() > 10.0


def test_of_equally_low_cells_the_signal_takes_the_lowest_indexed():
    """Cells 3 (5, 15) and 7 (15, 25) both believed 0.2, the lowest: the signal target is cell 3,
    the first, as numpy's argmin takes it (source seeking, exploration negligible, as above)."""
    information_params, goal_params = SOURCE_SEEKING
    information = _measured_world(information_params, [np.array([0.5, 0.9, 0.2, 0.4, 0.7, 0.2])])
    layers = _goal_layers(dataclasses.replace(goal_params, sigma_exploration=1e6), [[3.0, 27.0]])
    _retarget(layers, information, [[12.0, 8.0]])
    layers.iterate(np.array([0]))
    np.testing.assert_allclose(layers.mean[0, 0], [5.0, 15.0], atol=1e-3)


@pytest.mark.parametrize("sigma_exploration", [0.1, 2.0])
def test_the_exploration_factor_pulls_to_the_nearest_unvisited_centre_with_precision_s_e_squared_inverse(sigma_exploration):
    """The robot stands at (22, 21), started at (3, 27). Of the unvisited cells 2 (25, 5), 6 (5, 25)
    and 8 (25, 25), squared distances 9 + 256, 289 + 16 and 9 + 16: p_e = (25, 25), not the cell
    6 nearest the start. With the signal made negligible (s_i = 1e9 m), the goal belief is the
    prior plus the exploration potential: Lambda = (1e-4 + s_e^-2) I and
    eta = 1e-4 (3, 27) + s_e^-2 (25, 25); s_e^-2 = 100 or 0.25."""
    information = _measured_world(InformationParams(), [PSI_LOWEST_AT_7])
    layers = _goal_layers(dataclasses.replace(GoalParams(), sigma_signal=1e9, sigma_exploration=sigma_exploration), [[3.0, 27.0]])
    _retarget(layers, information, [[22.0, 21.0]])
    layers.iterate(np.array([0]))
    np.testing.assert_array_equal(layers.exploration_target[0], [25.0, 25.0])
    assert layers.exploration_cell[0] == 8
    precision = sigma_exploration**-2
    np.testing.assert_allclose(layers.lam[0, 0], (1e-4 + precision) * np.eye(2), rtol=1e-12)
    np.testing.assert_allclose(layers.eta[0, 0], [3e-4 + 25.0 * precision, 2.7e-3 + 25.0 * precision], rtol=1e-12)


@pytest.mark.parametrize(
    "settings, lam, eta",
    [
        # s_i = 1000: signal precision u^2 / s_i^2 = 0.64e-6.
        # lam = 1e-4 + 0.64e-6 + 100; eta = 1e-4 (3, 27) + 0.64e-6 (15, 25) + 100 (25, 5).
        (EXPLORATION, 100.00010064, [3e-4 + 9.6e-6 + 2500.0, 2.7e-3 + 1.6e-5 + 500.0]),
        # s_i = 0.5: signal precision 0.64 * 4 = 2.56.
        # lam = 1e-4 + 2.56 + 100; eta = 1e-4 (3, 27) + 2.56 (15, 25) + 100 (25, 5).
        (SOURCE_SEEKING, 102.5601, [3e-4 + 38.4 + 2500.0, 2.7e-3 + 64.0 + 500.0]),
    ],
    ids=["exploration", "source_seeking"],
)
def test_a_lone_robots_goal_belief_is_the_sum_of_its_prior_signal_and_exploration_potentials(settings, lam, eta):
    """Alone (no diversity rows), after a retarget and an iteration, the goal belief is exactly the
    sum of three linear potentials, each (Lambda_k, Lambda_k target_k): the prior N(start, 100^2 I)
    about the start (3, 27), Lambda = 1e-4; the signal about cell 7 (15, 25), believed lowest
    (psi 0.2, u = 0.8), Lambda = u^2 / s_i^2; the exploration factor about cell 2 (25, 5), the
    unvisited cell nearest the robot at (12, 8) (squared distance 169 + 9, against 49 + 289 for
    cell 6 and 169 + 289 for cell 8), Lambda = 1 / 0.1^2 = 100. The mean is eta / lam. Dropping
    any term, or weighting it otherwise, moves lam or eta by 1e-7 of itself at least."""
    information_params, goal_params = settings
    information = _measured_world(information_params, [PSI_LOWEST_AT_7])
    layers = _goal_layers(goal_params, [[3.0, 27.0]])
    _retarget(layers, information, [[12.0, 8.0]])
    layers.iterate(np.array([0]))
    np.testing.assert_array_equal(layers.exploration_target[0], [25.0, 5.0])
    np.testing.assert_allclose(layers.lam[0, 0], lam * np.eye(2), rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(layers.eta[0, 0], eta, rtol=1e-12)
    np.testing.assert_allclose(layers.mean[0, 0], np.array(eta) / lam, rtol=1e-12)


def test_the_goal_diversity_potential_is_h_equal_1_minus_distance_over_r_D_below_r_D_only():
    """The goal-diversity factor of a Goal layer in a world of 10 m cells: r_D = 10, s_g = 0.01.
    Goals at (10, 20) and (13, 24): d = 5, h = 1 - 5/10 = 0.5, J = dh/d(x1, x2) =
    -(x1 - x2) / (r_D d) on x1 and its negative on x2 = (0.06, 0.08, -0.06, -0.08).
    Lambda_f = J^T s_g^-2 J = 1e4 J J^T (36, 48, 64 in the owner's block);
    eta_f = J^T s_g^-2 (J x0 - h) with J x0 = 0.6 + 1.6 - 0.78 - 1.92 = -0.5, so J x0 - h = -1
    and eta_f = -1e4 J = (-600, -800, 600, 800). At d = 10 and d = 20 the factor is inactive:
    a zero potential."""
    kind = GoalLayers(GoalParams(), 10.0, 2).diversity.kind
    eta, lam = kind.potential(np.array([[10.0, 20.0, 13.0, 24.0], [10.0, 20.0, 16.0, 28.0], [10.0, 20.0, 22.0, 36.0]]))
    jacobian = np.array([0.06, 0.08, -0.06, -0.08])
    np.testing.assert_allclose(eta[0], [-600.0, -800.0, 600.0, 800.0], rtol=1e-12)
    np.testing.assert_allclose(lam[0], 1e4 * np.outer(jacobian, jacobian), rtol=1e-12)
    np.testing.assert_allclose(lam[0, :2, :2], [[36.0, 48.0], [48.0, 64.0]], rtol=1e-12)
    np.testing.assert_array_equal(eta[1:], 0.0)
    np.testing.assert_array_equal(lam[1:], 0.0)


def _exchange_goals(layers, robots, round_number):
    """One Goal exchange between all `robots` of `layers` (ids = indices): each sends every other
    its goal message, each takes all of them, then one iteration."""
    everyone = [np.array([n for n in robots if n != robot], dtype=np.int64) for robot in robots]
    sent = [
        LayerMessage(robot, "goal", round_number, layers.mean[robot, 0].copy(), others, *outgoing)
        for robot, others, outgoing in zip(robots, everyone, layers.outgoing(robots, everyone))
    ]
    layers.receive(robots, RoundMessages(robots, [[sent[n] for n in others] for others in everyone]), everyone)
    layers.iterate(np.array(robots, dtype=np.int64))


def test_goal_diversity_messages_push_apart_two_robots_given_the_same_exploration_target():
    """Two robots stand at (12, 8), so both take cell 2 (25, 5) as exploration target, and both
    believe cell 7 (15, 25) lowest (u = 0.8); they started at (10, 15) and (20, 15). Each prior
    (Goal prior plus signal plus exploration) has L = 1e-4 + 0.64e-6 + 100 and
    eta = 1e-4 start + 0.64e-6 (15, 25) + 100 (25, 5): the means share y and lie 1e-3 / L ~ 1e-5 m
    apart in x, robot 0 to the left. Along x the diversity potential is then
    (s_g^-2 / r_D^2) [[1, -1], [-1, 1]] = 100 [[1, -1], [-1, 1]] with eta_f = 1e3 (-1, 1) (J x0 - h
    = -1 at any d < r_D), nothing along y. Robot 1's first message is its whole prior, so by Schur
    complement the message to robot 0 is precision c = 100 L / (100 + L) along x and
    eta = -1e3 + 100 (1e3 + L m1) / (100 + L) = c (m1 - 10): "be r_D left of robot 1"; robot 1's
    mirrors it, c (m0 + 10). Robot 1 keeps sending its prior (its belief less that row's message),
    so the beliefs stay at prior + message: x means (L m0 + c (m1 - 10)) / (L + c) and
    (L m1 + c (m0 + 10)) / (L + c), about 6.67 m apart against 1e-5 m without the messages."""
    information = _measured_world(InformationParams(), [PSI_LOWEST_AT_7, PSI_LOWEST_AT_7])
    layers = _goal_layers(GoalParams(), [[10.0, 15.0], [20.0, 15.0]])
    _retarget(layers, information, [[12.0, 8.0], [12.0, 8.0]])
    np.testing.assert_array_equal(layers.exploration_target, [[25.0, 5.0], [25.0, 5.0]])
    L = 1e-4 + 0.64e-6 + 100.0
    prior_eta = np.array([[1e-3 + 9.6e-6 + 2500.0, 1.5e-3 + 1.6e-5 + 500.0], [2e-3 + 9.6e-6 + 2500.0, 1.5e-3 + 1.6e-5 + 500.0]])
    m0, m1 = prior_eta[:, 0] / L
    np.testing.assert_allclose(layers.mean[:, 0], prior_eta / L, rtol=1e-12)
    assert 0.0 < m1 - m0 < 2e-5
    c = 100.0 * L / (100.0 + L)
    for round_number in range(4):
        _exchange_goals(layers, [0, 1], round_number)
        np.testing.assert_allclose(layers.lam[0, 0], [[L + c, 0.0], [0.0, L]], rtol=1e-9)
        np.testing.assert_allclose(layers.lam[1, 0], [[L + c, 0.0], [0.0, L]], rtol=1e-9)
        np.testing.assert_allclose(layers.eta[0, 0], prior_eta[0] + [c * (m1 - 10.0), 0.0], rtol=1e-9)
        np.testing.assert_allclose(layers.eta[1, 0], prior_eta[1] + [c * (m0 + 10.0), 0.0], rtol=1e-9)
    apart = layers.mean[1, 0] - layers.mean[0, 0]
    expected = ((L * m1 + c * (m0 + 10.0)) - (L * m0 + c * (m1 - 10.0))) / (L + c)
    np.testing.assert_allclose(apart, [expected, 0.0], rtol=1e-9, atol=1e-9)
    assert 6.6 < apart[0] < 6.7


def test_goals_farther_apart_than_r_D_send_no_diversity_message():
    """Robot 0 at (22, 8) heads for cell 2 (25, 5) and robot 1 at (8, 22) for cell 6 (5, 25): their
    goals are about 28 m apart, beyond r_D = 10, so the diversity factor between them is inactive,
    its messages zero, and after exchanges each goal belief is its prior plus unary terms exactly."""
    information = _measured_world(InformationParams(), [PSI_LOWEST_AT_7, PSI_LOWEST_AT_7])
    layers = _goal_layers(GoalParams(), [[10.0, 15.0], [20.0, 15.0]])
    _retarget(layers, information, [[22.0, 8.0], [8.0, 22.0]])
    np.testing.assert_array_equal(layers.exploration_target, [[25.0, 5.0], [5.0, 25.0]])
    alone_eta, alone_lam = layers.eta.copy(), layers.lam.copy()
    for round_number in range(2):
        _exchange_goals(layers, [0, 1], round_number)
    assert len(layers.diversity.key) == 2
    np.testing.assert_array_equal(layers.diversity.msg_eta, 0.0)
    np.testing.assert_array_equal(layers.diversity.msg_lam, 0.0)
    np.testing.assert_array_equal(layers.eta, alone_eta)
    np.testing.assert_array_equal(layers.lam, alone_lam)


def test_once_every_cell_is_visited_the_target_is_a_random_cell_redrawn_within_arrival_m():
    """Every cell measured: no exploration cell, and the exploration factor pulls to a random cell
    drawn from the robot's own generator (seed 4: cell 6 (5, 25), then cell 8 (25, 25)). It is
    kept while the robot is farther than goal.arrival_m = 5 m from it (at (8, 29.1): sqrt(9 +
    16.81) = 5.08 m) and redrawn once within (at (8, 28.9): sqrt(9 + 15.21) = 4.92 m). The goal
    belief's eta is 1e-4 start + 0.64e-6 (15, 25) (signal at cell 7, psi 0.2) + 100 target."""
    everything = np.arange(9)
    information = _measured_world(InformationParams(), [[0.5, 0.9, 0.3, 0.6, 0.4, 0.7, 0.8, 0.2, 0.45]], cells=everything)
    layers = _goal_layers(GoalParams(), [[3.0, 27.0]], seeds=[4])
    twin = np.random.default_rng(4)
    first, second = int(twin.integers(9)), int(twin.integers(9))
    assert (first, second) == (6, 8)
    targets = []
    for position in ([25.0, 5.0], [8.0, 29.1], [8.0, 28.9], [25.0, 5.0]):
        _retarget(layers, information, [position])
        assert layers.exploration_cell[0] == -1
        targets.append(layers.exploration_target[0].tolist())
        np.testing.assert_allclose(
            layers.eta[0, 0], 1e-4 * np.array([3.0, 27.0]) + 0.64e-6 * np.array([15.0, 25.0]) + 100.0 * layers.exploration_target[0],
            rtol=1e-12,
        )
    assert targets == [[5.0, 25.0], [5.0, 25.0], [25.0, 25.0], [25.0, 25.0]]


def test_a_new_goal_layer_stands_at_its_start_and_a_reset_forgets_its_targets():
    """Two robots of one process start at (3, 27) and (12, 8): each goal belief is its weak prior
    N(start, 100^2 I) alone (Lambda = 1e-4 I, eta = 1e-4 start), so the means, (robots, 1, 2),
    are the starts; the exploration target is the start, no cell is picked, nothing is counted.
    After a retarget (robot 0 at (22, 21) takes cell 8 (25, 25)), robot 0 made new at (20, 20)
    has all of that back at its new start, and robot 1 keeps its target."""
    starts = [[3.0, 27.0], [12.0, 8.0]]
    layers = _goal_layers(GoalParams(), starts)
    np.testing.assert_allclose(layers.mean, [[[3.0, 27.0]], [[12.0, 8.0]]], rtol=1e-12)
    np.testing.assert_allclose(layers.lam, [[1e-4 * np.eye(2)], [1e-4 * np.eye(2)]], rtol=1e-12)
    for robot, start in enumerate(starts):
        np.testing.assert_allclose(layers.mean[robot, 0], start, rtol=1e-12)
        np.testing.assert_array_equal(layers.exploration_target[robot], start)
        assert int(layers.exploration_cell[robot]) == NO_CELL
        assert int(layers.non_finite[robot]) == 0
    _retarget(layers, _measured_world(InformationParams(), [PSI_LOWEST_AT_7, PSI_LOWEST_AT_7]), [[22.0, 21.0], [12.0, 8.0]])
    assert layers.exploration_cell.tolist() == [8, 2]
    layers.reset(0, np.array([20.0, 20.0]), np.random.default_rng(0))
    np.testing.assert_array_equal(layers.exploration_target[0], [20.0, 20.0])
    np.testing.assert_allclose(layers.mean[0, 0], [20.0, 20.0], rtol=1e-12)
    assert int(layers.exploration_cell[0]) == NO_CELL and int(layers.non_finite[0]) == 0
    np.testing.assert_array_equal(layers.exploration_target[1], [25.0, 5.0])
    assert int(layers.exploration_cell[1]) == 2


def test_a_diversity_message_that_is_not_finite_is_zeroed_and_counted_at_every_iteration():
    """Robot 0, at (10, 15), hears robot 7 of another process whose goal is at (13, 15) and whose
    message carries no information (eta = 0, Lambda = 0: finite, so the link lets it through).
    d = 3 < r_D = 10, so the factor is active, its potential along x only (Lambda_f =
    (s_g^-2 / r_D^2) [[1, -1], [-1, 1]] = 100 [[1, -1], [-1, 1]]): the neighbour's slot, 100 along
    x plus nothing, is singular along y, and the Schur complement is not finite. The message is
    zeroed (the belief stays the prior 1e-4 (10, 15), 1e-4 I) and counted: 1 after one
    iteration, 2 after two; robot 1 counts nothing. A reset clears the count."""
    layers = _goal_layers(GoalParams(), [[10.0, 15.0], [20.0, 5.0]])
    empty = LayerMessage(7, "goal", 0, np.array([13.0, 15.0]), np.array([0]), np.array([0]), np.array([[13.0, 15.0]]),
                         np.ones((1, 1), dtype=bool), np.zeros((1, 2)), np.zeros((1, 2, 2)))
    layers.receive([0], RoundMessages([0], [[empty]]), [np.array([7])])
    for count in (1, 2):
        layers.iterate(np.array([0, 1], dtype=np.int64))
        assert layers.non_finite.tolist() == [count, 0]
        np.testing.assert_array_equal(layers.diversity.msg_eta, 0.0)
        np.testing.assert_array_equal(layers.diversity.msg_lam, 0.0)
        np.testing.assert_allclose(layers.eta[0, 0], [1e-3, 1.5e-3], rtol=1e-12)
        np.testing.assert_allclose(layers.lam[0, 0], 1e-4 * np.eye(2), rtol=1e-12)
    layers.reset(0, np.array([10.0, 15.0]), np.random.default_rng(0))
    assert int(layers.non_finite[0]) == 0


def _rows_of(layers, robot):
    """(neighbour, remote eta, remote lam, remote mean, message eta, message lam) of a robot's
    diversity rows, as lists."""
    table = layers.diversity
    return [
        [int(table.neighbour[row])]
        + [getattr(table, name)[row].tolist() for name in ("remote_eta", "remote_lam", "remote_mean", "msg_eta", "msg_lam")]
        for row in np.flatnonzero(table.owner == robot)
    ]


def test_computing_one_robots_goal_layer_leaves_the_others_of_its_process_as_they_were():
    """Three robots of one process start within r_D = 10 of each other, at (10, 15), (16, 15) and
    (13, 19) (d = 6, 5, 5), and exchange goals once: each has rows with both others and active
    messages in its belief. Then robot 1 takes a second message of robot 2 only and no longer
    hears robot 0: its row with 0 goes, its row with 2 gets the new remote side, and its belief,
    not iterated since, is still prior + both rows' earlier messages. Iterating, retargeting or
    resetting robot 0 alone must leave robot 1's belief and rows exactly as they were; a reset
    of robot 0 drops robot 0's rows only, its goal back at its new start (the weak prior alone)."""
    layers = _goal_layers(GoalParams(), [[10.0, 15.0], [16.0, 15.0], [13.0, 19.0]])
    _exchange_goals(layers, [0, 1, 2], 0)
    assert len(layers.diversity.key) == 6 and (np.abs(layers.diversity.msg_eta).max(axis=1) > 0.0).all()
    second = LayerMessage(2, "goal", 1, layers.mean[2, 0].copy(), np.array([0, 1]), *layers.outgoing([2], [np.array([0, 1])])[0])
    layers.receive([1], RoundMessages([1], [[second]]), [np.array([2])])
    rows_1 = _rows_of(layers, 1)
    assert [row[0] for row in rows_1] == [2]
    belief_1 = [layers.eta[1].copy(), layers.lam[1].copy(), layers.mean[1].copy()]

    def robot_1_as_it_was():
        assert _rows_of(layers, 1) == rows_1
        for now, before in zip((layers.eta[1], layers.lam[1], layers.mean[1]), belief_1):
            np.testing.assert_array_equal(now, before)

    layers.iterate(np.array([0], dtype=np.int64))
    robot_1_as_it_was()
    _retarget(layers, _measured_world(InformationParams(), [PSI_LOWEST_AT_7]), [[12.0, 8.0]])
    assert int(layers.exploration_cell[0]) == 2
    robot_1_as_it_was()
    layers.reset(0, np.array([20.0, 20.0]), np.random.default_rng(0))
    robot_1_as_it_was()
    assert _rows_of(layers, 0) == []
    assert [row[0] for row in _rows_of(layers, 2)] == [0, 1]
    np.testing.assert_allclose(layers.mean[0, 0], [20.0, 20.0], rtol=1e-12)


def test_robots_retargeted_together_each_get_the_exploration_target_they_would_alone():
    """Three robots of one process retargeted in one call. Robots 0 and 1 measured the six cells
    of MEASURED (2 (25, 5), 6 (5, 25), 8 (25, 25) unvisited); robot 2 measured every cell.
    Robot 0 at (22, 8): squared distances 9 + 9 = 18 to cell 2, 9 + 289 to cell 8, 289 + 289 to
    cell 6, so cell 2. Robot 1 at (8, 20): 9 + 25 = 34 to cell 6, 289 + 25 to cell 8, 289 + 225
    to cell 2, so cell 6, though robot 0's nearest is nearer. Robot 2 has nothing unvisited: no
    exploration cell, a random target from its generator (seed 9 draws cell 3 (5, 15) first)."""
    information = InformationLayers(CellGrid(30.0, 10.0), InformationParams(), 30.0, 3)
    for robot in (0, 1):
        information.measure(robot, MEASURED, PSI_LOWEST_AT_7)
    information.measure(2, np.arange(9), np.full(9, 0.5))
    assert int(np.random.default_rng(9).integers(9)) == 3
    layers = _goal_layers(GoalParams(), [[3.0, 27.0]] * 3, seeds=[0, 1, 9])
    _retarget(layers, information, [[22.0, 8.0], [8.0, 20.0], [15.0, 15.0]])
    np.testing.assert_array_equal(layers.exploration_cell, [2, 6, -1])
    np.testing.assert_array_equal(layers.exploration_target, [[25.0, 5.0], [5.0, 25.0], [5.0, 15.0]])


def test_a_kept_target_at_cell_0_gives_way_once_it_is_visited():
    """Cells 0 (5, 5) and 1 (15, 5) unvisited, the robot at (4, 5): squared distances 1 and 121,
    so it takes cell 0 and keeps it. Once cell 0 is measured the target is dropped for the
    nearest unvisited cell left, cell 1, though cell 1 is still unvisited."""
    information = InformationLayers(CellGrid(30.0, 10.0), InformationParams(), 30.0, 1)
    information.measure(0, np.arange(2, 9), np.full(7, 0.5))
    layers = _goal_layers(GoalParams(), [[4.0, 5.0]])
    _retarget(layers, information, [[4.0, 5.0]])
    assert layers.exploration_cell[0] == 0
    information.measure(0, np.array([0]), np.array([0.5]))
    _retarget(layers, information, [[4.0, 5.0]])
    assert layers.exploration_cell[0] == 1
    np.testing.assert_array_equal(layers.exploration_target[0], [15.0, 5.0])


@pytest.mark.parametrize("x_m, cell", [(10.00000005, 0), (10.0000001, 1)])
def test_cells_are_equally_near_up_to_equally_near_m2_inclusive(x_m, cell):
    """Cells 0 (5, 5) and 1 (15, 5) unvisited, the robot at (10 + a, 20): squared distances
    (5 + a)^2 + 225 and (5 - a)^2 + 225, cell 0 farther by 20 a. At a = 5e-8 that is 1e-6 =
    EQUALLY_NEAR_M2 (250.0000005 against 249.9999995, exactly so in floating point): equally
    near, and the lower index, cell 0, wins. At a = 1e-7 (2e-6 farther) cell 1 is the nearer."""
    information = InformationLayers(CellGrid(30.0, 10.0), InformationParams(), 30.0, 1)
    information.measure(0, np.arange(2, 9), np.full(7, 0.5))
    layers = _goal_layers(GoalParams(), [[10.0, 20.0]])
    _retarget(layers, information, [[x_m, 20.0]])
    assert layers.exploration_cell[0] == cell


def test_each_resting_robot_redraws_its_random_target_on_arriving_within_arrival_m():
    """Two robots of one process (robots 0 and 1 of one GoalLayers) with every cell visited; robot 0's
    generator (seed 23) draws cells 0 (5, 5) then 6 (5, 25), robot 1's (seed 4) cells 6 (5, 25)
    then 8 (25, 25). Both at (15, 15): first draws, (5, 5) and (5, 25). Robot 0 at (5, 5) is on
    its target (0 m <= arrival_m = 5) and redraws (5, 25); robot 1 at (15, 15), sqrt(200) =
    14.1 m from its own, keeps it. Then robot 1 at (8, 29), sqrt(9 + 16) = 5 m from its target,
    exactly arrival_m, redraws (25, 25); robot 0 at (15, 15), 14.1 m from (5, 25), keeps it."""
    goal_layers = _goal_layers(GoalParams(), [[15.0, 15.0], [15.0, 15.0]], seeds=[23, 4])
    information = _measured_world(InformationParams(), [np.full(9, 0.5), np.full(9, 0.5)], cells=np.arange(9))
    targets = []
    for positions in ([[15.0, 15.0], [15.0, 15.0]], [[5.0, 5.0], [15.0, 15.0]], [[15.0, 15.0], [8.0, 29.0]]):
        _retarget(goal_layers, information, positions)
        assert goal_layers.exploration_cell.tolist() == [NO_CELL, NO_CELL]
        targets.append(goal_layers.exploration_target.tolist())
    assert targets == [
        [[5.0, 5.0], [5.0, 25.0]],
        [[5.0, 25.0], [5.0, 25.0]],
        [[5.0, 25.0], [25.0, 25.0]],
    ]
