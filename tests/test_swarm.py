"""The robots' stack at work: inter-robot factors follow the radio range, consensus spreads
knowledge, the planner avoids collisions and moves at most at V_max."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import pytest

from sim.run.settings import radio_for, robot_params
from sim.world.world import World
from swarm.layers.information import ZETA, visited
from swarm.layers.planning import HeldPlan, PlanningLayers, lookahead_steps
from swarm import engine
from swarm.engine import do_rounds, robots_of_process
from swarm.gbp.graph import split_key
from swarm.robot import layer_shapes
from swarm.config import PlanningParams
from swarm.messages import RoundMessages
from transport.codec import LayerMessage
from transport.link import Mailroom, RobotLink
from transport.memory import MemoryHub, MemoryTransport


class Swarm:
    """Robots of a scenario over the in-memory transport, stepped round by round."""

    def __init__(self, scenario):
        self.world = World(scenario)
        params = robot_params(scenario)
        n = scenario.robots.count
        radio = radio_for(scenario)
        self.mailroom = Mailroom(MemoryTransport(MemoryHub()), "test", layer_shapes(params), n)
        ids = list(range(n))
        self.robots = robots_of_process(
            ids, params, self.world.positions.copy(), [self.world.body(i) for i in ids], [RobotLink(self.mailroom, i, radio) for i in ids], 0,
            [params.information.period_s] * n,
        )
        self.step = 0

    def run_steps(self, steps):
        for _ in range(steps):
            for r in range(self.robots[0].rounds):
                do_rounds(self.robots, self.step, r)
            self.step += 1

    def teleport(self, robot_id, position):
        robot = self.robots[robot_id]
        robot.position = np.array(position, dtype=float)
        self.world.positions[robot_id] = robot.position
        robot.stack.planning.reset(robot.index, robot.position)


def _consensus_rows(robot):
    """(neighbour, cell) of the robot's consensus rows."""
    layers = robot.stack.information
    mine = layers.rows.owner == robot.index
    return layers.rows.neighbour[mine], layers.rows.cell[mine]


def _sensor_lam(robot):
    return robot.stack.information.sensor_lam[robot.index]


class Planner(NamedTuple):
    """A robot's Planning layer in tests: its process's arrays and its place in them."""

    layers: PlanningLayers
    robot: int

    @property
    def plan(self) -> np.ndarray:
        return self.layers.mean[self.robot].copy()


def _planner(robot) -> Planner:
    return Planner(robot.stack.planning, robot.index)


def _places(planners: list[Planner]) -> list[int]:
    return [planner.robot for planner in planners]


def _receive_plans(planners, robot_ids, messages, neighbours, positions):
    planners[0].layers.receive(_places(planners), RoundMessages(robot_ids, messages), neighbours, positions)


def _iterate_plans(planners):
    planners[0].layers.iterate(_places(planners))


def _advance_plans(planners, goals):
    return planners[0].layers.advance(_places(planners), goals)


def _outgoing_plans(planners, recipients):
    return planners[0].layers.outgoing(_places(planners), recipients)


def _recipients_of(planners, positions):
    return planners[0].layers.recipients(_places(planners), positions)


def _collision_neighbours(planner: Planner):
    """The neighbour of each of a Planning layer's collision rows."""
    table = planner.layers.rows
    return table.neighbour[table.owner == planner.robot]


def _diversity_neighbours(robot):
    """The neighbour of each of a robot's Goal diversity rows."""
    table = robot.stack.goal.diversity
    return table.neighbour[table.owner == robot.index]


def two_robots(tiny_scenario, **overrides):
    scenario = tiny_scenario(**{"robots.count": 2, "world.size_m": 100.0, "radio.comm_radius_m": 20.0, **overrides})
    swarm = Swarm(scenario)
    swarm.teleport(0, [20.0, 20.0])
    swarm.teleport(1, [30.0, 20.0])
    return swarm


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_inter_robot_factors_are_created_in_range_and_deleted_out_of_range(tiny_scenario, keep_dormant):
    """Out of range, Goal and Planning factors go; consensus factors lie dormant (the default)
    or go too (`information.keep_dormant=false`, the paper's literal reading)."""
    swarm = two_robots(tiny_scenario, **{"information.keep_dormant": keep_dormant})
    swarm.run_steps(1)
    a, b = swarm.robots
    assert set(_consensus_rows(a)[0].tolist()) == {1}
    assert set(_diversity_neighbours(b).tolist()) == {0}
    assert set(_collision_neighbours(_planner(a)).tolist()) == {1}
    # What robot 1 sends robot 0 is what it measured: the rest of its belief came from robot 0.
    assert set(_consensus_rows(a)[1].tolist()) == set(np.flatnonzero(_sensor_lam(b)[:, ZETA]).tolist())
    shared = len(_consensus_rows(a)[0])
    swarm.teleport(1, [90.0, 90.0])
    swarm.run_steps(11)
    assert len(_diversity_neighbours(a)) == 0 and len(_collision_neighbours(_planner(a))) == 0
    assert len(_consensus_rows(a)[0]) == (shared if keep_dormant else 0)


@pytest.mark.parametrize("keep_dormant", [True, False])
def test_consensus_spreads_what_one_robot_measured_and_keeps_it_after_parting(tiny_scenario, keep_dormant):
    swarm = two_robots(tiny_scenario, **{"information.keep_dormant": keep_dormant})
    a, b = swarm.robots
    swarm.run_steps(1)
    learnt = np.flatnonzero(visited(b.zeta) & ~visited(_sensor_lam(b)[:, ZETA]))
    assert learnt.size > 0, "robot 1 learnt of no cell it did not measure itself"
    np.testing.assert_allclose(b.psi[learnt], a.psi[learnt], atol=0.02)
    before = b.psi[learnt].copy()
    swarm.teleport(0, [90.0, 90.0])
    swarm.run_steps(11)
    assert (len(_consensus_rows(b)[0]) > 0) == keep_dormant
    assert visited(b.zeta[learnt]).all()
    np.testing.assert_allclose(b.psi[learnt], before, atol=1e-6)


def test_a_message_to_nobody_carries_only_its_header(tiny_scenario):
    """Robots apart still publish every round (hosts wait for every message), but with nobody
    to address, their messages carry no variables; once near, the plans travel."""
    swarm = two_robots(tiny_scenario)
    swarm.teleport(1, [90.0, 90.0])
    swarm.run_steps(1)
    last = swarm.robots[0].rounds - 1
    messages, _ = swarm.mailroom.round(0, last)
    assert {(m.sender, m.layer) for m in messages} >= {(0, "planning"), (1, "planning")}
    assert all(m.recipients.size == 0 and m.variables.size == 0 and m.mean.size == 0 and m.eta.size == 0 for m in messages)
    swarm.teleport(1, [30.0, 20.0])
    swarm.run_steps(1)
    plans = [m for m in swarm.mailroom.round(0, 2 * swarm.robots[0].rounds - 1)[0] if m.layer == "planning"]
    assert [m.recipients.tolist() for m in plans] == [[1], [0]] and all(m.variables.size and m.mean.size for m in plans)


def test_no_consensus_beyond_range(tiny_scenario):
    swarm = two_robots(tiny_scenario, **{"radio.comm_radius_m": 5.0})
    swarm.run_steps(11)
    a, b = swarm.robots
    own = visited(_sensor_lam(a)[:, ZETA])
    np.testing.assert_array_equal(visited(a.zeta), own)
    assert len(_consensus_rows(a)[0]) == 0


def test_alpha_one_silences_information_and_goal_but_not_planning(tiny_scenario):
    swarm = two_robots(tiny_scenario, **{"faults.alpha": 1.0})
    swarm.run_steps(11)
    a, b = swarm.robots
    own = visited(_sensor_lam(a)[:, ZETA])
    assert own.any(), "a failing robot still senses"
    np.testing.assert_array_equal(visited(a.zeta), own)
    assert len(_consensus_rows(a)[0]) == 0 and len(_diversity_neighbours(a)) == 0
    assert set(_collision_neighbours(_planner(a)).tolist()) == {1}
    counters = a.link.counters
    # Information and Goal every 1 s (steps 0 and 10 of the 11), each in the 5 rounds of a step it is due in.
    assert counters.messages_withheld == 5 * (2 + 2) and counters.deliveries_dropped == 0
    assert set(counters.bytes_sent_by_layer) == {"planning"}


def test_lookahead_steps_are_gbpplanners():
    assert lookahead_steps(10, 3) == [0, 1, 2, 3, 5, 7, 9, 10]
    steps = lookahead_steps(50, 3)
    assert steps[0] == 0 and steps[-1] == 50 and np.all(np.diff(steps) > 0)


def _planning_layers(params, starts):
    """Planning layers of robots at `starts` (r_R 1 m, V_max 5 m/s, dT 0.1 s), held together as
    a process holds its robots'."""
    layers = PlanningLayers(params, 1.0, 5.0, 0.1, len(starts))
    for index, start in enumerate(starts):
        layers.reset(index, np.array(start, dtype=float))
    return [Planner(layers, index) for index in range(len(starts))]


def _receive(layer, robot_id, messages, neighbours, positions):
    """One layer's `PlanningLayers.receive`."""
    _receive_plans([layer], [robot_id], [messages], [neighbours], [positions])


def _plan_pair(goals, starts, rounds=5, steps=120, together=False):
    """Two robots' Planning layers talking directly; `together` batches their iterations and
    their moves."""
    layers = _planning_layers(PlanningParams(), starts)
    track = []
    for _ in range(steps):
        for _ in range(rounds):
            sent = [_plan_message(layer, i, [1 - i], layer.plan[0, :2]) for i, layer in enumerate(layers)]
            heard = [(np.array([1 - i]), sent[1 - i].position[None]) for i in range(2)]
            if together:
                _receive_plans(layers, [0, 1], [[sent[1]], [sent[0]]], *zip(*heard))
                _iterate_plans(layers)
            else:
                for i, layer in enumerate(layers):
                    _receive(layer, i, [sent[1 - i]], *heard[i])
                    _iterate_plans([layer])
        if together:
            track.append(_advance_plans(layers, np.array(goals, dtype=float))[:, :2])
        else:
            track.append([_advance_plans([layer], np.array([goal], dtype=float))[0, :2] for layer, goal in zip(layers, goals)])
    return np.array(track)


def test_batched_planning_iterations_give_each_robot_its_own_numbers():
    """Head-on, so collision factors are active, and on until each stops on its goal: batching
    the two robots' iterations and moves changes no bit of either plan."""
    alone = _plan_pair(goals=[(20.0, 0.05), (0.0, 0.0)], starts=[(0.0, 0.0), (20.0, 0.05)], steps=120)
    together = _plan_pair(goals=[(20.0, 0.05), (0.0, 0.0)], starts=[(0.0, 0.0), (20.0, 0.05)], steps=120, together=True)
    assert np.array_equal(alone, together)


def test_a_lone_robots_plan_is_the_exact_solution_of_its_chain():
    """The Planning layer's batched iteration (the one runs use), on a robot with nobody near:
    its states' priors and dynamics factors form a chain, on which GBP is exact, so after as
    many iterations as the chain has factors the belief means and marginal covariances equal
    the dense joint solution's."""
    (layer,) = _planning_layers(PlanningParams(), [(3.0, 4.0)])
    for _ in range(3):
        _advance_plans([layer], np.array([[40.0, -20.0]]))
        for _ in range(5):
            _iterate_plans([layer])
    k, d = layer.layers.times.size, 4
    arrays = layer.layers
    information = np.zeros((k * d, k * d))
    vector = np.zeros(k * d)
    for state in range(k):
        block = slice(state * d, (state + 1) * d)
        information[block, block] += arrays.prior_lam[layer.robot, state]
        vector[block] += arrays.prior_eta[layer.robot, state]
    eta_f, lam_f = arrays.dynamics.potential(np.zeros((k - 1, 2 * d)))
    for factor, (a, b) in enumerate(arrays.dynamics_pairs):
        span = np.r_[a * d : (a + 1) * d, b * d : (b + 1) * d]
        information[np.ix_(span, span)] += lam_f[factor]
        vector[span] += eta_f[factor]
    covariance = np.linalg.inv(information)
    exact = (covariance @ vector).reshape(k, d)
    for _ in range(k - 1):
        _iterate_plans([layer])
    np.testing.assert_allclose(layer.plan, exact, rtol=0, atol=1e-9 * np.abs(exact).max())
    marginals = np.array([covariance[s * d : (s + 1) * d, s * d : (s + 1) * d] for s in range(k)])
    got = np.linalg.inv(layer.layers.lam[layer.robot])
    errors = np.linalg.norm(got - marginals, axis=(1, 2)) / np.linalg.norm(marginals, axis=(1, 2))
    assert errors.max() < 1e-6, errors
    assert np.abs(layer.plan[-1, :2] - layer.plan[0, :2]).max() > 1.0, "the plan must span a distance"


def test_planner_reaches_its_goal_at_most_at_vmax():
    track = _plan_pair(goals=[(30.0, 0.0), (0.0, 50.0)], starts=[(0.0, 0.0), (0.0, 40.0)], steps=100)
    speeds = np.linalg.norm(np.diff(track[:, 0], axis=0), axis=1) / 0.1
    assert speeds.max() <= 5.0 * 1.05
    assert np.linalg.norm(track[-1, 0] - [30.0, 0.0]) < 0.5


def test_planner_avoids_a_head_on_collision():
    track = _plan_pair(goals=[(20.0, 0.05), (0.0, 0.0)], starts=[(0.0, 0.0), (20.0, 0.05)], steps=120)
    separation = np.linalg.norm(track[:, 0] - track[:, 1], axis=1)
    assert separation.min() > 2.0, f"robots came {separation.min():.2f} m close"
    assert np.linalg.norm(track[-1, 0] - [20.0, 0.05]) < 1.5 and np.linalg.norm(track[-1, 1]) < 1.5


def _robots_together(tiny_scenario, **overrides):
    scenario = tiny_scenario(**{"robots.count": 4, "world.size_m": 100.0, "radio.comm_radius_m": 60.0, **overrides})
    swarm = Swarm(scenario)
    for robot, position in enumerate([[20.0, 20.0], [26.0, 20.0], [70.0, 20.0], [76.0, 20.0]]):
        swarm.teleport(robot, position)
    return swarm


def _own(robot):
    return visited(_sensor_lam(robot)[:, ZETA])


def test_dropping_every_information_message_leaves_each_robot_with_what_it_saw(tiny_scenario):
    swarm = _robots_together(tiny_scenario, **{"faults.drop_information": 1.0})
    swarm.run_steps(21)
    for robot in swarm.robots:
        np.testing.assert_array_equal(visited(robot.zeta), _own(robot))
        assert robot.link.counters.deliveries_dropped > 0 and robot.link.counters.messages_withheld == 0
    assert len(_collision_neighbours(_planner(swarm.robots[0]))) > 0


def test_a_partition_keeps_two_groups_apart_until_it_heals(tiny_scenario):
    swarm = _robots_together(tiny_scenario, **{"faults.partition_split": 2, "faults.partition_end_s": 2.0})
    swarm.run_steps(11)
    a, c = swarm.robots[0], swarm.robots[2]
    only_c = _own(c) & ~_own(a) & ~_own(swarm.robots[1])
    assert only_c.any()
    assert not visited(a.zeta[only_c]).any(), "robot 0 heard the other group during the partition"
    assert set(_consensus_rows(a)[0].tolist()) == {1}
    swarm.run_steps(20)
    assert visited(a.zeta[only_c]).all(), "the groups did not agree once the partition healed"
    np.testing.assert_allclose(a.psi[only_c], c.psi[only_c], atol=0.05)


def test_the_world_puts_a_robot_where_its_plan_took_it_even_past_the_edge(tiny_scenario):
    swarm = two_robots(tiny_scenario)
    swarm.world.body(0).move_to(np.array([-1.0, 105.0, 0.0, 5.0]))
    np.testing.assert_array_equal(swarm.world.positions[0], [-1.0, 105.0])


def test_a_restarted_robot_forgets_and_catches_up_through_consensus(tiny_scenario):
    swarm = _robots_together(tiny_scenario)
    swarm.run_steps(11)
    robot = swarm.robots[0]
    robot.restart()
    assert not visited(robot.zeta).any()
    swarm.run_steps(11)
    learnt = visited(robot.zeta) & ~_own(robot)
    assert learnt.any(), "the restarted robot learnt nothing from its neighbours"


def test_latency_delays_consensus_until_messages_arrive(tiny_scenario):
    late = _robots_together(tiny_scenario, **{"faults.latency_steps": 50})
    late.run_steps(21)
    for robot in late.robots:
        np.testing.assert_array_equal(visited(robot.zeta), _own(robot))
        assert len(_collision_neighbours(_planner(robot))) == 0, "a message arrived before its latency"
    soon = _robots_together(tiny_scenario, **{"faults.latency_steps": 2, "faults.jitter_steps": 1})
    soon.run_steps(21)
    a = soon.robots[0]
    others = _own(soon.robots[1]) | _own(soon.robots[2])
    assert visited(a.zeta[others & ~_own(a)]).all(), "delayed messages never arrived"


def test_planning_talks_only_to_neighbours_within_reach(tiny_scenario):
    swarm = two_robots(tiny_scenario, **{"radio.comm_radius_m": 60.0})
    swarm.teleport(1, [60.0, 20.0])
    swarm.run_steps(1)
    a, b = swarm.robots
    assert set(_consensus_rows(a)[0].tolist()) == {1}, "they are in radio range"
    assert len(_collision_neighbours(_planner(a))) == 0 and len(_collision_neighbours(_planner(b))) == 0, "40 m apart: no plan can meet"
    reach = a.stack.planning.within_reach
    assert not reach(a.position, np.array([60.0, 20.0])) and reach(a.position, np.array([35.0, 20.0]))
    swarm.teleport(1, [30.0, 20.0])
    swarm.run_steps(1)
    assert set(_collision_neighbours(_planner(a)).tolist()) == {1} and set(_collision_neighbours(_planner(b)).tolist()) == {0}


NOBODY = np.zeros(0, dtype=np.int64)
NOWHERE = np.zeros((0, 2))


def _close_pair(**params):
    return _planning_layers(PlanningParams(**params), [(0.0, 0.0), (2.0, 0.0)])


def _plan_message(layer, sender, recipients, position):
    recipients = np.array(recipients, dtype=np.int64)
    return LayerMessage(sender, "planning", 0, np.array(position), recipients, *_outgoing_plans([layer], [recipients])[0])


def test_a_plan_sent_is_each_future_states_belief_less_the_rows_last_message_to_it():
    """Three close robots of one process, after rounds of plans between robots 0 and 1 only:
    what each sends to each recipient is, state by state from the first future one, its belief
    less the last message of its collision row with that recipient for the state, and the
    whole belief towards a recipient it has no rows with (robot 2)."""
    layers = _planning_layers(PlanningParams(), [(0.0, 0.0), (2.0, 0.0), (1.0, 1.5)])
    for _ in range(4):
        sent = [_plan_message(layer, i, [1 - i], layer.plan[0, :2]) for i, layer in enumerate(layers[:2])]
        _receive_plans(layers[:2], [0, 1], [[sent[1]], [sent[0]]], [np.array([1]), np.array([0])], [sent[1].position[None], sent[0].position[None]])
        _iterate_plans(layers)
    table = layers[0].layers.rows
    assert len(table.key) and np.abs(table.msg_lam).max() > 0.0
    recipients = [np.array([1, 2]), np.array([0, 2]), np.array([0, 1])]
    future = layers[0].layers.future
    for layer, to, (variables, _, carried, eta, lam) in zip(layers, recipients, _outgoing_plans(layers, recipients)):
        belief_eta, belief_lam = layer.layers.eta[layer.robot], layer.layers.lam[layer.robot]
        assert variables.tolist() == future.tolist() and carried.all() and carried.shape == (len(to), len(future))
        for place, recipient in enumerate(to.tolist()):
            expected_eta, expected_lam = belief_eta[future].copy(), belief_lam[future].copy()
            for row in np.flatnonzero((table.owner == layer.robot) & (table.neighbour == recipient)).tolist():
                state = int(table.variable[row]) - int(future[0])
                expected_eta[state] -= table.msg_eta[row]
                expected_lam[state] -= table.msg_lam[row]
            span = slice(place * len(future), (place + 1) * len(future))
            np.testing.assert_array_equal(eta[span], expected_eta)
            np.testing.assert_array_equal(lam[span], expected_lam)


def test_a_silent_neighbour_stays_known_for_hold_rounds():
    """A round with no message from a close neighbour (all lost) keeps its collision factors
    and keeps it among the recipients of this robot's plan; after `hold_rounds` silent rounds
    it is forgotten, and comes back with its next message."""
    a, b = _close_pair()
    heard = (np.array([1]), np.array([[2.0, 0.0]]))
    _receive(a, 0, [_plan_message(b, 1, [0], (2.0, 0.0))], *heard)
    rows = len(_collision_neighbours(a))
    assert rows > 0 and _recipients_of([a], np.zeros((1, 2)))[0].tolist() == [1]
    for _ in range(a.layers.params.hold_rounds):
        _receive(a, 0, [], NOBODY, NOWHERE)
        assert len(_collision_neighbours(a)) == rows and _recipients_of([a], np.zeros((1, 2)))[0].tolist() == [1]
    _receive(a, 0, [], NOBODY, NOWHERE)
    assert len(_collision_neighbours(a)) == 0 and _recipients_of([a], np.zeros((1, 2)))[0].size == 0
    _receive(a, 0, [_plan_message(b, 1, [0], (2.0, 0.0))], *heard)
    assert len(_collision_neighbours(a)) == rows


def test_a_held_plan_moves_on_in_time_as_its_robot_would_follow_it():
    """A neighbour's plan at constant velocity, held for 0.4 s: each state becomes the one
    0.4 s further on, past the horizon too; the message precisions are unchanged."""
    a, b = _close_pair()
    times = a.layers.times[a.layers.future]
    velocity = np.array([3.0, -1.0])
    mean = np.column_stack([2.0 + velocity[0] * times, velocity[1] * times, np.full_like(times, 3.0), np.full_like(times, -1.0)])
    lam = np.tile(np.diag([4.0, 4.0, 1.0, 1.0]), (len(times), 1, 1))
    plan = HeldPlan(0, times, np.einsum("nij,nj->ni", lam, mean), lam, mean)
    eta, moved = plan.at(0.4)
    expected = mean.copy()
    expected[:, :2] += 0.4 * velocity
    assert np.allclose(moved, expected) and np.allclose(eta, np.einsum("nij,nj->ni", lam, expected))
    assert plan.at(0.0)[1] is mean


def test_a_plan_that_comes_steps_late_moves_on_by_their_time_and_one_of_the_round_before_stays():
    """A real-time robot that fell behind, or a delayed message, brings a plan made steps ago:
    its rows take it moved on to now (`HeldPlan.at`), as a held plan; the plan of the round
    before, what every lockstep take brings, comes as it is."""
    a, b = _close_pair()
    for _ in range(3):
        _advance_plans([b], np.array([[30.0, 0.0]]))
        _iterate_plans([b])
    message = _plan_message(b, 1, [0], (2.0, 0.0))
    message = LayerMessage(1, "planning", 5 * 7 + 2, message.position, message.recipients, message.variables, message.mean,
                           message.carried, message.eta, message.lam)
    heard = ([np.array([1])], [np.array([[2.0, 0.0]])])
    a.layers.receive([0], RoundMessages([0], [[message]], 5, 5 * 7 + 3), *heard)
    table = a.layers.rows
    rows = table.run(0, 1)
    on_time = (table.remote_eta[rows].copy(), table.remote_mean[rows].copy(), table.remote_lam[rows].copy())
    assert rows.stop > rows.start and np.abs(on_time[1][:, 2]).max() > 0.5, "the plan moves"
    a.layers.receive([0], RoundMessages([0], [[message]], 5, 5 * 9 + 3), *heard)
    rows = table.run(0, 1)
    plan = HeldPlan(0, a.layers.times[table.variable[rows]], on_time[0], on_time[2], on_time[1])
    eta, mean = plan.at(2 * a.layers.dt)
    np.testing.assert_array_equal(table.remote_mean[rows], mean)
    np.testing.assert_array_equal(table.remote_eta[rows], eta)
    assert not np.array_equal(mean, on_time[1])


def test_a_robot_slows_down_as_the_plan_it_holds_of_a_neighbour_ages():
    """Full speed on plans up to a step old, none on one as old as the horizon (1 s), linearly
    in between; a robot that stops hearing a neighbour 5 m away after 0.5 s comes almost to
    rest 0.8 s later, while one that keeps hearing it keeps gathering speed towards its goal,
    as does one whose silent neighbour is 15 m away (no plan that old could hide a contact)."""
    layers = _planning_layers(PlanningParams(), [(0.0, 0.0), (0.0, 15.0)])[0].layers
    np.testing.assert_allclose(layers.speed_factor(np.array([0.0, 0.1, 0.55, 1.0, 2.0])), [1.0, 1.0, 0.5, 0.0, 0.0], atol=1e-12)

    def last_step(silent: bool, away: float = 5.0) -> float:
        a, b = _planning_layers(PlanningParams(), [(0.0, 0.0), (0.0, away)])
        heard = (np.array([1]), np.array([[0.0, away]]))
        positions = [np.zeros(2)]
        for step in range(14):
            for _ in range(5):
                if silent and step >= 5:
                    _receive(a, 0, [], NOBODY, NOWHERE)
                else:
                    _receive(a, 0, [_plan_message(b, 1, [0], (0.0, away))], *heard)
                _iterate_plans([a])
            positions.append(_advance_plans([a], np.array([[40.0, 0.0]]))[0, :2])
        return float(np.linalg.norm(positions[-1] - positions[-2]))

    heard, silent, far = last_step(False), last_step(True), last_step(True, 15.0)
    assert heard > 0.3 and silent < 0.1 * heard and far > 0.3, (heard, silent, far)


def test_a_close_neighbour_that_did_not_hear_this_robot_keeps_its_rows():
    """Its plan came addressed to others only because this robot's messages to it were lost:
    its rows are held, not deleted. A neighbour beyond reach that leaves this robot out loses
    them at once."""
    a, b = _close_pair()
    _receive(a, 0, [_plan_message(b, 1, [0], (2.0, 0.0))], np.array([1]), np.array([[2.0, 0.0]]))
    rows = len(_collision_neighbours(a))
    _receive(a, 0, [_plan_message(b, 1, [2], (2.0, 0.0))], np.array([1]), np.array([[2.0, 0.0]]))
    assert len(_collision_neighbours(a)) == rows
    _receive(a, 0, [_plan_message(b, 1, [2], (80.0, 0.0))], np.array([1]), np.array([[80.0, 0.0]]))
    assert len(_collision_neighbours(a)) == 0


def _drive(starts, steps, next_goals, drop=0.0, seed=0, **params) -> float:
    """Planning layers of robots at `starts` driving for `steps` steps, each message lost with
    probability `drop`, each robot addressing whom it knows (`recipients`); `next_goals(step,
    positions, rng)` gives the goals of a step. Returns the closest approach of two centres."""
    layers = _planning_layers(PlanningParams(**params), starts)
    rng = np.random.default_rng(seed)
    inbox: list[list[LayerMessage]] = [[] for _ in layers]
    positions = np.array(starts, dtype=float)
    closest = np.inf
    for step in range(steps):
        for _ in range(5):
            _receive_plans(
                layers, list(range(len(layers))), inbox, [np.array([m.sender for m in box], dtype=np.int64) for box in inbox],
                [np.array([m.position for m in box]).reshape(-1, 2) for box in inbox],
            )
            _iterate_plans(layers)
            sent = [_plan_message(layer, i, _recipients_of([layer], layer.plan[None, 0, :2])[0], layer.plan[0, :2]) for i, layer in enumerate(layers)]
            inbox = [[m for m in sent if m.sender != i and rng.random() >= drop] for i in range(len(layers))]
        positions = _advance_plans(layers, next_goals(step, positions, rng))[:, :2]
        gaps = np.linalg.norm(positions[:, None] - positions[None], axis=2)
        closest = min(closest, float(gaps[np.triu_indices(len(layers), 1)].min()))
    return closest


def _head_on_under_loss(drop: float, seed: int, **params) -> float:
    """Two robots driving head-on past each other at V_max."""
    goals = np.array([(30.0, 0.0), (0.0, 0.3)])
    return _drive([(0.0, 0.0), (30.0, 0.3)], 100, lambda step, positions, rng: goals, drop, seed, **params)


def test_robots_pass_head_on_without_contact_when_nine_messages_in_ten_are_lost():
    """Contact is centres 2 r_R = 2 m apart. Forgetting a silent neighbour at once
    (`hold_rounds=0`) lets them collide."""
    held = [_head_on_under_loss(0.9, seed) for seed in range(4)]
    assert min(held) > 2.0, held
    forgotten = [_head_on_under_loss(0.9, seed, hold_rounds=0) for seed in range(4)]
    assert min(forgotten) < 2.0, forgotten


def _crowd(**params) -> float:
    """Ten robots in a 30 m square, each driving to a random goal that is redrawn on arrival
    and, at three Goal updates in ten (every 1 s), at once, as exploration targets change under
    consensus; the closest approach in 20 s."""
    size, count = 30.0, 10
    draws = np.random.default_rng(0)
    starts: list[np.ndarray] = []
    while len(starts) < count:
        point = draws.uniform(2.0, size - 2.0, 2)
        if all(np.linalg.norm(point - other) > 4.0 for other in starts):
            starts.append(point)
    goals = draws.uniform(2.0, size - 2.0, (count, 2))

    def next_goals(step, positions, rng):
        if step:
            redraw = np.linalg.norm(positions - goals, axis=1) < 1.0
            if (step - 1) % 10 == 0:
                redraw |= draws.random(count) < 0.3
            goals[redraw] = draws.uniform(2.0, size - 2.0, (int(redraw.sum()), 2))
        return goals

    return _drive(starts, 200, next_goals, **params)


def test_robots_crossing_in_a_crowd_keep_apart():
    """Contact is centres 2 r_R = 2 m apart. With the paper's s_r = 0.01 robots whose goals jump
    across each other's paths touch."""
    assert _crowd() > 2.0
    assert _crowd(sigma_collision=0.01) < 2.0

@pytest.mark.parametrize("shared_cells", ["link", "sender"])
def test_robots_that_meet_swap_whole_maps_in_the_links_first_update(tiny_scenario, shared_cells):
    """Two robots each sense a corner of their own, far apart, then meet in the middle. With the
    reference's rule both know the union of what either sensed after the link's first
    Information update (step 10, whose last exchange is used in step 11); with the paper's text
    (cells within r_C of the sender) neither learns of the other's corner."""
    swarm = two_robots(tiny_scenario, **{"information.shared_cells": shared_cells})
    swarm.teleport(0, [5.0, 5.0])
    swarm.teleport(1, [95.0, 95.0])
    swarm.run_steps(1)
    a, b = swarm.robots
    corners = [_own(a), _own(b)]
    assert corners[0].any() and corners[1].any() and not (corners[0] & corners[1]).any()
    swarm.teleport(0, [45.0, 50.0])
    swarm.teleport(1, [55.0, 50.0])
    swarm.run_steps(11)
    union = _own(a) | _own(b)
    for robot, other_corner in ((a, corners[1]), (b, corners[0])):
        if shared_cells == "link":
            np.testing.assert_array_equal(visited(robot.zeta), union)
        else:
            assert not visited(robot.zeta)[other_corner].any()
            assert visited(robot.zeta)[union & ~corners[0] & ~corners[1]].all(), "the cells near both were shared"


def test_every_exchange_of_an_update_is_used_in_the_next_round(tiny_scenario, monkeypatch):
    """Two robots in range for 22 steps (Information and Goal updates at steps 0, 10 and 20):
    every round in which robot 1 published Information or Goal messages is a round whose
    messages robot 0 then loaded, the last one of each update included."""
    swarm = two_robots(tiny_scenario)
    a, b = swarm.robots
    published, loaded = {"information": [], "goal": []}, {"information": [], "goal": []}
    publish = engine.publish_together

    def recording_publish(links, messages):
        for message in messages:
            if message.sender == 1 and message.layer in published:
                published[message.layer].append(message.round)
        publish(links, messages)

    monkeypatch.setattr(engine, "publish_together", recording_publish)
    def recording(name, receive):
        def recording_receive(robots, round_messages, heard):
            for place, message in zip(round_messages.places.tolist(), round_messages.message.tolist()):
                taken = round_messages.distinct[message]
                if robots[place] == a.index and taken.sender == 1:
                    loaded[name].append(taken.round)
            receive(robots, round_messages, heard)

        return recording_receive

    for name, layers in (("information", a.stack.information), ("goal", a.stack.goal)):
        monkeypatch.setattr(layers, "receive", recording(name, layers.receive))
    swarm.run_steps(22)
    rounds = a.rounds
    for name in loaded:
        assert published[name] == [step * rounds + r for step in (0, 10, 20) for r in range(rounds)]
        assert loaded[name] == published[name]


def test_a_link_that_breaks_and_forms_again_swaps_whole_maps_again(tiny_scenario):
    """After a first meeting, the robots part for more than an Information period, each senses
    a new corner, and they meet again: the link formed anew, so its first update swaps whole
    maps once more."""
    swarm = two_robots(tiny_scenario)
    a, b = swarm.robots
    swarm.run_steps(12)
    before = _own(a) | _own(b)
    swarm.teleport(0, [5.0, 95.0])
    swarm.teleport(1, [95.0, 5.0])
    swarm.run_steps(12)
    corners = [_own(a) & ~before, _own(b) & ~before]
    assert corners[0].any() and corners[1].any()
    assert not visited(a.zeta)[corners[1]].any(), "they were apart"
    swarm.teleport(0, [45.0, 50.0])
    swarm.teleport(1, [55.0, 50.0])
    swarm.run_steps(12)
    union = _own(a) | _own(b)
    for robot in (a, b):
        np.testing.assert_array_equal(visited(robot.zeta), union)


@pytest.mark.parametrize("retarget_period_s", [0.1, 1.0])
def test_a_target_learnt_visited_is_dropped_at_the_next_retarget(tiny_scenario, retarget_period_s):
    """Robot 0's nearest unvisited cell at the start is one robot 1 measures at once. The news
    arrives with the first Information update's last exchange, in step 1: retargeting every
    step (the default, as the reference) drops the target then; retargeting with the Goal
    layer's updates (the paper's literal reading) keeps chasing it until step 10."""
    swarm = two_robots(tiny_scenario, **{"radio.comm_radius_m": 30.0, "goal.retarget_period_s": retarget_period_s})
    swarm.teleport(0, [25.0, 5.0])
    swarm.teleport(1, [15.0, 25.0])
    a, b = swarm.robots
    swarm.run_steps(1)
    assert a.exploration_cell == 11 and _own(b)[11]
    swarm.run_steps(2)
    assert visited(a.zeta)[11]
    assert (a.exploration_cell != 11) == (retarget_period_s == 0.1)


def _tagged_message(sender, recipients, variables, carried, with_means=True):
    """A message whose rows' numbers encode (sender, recipient, variable): eta is 100 sender +
    10 recipient + variable, lam that times the identity, the mean of variable v is -v."""
    recipients, variables = np.array(recipients, dtype=np.int64), np.array(variables, dtype=np.int64)
    carried = np.array(carried, dtype=bool)
    slot, place = np.nonzero(carried)
    tags = 100.0 * sender + 10.0 * recipients[slot] + variables[place]
    mean = -np.repeat(variables[:, None], 2, axis=1).astype(float) if with_means else np.zeros((0, 2))
    return LayerMessage(sender, "goal", 0, np.zeros(2), recipients, variables, mean, carried, np.repeat(tags[:, None], 2, axis=1),
                        tags[:, None, None] * np.eye(2))


def test_the_rows_of_a_round_are_each_variable_carried_to_a_member_that_took_the_message():
    """Members 4, 6 and 7 (robots 0, 1 and 2 of the process); robot 8 of another process.
    Message A (from 5) carries variables 1 and 3 to 4, variable 3 only to 6 and 1 to 8; message
    B (from 9, without means) carries 2 to 4 and 7. Member 6 did not take B, 7 took A but
    is not its recipient, and 7 is not taking: the rows are A's and B's to 4, then A's to 6,
    member after member in the order each took its messages."""
    a = _tagged_message(5, [4, 6, 8], [1, 3], [[True, True], [False, True], [True, False]])
    b = _tagged_message(9, [4, 7], [2], [[True], [True]], with_means=False)
    taken = RoundMessages([4, 6, 7], [[a, b], [a], [a, b]])
    np.testing.assert_array_equal(taken.places, [0, 0, 1, 2, 2])
    np.testing.assert_array_equal(taken.sender, [5, 9, 5, 5, 9])
    np.testing.assert_array_equal(taken.addressed, [True, True, True, False, True])
    key, eta, lam, mean = taken.remote_sides(np.array([0, 1, 2]), np.array([True, True, False]), 2)
    owner, neighbour, variable = split_key(key)
    assert list(zip(owner.tolist(), neighbour.tolist(), variable.tolist())) == [(0, 5, 1), (0, 5, 3), (0, 9, 2), (1, 5, 3)]
    np.testing.assert_array_equal(eta[:, 0], [541.0, 543.0, 942.0, 563.0])
    np.testing.assert_array_equal(lam[:, 1, 1], eta[:, 0])
    np.testing.assert_array_equal(mean[:, 0], [-1.0, -3.0, 0.0, -3.0])
