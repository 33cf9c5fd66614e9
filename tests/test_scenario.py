"""Scenario files and their loader: every shipped file loads, and every mistake is explained."""

from __future__ import annotations

import dataclasses
import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest

from sim.scenario import (
    GBPParams,
    GoalParams,
    InformationParams,
    PlanningParams,
    RadioParams,
    RobotsParams,
    RunParams,
    Scenario,
    ScenarioError,
    ScenarioInfo,
    WorldParams,
    load_scenario,
    parse_set_option,
    scenario_from_dict,
    with_overrides,
)
from sim.world.world import start_positions

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
# Sweep files under scenarios/experiments/ are checked by tests/test_experiment.py.
SCENARIO_FILES = sorted(p for p in SCENARIOS.rglob("*.toml") if "experiments" not in p.relative_to(SCENARIOS).parts)


def write(tmp_path: Path, text: str, name: str = "x.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


@pytest.mark.parametrize("path", SCENARIO_FILES, ids=lambda p: str(p.relative_to(SCENARIOS)))
def test_every_scenario_file_loads(path):
    scenario = load_scenario(path)
    assert scenario.scenario.name
    assert scenario.scenario.description
    assert scenario.source == str(path)
    json.dumps(scenario.to_dict())


def test_shipped_scenarios_are_the_papers_experiments():
    assert {"source_seeking.toml", "exploration.toml", "demo.toml"} <= {p.name for p in SCENARIO_FILES}
    seek = load_scenario(SCENARIOS / "source_seeking.toml")
    assert (seek.scenario.task, seek.world.size_m, seek.robots.count, seek.robots.formation) == (
        "source_seeking", 100.0, 10, "corner")
    assert (seek.radio.comm_radius_m, seek.information.sigma_psi, seek.goal.sigma_signal) == (40.0, 0.01, 0.5)
    assert (seek.run.duration_s, seek.scenario.seed) == (300.0, 1)
    explore = load_scenario(SCENARIOS / "exploration.toml")
    assert (explore.scenario.task, explore.world.size_m, explore.robots.count, explore.robots.formation) == (
        "exploration", 200.0, 20, "random")
    assert (explore.radio.comm_radius_m, explore.information.sigma_psi, explore.goal.sigma_signal) == (
        50.0, 0.1, 1000.0)
    assert (explore.run.duration_s, explore.scenario.seed) == (1000.0, 1)
    demo = load_scenario(SCENARIOS / "demo.toml")
    assert (demo.world.size_m, demo.robots.count, demo.robots.formation, demo.radio.comm_radius_m) == (
        100.0, 6, "random", 30.0)
    assert (demo.scenario.task, demo.run.duration_s) == ("exploration", 60.0)


def test_defaults():
    scenario = scenario_from_dict({})
    assert scenario == Scenario()
    assert scenario.source == "<dict>"
    assert scenario.scenario == ScenarioInfo(name="", description="", task="exploration", seed=0)
    assert scenario.world == WorldParams(200.0, 10.0, "perlin", 0, 3, 10.0, 10 / 255)
    assert scenario.robots == RobotsParams(20, "random", 1.0, 5.0)
    assert scenario.radio == RadioParams(50.0) and scenario.faults.alpha == 0.0
    assert scenario.run == RunParams(0.1, 1000.0, True, 1.0)
    assert (scenario.information, scenario.goal, scenario.planning, scenario.gbp) == (
        InformationParams(), GoalParams(), PlanningParams(), GBPParams())


def test_every_field_has_help_and_the_name_defaults_to_the_file_stem(tmp_path):
    scenario = Scenario()
    for section in scenario.to_dict():
        assert all(f.metadata["help"] for f in dataclasses.fields(getattr(scenario, section))), section
    assert load_scenario(write(tmp_path, "[faults]\nalpha = 0.5\n", "my_run.toml")).scenario.name == "my_run"
    assert load_scenario(write(tmp_path, '[scenario]\nname = "kept"\n')).scenario.name == "kept"


def test_int_is_accepted_for_a_float_and_stored_as_float(tmp_path):
    world = load_scenario(write(tmp_path, "[world]\nsize_m = 100\n")).world
    assert world.size_m == 100.0 and isinstance(world.size_m, float)


def test_to_dict_round_trips():
    scenario = load_scenario(SCENARIOS / "source_seeking.toml")
    data = scenario.to_dict()
    assert set(data) == {"scenario", "world", "robots", "radio", "run", "information", "goal", "planning", "gbp", "faults"}
    assert data["radio"] == {"comm_radius_m": 40.0}
    assert data["faults"]["alpha"] == 0.0
    assert scenario_from_dict(data) == scenario


def test_field_file_is_resolved_relative_to_the_scenario_file(tmp_path, monkeypatch):
    (tmp_path / "fields").mkdir()
    np.save(tmp_path / "fields" / "psi.npy", np.full((20, 20), 0.5))
    path = write(tmp_path, '[world]\nfield = "fields/psi.npy"\n')
    monkeypatch.chdir(Path(__file__).parent)
    assert load_scenario(path).world.field == str((tmp_path / "fields" / "psi.npy").resolve())


@pytest.mark.parametrize(
    "key, text, expected",
    [
        ("planning.sigma_dynamics", "0.2", 0.2),
        ("information.sigma_zeta", "1e-5", 1e-5),
        ("world.size_m", "150", 150.0),
        ("robots.count", "3", 3),
        ("world.octaves", "5", 5),
        ("run.stop_when_done", "false", False),
        ("run.stop_when_done", "0", False),
        ("run.stop_when_done", "no", False),
        ("run.stop_when_done", "True", True),
        ("run.stop_when_done", "1", True),
        ("run.stop_when_done", "yes", True),
        ("robots.formation", "corner", "corner"),
        ("scenario.description", "a run with spaces", "a run with spaces"),
    ],
)
def test_overrides_from_strings(key, text, expected):
    scenario = with_overrides(Scenario(), {key: text})
    section, name = key.split(".")
    value = getattr(getattr(scenario, section), name)
    assert value == expected and type(value) is type(expected)


def test_overrides_take_typed_values_and_keep_the_rest():
    base = load_scenario(SCENARIOS / "exploration.toml")
    scenario = with_overrides(base, {"radio.comm_radius_m": 100, "faults.alpha": 0.25, "run.stop_when_done": False})
    assert scenario.radio == RadioParams(100.0) and scenario.faults.alpha == 0.25 and scenario.run.stop_when_done is False
    assert scenario.source == base.source and scenario.scenario.name == "exploration"
    assert dataclasses.replace(scenario, radio=base.radio, faults=base.faults, run=base.run) == base


def test_parse_set_option():
    assert parse_set_option("planning.sigma_dynamics=0.2") == ("planning.sigma_dynamics", "0.2")
    assert parse_set_option("scenario.description=a=b") == ("scenario.description", "a=b")
    with pytest.raises(ScenarioError, match="section.key=value"):
        parse_set_option("planning.sigma_dynamics")


def test_the_message_form():
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict({"faults": {"alpha": 1.5}}, source="scenarios/x.toml")
    error = info.value
    assert str(error) == (
        "scenarios/x.toml: faults.alpha = 1.5 is not allowed: "
        "a number from 0 to 1 (the paper's communication-failure fraction)"
    )
    assert (error.source, error.key, error.value) == ("scenarios/x.toml", "faults.alpha", 1.5)
    assert error.allowed == "a number from 0 to 1 (the paper's communication-failure fraction)"
    assert isinstance(error, ValueError)
    copy = pickle.loads(pickle.dumps(error))
    assert (str(copy), copy.key, copy.allowed) == (str(error), error.key, error.allowed)


@pytest.mark.parametrize(
    "text, key, allowed_words",
    [
        ("[radoi]\ncomm_radius_m = 30\n", "radoi", ["did you mean [radio]", "[world]", "[planning]"]),
        ("seed = 3\n", "seed", ["seed = 3 is outside any table", "put it under [scenario]"]),
        ("world = 3\n", "world", ["world = 3 is not allowed: a table, written [world]"]),
        ("[faults]\nalfa = 0.5\n", "faults.alfa", ["did you mean faults.alpha", "alpha, drop"]),
        ("[radio]\nalpha = 0.5\n", "radio.alpha", ["it belongs under [faults] (faults.alpha)"]),
        ("[robots]\ncount = true\n", "robots.count", ["= true", "a whole number of at least 1"]),
        ("[robots]\ncount = 2.5\n", "robots.count", ["a whole number of at least 1"]),
        ("[faults]\nalpha = true\n", "faults.alpha", ["a number from 0 to 1"]),
        ('[world]\nsize_m = "100"\n', "world.size_m", ['= "100"', "a number greater than 0", "(D)"]),
        ("[run]\nstop_when_done = 1\n", "run.stop_when_done", ["true or false"]),
        ("[scenario]\nname = 3\n", "scenario.name", ["a string"]),
        ("[run]\ndt_s = 0\n", "run.dt_s", ["a number greater than 0", "dT"]),
        ("[scenario]\nseed = -1\n", "scenario.seed", ["a whole number from 0 to 18446744073709551615"]),
        ("[world]\nsize_m = 10\n[robots]\ncount = 20\n", "robots.count", ["at most 4 robots for random starts at least 4 m apart"]),
        ('[world]\nsize_m = 200\n[robots]\ncount = 2600\nformation = "corner"\n', "robots.count",
         ["at most 2500 robots for the corner formation", "world.size_m"]),
        ("[world]\nsize_m = 10\ncell_m = 1\n[robots]\ncount = 1\nradius_m = 5\n", "world.size_m", ["more than a robot's diameter"]),
        ("[run]\nduration_s = 0.05\n", "run.duration_s", ["at least one step, run.dt_s = 0.1 s"]),
        ("[faults]\nalpha = nan\n", "faults.alpha", ["a number from 0 to 1"]),
        ("[planning]\nsafety_factor = 1.5\n", "planning.safety_factor", ["a number of at least 2", "r_s"]),
        ('[robots]\nformation = "line"\n', "robots.formation", ['one of "corner", "random"']),
        ('[scenario]\ntask = "mapping"\n', "scenario.task", ['one of "exploration", "source_seeking"']),
        ("[world]\noctaves = 2\n", "world.octaves", ["one of 1, 3, 5"]),
        ("[world]\nsize_m = 105\n", "world.size_m", ["a whole multiple of world.cell_m = 10"]),
        ("[world]\ncell_m = 300\n", "world.size_m", ["a whole multiple of world.cell_m = 300"]),
        ('[world]\nfield = "missing.npy"\n', "world.field", ['"perlin" or an existing .npy or .png file']),
        ('[world]\nfield = "x.toml"\n', "world.field", ['"perlin" or an existing .npy or .png file']),
        ('[robots]\ninformation_periods_s = "0.5,0.25"\n', "robots.information_periods_s", ["whole numbers of run.dt_s = 0.1 s", '"0.5,2"']),
        ('[robots]\ninformation_periods_s = "1,0"\n', "robots.information_periods_s", ["positive whole numbers"]),
        ('[robots]\ninformation_periods_s = "fast"\n', "robots.information_periods_s", ["a comma-separated list"]),
        ('[robots]\nclock_offsets_s = "0,-0.1"\n', "robots.clock_offsets_s", ["none negative", '"0,0.03"']),
    ],
)
def test_errors_name_the_file_the_key_and_what_is_allowed(tmp_path, text, key, allowed_words):
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    assert info.value.key == key and key in message
    for words in allowed_words:
        assert words in message


def test_per_robot_periods_and_offsets_are_taken_in_turn_by_robot_ids():
    from sim.scenario import clock_offsets_s, information_periods_s

    base = load_scenario(SCENARIOS / "demo.toml")
    mixed = with_overrides(base, {"robots.count": 5, "robots.information_periods_s": "0.5, 2", "robots.clock_offsets_s": "0.1"})
    assert information_periods_s(mixed) == [0.5, 2.0, 0.5, 2.0, 0.5]
    assert clock_offsets_s(mixed) == [0.1] * 5
    plain = with_overrides(base, {"robots.count": 3})
    assert information_periods_s(plain) == [base.information.period_s] * 3 and clock_offsets_s(plain) == [0.0] * 3


def test_a_field_file_that_cannot_be_read_is_refused_naming_the_key(tmp_path):
    """Found when the scenario is read, before any process starts, not in each host."""
    (tmp_path / "broken.png").write_bytes(b"not a png")
    (tmp_path / "empty.npy").write_bytes(b"")
    for name, words in (("broken.png", "cannot read PNG"), ("empty.npy", "cannot read .npy")):
        with pytest.raises(ScenarioError) as info:
            load_scenario(write(tmp_path, f'[world]\nfield = "{name}"\n'))
        assert info.value.key == "world.field" and words in str(info.value)


def test_an_empty_scenario_file_is_refused(tmp_path):
    for text in ("", "# only a comment\n"):
        with pytest.raises(ScenarioError) as info:
            load_scenario(write(tmp_path, text))
        assert "holds no settings" in str(info.value)


def test_toml_syntax_error_gives_the_line(tmp_path):
    path = write(tmp_path, "[faults]\nalpha = = 1\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value).startswith(f"{path}: line 2 is not valid TOML")
    assert "alpha = = 1" in str(info.value)


def test_missing_file_suggests_the_closest(tmp_path):
    write(tmp_path, "", "exploration.toml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path / "exploraton.toml")
    assert str(info.value) == (
        f"{tmp_path / 'exploraton.toml'}: no such scenario file; did you mean {tmp_path / 'exploration.toml'}?"
    )
    assert info.value.allowed == "an existing scenario file"


@pytest.mark.parametrize(
    "overrides, key, allowed_words",
    [
        ({"faults.alpha": "1.5"}, "faults.alpha", ["= 1.5", "a number from 0 to 1"]),
        ({"planning.sigma_dynamics": "abc"}, "planning.sigma_dynamics", ['= "abc"', "a number greater than 0"]),
        ({"robots.count": "3.5"}, "robots.count", ["a whole number of at least 1"]),
        ({"run.stop_when_done": "maybe"}, "run.stop_when_done", ["true or false"]),
        ({"robots.count": True}, "robots.count", ["a whole number"]),
        ({"faults.alfa": "0.1"}, "faults.alfa", ["did you mean faults.alpha"]),
        ({"radoi.comm_radius_m": "0.1"}, "radoi", ["did you mean [radio]"]),
        ({"alpha": "0.1"}, "alpha", ["section.key"]),
        ({"world.size_m": "105"}, "world.size_m", ["a whole multiple of world.cell_m"]),
        ({"scenario.seed": str(2**64)}, "scenario.seed", ["a whole number from 0 to 18446744073709551615"]),
        ({"robots.count": "100000"}, "robots.count", ["at most 331 robots for random starts"]),
    ],
)
def test_bad_overrides_are_scenario_errors(overrides, key, allowed_words):
    base = load_scenario(SCENARIOS / "demo.toml")
    with pytest.raises(ScenarioError) as info:
        with_overrides(base, overrides)
    assert str(info.value).startswith(f"{base.source}: ")
    assert info.value.key == key
    for words in allowed_words:
        assert words in str(info.value)


@pytest.mark.parametrize("formation", ["random", "corner"])
def test_the_densest_swarm_allowed_starts_inside_its_world_and_apart(formation):
    """As many robots as the check lets start in the 100 m demo world are placed, every one
    inside the world and every pair at least 4 r_R apart; one more is refused."""
    base = with_overrides(load_scenario(SCENARIOS / "demo.toml"), {"robots.formation": formation})
    with pytest.raises(ScenarioError) as info:
        with_overrides(base, {"robots.count": 100000})
    most = int(re.search(r"at most (\d+) robots", str(info.value)).group(1))
    with pytest.raises(ScenarioError):
        with_overrides(base, {"robots.count": most + 1})
    scenario = with_overrides(base, {"robots.count": most})
    positions = start_positions(scenario)
    radius = scenario.robots.radius_m
    assert positions.shape == (most, 2)
    assert (positions >= radius).all() and (positions <= scenario.world.size_m - radius).all()
    gaps = np.linalg.norm(positions[:, None] - positions[None], axis=2) + np.eye(most) * 1e9
    assert gaps.min() >= 4.0 * radius - 1e-9


def test_the_python_api_loads_a_shipped_scenario_by_its_name_as_the_cli_does(tmp_path, monkeypatch):
    """load_scenario("exploration") reads the shipped file, as `gbpswarm run exploration` does;
    a file is read by its path, suffix and all, even beside a shipped scenario's name."""
    monkeypatch.chdir(tmp_path)
    shipped = load_scenario("exploration")
    assert shipped.robots.count == 20 and Path(shipped.source).name == "exploration.toml"
    (tmp_path / "exploration.toml").write_text('[robots]\ncount = 3\n')
    assert load_scenario("exploration.toml").robots.count == 3
    assert load_scenario("exploration").robots.count == 20
