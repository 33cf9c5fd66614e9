"""The gbpswarm command as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys

from sim.cli import main
from swarm.layers.goal import GoalLayers


def test_run_writes_results_and_prints_a_summary(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["run", "scenarios/demo.toml", "--duration", "2", "--robots", "3", "--comm-radius", "25",
                 "--formation", "corner", "--seed", "5", "--set", "planning.sigma_dynamics=0.2", "--out", str(out), "--quiet"])
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["n_robots"], summary["formation"], summary["comm_radius_m"], summary["seed"]) == (3, "corner", 25.0, 5)
    assert summary["scenario"]["planning"]["sigma_dynamics"] == 0.2
    printed = capsys.readouterr().out
    assert "coverage final" in printed and "sim speed" in printed


def test_an_existing_result_is_kept_without_force(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "scenarios/demo.toml", "--duration", "1", "--robots", "2", "--out", str(out), "--quiet"]) == 0
    before = (out / "summary.json").read_text()
    assert main(["run", "scenarios/demo.toml", "--duration", "1", "--robots", "2", "--out", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == before


def test_an_out_that_cannot_hold_results_is_refused_before_the_run(tmp_path, capsys):
    """A file named as --out, or a directory under a file, exits 2 at once, not after the run."""
    taken = tmp_path / "taken"
    taken.write_text("mine")
    for out in (taken, taken / "run"):
        assert main(["run", "scenarios/demo.toml", "--duration", "300", "--out", str(out), "--quiet"]) == 2
        assert str(out) in capsys.readouterr().err
    assert taken.read_text() == "mine"


def test_an_endpoint_zenoh_cannot_read_exits_2_before_anything_runs():
    for argv in (["run", "scenarios/demo.toml", "--listen", "notanendpoint"], ["join", "--connect", "127.0.0.1:7447", "--robots", "0-1"]):
        process = subprocess.run([sys.executable, "-m", "sim.cli", *argv], capture_output=True, text=True)
        assert process.returncode == 2 and "is not a Zenoh endpoint" in process.stderr and "Traceback" not in process.stderr


def test_bad_values_exit_2_naming_file_key_and_allowed(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[radio]\ncomm_radius_m = -3\n")
    process = subprocess.run([sys.executable, "-m", "sim.cli", "run", str(bad)], capture_output=True, text=True)
    assert process.returncode == 2
    assert "bad.toml" in process.stderr and "radio.comm_radius_m" in process.stderr and "0" in process.stderr
    process = subprocess.run([sys.executable, "-m", "sim.cli", "run", "scenarios/demo.toml", "--alpha", "1.5"],
                             capture_output=True, text=True)
    assert process.returncode == 2 and "faults.alpha" in process.stderr
    process = subprocess.run([sys.executable, "-m", "sim.cli", "run", "scenarios/demo.toml", "--transport", "memory",
                              "--fault", "latency.ms=30"], capture_output=True, text=True)
    assert process.returncode == 2 and "faults.latency_ms" in process.stderr and "faults.latency_steps" in process.stderr


def test_help_explains_the_flags():
    process = subprocess.run([sys.executable, "-m", "sim.cli", "run", "--help"], capture_output=True, text=True)
    assert process.returncode == 0
    for flag in ("--robots", "--comm-radius", "--formation", "--alpha", "--duration", "--seed", "--set", "--out"):
        assert flag in process.stdout


def test_bench_transport_prints_a_table(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "transport", "--scenario", "scenarios/demo.toml", "--robots", "2", "--processes", "1",
                 "--duration", "1", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "memory" in table and "zenoh" in table and "step p99 ms" in table
    figures = json.loads(out.read_text())
    assert [(f["transport"], f["processes"]) for f in figures] == [("memory", 1), ("zenoh", 1)]
    assert all(f["messages_per_s"] > 0 and f["step_p50_ms"] > 0 for f in figures)


def test_an_error_in_the_robots_code_in_memory_keeps_the_results_so_far_and_exits_3(tmp_path, capsys, monkeypatch):
    """A bug in robot code (here the Goal layer's retargeting raising from 1.5 s on) is shown
    with its traceback; the run stops at the last step its robots reported and writes what it
    recorded, marked incomplete, naming the robots lost, as when a host process dies."""
    retarget = GoalLayers.retarget
    calls = []

    def buggy_retarget(layers, *args):
        calls.append(1)
        if len(calls) > 15:  # the robots retarget together every 0.1 s
            raise ZeroDivisionError("a bug in robot code")
        return retarget(layers, *args)

    monkeypatch.setattr(GoalLayers, "retarget", buggy_retarget)
    out = tmp_path / "run"
    code = main(["run", "scenarios/demo.toml", "--transport", "memory", "--duration", "4", "--robots", "3", "--out", str(out), "--quiet"])
    assert code == 3
    error = capsys.readouterr().err
    assert "ZeroDivisionError: a bug in robot code" in error and "robots 0-2 stopped: their code raised the error above" in error
    summary = json.loads((out / "summary.json").read_text())
    assert summary["robots_lost"] == [0, 1, 2] and not summary["complete"]
    assert 1.0 <= summary["duration_s"] < 2.0
    trajectories = (out / "trajectories.csv").read_text().splitlines()
    assert len(trajectories) == 1 + 3 * (round(summary["duration_s"] / 0.1) + 1)
