"""Faulty robots injected by `[faults]`: biased and stuck psi sensors, and robots that lie in
their Information messages; refused when they name robots the swarm does not have."""

from __future__ import annotations

import numpy as np
import pytest

from sim.cli import main
from sim.scenario import ScenarioError, with_overrides
from sim.world.world import World
from swarm.layers.information import PSI, ZETA

from test_swarm import Swarm


def test_a_biased_sensor_reads_the_honest_readings_plus_the_bias(tiny_scenario):
    honest = World(tiny_scenario())
    biased = World(tiny_scenario(**{"faults.biased_robots": "1-2", "faults.bias": 0.3}))
    for robot in range(4):
        cells, readings = biased.sense(robot, 7)
        same_cells, honest_readings = honest.sense(robot, 7)
        assert cells.size and np.array_equal(cells, same_cells)
        np.testing.assert_array_equal(readings, honest_readings + (0.3 if robot in (1, 2) else 0.0))


def test_a_stuck_sensor_reads_the_true_psi_of_its_start_cell_everywhere_at_every_step(tiny_scenario):
    world = World(tiny_scenario(**{"faults.stuck_robots": "2"}))
    start = np.argmin(((world.centres - world.positions[2]) ** 2).sum(axis=1))
    first_cells, first = world.sense(2, 0)
    world.positions[2] = world.centres[(start + 7) % world.truth.size]
    later_cells, later = world.sense(2, 40)
    assert first_cells.size and later_cells.size and not np.array_equal(first_cells, later_cells)
    assert set(first.tolist()) == set(later.tolist()) == {world.truth[start]}
    honest_cells, honest = world.sense(1, 0)
    assert len(set(honest.tolist())) == honest.size, "the others still read the field with noise"


def test_a_lying_robot_claims_its_lie_at_a_readings_precision_in_every_cell_it_shares(tiny_scenario, monkeypatch):
    scenario = tiny_scenario(**{"robots.count": 2, "faults.lying_robots": "1", "faults.lie_psi": 0.0})
    swarm = Swarm(scenario)
    swarm.teleport(0, [20.0, 20.0])
    swarm.teleport(1, [30.0, 20.0])
    kept = []

    def keeping(mailroom_publish):
        def publish(keys, messages):
            kept.extend(m for m in messages if m.layer == "information" and m.eta.shape[0])
            return mailroom_publish(keys, messages)
        return publish

    monkeypatch.setattr(swarm.mailroom, "publish", keeping(swarm.mailroom.publish))
    swarm.run_steps(12)
    precision = scenario.information.sigma_psi**-2.0
    lies = [m for m in kept if m.sender == 1]
    honest = [m for m in kept if m.sender == 0]
    assert lies and honest
    for m in lies:
        assert np.all(m.eta[:, PSI] == 0.0) and np.all(m.lam[:, PSI] == precision)
    assert any(np.any(m.eta[:, PSI] != 0.0) for m in honest)
    assert any(np.any(m.lam[:, ZETA] != precision) for m in lies), "only psi is a lie"
    a = swarm.robots[0]
    shared = np.unique(np.concatenate([m.variables for m in lies]))
    assert a.psi[shared].mean() < swarm.world.truth[shared].mean() - 0.05, "the lie pulls the honest robot's map"


@pytest.mark.parametrize("key", ["faults.biased_robots", "faults.stuck_robots", "faults.lying_robots"])
def test_faulty_robots_beyond_the_swarm_are_refused_naming_the_key(tiny_scenario, key):
    with pytest.raises(ScenarioError, match=key.replace(".", r"\.") + ".*robot ids from 0 to 3"):
        with_overrides(tiny_scenario(), {key: "2-4"})


def test_the_cli_takes_faulty_robots_as_faults(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "demo", "--transport", "memory", "--duration", "2", "--robots", "3", "--fault", "lying.robots=0",
                 "--fault", "lie.psi=1", "--fault", "biased.robots=1-2", "--fault", "bias=-0.2", "--out", str(out), "--quiet"])
    assert code == 0
    assert main(["run", "demo", "--transport", "memory", "--duration", "2", "--fault", "bias=2", "--out", str(tmp_path / "bad")]) == 2
    assert "faults.bias" in capsys.readouterr().err
