"""`gbpswarm bench`: tiny real runs through the Python API and the CLI, and the figures the
runner now reports for it (time per layer, peak memory)."""

from __future__ import annotations

import json
import math
import resource
import subprocess
import sys

import pytest

from sim.studies.bench import bench_scaling, fixed_density_size, scaling_configs, scaling_table
from sim.cli import main
from sim.run.launch import run_distributed
from sim.run.summary import WALL_CLOCK_KEYS, comparable
from sim.run.runner import run_scenario
from sim.scenario import load_scenario

EXPLORATION = "scenarios/exploration.toml"
HEADERS = ("robots", "size m", "cells", "transport", "procs", "sim speed", "step p50 ms", "step p99 ms", "info s/s",
           "goal s/s", "plan s/s", "transp s/s", "msgs/robot/s", "bytes/robot/s", "RSS MiB")
FIGURES = ("sim_speed", "step_p50_ms", "step_p99_ms", "information_s_per_s", "goal_s_per_s", "planning_s_per_s",
           "transport_s_per_s", "messages_per_robot_s", "bytes_per_robot_s", "peak_rss_mib", "wall_time_s")
LAYERS = {"information", "goal", "planning", "transport"}


def own_peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def assert_rows_are_right(rows: list[dict]) -> None:
    """2 and 4 robots at exploration.toml's density: D = 200 m * sqrt(N / 20) in whole 10 m cells."""
    assert [(r["robots"], r["size_m"], r["cells"]) for r in rows] == [(2, 60.0, 36), (4, 90.0, 81)]
    for row in rows:
        assert (row["transport"], row["processes"], row["duration_s"]) == ("memory", 1, 1.0)
        for name in FIGURES:
            assert math.isfinite(row[name]) and row[name] > 0, name


def test_fixed_density_grows_the_world_as_the_square_root_of_the_robots():
    scenario = load_scenario(EXPLORATION)
    assert [fixed_density_size(scenario, n) for n in (10, 20, 50, 100)] == [140.0, 200.0, 320.0, 450.0]


def test_robots_sizes_and_processes_make_the_configurations():
    scenario = load_scenario(EXPLORATION)
    default = scaling_configs(scenario, None, None, ["memory"], [1], 1.0)
    assert [(c.robots, c.size_m) for c in default] == [(10, 140.0), (20, 200.0), (50, 320.0), (100, 450.0)]
    sizes = scaling_configs(scenario, None, [100.0, 300.0], ["memory"], [1], 1.0)
    assert [(c.robots, c.size_m) for c in sizes] == [(20, 100.0), (20, 300.0)]
    both = scaling_configs(scenario, [2, 8], [100.0, 300.0], ["memory"], [1], 1.0)
    assert {(c.robots, c.size_m) for c in both} == {(2, 100.0), (2, 300.0), (8, 100.0), (8, 300.0)}
    loads = [c.robots * c.size_m**2 for c in both]
    assert loads == sorted(loads)
    zenoh = scaling_configs(scenario, [2, 4], None, ["memory", "zenoh"], [1, 4], 1.0)
    assert [(c.robots, c.transport, c.processes) for c in zenoh] == [
        (2, "memory", 1), (2, "zenoh", 1), (4, "memory", 1), (4, "zenoh", 1), (4, "zenoh", 4),
    ]
    assert all(c.scenario.world.size_m == c.size_m and c.scenario.run.duration_s == 1.0 for c in zenoh)


def test_bench_through_the_api():
    configs = scaling_configs(load_scenario(EXPLORATION), [2, 4], None, ["memory"], [1], 1.0)
    rows = bench_scaling(configs)
    assert_rows_are_right([vars(row) for row in rows])
    table = scaling_table(rows)
    assert all(header in table.splitlines()[0] for header in HEADERS)


def test_bench_through_the_cli(tmp_path):
    out = tmp_path / "bench.json"
    process = subprocess.run([sys.executable, "-m", "sim.cli", "bench", "--robots", "2,4", "--duration", "1", "--json", str(out)],
                             capture_output=True, text=True)
    assert process.returncode == 0, process.stderr
    header = process.stdout.splitlines()[0]
    assert all(name in header for name in HEADERS)
    assert process.stderr.count(" robots, ") == 2
    assert_rows_are_right(json.loads(out.read_text()))


@pytest.mark.parametrize("flags", [["--robots", "0"], ["--size", "-5"], ["--transport", "tcp"], ["--duration", "0"]])
def test_bad_bench_flags_exit_2(flags):
    with pytest.raises(SystemExit) as stopped:
        main(["bench", *flags])
    assert stopped.value.code == 2


def test_bench_flags_that_do_not_fit_exit_2(capsys):
    assert main(["bench", "--size", "55", "--duration", "1"]) == 2  # not whole 10 m cells
    assert main(["bench", "--processes", "2"]) == 2  # processes without zenoh
    assert main(["bench", "--transport", "zenoh", "--processes", "8", "--robots", "2"]) == 2
    assert main(["bench", "transport", "--robots", "2,4"]) == 2
    assert "--processes" in capsys.readouterr().err


def test_summary_has_the_time_by_layer_and_one_process_of_memory(tiny_scenario):
    result = run_scenario(tiny_scenario(**{"run.duration_s": 1.0}), hosts=2)
    summary = result.summary
    assert set(summary["time_by_layer_s"]) == LAYERS and all(s > 0 for s in summary["time_by_layer_s"].values())
    assert 0 < summary["peak_rss_mib"] <= own_peak_mib()  # two hosts in this one process count once
    assert list(summary["peak_rss_mib_by_process"]) == ["launcher"]
    assert {"time_by_layer_s", "peak_rss_mib", "peak_rss_mib_by_process"} <= set(WALL_CLOCK_KEYS)
    assert not {"time_by_layer_s", "peak_rss_mib"} & set(comparable(summary))


def test_zenoh_summary_adds_every_host_process(tiny_scenario):
    summary = run_distributed(tiny_scenario(**{"robots.count": 2, "run.duration_s": 1.0}), 2).summary
    assert set(summary["time_by_layer_s"]) == LAYERS
    # The launcher (this process) plus two spawned hosts, each with its own Python and numpy.
    assert summary["peak_rss_mib"] > own_peak_mib() + 2 * 20.0
    by_process = summary["peak_rss_mib_by_process"]
    assert list(by_process) == ["launcher", "host 0", "host 1"] and all(mib > 20.0 for mib in by_process.values())
    assert summary["peak_rss_mib"] == pytest.approx(sum(by_process.values()))


def test_the_scaling_scenario_is_exploration_with_100_robots_in_500_m():
    scale, explore = load_scenario("scenarios/scale_100.toml"), load_scenario(EXPLORATION)
    assert (scale.robots.count, scale.world.size_m, scale.world.cell_m, scale.radio.comm_radius_m) == (100, 500.0, 10.0, 50.0)
    assert (scale.scenario.task, scale.robots.formation) == ("exploration", "random")
    assert scale.information == explore.information and scale.goal == explore.goal and scale.planning == explore.planning


def test_the_thousand_robot_scenario_is_exploration_at_its_density():
    """scale_1000.toml: 1000 robots at exploration.toml's density (20 robots in 200 m: D = 200
    sqrt(50) = 1414 m, whole 10 m cells: 1410 m), r_C 50 m, its layers' settings."""
    scale, explore = load_scenario("scenarios/scale_1000.toml"), load_scenario(EXPLORATION)
    assert (scale.robots.count, scale.world.size_m, scale.radio.comm_radius_m) == (1000, 1410.0, 50.0)
    assert scale.world.size_m == fixed_density_size(explore, 1000)
    assert (scale.scenario.task, scale.robots.formation) == ("exploration", "random")
    assert scale.information == explore.information and scale.goal == explore.goal and scale.planning == explore.planning
