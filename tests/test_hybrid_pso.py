"""The Hybrid PSO baseline: its update rule, its state machine and whole runs, on small cases."""

from __future__ import annotations

import dataclasses
import time
from typing import get_type_hints

import numpy as np
import pytest

from sim.baselines.hybrid_pso import (
    DECIDED,
    DISPERSE_STREAM,
    DO_PSO,
    INIT_STREAM,
    NEVER,
    PSO_STREAM,
    SPREAD,
    HybridPSOParams,
    HybridPSOSwarm,
    clip_speed,
    disperse_angles,
    lennard_jones_weight,
    pso_draws,
    pso_velocity,
    reflect,
    run_hybrid_pso,
    update_interval_steps,
)
from sim.run.summary import peak_rss_kib
from sim.world.metrics import BeliefFigures, Metrics
from sim.run.summary import comparable
from sim.run.runner import run_scenario
from sim.scenario import ScenarioError, load_scenario, with_overrides
from sim.world.world import World

SOURCE_CELL = 88  # row 8, column 8 of the 10 x 10 cells: centre (85, 85)


@pytest.fixture(scope="module")
def field_file(tmp_path_factory):
    """A 100 m world of 10 m cells, 1 px per cell: 0.5 everywhere but one source cell at 0."""
    image = np.full((10, 10), 0.5)
    image[8, 8] = 0.0
    path = tmp_path_factory.mktemp("field") / "one_source.npy"
    np.save(path, image)
    return str(path)


@pytest.fixture
def scenario(field_file):
    def make(**overrides):
        values = {
            "scenario.task": "source_seeking",
            "scenario.seed": 5,
            "world.size_m": 100.0,
            "world.field": field_file,
            "robots.count": 3,
            "robots.formation": "random",
            "radio.comm_radius_m": 35.0,
            "run.duration_s": 5.0,
        }
        values.update(overrides)
        return with_overrides(load_scenario("scenarios/source_seeking.toml"), values)

    return make


@pytest.fixture(scope="module")
def graded_field_file(tmp_path_factory):
    """A 100 m world of 10 m cells, 1 px per cell, cell c (row * 10 + column) of true value c / 200."""
    path = tmp_path_factory.mktemp("field") / "graded.npy"
    np.save(path, np.arange(100.0).reshape(10, 10) / 200.0)
    return str(path)


@pytest.fixture
def graded_scenario(scenario, graded_field_file):
    return lambda **overrides: scenario(**{"world.field": graded_field_file, **overrides})


def place(swarm: HybridPSOSwarm, *positions) -> None:
    swarm.x = np.array(positions, dtype=float)
    swarm.v = np.zeros_like(swarm.x)


def hear(swarm: HybridPSOSwarm, receiver: int, sender: int, position, stamp: int, direct: bool = True) -> None:
    """Robot `receiver`'s table entry of robot `sender`: at `position`, stamped `stamp`."""
    swarm.table_pos[receiver, sender] = position
    swarm.table_step[receiver, sender] = stamp
    swarm.table_direct[receiver, sender] = direct


# --- the update rule -------------------------------------------------------------------------


def test_the_draws_are_the_seeded_generators():
    r_p, r_g = pso_draws(7, 3, 11)
    expected = np.random.default_rng([7, PSO_STREAM, 3, 11]).random(4)
    assert np.array_equal(np.concatenate([r_p, r_g]), expected)
    assert not np.array_equal(pso_draws(7, 3, 12)[0], r_p) and not np.array_equal(pso_draws(7, 4, 11)[0], r_p)


def test_velocity_update_multiply_and_add_by_hand():
    v, x, p, g = np.array([1.0, -2.0]), np.array([10.0, 10.0]), np.array([12.0, 10.0]), np.array([10.0, 4.0])
    r_p, r_g = np.array([0.5, 0.25]), np.array([0.1, 0.8])
    params = HybridPSOParams(omega=0.5, c_p=1.0, c_g=2.0, tick_s=0.5)
    # pulls: c_p r_p (p - x) = (1, 0); c_g r_g (g - x) = (0, -9.6); per tick of 0.5 s: (2, -19.2)
    multiply = pso_velocity(v, x, p, g, r_p, r_g, params, max_speed=100.0)
    assert np.allclose(multiply, [0.5 * 1 + 2.0, 0.5 * -2 - 19.2])
    added = pso_velocity(v, x, p, g, r_p, r_g, dataclasses.replace(params, omega_mode="add"), max_speed=100.0)
    assert np.allclose(added, [(0.5 + 1) + 2.0, (0.5 - 2) - 19.2])
    # with the draws of a seeded generator, vectorised over two robots
    r = np.random.default_rng([1, PSO_STREAM, 0, 0]).random(4)
    both = pso_velocity(np.stack([v, v]), np.stack([x, x]), np.stack([p, p]), np.stack([g, g]),
                        np.stack([r[:2]] * 2), np.stack([r[2:]] * 2), params, max_speed=100.0)
    by_hand = 0.5 * v + (1.0 * r[:2] * (p - x) + 2.0 * r[2:] * (g - x)) / 0.5
    assert np.allclose(both, [by_hand, by_hand])


def test_velocity_is_clipped_to_the_speed_limit_keeping_its_direction():
    params = HybridPSOParams(omega=0.5, c_p=1.0, c_g=2.0, tick_s=0.5)
    v, x, p, g = [1.0, -2.0], [10.0, 10.0], [12.0, 10.0], [10.0, 4.0]
    clipped = pso_velocity(v, x, p, g, [0.5, 0.25], [0.1, 0.8], params, max_speed=5.0)
    assert np.isclose(np.linalg.norm(clipped), 5.0)
    assert np.allclose(clipped / 5.0, np.array([2.5, -20.2]) / np.hypot(2.5, -20.2))
    assert np.allclose(clip_speed([[3.0, 4.0], [0.0, 0.0], [30.0, 40.0]], 5.0), [[3.0, 4.0], [0.0, 0.0], [3.0, 4.0]])


def test_textbook_pso_with_zero_inertia_stops_at_its_bests_and_a_missing_best_pulls_nothing():
    params = HybridPSOParams()
    at_best = pso_velocity([3.0, 1.0], [5.0, 5.0], [5.0, 5.0], [5.0, 5.0], [0.7, 0.2], [0.4, 0.9], params, 5.0)
    assert np.allclose(at_best, 0.0)
    alone = pso_velocity([0.0, 0.0], [0.0, 0.0], [np.nan, np.nan], [0.1, 0.0], [0.5, 0.5], [0.5, 0.5], params, 100.0)
    assert np.allclose(alone, [0.05 / params.tick_s, 0.0])


def test_reflection_at_the_walls_flips_that_velocity_component():
    positions = np.array([[-0.3, 50.0], [100.2, 99.9], [40.0, 60.0]])
    x, v = reflect(positions, np.array([[-3.0, 1.0], [2.0, 1.0], [1.0, 1.0]]), 100.0)
    assert np.allclose(x, [[0.3, 50.0], [99.8, 99.9], [40.0, 60.0]])
    assert np.allclose(v, [[3.0, 1.0], [-2.0, 1.0], [1.0, 1.0]])


def test_a_flying_robot_bounces_off_the_wall(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    swarm.state[:] = DO_PSO
    place(swarm, (0.2, 50.0))
    swarm.v[:] = [-5.0, 1.0]
    swarm.move()
    assert np.allclose(swarm.x, [[0.3, 50.1]]) and np.allclose(swarm.v, [[5.0, 1.0]])


def test_the_variable_interval():
    assert update_interval_steps(100, 95, 90, 64) == 5
    assert update_interval_steps(100, 100, 40, 64) == 1  # a best improved just now: max(1, 0)
    assert update_interval_steps(1000, 10, 20, 64) == 64
    assert np.array_equal(update_interval_steps(50, np.array([48, 10, 50]), np.array([30, 7, 0]), 16), [2, 16, 1])


def test_a_pso_update_schedules_the_next_one_by_the_interval(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    swarm.state[:] = DO_PSO
    place(swarm, (50.0, 50.0))
    swarm.p_cell[:], swarm.g_cell[:] = 44, 44
    swarm.step, swarm.step_p[:], swarm.step_g[:] = 30, 27, 25
    swarm.steer()
    assert swarm.next_update[0] == 30 + 3
    swarm.step = 31
    before = swarm.v.copy()
    swarm.steer()  # not due yet
    assert np.array_equal(swarm.v, before)


# --- personal and group bests ----------------------------------------------------------------


def test_personal_best_only_at_or_below_the_known_group_best(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    swarm.g_val[:], swarm.g_cell[:] = 0.3, 7  # heard from another robot
    one = np.array([True])
    swarm.step = 4
    swarm.observe(one, np.array([12]), np.array([0.4]))
    assert swarm.p_cell[0] == -1 and swarm.g_val[0] == 0.3  # better than nothing, but above g
    swarm.step = 5
    swarm.observe(one, np.array([13]), np.array([0.3]))
    assert (swarm.p_cell[0], swarm.p_val[0], swarm.step_p[0]) == (13, 0.3, 5)
    assert (swarm.g_cell[0], swarm.step_g[0]) == (7, 0)  # a tie does not improve the group best
    swarm.step = 6
    swarm.observe(one, np.array([14]), np.array([0.35]))
    assert swarm.p_cell[0] == 13  # a worse own sample never replaces p
    swarm.step = 9
    swarm.observe(one, np.array([15]), np.array([0.2]))
    assert (swarm.p_cell[0], swarm.step_p[0], swarm.g_cell[0], swarm.g_val[0], swarm.step_g[0]) == (15, 9, 15, 0.2, 9)


def test_group_best_is_the_minimum_of_own_and_heard(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}))
    place(swarm, (50.0, 50.0), (70.0, 50.0))
    both = np.ones(2, dtype=bool)
    swarm.observe(both, np.array([55, 57]), np.array([0.5, 0.2]))
    swarm.step = 1
    swarm.communicate(both)
    assert list(swarm.g_val) == [0.2, 0.2] and list(swarm.g_cell) == [57, 57]
    assert swarm.step_g[0] == 1 and swarm.step_g[1] == 0
    assert swarm.p_cell[0] == 55  # what it heard is not its personal best
    assert swarm.known[0, 57] and swarm.known[0, 55]


# --- communication ---------------------------------------------------------------------------


def test_tables_flood_over_two_hops_within_range_only(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 4}))
    a, b, c, far = range(4)
    place(swarm, (10.0, 50.0), (40.0, 50.0), (70.0, 50.0), (10.0, 95.0))  # r_C = 35: A-B-C a chain
    everyone = np.ones(4, dtype=bool)
    swarm.observe(everyone, np.array([41, 44, 47, 91]), np.array([0.5, 0.4, 0.1, 0.05]))
    swarm.step = 1
    swarm.communicate(everyone)
    assert swarm.g_val[b] == 0.1 and swarm.g_val[a] == 0.4  # A heard B only
    assert swarm.table_step[a, c] < 0 and swarm.table_step[b, c] == 1 and swarm.table_direct[b, c]
    swarm.step = 2
    swarm.communicate(everyone)
    assert swarm.g_val[a] == 0.1 and swarm.g_cell[a] == 47  # through B
    assert swarm.table_step[a, c] == 1 and not swarm.table_direct[a, c]  # relayed, with C's stamp
    assert swarm.known[a, 47]
    # the far robot (45 m from A) never hears anyone, nor anyone it
    assert swarm.g_val[far] == 0.05 and np.all(swarm.g_val[:3] > 0.05)
    assert np.all(swarm.table_step[far] < 0) and np.all(swarm.table_step[:3, far] < 0)


def test_messages_are_counted_and_weighed(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}))
    place(swarm, (50.0, 50.0), (60.0, 50.0))
    both = np.ones(2, dtype=bool)
    swarm.observe(both, np.array([55, 56]), np.array([0.5, 0.5]))
    swarm.communicate(both)
    assert list(swarm.messages_sent) == [1, 1] and list(swarm.bytes_sent) == [72, 72]  # 9 numbers of 8 bytes
    swarm.step = 1
    swarm.communicate(both)
    assert list(swarm.bytes_sent) == [72 + 144, 72 + 144]  # now with one table entry each
    assert list(swarm.deliveries) == [2, 2]


def test_table_entries_expire_but_the_best_stays(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}), HybridPSOParams(table_timeout_s=1.0))
    place(swarm, (50.0, 50.0), (60.0, 50.0))
    both = np.ones(2, dtype=bool)
    swarm.observe(both, np.array([55, 56]), np.array([0.5, 0.2]))
    swarm.communicate(both)
    swarm.step = 10
    swarm.prune()
    assert np.all(swarm.table_step < 0) and swarm.g_val[0] == 0.2


@pytest.mark.parametrize("fault", [{"faults.drop": 0.2}, {"faults.crash_robots": "0"}, {"faults.partition_split": 1}])
def test_a_fault_the_baseline_does_not_model_is_refused_naming_it(scenario, fault):
    with pytest.raises(ScenarioError, match=f"{next(iter(fault))} = .* does not apply to the Hybrid PSO baseline"):
        HybridPSOSwarm(scenario(**fault))


def test_failing_robots_sense_but_do_not_talk(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 3, "faults.alpha": 1.0, "radio.comm_radius_m": 200.0}))
    for _ in range(12):
        swarm.advance()
    assert swarm.known.any(axis=1).all() and swarm.messages_sent.sum() == 0
    withheld = swarm.messages_withheld.sum()
    assert withheld > 0
    swarm.g_cell[:], swarm.g_val[:] = 3, 0.4
    swarm.advance()
    assert swarm.messages_sent.sum() == 0 and swarm.messages_withheld.sum() == withheld + 3


# --- the state machine -----------------------------------------------------------------------


def test_spread_ends_on_arrival(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    place(swarm, (20.0, 20.0))
    swarm.spread_target[:] = [21.0, 20.0]  # two steps at 0.5 m per step
    swarm.advance()
    assert swarm.state[0] == SPREAD and np.allclose(swarm.x, [[20.5, 20.0]])
    swarm.advance()
    assert swarm.state[0] == SPREAD and swarm.arrived[0] and np.allclose(swarm.x, [[21.0, 20.0]])
    swarm.advance()
    assert swarm.state[0] == DO_PSO and swarm.next_update[0] > 2  # its first PSO update was made


def test_spread_ends_on_learning_a_value_below_the_threshold(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}))
    place(swarm, (20.0, 20.0), (30.0, 20.0))
    swarm.spread_target[:] = [[90.0, 20.0], [90.0, 30.0]]
    swarm.g_val[:] = [swarm.threshold, 0.5 * swarm.threshold]  # exactly at psi*: not below it
    swarm.transition()
    assert swarm.state[0] == SPREAD
    assert swarm.state[1] == DECIDED and not swarm.arrived[1]  # SPREAD -> DO_PSO -> DECIDED in one step
    swarm.arrived[0] = True
    swarm.transition()
    assert swarm.state[0] == DO_PSO  # arrived; exactly psi* is not below it, so it searches on


def test_pso_decides_once_the_best_known_is_below_the_threshold_and_stays_decided(scenario):
    """A value of exactly psi* is not a source (found counts cells strictly below it): a robot
    that knows only that keeps searching."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}))
    swarm.state[:] = DO_PSO
    swarm.g_val[:] = [swarm.threshold, swarm.threshold * 0.99]
    swarm.transition()
    assert list(swarm.state) == [DO_PSO, DECIDED] and swarm.decided_step[1] == 0
    swarm.g_val[1] = 0.9
    swarm.transition()
    assert swarm.state[1] == DECIDED


def test_a_robot_that_senses_the_source_decides(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    place(swarm, (84.0, 84.0))
    swarm.spread_target[:] = [10.0, 10.0]
    swarm.advance()
    assert swarm.g_cell[0] == SOURCE_CELL and swarm.p_cell[0] == SOURCE_CELL and swarm.state[0] == DECIDED


def test_decided_robots_move_apart(scenario):
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2, "radio.comm_radius_m": 40.0}))
    place(swarm, (50.0, 50.0), (53.0, 50.0))
    swarm.state[:] = DECIDED
    swarm.g_cell[:], swarm.g_val[:] = SOURCE_CELL, 0.0
    gaps = []
    for _ in range(30):
        swarm.advance()
        gaps.append(float(np.linalg.norm(swarm.x[0] - swarm.x[1])))
    assert gaps[-1] > 20.0 and gaps == sorted(gaps)
    assert np.allclose(np.linalg.norm(swarm.v, axis=1), swarm.max_speed)
    assert lennard_jones_weight(np.array([10.0, 40.0, 80.0]), 40.0).tolist()[1] == 0.0


# --- whole runs ------------------------------------------------------------------------------


def test_same_seed_same_trajectories_another_seed_different(scenario):
    first = run_hybrid_pso(scenario(**{"robots.count": 4}))
    second = run_hybrid_pso(scenario(**{"robots.count": 4}))
    other = run_hybrid_pso(scenario(**{"robots.count": 4, "scenario.seed": 6}))
    assert np.array_equal(first.trajectories, second.trajectories)
    assert comparable(first.summary) == comparable(second.summary)
    assert first.timeseries == second.timeseries
    assert not np.array_equal(first.trajectories, other.trajectories)


def test_summary_has_the_gbp_runners_keys(scenario, tiny_scenario):
    progress = []
    result = run_hybrid_pso(
        scenario(**{"run.stop_when_done": False}), progress=lambda t, sample: progress.append((t, sample.time_s))
    )
    gbp = run_scenario(tiny_scenario(**{"robots.count": 2, "run.duration_s": 0.2}))
    assert set(result.summary) == set(gbp.summary)
    summary = result.summary
    assert summary["method"] == "hybrid-pso" and summary["non_finite_messages"] == 0
    assert summary["messages_sent"] > 0 and summary["bytes_sent"] > summary["messages_sent"]
    assert set(summary["bytes_sent_per_robot_by_layer"]) == {"hybrid_pso"}
    assert summary["scenario"]["hybrid_pso"] == dataclasses.asdict(HybridPSOParams())
    assert result.trajectories.shape == (51, 3, 2) and len(result.timeseries) == 6
    assert [t for t, _ in progress] == pytest.approx([1, 2, 3, 4, 5])


def test_a_small_source_seeking_run_completes():
    scenario = with_overrides(load_scenario("scenarios/source_seeking.toml"), {"run.duration_s": 60.0})
    for mode in ("multiply", "add"):
        result = run_hybrid_pso(scenario, HybridPSOParams(omega_mode=mode))
        completion = result.summary["completion_time_s"]
        assert completion is not None and result.summary["duration_s"] == completion < 60.0
        assert result.timeseries[-1].found_fraction == 1.0 and result.timeseries[-2].found_fraction < 1.0


def test_the_parameters_can_be_a_scenario_section():
    hints = get_type_hints(HybridPSOParams)
    for f in dataclasses.fields(HybridPSOParams):
        assert hints[f.name] in (bool, int, float, str) and f.metadata["help"]
        low, choices = f.metadata["minimum"], f.metadata["choices"]
        assert low is None or f.default >= low
        assert choices is None or f.default in choices
    scaled = HybridPSOParams.for_world(200.0, 5.0)
    assert scaled.interval_bound_s == pytest.approx(2 * HybridPSOParams().interval_bound_s)
    assert HybridPSOParams.for_world(100.0, 5.0) == HybridPSOParams()


# --- the update rule, by hand, with c_p != c_g -----------------------------------------------

# One robot's PSO update written out by hand. x = (10, 20), p = (12, 24), g = (11, 19), so
# p - x = (2, 4) and g - x = (1, -1); r_p = (0.5, 0.25), r_g = (0.25, 0.5); c_p = 1.5, c_g = 0.5,
# tick_s = 0.25, omega = 0.5, v = (3, 2).
#   c_p r_p (p - x) = 1.5 (0.5 * 2, 0.25 * 4)  = (1.5, 1.5)
#   c_g r_g (g - x) = 0.5 (0.25 * 1, 0.5 * -1) = (0.125, -0.25)
#   pulls per tick  = (1.625, 1.25) / 0.25    = (6.5, 5)
#   multiply: omega v + pulls       = (1.5, 1) + (6.5, 5)   = (8, 6),    speed 10
#   add:      (omega + v) + pulls   = (3.5, 2.5) + (6.5, 5) = (10, 7.5), speed 12.5
HAND_V, HAND_X, HAND_P, HAND_G = [3.0, 2.0], [10.0, 20.0], [12.0, 24.0], [11.0, 19.0]
HAND_R_P, HAND_R_G = [0.5, 0.25], [0.25, 0.5]
HAND_PARAMS = HybridPSOParams(omega=0.5, c_p=1.5, c_g=0.5, tick_s=0.25)
ADD_PARAMS = dataclasses.replace(HAND_PARAMS, omega_mode="add")


def hand_velocity(params, max_speed, p=HAND_P, g=HAND_G, v=HAND_V, x=HAND_X):
    return pso_velocity(v, x, p, g, HAND_R_P, HAND_R_G, params, max_speed)


def test_velocity_update_with_unequal_weights_in_both_omega_modes_below_the_speed_limit():
    """Below the speed limit (100 m/s) the update is exactly (8, 6) when omega multiplies the old
    velocity and (10, 7.5) when it is added to it (the hand computation above)."""
    assert np.allclose(hand_velocity(HAND_PARAMS, 100.0), [8.0, 6.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(ADD_PARAMS, 100.0), [10.0, 7.5], rtol=0, atol=1e-12)


def test_velocity_update_above_the_speed_limit_is_scaled_down_along_its_direction():
    """At V_max = 11 the multiply result (8, 6), speed 10, is kept, while the add result (10, 7.5),
    speed 12.5, becomes (10, 7.5) * 11 / 12.5 = (8.8, 6.6) (clipping each component to 11 would
    leave it unchanged). At V_max = 5 both lie along (4, 3): (8, 6) / 2 and (10, 7.5) / 2.5 are
    (4, 3); clipping each component to 5 would give (5, 5)."""
    assert np.allclose(hand_velocity(HAND_PARAMS, 11.0), [8.0, 6.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(ADD_PARAMS, 11.0), [8.8, 6.6], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(HAND_PARAMS, 5.0), [4.0, 3.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(ADD_PARAMS, 5.0), [4.0, 3.0], rtol=0, atol=1e-12)


def test_personal_and_group_bests_pull_with_their_own_weights_and_draws():
    """With p and g exchanged the update differs: c_p r_p (g - x) + c_g r_g (p - x) =
    1.5 (0.5, -0.25) + 0.5 (0.5, 2) = (1, 0.625), per tick (4, 2.5), so multiply gives
    (1.5, 1) + (4, 2.5) = (5.5, 3.5), not (8, 6). Each pull alone, with omega = 0 (no inertia):
    p only (g = x): 1.5 (0.5 * 2, 0.25 * 4) / 0.25 = (6, 6); g only (p = x):
    0.5 (0.25 * 1, 0.5 * -1) / 0.25 = (0.5, -1)."""
    assert np.allclose(hand_velocity(HAND_PARAMS, 100.0, p=HAND_G, g=HAND_P), [5.5, 3.5], rtol=0, atol=1e-12)
    still = dataclasses.replace(HAND_PARAMS, omega=0.0)
    assert np.allclose(hand_velocity(still, 100.0, g=HAND_X), [6.0, 6.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(still, 100.0, p=HAND_X), [0.5, -1.0], rtol=0, atol=1e-12)


def test_a_missing_best_pulls_nothing_and_the_other_still_pulls():
    """A NaN best adds no pull, not a pull towards the origin or anywhere else (x is far from 0).
    No personal best: only the group pull, multiply: (1.5, 1) + (0.5, -1) = (2, 0). No group best:
    (1.5, 1) + (6, 6) = (7.5, 7). Neither: the inertia alone, (1.5, 1) multiplied, (3.5, 2.5) added."""
    none = [np.nan, np.nan]
    assert np.allclose(hand_velocity(HAND_PARAMS, 100.0, p=none), [2.0, 0.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(HAND_PARAMS, 100.0, g=none), [7.5, 7.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(HAND_PARAMS, 100.0, p=none, g=none), [1.5, 1.0], rtol=0, atol=1e-12)
    assert np.allclose(hand_velocity(ADD_PARAMS, 100.0, p=none, g=none), [3.5, 2.5], rtol=0, atol=1e-12)
    assert np.all(np.isfinite(hand_velocity(ADD_PARAMS, 5.0, p=none)))


def test_steer_pulls_towards_the_personal_best_cell_with_c_p_and_the_group_best_cell_with_c_g(scenario):
    """steer() feeds pso_velocity the personal best's cell centre as p and the group best's as g,
    with the draws of pso_draws(seed, robot, step), r_p first. Robot 0 at (50, 50): p = cell 66,
    centre (65, 65); g = cell 23, centre (35, 25). Robot 1 at (20, 80) has no personal best
    (cell -1): only g = cell 88, centre (85, 85), pulls. With c_p = 1.5, c_g = 0.5, omega = 0.5
    added, tick_s = 20 s (so that no speed reaches V_max = 5 m/s and nothing is clipped):
    v = (0.5 + v_old) + (1.5 r_p (p - x) + 0.5 r_g (g - x)) / 20."""
    params = HybridPSOParams(omega=0.5, c_p=1.5, c_g=0.5, omega_mode="add", tick_s=20.0)
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}), params)
    swarm.state[:] = DO_PSO
    place(swarm, (50.0, 50.0), (20.0, 80.0))
    swarm.v[:] = [[0.5, -1.0], [-0.25, 0.75]]
    swarm.p_cell[:], swarm.g_cell[:] = [66, -1], [23, 88]
    swarm.step = 7
    swarm.steer()
    r_p, r_g = pso_draws(swarm.seed, 0, 7)
    to_p, to_g = np.array([65.0, 65.0]) - [50.0, 50.0], np.array([35.0, 25.0]) - [50.0, 50.0]
    robot_0 = (0.5 + np.array([0.5, -1.0])) + (1.5 * r_p * to_p + 0.5 * r_g * to_g) / 20
    _, r_g = pso_draws(swarm.seed, 1, 7)
    robot_1 = (0.5 + np.array([-0.25, 0.75])) + 0.5 * r_g * (np.array([85.0, 85.0]) - [20.0, 80.0]) / 20
    assert np.all(np.linalg.norm([robot_0, robot_1], axis=1) < swarm.max_speed)
    assert np.allclose(swarm.v, [robot_0, robot_1], rtol=0, atol=1e-12)


# --- speed limit and walls -------------------------------------------------------------------


def test_clip_speed_scales_the_whole_vector_and_keeps_its_direction():
    """(4, 4), speed 5.66, becomes 5 (1, 1) / sqrt 2 = (3.536, 3.536) (each component is below 5,
    so a per-component clip would keep it); (-6, 8), speed 10, becomes (-3, 4); (0.3, -0.4) and
    (3, 4), at or below 5, and 0 stay; the speed is taken over the last axis only."""
    v = np.array([[[4.0, 4.0], [-6.0, 8.0]], [[0.3, -0.4], [3.0, 4.0]], [[0.0, 0.0], [0.0, -7.0]]])
    clipped = clip_speed(v, 5.0)
    half = 5.0 / np.sqrt(2.0)
    expected = [[[half, half], [-3.0, 4.0]], [[0.3, -0.4], [3.0, 4.0]], [[0.0, 0.0], [0.0, -5.0]]]
    assert clipped.shape == v.shape
    assert np.allclose(clipped, expected, rtol=0, atol=1e-12)


def test_reflect_folds_far_positions_back_and_flips_only_the_reflected_components():
    """A mirror at 0 and at 100: -130 -> 130 -> 70 and 230 -> -30 -> 30 (two reflections, velocity
    kept); 150 -> 50 (one) and -250 -> 250 -> -50 -> 50 (three: flipped); -20 -> 20 (one: flipped)
    while its other component, 50, inside, keeps its velocity."""
    x = np.array([[-130.0, 150.0], [230.0, -250.0], [-20.0, 50.0]])
    v = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]])
    folded, turned = reflect(x, v, 100.0)
    assert np.allclose(folded, [[70.0, 50.0], [30.0, 50.0], [20.0, 50.0]], rtol=0, atol=1e-9)
    assert np.array_equal(turned, [[1.0, -2.0], [3.0, -4.0], [-5.0, 6.0]])


# --- deciding, and what the robots believe ---------------------------------------------------


def test_a_robot_that_senses_exactly_psi_star_does_not_decide_and_is_not_found(scenario):
    """With psi* = 0.5, every cell of the field but the source (0 at cell 88) is exactly psi*: a
    robot at (20, 20) senses only 0.5 and keeps searching; one at (84, 84) senses the source and
    decides in the same step. Deciding agrees with `Metrics`' found (strictly below psi*)."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2, "world.source_threshold": 0.5, "radio.comm_radius_m": 0.0}))
    swarm.state[:] = DO_PSO
    place(swarm, (20.0, 20.0), (84.0, 84.0))
    swarm.advance()
    assert swarm.g_val.tolist() == [0.5, 0.0]
    assert swarm.state.tolist() == [DO_PSO, DECIDED] and swarm.decided_step.tolist() == [-1, 0]
    metrics = Metrics(2.0, 2)
    sample = metrics.sample(0.1, BeliefFigures.of(np.arange(2), *swarm.beliefs(), swarm.truth, swarm.threshold))
    assert sample.found_fraction == 0.5


def test_hearing_exactly_psi_star_does_not_decide_hearing_less_does(scenario):
    """Robot 0 knows a cell at exactly psi* (0.5 here), robot 2 one below it (0 at cell 88);
    robot 1 hears 0 only, robot 3 hears 2 only (r_C = 35 m; 0-1 and 2-3 are 10 m apart, the
    pairs 60 m apart). In the step of hearing, 1 keeps spreading and 3 goes to DECIDED."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 4, "world.source_threshold": 0.5}))
    place(swarm, (10.0, 50.0), (20.0, 50.0), (80.0, 50.0), (90.0, 50.0))
    swarm.spread_target[:] = [[10.0, 90.0]] * 4
    swarm.g_cell[:], swarm.g_val[:] = [44, -1, 88, -1], [0.5, np.inf, 0.0, np.inf]
    swarm.communicate(np.ones(4, dtype=bool))
    swarm.transition()
    assert swarm.g_val[1] == 0.5 and swarm.g_val[3] == 0.0
    assert swarm.state[1] == SPREAD and swarm.state[3] == DECIDED


def test_beliefs_are_the_true_value_of_every_sensed_or_heard_cell_and_1_elsewhere(graded_scenario):
    """On a field whose cell c has the true value c / 200: before anything, psi = 1 and zeta = 0
    everywhere. Robot 0 at (50, 50) senses the cells with centres within 10 m, 44, 45, 54, 55
    (7.07 m away); robot 1 at (70, 50) senses 46, 47, 56, 57. Their group bests are 44 (0.22) and
    46 (0.23). After one exchange, robot 1 also knows 44 (it heard 0's better best) and robot 0
    knows 46 (heard in 1's entry, though worse than its own). psi is then c / 200 on exactly
    those cells and 1 on the others; zeta is 1 on them. An expired table entry forgets nothing."""
    swarm = HybridPSOSwarm(graded_scenario(**{"robots.count": 2}), HybridPSOParams(table_timeout_s=1.0))
    place(swarm, (50.0, 50.0), (70.0, 50.0))
    psi, zeta = swarm.beliefs()
    assert psi.shape == zeta.shape == (2, 100) and np.all(psi == 1.0) and np.all(zeta == 0.0)
    swarm.measure()
    assert swarm.g_cell.tolist() == [44, 46]
    swarm.communicate(np.ones(2, dtype=bool))
    known = [[44, 45, 46, 54, 55], [44, 46, 47, 56, 57]]
    for _ in range(2):
        psi, zeta = swarm.beliefs()
        for robot, cells in enumerate(known):
            expected = np.ones(100)
            expected[cells] = np.array(cells) / 200.0
            assert np.array_equal(psi[robot], expected)
            assert np.array_equal(zeta[robot], (expected < 1.0).astype(float))
        swarm.step = 20
        swarm.prune()
        assert np.all(swarm.table_step < 0)


# --- the metrics of a run --------------------------------------------------------------------


def count_contacts(trajectories: np.ndarray, distance: float) -> int:
    """Pairs closer than `distance`, each counted once per contact (on the step it starts)."""
    a, b = np.triu_indices(trajectories.shape[1], 1)
    before, contacts = set(), 0
    for positions in trajectories:
        gap = np.hypot(*(positions[a] - positions[b]).T)
        now = set(zip(a[gap < distance].tolist(), b[gap < distance].tolist()))
        contacts += len(now - before)
        before = now
    return contacts


def test_a_run_counts_contacts_closer_than_a_robot_diameter(scenario):
    """Five robots of radius 1.5 m start in the corner, 6 m apart, and meet at their shared bests
    (nothing avoids anything). The run's collisions are the contacts closer than 2 r_R = 3 m
    counted along its own trajectories (3 here); at r_R, 1.5 r_R, 3 r_R or 4 r_R the same paths
    give 1, 2, 4 and 6, so the contact distance is the diameter. min_separation_m is the closest
    approach along them."""
    run = run_hybrid_pso(scenario(**{
        "scenario.seed": 1, "robots.count": 5, "robots.formation": "corner", "robots.radius_m": 1.5,
        "run.stop_when_done": False,
    }))
    paths = run.trajectories
    assert paths.shape == (51, 5, 2)
    assert run.summary["collisions"] == count_contacts(paths, 3.0) == 3
    assert [count_contacts(paths, 1.5 * k) for k in (1.0, 1.5, 3.0, 4.0)] == [1, 2, 4, 6]
    a, b = np.triu_indices(5, 1)
    closest = np.hypot(*(paths[:, a] - paths[:, b]).transpose(2, 0, 1)).min()
    assert run.summary["min_separation_m"] == pytest.approx(closest)


# --- the start state and the parameters ------------------------------------------------------


def test_the_start_state_of_every_robot(scenario):
    """A given world is used as it is: its start positions (copied) become x. Robot i's spread
    target and velocity come from default_rng([seed, INIT_STREAM, i]), in this order: the target
    uniform in [0, D)^2, a heading uniform in [0, 2 pi), a speed uniform in [0, V_max) (here 4 m/s),
    v = speed (cos heading, sin heading). Everyone starts in SPREAD, not arrived, undecided (-1),
    with no bests (cells -1, values inf, steps 0), knowing no cell and with an empty table (stamps
    NEVER, values inf, cells -1, positions 0, none direct) and zero counters; steps, cells and
    counters are int64, the state int8. The periods in steps at dT = 0.1 s: sensing 1 s -> 10,
    broadcast 2 ticks = 0.104 s -> 1, interval bound 128 ticks = 6.67 s -> 67, table timeout
    512 ticks = 26.7 s -> 267, dispersion 8 ticks = 0.417 s -> 4."""
    scen = scenario(**{"robots.count": 3, "robots.max_speed_mps": 4.0})
    world = World(scen)
    world.positions = np.array([[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]])
    swarm = HybridPSOSwarm(scen, HybridPSOParams(), world)
    assert swarm.scenario is scen and swarm.world is world
    assert np.array_equal(swarm.x, [[10.0, 20.0], [30.0, 40.0], [50.0, 60.0]]) and swarm.x is not world.positions
    for i in range(3):
        rng = np.random.default_rng([5, INIT_STREAM, i])
        target = rng.uniform(0.0, 100.0, size=2)
        heading, speed = rng.uniform(0.0, 2 * np.pi), rng.uniform(0.0, 4.0)
        assert np.array_equal(swarm.spread_target[i], target)
        assert np.allclose(swarm.v[i], [speed * np.cos(heading), speed * np.sin(heading)], rtol=0, atol=1e-12)
    assert swarm.state.dtype == np.int8 and swarm.state.tolist() == [SPREAD] * 3
    assert swarm.arrived.tolist() == [False] * 3
    for name, start in (("decided_step", -1), ("next_update", 0), ("p_cell", -1), ("g_cell", -1),
                        ("step_p", 0), ("step_g", 0), ("messages_sent", 0), ("deliveries", 0),
                        ("messages_withheld", 0), ("bytes_sent", 0)):
        values = getattr(swarm, name)
        assert values.dtype == np.int64 and values.tolist() == [start] * 3, name
    assert swarm.p_val.tolist() == swarm.g_val.tolist() == [np.inf] * 3
    assert swarm.known.shape == (3, 100) and not swarm.known.any()
    assert swarm.table_step.dtype == np.int64 and np.all(swarm.table_step == NEVER)
    assert swarm.table_val.dtype == np.float64 and np.all(swarm.table_val == np.inf)
    assert swarm.table_cell.dtype == np.int64 and np.all(swarm.table_cell == -1)
    assert np.array_equal(swarm.table_pos, np.zeros((3, 3, 2))) and not swarm.table_direct.any()
    periods = (swarm.measure_every, swarm.broadcast_every, swarm.bound_steps, swarm.timeout_steps, swarm.disperse_every)
    assert periods == (10, 1, 67, 267, 4)


def test_periods_are_whole_steps_and_at_least_one_and_a_step_moves_the_clock_by_dt(scenario):
    """At dT = 0.1 s: 0.04 s -> 1 step (at least one), 0.14 s -> 1, 0.16 s -> 2, 0.26 s -> 3.
    One advance() moves the clock from step 0 to step 1, 0.1 s."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    assert [swarm.steps(s) for s in (0.04, 0.14, 0.16, 0.26)] == [1, 1, 2, 3]
    swarm.advance()
    assert swarm.step == 1 and swarm.time_s == 0.1


def test_for_world_rescales_every_tick_based_period():
    """D = 200 m at V_max = 4 m/s: one tick is 200 / (384 * 4) s; the interval bound is 128 ticks,
    the broadcast period 2, the table timeout 512, the dispersion period 8; other parameters keep
    their defaults unless given."""
    tick = 200.0 / (384 * 4.0)
    scaled = HybridPSOParams.for_world(200.0, 4.0, omega=0.25)
    assert scaled.tick_s == pytest.approx(tick, rel=1e-12)
    assert scaled.interval_bound_s == pytest.approx(128 * tick, rel=1e-12)
    assert scaled.broadcast_period_s == pytest.approx(2 * tick, rel=1e-12)
    assert scaled.table_timeout_s == pytest.approx(512 * tick, rel=1e-12)
    assert scaled.disperse_period_s == pytest.approx(8 * tick, rel=1e-12)
    assert scaled.omega == 0.25 and scaled.c_p == scaled.c_g == 1.0 and scaled.repulsion_gain == 1.0


# --- pure functions, by hand -----------------------------------------------------------------


def test_lennard_jones_weight_has_the_6_3_exponents():
    """sigma = 20: at d = 10 the ratio is 2, 2^6 - 2^3 = 56; at d = 20, 0; at d = 40 the ratio is
    1/2, 1/64 - 1/8 = -0.109375 (a pull)."""
    assert lennard_jones_weight(np.array([10.0, 20.0, 40.0]), 20.0).tolist() == [56.0, 0.0, -0.109375]


def test_disperse_angles_are_uniform_headings_from_the_dispersion_stream():
    """Entry i is robot i's heading, uniform in [0, 2 pi), from default_rng([seed, DISPERSE_STREAM, step])."""
    angles = disperse_angles(7, 3, 50)
    assert np.array_equal(angles, np.random.default_rng([7, DISPERSE_STREAM, 3]).uniform(0.0, 2 * np.pi, size=50))
    assert np.array_equal(disperse_angles(7, 3, 50), angles) and not np.array_equal(disperse_angles(7, 4, 50), angles)


def test_clip_speed_below_one_metre_per_second_and_at_rest():
    """With V_max = 0.25 m/s, (0.3, 0.4), speed 0.5, becomes (0.15, 0.2) and (0.03, 0.04), speed
    0.05, stays; a velocity of 0 stays 0 without any division by zero."""
    with np.errstate(all="raise"):
        clipped = clip_speed([[0.3, 0.4], [0.03, 0.04], [0.0, 0.0]], 0.25)
    assert np.allclose(clipped, [[0.15, 0.2], [0.03, 0.04], [0.0, 0.0]], rtol=0, atol=1e-15)


# --- moving ----------------------------------------------------------------------------------


def test_spreading_robots_walk_to_their_targets_and_keep_their_velocity(scenario):
    """0.5 m per step (5 m/s, dT = 0.1 s). Robot 0 at (0.2, 50), 0.3 m from its target (0.38, 50.24),
    lands on it (arrived); its velocity (-5, 1), which points out of the wall, is kept as it is
    (the walls turn only flying robots). Robot 1 at (50, 50), 0.8 m from (50.48, 50.64), walks
    0.5 m along (0.6, 0.8), to (50.3, 50.4). Robot 2 sits on its target (70, 70): it stays,
    arrived, with no division by zero."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 3}))
    place(swarm, (0.2, 50.0), (50.0, 50.0), (70.0, 70.0))
    swarm.v[0] = [-5.0, 1.0]
    swarm.spread_target[:] = [[0.38, 50.24], [50.48, 50.64], [70.0, 70.0]]
    with np.errstate(all="raise"):
        swarm.move()
    assert np.allclose(swarm.x, [[0.38, 50.24], [50.3, 50.4], [70.0, 70.0]], rtol=0, atol=1e-12)
    assert swarm.arrived.tolist() == [True, False, True]
    assert np.array_equal(swarm.v, [[-5.0, 1.0], [0.0, 0.0], [0.0, 0.0]])


# --- sensing and the bests -------------------------------------------------------------------


def test_sensing_reaches_cells_exactly_r_s_away_and_adds_to_what_is_known(graded_scenario):
    """r_S = 10 m; cell c has centre (10 (c mod 10) + 5, 10 (c div 10) + 5) and value c / 200. A
    robot at (25, 35), the centre of cell 32, senses 32 and the four cells whose centres are exactly
    10 m away, 22, 31, 33, 42 (the diagonal ones are 14.1 m away); its best is 22 (0.11). Moved to
    (75, 75), the centre of cell 77, it senses 67, 76, 77, 78, 87 and still knows the first five;
    its best stays 22."""
    swarm = HybridPSOSwarm(graded_scenario(**{"robots.count": 1}))
    place(swarm, (25.0, 35.0))
    swarm.measure()
    assert np.flatnonzero(swarm.known[0]).tolist() == [22, 31, 32, 33, 42]
    assert (swarm.g_cell[0], swarm.g_val[0], swarm.p_cell[0]) == (22, 0.11, 22)
    place(swarm, (75.0, 75.0))
    swarm.measure()
    assert np.flatnonzero(swarm.known[0]).tolist() == [22, 31, 32, 33, 42, 67, 76, 77, 78, 87]
    assert (swarm.g_cell[0], swarm.p_cell[0]) == (22, 22)


def test_an_own_sample_equal_to_the_personal_best_does_not_replace_it(scenario):
    """p = g = 0.3 at cell 13 since step 5; a sample of 0.3 at cell 16 at step 7 improves nothing:
    p stays at cell 13, from step 5."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    one = np.array([True])
    swarm.step = 5
    swarm.observe(one, np.array([13]), np.array([0.3]))
    swarm.step = 7
    swarm.observe(one, np.array([16]), np.array([0.3]))
    assert (swarm.p_cell[0], swarm.p_val[0], swarm.step_p[0]) == (13, 0.3, 5)
    assert (swarm.g_cell[0], swarm.step_g[0]) == (13, 5)


def test_cell_positions_are_the_centres_and_nan_for_no_cell(scenario):
    """Cell 0's centre is (5, 5), 11's (15, 15), 99's (95, 95); -1 (no cell) is NaN."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    positions = swarm.cell_position(np.array([0, 11, 99, -1]))
    assert np.array_equal(positions[:3], [[5.0, 5.0], [15.0, 15.0], [95.0, 95.0]])
    assert np.isnan(positions[3]).all()


# --- communication, entry by entry -----------------------------------------------------------


def test_a_relayed_entry_carries_the_value_and_position_its_robot_broadcast(scenario):
    """A (10, 50), B (40, 50), C (70, 50), r_C = 35 m: a chain. Bests: A 0.5 at cell 41, B 0.4 at
    44, C 0.1 at 47. Step 1: B's entry of C is C's own: 0.1, cell 47, at (70, 50); A's entry of B
    is 0.4 (B's best when it sent), cell 44, at (40, 50). C then moves to (75, 50). Step 2: A's
    entry of C comes through B: 0.1, cell 47, at (70, 50) (where C was when it sent), stamped 1;
    A's entry of B is B's best since step 1, 0.1 at cell 47, at (40, 50), stamped 2."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 3}))
    a, b, c = range(3)
    place(swarm, (10.0, 50.0), (40.0, 50.0), (70.0, 50.0))
    everyone = np.ones(3, dtype=bool)
    swarm.observe(everyone, np.array([41, 44, 47]), np.array([0.5, 0.4, 0.1]))
    swarm.step = 1
    swarm.communicate(everyone)
    assert (swarm.table_val[b, c], swarm.table_cell[b, c], swarm.table_pos[b, c].tolist()) == (0.1, 47, [70.0, 50.0])
    assert (swarm.table_val[a, b], swarm.table_cell[a, b], swarm.table_pos[a, b].tolist()) == (0.4, 44, [40.0, 50.0])
    swarm.x[c] = [75.0, 50.0]
    swarm.step = 2
    swarm.communicate(everyone)
    assert (swarm.table_val[a, c], swarm.table_cell[a, c], swarm.table_pos[a, c].tolist()) == (0.1, 47, [70.0, 50.0])
    assert (swarm.table_step[a, c], swarm.table_direct[a, c]) == (1, False)
    assert (swarm.table_val[a, b], swarm.table_cell[a, b], swarm.table_pos[a, b].tolist()) == (0.1, 47, [40.0, 50.0])
    assert (swarm.table_step[a, b], swarm.table_direct[a, b]) == (2, True)


def test_who_sends_who_receives_and_what_is_counted(scenario):
    """S (50, 50), R (60, 50), T (50, 60), U (60, 60), all within r_C = 35 m of each other. Bests
    (observed at step 0): S 0.5 at cell 0, R 0.3 at cell 12, T 0.3 at cell 34; U has none.
    Step 1, all active: S, R, T send (a best at cell 0 is a best), U does not (it knows nothing),
    so nobody has an entry of U. R and T hear each other's 0.3, equal to their own, and keep their
    own cell and step_g 0; S and U take R's 0.3 (the lowest id of the equal ones) at step 1. Each
    message is 9 numbers of 8 bytes, 72 bytes, plus 72 per table entry: at step 1 nobody has any.
    Step 2, S failing: it neither sends (a dropped broadcast) nor receives (its entries keep their
    stamps of step 1). T offers R its entry of S stamped 1, no newer than R's own (heard
    directly at step 1), which stays a direct one. R and T send with 2 entries (216 bytes), U, now
    knowing a best, with 3 (288 bytes)."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 4}))
    s, r, t, u = range(4)
    place(swarm, (50.0, 50.0), (60.0, 50.0), (50.0, 60.0), (60.0, 60.0))
    swarm.observe(np.array([True, True, True, False]), np.array([0, 12, 34, 0]), np.array([0.5, 0.3, 0.3, np.inf]))
    swarm.step = 1
    swarm.communicate(np.ones(4, dtype=bool))
    assert swarm.messages_sent.tolist() == [1, 1, 1, 0] and swarm.bytes_sent.tolist() == [72, 72, 72, 0]
    assert swarm.deliveries.tolist() == [2, 2, 2, 3] and swarm.messages_withheld.tolist() == [0, 0, 0, 0]
    assert swarm.table_step[r, s] == 1 and swarm.table_cell[r, s] == 0 and swarm.table_direct[r, s]
    assert np.all(swarm.table_step[:, u] == NEVER)
    assert swarm.g_cell.tolist() == [12, 12, 34, 12] and swarm.step_g.tolist() == [1, 0, 0, 1]
    assert swarm.g_val.tolist() == [0.3] * 4
    swarm.step = 2
    swarm.communicate(np.array([False, True, True, True]))
    assert swarm.messages_sent.tolist() == [1, 2, 2, 1] and swarm.bytes_sent.tolist() == [72, 288, 288, 288]
    assert swarm.messages_withheld.tolist() == [1, 0, 0, 0] and swarm.deliveries.tolist() == [2, 4, 4, 5]
    assert swarm.table_step[s].tolist() == [NEVER, 1, 1, NEVER]
    assert swarm.table_step[r, s] == 1 and swarm.table_direct[r, s]


def test_a_table_entry_expires_exactly_the_timeout_after_its_stamp(scenario):
    """table_timeout_s = 1 s = 10 steps. Robot 0's entry of robot 1, stamped 5 and heard directly,
    is kept at step 14 and forgotten at step 15 (5 <= 15 - 10): stamp NEVER, no longer direct.
    Robot 1's entry of robot 0, stamped 8, is kept."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2}), HybridPSOParams(table_timeout_s=1.0))
    hear(swarm, 0, 1, (60.0, 50.0), 5)
    hear(swarm, 1, 0, (50.0, 50.0), 8)
    swarm.step = 14
    swarm.prune()
    assert swarm.table_step.tolist() == [[NEVER, 5], [8, NEVER]]
    assert swarm.table_direct.tolist() == [[False, True], [True, False]]
    swarm.step = 15
    swarm.prune()
    assert swarm.table_step.tolist() == [[NEVER, NEVER], [8, NEVER]]
    assert swarm.table_direct.tolist() == [[False, False], [True, False]]


# --- dispersion, by hand ---------------------------------------------------------------------


def nudges(swarm: HybridPSOSwarm, step: int) -> np.ndarray:
    """Every robot's unit random heading of the dispersion update at `step`."""
    angles = np.random.default_rng([swarm.seed, DISPERSE_STREAM, step]).uniform(0.0, 2 * np.pi, size=swarm.n)
    return np.column_stack([np.cos(angles), np.sin(angles)])


def along(vector, speed: float = 5.0) -> np.ndarray:
    vector = np.asarray(vector, dtype=float)
    return speed * vector / np.linalg.norm(vector)


def test_dispersion_pushes_away_from_the_neighbours_heard_directly_in_the_last_period(scenario):
    """sigma = disperse_distance r_C = 20 m; 2 r_R = 5 m floors d; repulsion_gain 1/8; V_max 5.
    At step 8 with a period of 4 steps an entry counts if heard directly at step 4 or later.
    Weights (sigma/d)^6 - (sigma/d)^3: d = 10: 2^6 - 2^3 = 56; d = 0.5, floored to 5: 4^6 - 4^3 = 4032.
    Robot 0 at (50, 50), v = (0, 2.5), heading (0, 1): a neighbour heard at step 8 at (60, 50) pushes
    56 (-1, 0); one at its own position pushes nothing (no direction to flee); one at (45, 50)
    heard only relayed does not count: wanted (0, 1) + (-56, 0) / 8 = (-7, 1).
    Robot 1 at (20, 80), v = (0.3, -0.4), speed 0.5, heading (0.6, -0.8): a neighbour heard at step 4
    at (20, 70) pushes 56 (0, 1); one heard directly at step 3, before the period, does not count:
    wanted (0.6, -0.8) + (0, 7) = (0.6, 6.2).
    Robot 2 at (80, 20), v = (5, 0): a neighbour 0.5 m away at (80, 19.5) pushes 4032 (0, 1):
    wanted (1, 0) + (0, 504) = (1, 504). Each flies at V_max along its wanted heading."""
    params = HybridPSOParams(repulsion_gain=0.125)
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 6, "radio.comm_radius_m": 20.0, "robots.radius_m": 2.5}), params)
    place(swarm, (50.0, 50.0), (20.0, 80.0), (80.0, 20.0), (10.0, 10.0), (90.0, 90.0), (10.0, 90.0))
    swarm.v[:3] = [[0.0, 2.5], [0.3, -0.4], [5.0, 0.0]]
    swarm.state[:3] = DECIDED
    swarm.step = 8
    assert swarm.disperse_every == 4
    hear(swarm, 0, 3, (60.0, 50.0), 8)
    hear(swarm, 0, 4, (50.0, 50.0), 8)
    hear(swarm, 0, 5, (45.0, 50.0), 8, direct=False)
    hear(swarm, 1, 3, (20.0, 70.0), 4)
    hear(swarm, 1, 4, (25.0, 80.0), 3)
    hear(swarm, 2, 5, (80.0, 19.5), 7)
    with np.errstate(divide="raise", invalid="raise"):
        v = swarm.disperse_velocity(np.array([0, 1, 2]))
    expected = [along([-7.0, 1.0]), along([0.6, 6.2]), along([1.0, 504.0])]
    assert np.allclose(v, expected, rtol=0, atol=1e-12)


def test_an_isolated_or_balanced_decided_robot_takes_its_random_nudge(scenario):
    """sigma = r_C = 20 m, repulsion_gain 1/64, isolated_jitter 0.5, at step 8; nudge_i is robot i's
    unit random heading (`disperse_angles`).
    Robot 0 at (20, 20), v = (0, 4), heard nobody: wanted (0, 1) + 0.5 nudge_0.
    Robot 1 at (50, 50), v = (3, 4), heading (0.6, 0.8), a neighbour at (60, 50): push 56 (-1, 0),
    times 1/64 = (-0.875, 0): wanted (-0.275, 0.8), of length 0.85 (short, but a heading).
    Robot 2 at (80, 80), at rest between neighbours at (70, 80) and (90, 80): the pushes cancel,
    wanted = 0, so it takes nudge_2. Each flies at V_max along its wanted heading, whichever
    robots are updated together: without robot 0 (nobody isolated, robot 2 still takes its nudge)
    or without robot 2 (nobody balanced, robot 0 still takes its nudge)."""
    params = HybridPSOParams(repulsion_gain=1.0 / 64.0)
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 5, "radio.comm_radius_m": 20.0}), params)
    place(swarm, (20.0, 20.0), (50.0, 50.0), (80.0, 80.0), (10.0, 90.0), (90.0, 10.0))
    swarm.v[:3] = [[0.0, 4.0], [3.0, 4.0], [0.0, 0.0]]
    swarm.state[:3] = DECIDED
    swarm.step = 8
    hear(swarm, 1, 3, (60.0, 50.0), 8)
    hear(swarm, 2, 3, (70.0, 80.0), 8)
    hear(swarm, 2, 4, (90.0, 80.0), 8)
    nudge = nudges(swarm, 8)
    expected = np.array([along(np.array([0.0, 1.0]) + 0.5 * nudge[0]), along([-0.275, 0.8]), along(nudge[2])])
    assert np.allclose(swarm.disperse_velocity(np.array([0, 1, 2])), expected, rtol=0, atol=1e-12)
    assert np.allclose(swarm.disperse_velocity(np.array([1, 2])), expected[1:], rtol=0, atol=1e-12)
    assert np.allclose(swarm.disperse_velocity(np.array([0, 1])), expected[:2], rtol=0, atol=1e-12)


def test_a_wanted_heading_of_length_1e_12_counts_as_none(scenario):
    """A robot at rest with one neighbour 10 m ahead (weight 56 at sigma = 20 m) and a repulsion
    gain g with g * 56 = 1e-12 exactly wants (-1e-12, 0): a length of at most 1e-12 is no heading,
    so it flies along its nudge rather than (-5, 0)."""
    gain = 1e-12 / 56.0
    assert gain * 56.0 == 1e-12
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 2, "radio.comm_radius_m": 20.0}), HybridPSOParams(repulsion_gain=gain))
    place(swarm, (50.0, 50.0), (60.0, 50.0))
    swarm.state[0] = DECIDED
    swarm.step = 8
    hear(swarm, 0, 1, (60.0, 50.0), 8)
    assert np.allclose(swarm.disperse_velocity(np.array([0])), [5.0 * nudges(swarm, 8)[0]], rtol=0, atol=1e-12)


def test_decided_robots_turn_only_at_multiples_of_the_dispersion_period(scenario):
    """The dispersion period is 4 steps. An isolated decided robot flying at (5, 0) turns to
    5 ((1, 0) + 0.5 nudge) / |.| at step 4 (with step 4's nudge), keeps that velocity at step 5, and
    turns again at step 8 (from its new heading, with step 8's nudge)."""
    swarm = HybridPSOSwarm(scenario(**{"robots.count": 1}))
    place(swarm, (50.0, 50.0))
    swarm.v[0] = [5.0, 0.0]
    swarm.state[0] = DECIDED
    swarm.step = 4
    swarm.steer()
    at_4 = along(np.array([1.0, 0.0]) + 0.5 * nudges(swarm, 4)[0])
    assert np.allclose(swarm.v[0], at_4, rtol=0, atol=1e-12)
    swarm.step = 5
    swarm.steer()
    assert np.allclose(swarm.v[0], at_4, rtol=0, atol=1e-12)
    swarm.step = 8
    swarm.steer()
    assert np.allclose(swarm.v[0], along(at_4 / 5.0 + 0.5 * nudges(swarm, 8)[0]), rtol=0, atol=1e-12)


# --- a run's figures, by hand ----------------------------------------------------------------


def test_a_short_runs_summary_by_hand(scenario):
    """Two robots start in the corner 4 m apart ((2, 98) and (6, 98)) and stay within r_C = 35 m
    (at 5 m/s for 1.5 s). Both sense a best at step 0; with broadcast_period_s = 0.5 s (5 steps) they
    broadcast at steps 0, 5 and 10: 3 messages each, 6 in all; 72 bytes at step 0 (no table
    entries), 144 at steps 5 and 10 (one entry): 360 bytes a robot, 720 in all. Metric samples at
    0, 1 and 1.5 s (the last step); the run lasts 1.5 s. The constant figures: nothing compiled,
    rejected, lost or stopped by another clock; complete. The field is the world's image; the peak
    memory is this process's, in MiB."""
    scen = scenario(**{"robots.count": 2, "robots.formation": "corner", "run.duration_s": 1.5, "run.stop_when_done": False})
    params = HybridPSOParams(broadcast_period_s=0.5)
    started = time.perf_counter()
    result = run_hybrid_pso(scen, params)
    elapsed = time.perf_counter() - started
    peak_mib = peak_rss_kib() / 1024.0  # at least the run's, and hardly more so soon after it
    summary = result.summary
    assert [sample.time_s for sample in result.timeseries] == [0.0, 1.0, 1.5]
    assert summary["duration_s"] == 1.5 and result.trajectories.shape == (16, 2, 2)
    assert np.array_equal(result.trajectories[0], [[2.0, 98.0], [6.0, 98.0]])
    assert summary["messages_sent"] == 6 and summary["bytes_sent"] == 720 and summary["messages_withheld"] == 0
    assert summary["bytes_sent_per_robot_by_layer"] == {"hybrid_pso": 360.0}
    assert summary["scenario"]["hybrid_pso"] == dataclasses.asdict(params)
    assert summary["compile_s"] == 0.0 and summary["messages_rejected"] == 0
    assert summary["records_rejected"] == {"telemetry": 0, "clock": 0}
    assert summary["stopped_by_other_clock"] is False and summary["complete"] is True
    assert summary["robots_lost"] == [] and summary["unreported_step_s"] is None and summary["time_by_layer_s"] == {}
    assert 0.0 < summary["wall_time_s"] <= elapsed
    assert np.array_equal(result.field, World(scen).image)
    assert summary["peak_rss_mib"] <= peak_mib and summary["peak_rss_mib"] == pytest.approx(peak_mib, rel=1e-4)
    assert summary["peak_rss_mib_by_process"] == {"launcher": pytest.approx(peak_mib, rel=1e-4)}


def test_sample_times_are_rounded_to_ten_decimals(scenario):
    """dT = 0.33333333333333 s, a sample every step, two steps: the samples are at 0,
    0.3333333333 and 0.6666666667 s (10 decimals, as the GBP runner's), and so is the duration."""
    dt = 0.33333333333333
    scen = scenario(**{"run.dt_s": dt, "run.metrics_period_s": dt, "run.duration_s": 2 * dt, "run.stop_when_done": False})
    result = run_hybrid_pso(scen)
    assert [sample.time_s for sample in result.timeseries] == [0.0, 0.3333333333, 0.6666666667]
    assert result.summary["duration_s"] == 0.6666666667
