"""The run's figures (docs/design.md section 5.1) on small hand-made arrays: coverage and swarm
coverage, RMS_psi, the source found, contacts and closest approach, the central-fusion bound,
and the times derived from them in the summary."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest

from sim.baselines.hybrid_pso import run_hybrid_pso
from sim.world.metrics import BeliefFigures, CentralFusion, Metrics
from sim.run.summary import common_summary
from sim.run.runner import run_scenario
from sim.scenario import load_scenario, with_overrides


@dataclass
class MetricsOfMaps(Metrics):
    """Metrics of robots whose beliefs are given as maps of a field `truth`, with source
    threshold `threshold`: each sample takes their figures first, as a host does (`sample_of`)."""

    truth: np.ndarray = None
    threshold: float = 0.0


def metrics_for(truth, threshold: float = 0.2, collision_distance_m: float = 2.0, n_robots: int = 3) -> MetricsOfMaps:
    return MetricsOfMaps(collision_distance_m, n_robots, truth=np.asarray(truth, dtype=float), threshold=threshold)


def sample_of(metrics: MetricsOfMaps, time_s: float, robots, psi, zeta, rms_bound: float | None = None):
    """A sample of the robots' beliefs psi and zeta, as a run takes it: a host computes their
    figures (`BeliefFigures.of`), the launcher samples them."""
    figures = BeliefFigures.of(np.asarray(robots), np.asarray(psi, dtype=float), np.asarray(zeta, dtype=float), metrics.truth, metrics.threshold)
    return metrics.sample(time_s, figures, rms_bound)


def summary_of(metrics: Metrics, seeking: bool = False) -> dict:
    scenario = load_scenario("scenarios/demo.toml")
    return common_summary(scenario, "gbp", metrics, 2.0, 1.0, seeking, [])


# --- coverage --------------------------------------------------------------------------------


def test_coverage_is_each_robots_own_visited_fraction_averaged_and_swarm_coverage_their_union():
    """Three robots, four cells; a cell is visited when its zeta mean is above zero (0 and
    negative are not, 1e-3 is). Robot 0 visited cell 0 (1/4), robot 1 cells 0 and 1 (2/4),
    robot 2 cell 2 (1/4): coverage (1/4 + 2/4 + 1/4) / 3 = 1/3. Swarm coverage counts cells
    0, 1, 2 once: 3/4. The best robot alone would give 1/2, the worst 1/4."""
    metrics = metrics_for(np.full(4, 0.5))
    zeta = np.array([
        [2.0, 0.0, -1.0, 0.0],
        [1e-3, 5.0, 0.0, -0.5],
        [0.0, -2.0, 0.7, 0.0],
    ])
    psi = np.full((3, 4), 0.5)
    sample = sample_of(metrics, 0.0, np.arange(3), psi, zeta)
    assert sample.coverage == pytest.approx(1.0 / 3.0)
    assert sample.swarm_coverage == pytest.approx(3.0 / 4.0)


def test_coverage_counts_only_the_robots_passed_in():
    """Robots 1 and 3 of four report, in that row order: robot 1 visited 3 of 4 cells, robot 3
    one. Coverage (3/4 + 1/4) / 2 = 1/2; swarm coverage 3/4 (robot 3's cell is among robot 1's)."""
    metrics = metrics_for(np.full(4, 0.5), n_robots=4)
    zeta = np.array([[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    sample = sample_of(metrics, 0.0, np.array([1, 3]), np.full((2, 4), 0.5), zeta)
    assert sample.coverage == pytest.approx(0.5)
    assert sample.swarm_coverage == pytest.approx(0.75)


def test_coverage_time_is_the_first_sample_where_every_robot_knows_every_cell():
    """Two robots, two cells. t=0: robot 0 knows cell 0, robot 1 cell 1: coverage 1/2, swarm
    coverage already 1. t=1: robot 0 knows both: coverage (1 + 1/2) / 2 = 3/4. t=2: both know
    both: coverage 1. So coverage_time_s = 2 and swarm_coverage_time_s = 0 (coverage taken as
    swarm coverage would give 0, the best robot's coverage 1)."""
    metrics = metrics_for(np.full(2, 0.5), n_robots=2)
    psi = np.full((2, 2), 0.5)
    zetas = {0.0: [[1.0, 0.0], [0.0, 1.0]], 1.0: [[1.0, 1.0], [0.0, 1.0]], 2.0: [[1.0, 1.0], [1.0, 1.0]]}
    for time_s, zeta in zetas.items():
        sample_of(metrics, time_s, np.arange(2), psi, np.array(zeta))
    assert [s.coverage for s in metrics.samples] == pytest.approx([0.5, 0.75, 1.0])
    assert [s.swarm_coverage for s in metrics.samples] == pytest.approx([1.0, 1.0, 1.0])
    summary = summary_of(metrics)
    assert summary["coverage_time_s"] == 2.0
    assert summary["swarm_coverage_time_s"] == 0.0
    assert summary["coverage_final"] == 1.0
    assert metrics.first_time("coverage", 0.75) == 1.0  # reaching the level exactly counts
    assert metrics.first_time("coverage", 0.5) == 0.0  # the first such sample, not a later one


def test_coverage_time_is_none_when_coverage_never_reaches_one():
    """One sample, robot 0 knows both cells and robot 1 one: coverage 3/4, swarm coverage 1."""
    metrics = metrics_for(np.full(2, 0.5), n_robots=2)
    sample_of(metrics, 0.5, np.arange(2), np.full((2, 2), 0.5), np.array([[1.0, 1.0], [0.0, 1.0]]))
    summary = summary_of(metrics)
    assert summary["coverage_time_s"] is None
    assert summary["swarm_coverage_time_s"] == 0.5
    assert metrics.first_time("coverage", 0.8) is None


# --- RMS_psi ---------------------------------------------------------------------------------


def test_rms_is_each_robots_rms_error_averaged_over_robots():
    """Truth (0.1, 0.9, 0.5, 0.7). Robot 0 errs (0.2, 0, 0, 0): sqrt(0.04 / 4) = 0.1. Robot 1
    errs (-0.3, 0.3, 0.3, -0.3): sqrt(0.36 / 4) = 0.3. RMS_psi = (0.1 + 0.3) / 2 = 0.2; the worst
    robot would give 0.3, the RMS pooled over all eight entries sqrt((0.04 + 0.36) / 8) = 0.2236."""
    truth = np.array([0.1, 0.9, 0.5, 0.7])
    metrics = metrics_for(truth, n_robots=2)
    psi = truth + np.array([[0.2, 0.0, 0.0, 0.0], [-0.3, 0.3, 0.3, -0.3]])
    sample = sample_of(metrics, 0.0, np.arange(2), psi, np.ones((2, 4)))
    assert sample.rms == pytest.approx(0.2)


def test_rms_of_a_single_robot_is_its_rms_error_not_its_mean_error():
    """Errors (0.3, -0.3, 0.3, -0.3): the mean error is 0, the RMS 0.3."""
    truth = np.array([0.5, 0.5, 0.5, 0.5])
    metrics = metrics_for(truth, n_robots=1)
    psi = truth + np.array([[0.3, -0.3, 0.3, -0.3]])
    assert sample_of(metrics, 0.0, np.arange(1), psi, np.ones((1, 4))).rms == pytest.approx(0.3)


def test_the_summary_takes_the_last_samples_rms_and_its_ratio_to_the_bound():
    """Two samples: RMS 0.3 with bound 0.1, then RMS 0.2 (errors 0.2 everywhere) with bound 0.05:
    rms_final 0.2, rms_bound_final 0.05, rms_ratio_final 0.2 / 0.05 = 4."""
    truth = np.full(2, 0.5)
    metrics = metrics_for(truth, n_robots=1)
    sample_of(metrics, 0.0, np.arange(1), truth[None] + 0.3, np.ones((1, 2)), 0.1)
    sample_of(metrics, 1.0, np.arange(1), truth[None] - 0.2, np.ones((1, 2)), 0.05)
    summary = summary_of(metrics)
    assert summary["rms_final"] == pytest.approx(0.2)
    assert summary["rms_bound_final"] == 0.05
    assert summary["rms_ratio_final"] == pytest.approx(4.0)


# --- found and completion --------------------------------------------------------------------


FOUND_TRUTH = np.array([0.1, 0.9, 0.5, 0.2])  # threshold 0.2: only cell 0 is truly below it


def test_a_robot_finds_the_source_on_a_cell_whose_belief_and_truth_are_both_below_threshold():
    """Threshold 0.2, truth (0.1, 0.9, 0.5, 0.2). Robot 0 believes 0.15 on cell 0: both below,
    found. Robot 1 believes 0.05 on cell 1, whose truth is 0.9: not found. Robot 2 believes
    exactly 0.2 on cell 0 (not below) and 0.1 on cell 3, whose truth is exactly 0.2 (not below):
    not found. found_fraction 1/3."""
    metrics = metrics_for(FOUND_TRUTH)
    psi = np.array([
        [0.15, 0.5, 0.5, 0.5],
        [0.5, 0.05, 0.5, 0.5],
        [0.2, 0.5, 0.5, 0.1],
    ])
    assert sample_of(metrics, 0.0, np.arange(3), psi, np.ones((3, 4))).found_fraction == pytest.approx(1.0 / 3.0)


def test_found_is_sticky_counts_only_the_robots_passed_in_and_gives_the_completion_time():
    """Threshold 0.2, truth (0.1, 0.9, 0.5, 0.2).
    t=0: robot 0 believes 0.15 on cell 0: found; robots 1 and 2 not: 1/3.
    t=1: robot 0 forgot (0.6 everywhere) but stays found; robot 1 believes 0.19 on cell 0: found;
    robot 2 not: 2/3 (without stickiness 1/3).
    t=2: robot 2 has left; robots 0 and 1, both found, are all that count: 1 (over all three
    robots it would stay 2/3). completion_time_s = 2."""
    metrics = metrics_for(FOUND_TRUTH)
    high = np.full(4, 0.6)
    found_at_0 = np.array([0.15, 0.6, 0.6, 0.6])
    rows = {
        0.0: (np.arange(3), [found_at_0, high, high]),
        1.0: (np.arange(3), [high, [0.19, 0.6, 0.6, 0.6], high]),
        2.0: (np.array([0, 1]), [high, high]),
    }
    fractions = [sample_of(metrics, t, robots, np.array(psi), np.ones((robots.size, 4))).found_fraction
                 for t, (robots, psi) in rows.items()]
    assert fractions == pytest.approx([1.0 / 3.0, 2.0 / 3.0, 1.0])
    summary = summary_of(metrics, seeking=True)
    assert summary["completion_time_s"] == 2.0
    assert summary["found_fraction_final"] == 1.0
    assert summary_of(metrics, seeking=False)["completion_time_s"] is None  # exploration has no completion


def test_found_belongs_to_the_robot_id_not_the_row():
    """Four robots. t=0: robots 3 and 1 report, in that row order; row 0 (robot 3) believes 0.1
    on cell 0: robot 3 found, robot 1 not: 1/2. t=1: robots 0 and 1 report, both high: neither
    ever found it: 0 (row 0 at t=0 was robot 3, not robot 0). t=2: robot 3 alone, high now: still
    found, 1."""
    metrics = metrics_for(FOUND_TRUTH, n_robots=4)
    high = [0.6, 0.6, 0.6, 0.6]
    fractions = [
        sample_of(metrics, 0.0, np.array([3, 1]), np.array([[0.1, 0.6, 0.6, 0.6], high]), np.ones((2, 4))).found_fraction,
        sample_of(metrics, 1.0, np.array([0, 1]), np.array([high, high]), np.ones((2, 4))).found_fraction,
        sample_of(metrics, 2.0, np.array([3]), np.array([high]), np.ones((1, 4))).found_fraction,
    ]
    assert fractions == pytest.approx([0.5, 0.0, 1.0])


def test_completion_time_is_none_when_a_robot_never_finds_the_source():
    """Robot 0 found it at t=0, robot 1 never: found_fraction stays 1/2."""
    metrics = metrics_for(FOUND_TRUTH, n_robots=2)
    for t in (0.0, 1.0):
        sample_of(metrics, t, np.arange(2), np.array([[0.15, 0.6, 0.6, 0.6], [0.6, 0.6, 0.6, 0.6]]), np.ones((2, 4)))
    assert summary_of(metrics, seeking=True)["completion_time_s"] is None
    assert metrics.first_time("found_fraction", 0.5) == 0.0


# --- contacts and closest approach -----------------------------------------------------------


def test_contacts_are_pairs_closer_than_the_collision_distance_counted_once_per_contact():
    """Collision distance 2 m, robots 3, 7 and 10 (ids, not rows). Robot 3 at the origin,
    robot 10 far away. Robot 7 at 1.9 m: contact 1; stays at 1.9 m: still contact 1; moves to
    2.1 m: apart; back at 1.95 m: contact 2. Then robot 7 at (5, 0) and robot 10 at (5, 2):
    exactly 2 m, not closer: no contact. Closest approach 1.9 m."""
    metrics = metrics_for(np.full(4, 0.5), collision_distance_m=2.0, n_robots=11)
    robots = np.array([3, 7, 10])
    steps = [
        ([0.0, 0.0], [1.9, 0.0], [10.0, 0.0]),
        ([0.0, 0.0], [1.9, 0.0], [10.0, 0.0]),
        ([0.0, 0.0], [2.1, 0.0], [10.0, 0.0]),
        ([0.0, 0.0], [1.95, 0.0], [10.0, 0.0]),
        ([0.0, 0.0], [5.0, 0.0], [5.0, 2.0]),
    ]
    collisions = []
    for positions in steps:
        metrics.track(robots, np.array(positions))
        collisions.append(metrics.collisions)
    assert collisions == [1, 1, 1, 2, 2]
    assert metrics.min_separation_m == pytest.approx(1.9)


def test_a_pair_at_2_1_m_is_not_a_contact_and_sets_the_closest_approach():
    """Collision distance 2 m: robots 2.1 m apart never touch; the closest approach is 2.1 m."""
    metrics = metrics_for(np.full(4, 0.5), collision_distance_m=2.0, n_robots=2)
    metrics.track(np.array([0, 1]), np.array([[0.0, 0.0], [2.1, 0.0]]))
    metrics.track(np.array([0, 1]), np.array([[0.0, 0.0], [0.0, 3.0]]))
    assert metrics.collisions == 0
    assert metrics.min_separation_m == pytest.approx(2.1)


def test_a_contact_is_a_pair_of_robot_ids_not_of_rows():
    """Robots 3 and 7 touch (1 m apart, rows 0 and 1); next step robot 3 has left and robots 7
    and 10 touch, again rows 0 and 1: a new pair, so a second contact."""
    metrics = metrics_for(np.full(4, 0.5), collision_distance_m=2.0, n_robots=11)
    metrics.track(np.array([3, 7, 10]), np.array([[0.0, 0.0], [1.0, 0.0], [20.0, 0.0]]))
    metrics.track(np.array([7, 10]), np.array([[1.0, 0.0], [1.0, 1.5]]))
    assert metrics.collisions == 2
    assert metrics.min_separation_m == pytest.approx(1.0)


def test_fewer_than_two_robots_leave_contacts_and_closest_approach_untouched():
    metrics = metrics_for(np.full(4, 0.5), collision_distance_m=2.0, n_robots=4)
    metrics.track(np.array([2]), np.array([[0.0, 0.0]]))
    metrics.track(np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    assert metrics.collisions == 0 and metrics.min_separation_m == math.inf
    sample_of(metrics, 0.0, np.arange(1), np.full((1, 4), 0.5), np.ones((1, 4)))
    assert summary_of(metrics)["min_separation_m"] is None  # no pair ever: no closest approach


def contacts_in(trajectories: np.ndarray, distance_m: float) -> int:
    """Contacts in (steps, robots, 2) positions: for each pair, the steps where it comes closer
    than `distance_m` after not being so the step before."""
    gaps = np.linalg.norm(trajectories[:, :, None] - trajectories[:, None, :], axis=-1)
    close = gaps < distance_m
    upper = np.triu(np.ones(close.shape[1:], dtype=bool), 1)
    started = close[0] & upper
    later = close[1:] & ~close[:-1] & upper
    return int(started.sum() + later.sum())


def closest_approach(trajectories: np.ndarray) -> float:
    gaps = np.linalg.norm(trajectories[:, :, None] - trajectories[:, None, :], axis=-1)
    rows, columns = np.triu_indices(trajectories.shape[1], 1)
    return float(gaps[:, rows, columns].min())


@pytest.mark.parametrize("method", ["gbp", "hybrid_pso"])
def test_runs_count_contacts_at_twice_the_robot_radius(method):
    """Robot radius 1 m: a contact is two robots closer than 2 r_R = 2 m. Each run below has one
    pair coming between 1 m and 2 m of each other (and never closer): one contact at 2 m, none
    at 1 m, read from its trajectories. The GBP run weakens its collision factors so that the
    robots do come that close; the baseline's do on their own."""
    if method == "gbp":
        overrides = {"robots.count": 2, "world.size_m": 20.0, "run.duration_s": 3.0, "scenario.seed": 4,
                     "planning.sigma_collision": 10.0, "planning.safety_factor": 2.0}
        run = run_scenario
    else:
        overrides = {"robots.count": 6, "world.size_m": 60.0, "run.duration_s": 10.0, "scenario.seed": 3}
        run = run_hybrid_pso
    scenario = with_overrides(load_scenario("scenarios/demo.toml"), {
        "robots.formation": "random", "robots.radius_m": 1.0, "radio.comm_radius_m": 30.0, **overrides,
    })
    result = run(scenario)
    closest = closest_approach(result.trajectories)
    assert 1.0 < closest < 2.0, "the scenario no longer brings two robots between r_R and 2 r_R: retune it"
    assert contacts_in(result.trajectories, 2.0) == 1 and contacts_in(result.trajectories, 1.0) == 0
    assert result.summary["collisions"] == 1
    assert result.summary["min_separation_m"] == pytest.approx(closest)


# --- the central-fusion bound ----------------------------------------------------------------


@pytest.mark.parametrize("sigma, cell_0_precision, cell_0_mean, cell_1_precision, cell_1_mean", [
    # s = 0.5: s^-2 = 4. Cell 0, three values summing to 1.2: 2 + 3 * 4 = 14, (2 * 1 + 4 * 1.2) / 14 = 6.8 / 14.
    # Cell 1, one value 0.7: 2 + 4 = 6, (2 + 4 * 0.7) / 6 = 0.8.
    (0.5, 14.0, 6.8 / 14.0, 6.0, 0.8),
    # s = 0.1: s^-2 = 100. Cell 0: 2 + 300 = 302, (2 + 120) / 302. Cell 1: 102, (2 + 70) / 102.
    (0.1, 302.0, 122.0 / 302.0, 102.0, 72.0 / 102.0),
])
def test_central_fusion_combines_prior_and_every_measurement_exactly(
    sigma, cell_0_precision, cell_0_mean, cell_1_precision, cell_1_mean
):
    """Prior mean 1 and precision 2 on every cell. Cell 0 is measured three times (0.3 and 0.5
    in one call, each counting, then 0.4), cell 1 once (0.7), cells 2 and 3 never (they keep
    the prior: precision 2, mean 1). Truth (0.4, 0.8, 0.9, 1.0): RMS
    sqrt(((mean_0 - 0.4)^2 + (mean_1 - 0.8)^2 + 0.1^2 + 0) / 4)."""
    truth = np.array([0.4, 0.8, 0.9, 1.0])
    fusion = CentralFusion(truth, 1.0, 2.0, sigma)
    fusion.add(np.array([0, 0, 1]), np.array([0.3, 0.5, 0.7]))
    fusion.add(np.array([0]), np.array([0.4]))
    assert fusion.precision == pytest.approx([cell_0_precision, cell_1_precision, 2.0, 2.0])
    assert fusion.information / fusion.precision == pytest.approx([cell_0_mean, cell_1_mean, 1.0, 1.0])
    expected = math.sqrt(((cell_0_mean - 0.4) ** 2 + (cell_1_mean - 0.8) ** 2 + 0.1**2) / 4.0)
    assert fusion.rms() == pytest.approx(expected)


def test_central_fusion_without_prior_averages_the_values_and_counts_unmeasured_cells_at_one():
    """No prior (precision 0), s = 0.1. Cell 0 measured 0.3, 0.5, 0.4: mean 0.4, precision 300;
    cell 1 once, 0.7: mean 0.7, precision 100; cells 2 and 3 never: mean 1 (not 0, not NaN).
    Truth (0.4, 0.8, 0.9, 1.0): errors (0, -0.1, 0.1, 0), RMS sqrt(0.02 / 4) = sqrt(0.005)."""
    truth = np.array([0.4, 0.8, 0.9, 1.0])
    fusion = CentralFusion(truth, 1.0, 0.0, 0.1)
    assert fusion.rms() == pytest.approx(math.sqrt((0.6**2 + 0.2**2 + 0.1**2) / 4.0))  # nothing measured: all at 1
    fusion.add(np.array([0, 1, 0, 0]), np.array([0.3, 0.7, 0.5, 0.4]))
    assert fusion.precision == pytest.approx([300.0, 100.0, 0.0, 0.0])
    assert fusion.rms() == pytest.approx(math.sqrt(0.005))


def test_central_fusion_weighs_the_prior_mean_by_the_prior_precision():
    """Prior mean 0.5 and precision 4 on both cells, s = 0.5 (precision 4 a measurement). Cell 0
    measured once, 0.9: precision 8, mean (4 * 0.5 + 4 * 0.9) / 8 = 0.7; cell 1 never: the
    prior, mean 0.5. Truth (0.7, 0.3): errors (0, 0.2), RMS sqrt(0.04 / 2)."""
    fusion = CentralFusion(np.array([0.7, 0.3]), 0.5, 4.0, 0.5)
    fusion.add(np.array([0]), np.array([0.9]))
    assert fusion.information == pytest.approx([5.6, 2.0])
    assert fusion.rms() == pytest.approx(math.sqrt(0.02))


@pytest.mark.parametrize("kept", [0, 1])
def test_a_robot_that_leaves_one_contact_for_another_makes_a_new_contact(kept):
    """Robots 1, 2 and 3 on a line; a contact is a pair. Robot `kept + 1`'s neighbour changes
    while one of the two stays in contact: (1, 2) then (1, 3), or (1, 3) then (2, 3). Each is a
    new pair, so two contacts, though one robot of each stays the same."""
    metrics = Metrics(2.0, 4)
    robots = np.array([1, 2, 3])
    if kept == 0:
        steps = [[[0.0, 0.0], [1.0, 0.0], [10.0, 0.0]], [[0.0, 0.0], [10.0, 0.0], [1.0, 0.0]]]
    else:
        steps = [[[0.0, 0.0], [10.0, 0.0], [1.0, 0.0]], [[10.0, 0.0], [0.0, 0.0], [1.0, 0.0]]]
    for positions in steps:
        metrics.track(robots, np.array(positions))
    assert metrics.collisions == 2


def test_speeds_are_each_robots_distance_per_step_and_full_speed_is_at_least_nine_tenths_of_v_max():
    """Robot 0 alone for three steps at 5 m/s (0.5 m per 0.1 s), then robot 1 joins, and both
    go on: robot 0 at 2 m/s, robot 1 at 4.6 m/s. A robot's first position gives no speed; of
    the 8 robot steps, 3 + 2 are at 0.9 V_max or more."""
    metrics = Metrics(2.0, 2, 0.1, 5.0)
    assert metrics.mean_speed_mps is None and metrics.fast_fraction is None
    for x in (0.0, 0.5, 1.0, 1.5):
        metrics.track(np.array([0]), np.array([[x, 0.0]]))
    for step in range(3):
        metrics.track(np.array([0, 1]), np.array([[1.7 + 0.2 * step, 0.0], [0.0, 20.0 + 0.46 * step]]))
    assert metrics.mean_speed_mps == pytest.approx((3 * 5.0 + 3 * 2.0 + 2 * 4.6) / 8)
    assert metrics.fast_fraction == pytest.approx(5 / 8)


def test_the_figures_of_several_hosts_joined_are_those_of_all_their_robots():
    """Robots 0 to 4 split over two hosts as (3, 0) and (4, 1, 2): the joined figures are in id
    order, each robot's its own, and the cells any of them visited the union of both hosts';
    through the step report's fields, encoded and decoded, they are the same again."""
    from sim.run.records import figure_fields, step_figures
    from transport.codec import decode_record, encode_record

    rng = np.random.default_rng(4)
    truth = rng.random(11)
    psi, zeta = rng.random((5, 11)), (rng.random((5, 11)) > 0.7).astype(float)
    every = BeliefFigures.of(np.arange(5), psi, zeta, truth, 0.3)
    parts = [BeliefFigures.of(np.array(ids), psi[ids], zeta[ids], truth, 0.3) for ids in ([3, 0], [4, 1, 2])]
    carried = [step_figures({"robots": part.robots, **decode_record(encode_record(figure_fields(part)))}, 11) for part in parts]
    for joined in (BeliefFigures.joined(parts, 11), BeliefFigures.joined(carried, 11)):
        for name in ("robots", "visited_cells", "squared_error", "knows_source", "visited_by_any"):
            np.testing.assert_array_equal(getattr(joined, name), getattr(every, name))
    assert every.visited_by_any.any() and not every.visited_by_any.all()


@pytest.mark.parametrize("spread_m", [30.0, 3000.0])
def test_contacts_and_closest_approach_are_those_of_every_pair(spread_m):
    """Over a few steps of 40 robots (ids 5 to 44) moving at random, in a crowd (30 m square) and
    spread out (3 km, where no pair is within the mean spacing's search), the contacts and the
    closest approach are what comparing every pair gives."""
    rng = np.random.default_rng(7)
    robots = np.arange(5, 45)
    metrics = metrics_for(np.zeros(1), collision_distance_m=2.0, n_robots=45)
    touching, contacts, closest = set(), 0, np.inf
    positions = rng.uniform(0.0, spread_m, (40, 2))
    for _ in range(6):
        positions = positions + rng.normal(0.0, 1.0, positions.shape)
        metrics.track(robots, positions)
        a, b = np.triu_indices(40, 1)
        distance = np.hypot(*(positions[a] - positions[b]).T)
        closest = min(closest, float(distance.min()))
        now = set(zip(robots[a][distance < 2.0].tolist(), robots[b][distance < 2.0].tolist()))
        contacts += len(now - touching)
        touching = now
    assert metrics.collisions == contacts and metrics.min_separation_m == closest
    assert (contacts > 0) == (spread_m == 30.0)
