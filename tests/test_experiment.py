"""Sweeps end to end: every shipped sweep file is valid, a two-run sweep runs in workers, is
repeatable and skips what is done."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import threading
from pathlib import Path

import pytest

from sim.studies.experiment import experiment_names, load_sweep, run_seed, run_sweep
from sim.provenance import code_version, describe
from sim.studies.report import write_report
from sim.run.recorder import HostLost, RunInterrupted
from sim.scenario import ScenarioError
from swarm.layers.goal import GoalLayers

DEMO = Path("scenarios/demo.toml").resolve()


def test_every_shipped_sweep_loads_and_names_distinct_runs():
    assert {"source-seeking", "exploration", "comms-radius", "comms-failure"} <= set(experiment_names())
    for name in experiment_names():
        runs = load_sweep(name).runs()
        assert len({r.run_id for r in runs}) == len(runs)
    source = load_sweep("source-seeking", seeds=5).runs()
    assert len(source) == 2 * 3 * 4 * 5 * 5  # methods, N_R, r_C, fields, seeds


def test_run_seeds_depend_on_sweep_seed_field_and_parameters():
    base = run_seed(0, 0, 0, "gbp", {"radio.comm_radius_m": 20.0})
    assert base == run_seed(0, 0, 0, "gbp", {"radio.comm_radius_m": 20.0})
    assert len({base, run_seed(1, 0, 0, "gbp", {"radio.comm_radius_m": 20.0}), run_seed(0, 1, 0, "gbp", {"radio.comm_radius_m": 20.0}),
                run_seed(0, 0, 1, "gbp", {"radio.comm_radius_m": 20.0}), run_seed(0, 0, 0, "gbp", {"radio.comm_radius_m": 50.0})}) == 5


def _tiny_sweep(tmp_path) -> Path:
    path = tmp_path / "tiny.toml"
    path.write_text(
        f'[experiment]\nscenario = "{DEMO}"\nseeds = 1\nfields = [0]\nmethods = ["gbp", "hybrid-pso"]\n'
        '[set]\n"robots.count" = 3\n"run.duration_s" = 2.0\n"world.size_m" = 60.0\n'
    )
    return path


def test_a_two_run_sweep_runs_in_workers_repeats_and_skips_what_is_done(tmp_path):
    sweep = load_sweep(str(_tiny_sweep(tmp_path)))
    first = run_sweep(sweep, tmp_path / "a", jobs=2)
    rows = list(csv.DictReader(first.open()))
    assert sorted(r["method"] for r in rows) == ["gbp", "hybrid-pso"]
    assert all(float(r["duration_s"]) == 2.0 and r["coverage_final"] for r in rows)
    gbp = next(r for r in rows if r["method"] == "gbp")
    assert float(gbp["rms_ratio_final"]) >= 1.0
    for row in rows:
        run = tmp_path / "a" / "runs" / row["run_id"]
        assert (run / "summary.json").exists() and (run / "timeseries.csv").exists() and (run / "field.npy").exists()
    summary = tmp_path / "a" / "runs" / rows[0]["run_id"] / "summary.json"
    stamp = summary.stat().st_mtime_ns
    again = run_sweep(sweep, tmp_path / "a", jobs=1)
    assert summary.stat().st_mtime_ns == stamp
    assert again.read_text() == first.read_text()
    other = run_sweep(sweep, tmp_path / "b", jobs=1)
    assert other.read_text() == first.read_text()
    assert sorted(r["run_id"] for r in rows) == ["gbp-f0-s0", "hybrid-pso-f0-s0"]


def test_a_sweep_with_the_baseline_refuses_a_fault_it_does_not_model_before_any_run(tmp_path):
    with pytest.raises(ScenarioError, match=r"faults\.drop = 0\.5 does not apply to the Hybrid PSO baseline"):
        load_sweep(str(_tiny_sweep(tmp_path)), overrides={"faults.drop": 0.5})


def test_a_sweep_refuses_to_resume_over_runs_made_with_other_settings(tmp_path):
    """Resumed with another --set or --fault, the finished runs would stand in results.csv
    beside runs of the new settings, under the same names: refused, naming what changed."""
    sweep = load_sweep(str(_tiny_sweep(tmp_path)))
    run_sweep(sweep, tmp_path / "out", jobs=1)
    changed = load_sweep(str(_tiny_sweep(tmp_path)), overrides={"faults.alpha": 0.5})
    with pytest.raises(ScenarioError, match=r"faults\.alpha = 0\.0 there, 0\.5 now.*another --out"):
        run_sweep(changed, tmp_path / "out", jobs=1)
    assert run_sweep(changed, tmp_path / "elsewhere", jobs=1).exists()


def test_a_sweep_refuses_to_resume_over_runs_of_other_code_and_its_report_names_the_code(tmp_path):
    """Every run records the code that made it; a finished run of another commit is refused on
    resume unless mixing is asked for, and the report counts the runs of each code."""
    sweep = load_sweep(str(_tiny_sweep(tmp_path)))
    run_sweep(sweep, tmp_path / "out", jobs=1)
    summary_path = tmp_path / "out" / "runs" / "gbp-f0-s0" / "summary.json"
    summary = json.loads(summary_path.read_text())
    assert summary["code"] == code_version() and summary["code"]["version"]
    summary["code"] = {"version": "0.0.1", "commit": "0" * 40, "uncommitted": None}
    summary_path.write_text(json.dumps(summary))
    with pytest.raises(ScenarioError, match=r"other code \(gbpswarm 0\.0\.1 at commit 0000000000; this is .*--allow-mixed-code"):
        run_sweep(sweep, tmp_path / "out", jobs=1)
    run_sweep(sweep, tmp_path / "out", jobs=1, allow_mixed_code=True)
    report = write_report(tmp_path / "out")[0].read_text()
    assert f"1 runs by gbpswarm 0.0.1 at commit 0000000000; 1 runs by {describe(code_version())}." in report


@pytest.mark.parametrize("jobs", [1, 2])
def test_a_sweep_reports_how_far_its_runs_have_got(tmp_path, jobs):
    """For the progress bar: every run reports its simulated seconds as it goes, from the
    workers too, up to its duration."""
    sweep = load_sweep(str(_tiny_sweep(tmp_path)))
    reports: dict[str, list[float]] = {}
    run_sweep(sweep, tmp_path / "out", jobs=jobs, advanced=lambda run_id, seconds: reports.setdefault(run_id, []).append(seconds))
    assert set(reports) == {spec.run_id for spec in sweep.runs()}
    for seconds in reports.values():
        assert len(seconds) >= 2 and seconds == sorted(seconds) and seconds[-1] == 2.0


def test_an_interrupted_run_stops_the_sweep_and_is_redone_when_it_starts_again(tmp_path):
    """SIGINT during a sweep's first run keeps its results marked incomplete and stops the
    sweep there; started again, the sweep redoes that run instead of counting it as done."""
    path = tmp_path / "slow.toml"
    path.write_text(
        f'[experiment]\nscenario = "{DEMO}"\nseeds = 2\nfields = [0]\nmethods = ["gbp"]\n'
        '[set]\n"robots.count" = 3\n"run.duration_s" = 300.0\n"world.size_m" = 60.0\n'
    )
    sweep = load_sweep(str(path))
    first, second = (tmp_path / "out" / "runs" / spec.run_id for spec in sweep.runs())
    timer = threading.Timer(2.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()
    try:
        with pytest.raises(RunInterrupted):
            run_sweep(sweep, tmp_path / "out", jobs=1)
    finally:
        timer.cancel()
    summary = json.loads((first / "summary.json").read_text())
    assert summary["complete"] is False and 0 < summary["duration_s"] < 300.0
    assert not second.exists(), "the sweep went on to the next run after the interrupt"
    short = load_sweep(str(path), overrides={"run.duration_s": 1.0})
    run_sweep(short, tmp_path / "out", jobs=1)
    assert json.loads((first / "summary.json").read_text())["complete"] is True


def test_an_error_in_the_robots_code_stops_the_sweep_naming_the_run(tmp_path, monkeypatch):
    """A run whose robots' code raises keeps its results so far, marked incomplete, and stops
    the sweep with an error naming it; once the code is mended the sweep redoes it."""
    retarget = GoalLayers.retarget

    def buggy_retarget(layers, *args):
        raise ZeroDivisionError("a bug in robot code")

    sweep = load_sweep(str(_tiny_sweep(tmp_path)))
    first = sorted(spec.run_id for spec in sweep.runs())[0]
    monkeypatch.setattr(GoalLayers, "retarget", buggy_retarget)
    with pytest.raises(HostLost, match=f"{first}: robots .* were lost"):
        run_sweep(sweep, tmp_path / "out", jobs=1)
    assert json.loads((tmp_path / "out" / "runs" / first / "summary.json").read_text())["complete"] is False
    monkeypatch.setattr(GoalLayers, "retarget", retarget)
    run_sweep(sweep, tmp_path / "out", jobs=1)
    assert json.loads((tmp_path / "out" / "runs" / first / "summary.json").read_text())["complete"] is True


def test_a_bad_sweep_is_refused_before_anything_runs(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(f'[experiment]\nscenario = "{DEMO}"\n[grid]\n"faults.alpha" = [0.5, 3.0]\n')
    with pytest.raises(ScenarioError, match="faults.alpha"):
        load_sweep(str(path))


def test_sigterm_stops_a_sweep_and_its_workers_keeping_the_runs_so_far(tmp_path):
    """`kill` of a sweep with two workers must not leave the workers running as orphans: the
    sweep exits, its workers with it, each run's results so far kept and marked incomplete."""
    import subprocess
    import sys
    import time
    import uuid

    from test_distributed import _processes_tagged

    path = tmp_path / "slow.toml"
    path.write_text(
        f'[experiment]\nscenario = "{DEMO}"\nseeds = 2\nfields = [0]\nmethods = ["gbp"]\n'
        '[set]\n"robots.count" = 3\n"run.duration_s" = 300.0\n"world.size_m" = 60.0\n'
    )
    tag = uuid.uuid4().hex
    env = {**os.environ, "GBPSWARM_TEST_TAG": tag}
    out = tmp_path / "out"
    command = [sys.executable, "-m", "sim.cli", "experiment", str(path), "--jobs", "2", "--out", str(out)]
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seen = bytearray()
    reader = threading.Thread(target=lambda: [seen.extend(chunk) for chunk in iter(lambda: process.stderr.read1(4096), b"")])
    reader.start()
    try:
        deadline = time.monotonic() + 90
        # The progress bar counts simulated seconds over both runs, so 6 of them can be one
        # run's alone while the other worker still loads its kernels: 3 s later both are under
        # way, far from their 300 s.
        while time.monotonic() < deadline and not any(int(n) >= 6 for n in re.findall(rb"\| *(\d+)/600 sim s", bytes(seen))):
            time.sleep(0.1)
        time.sleep(3.0)
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=20)
        deadline = time.monotonic() + 5
        while _processes_tagged(tag) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _processes_tagged(tag) == [], "sweep workers outlived the sweep"
    finally:
        if process.poll() is None:
            process.kill()
        for pid in _processes_tagged(tag):
            os.kill(pid, signal.SIGKILL)
    reader.join(10)
    assert process.returncode == 130, seen.decode(errors="replace")[-500:]
    summaries = [json.loads(p.read_text()) for p in (out / "runs").glob("*/summary.json")]
    assert len(summaries) == 2 and all(s["complete"] is False for s in summaries)


def test_a_resumed_sweeps_bar_starts_with_the_runs_done_and_counts_each_run_once():
    """The runs done before the sweep started fill the bar from the start (so the pace, and the
    time left, are those of the runs to go); run_sweep reporting them again adds nothing."""
    import io

    from tqdm import tqdm

    from sim.cli import _sweep_progress

    durations = {"a": 100.0, "b": 300.0}
    with tqdm(total=400, initial=100, smoothing=0, file=io.StringIO()) as bar:
        finished_run, advanced = _sweep_progress(bar, durations, {"a"})
        finished_run({"run_id": "a"})
        assert bar.n == 100
        advanced("b", 120.0)
        advanced("b", 90.0)  # a late, older report moves nothing back
        assert bar.n == 220
        finished_run({"run_id": "b"})
        assert bar.n == 400 and bar.postfix == "2/2 runs"


def test_code_is_described_for_people_whatever_was_recorded():
    assert describe({"version": "0.1.0", "commit": None, "uncommitted": None}) == "gbpswarm 0.1.0, not from a git checkout"
    assert describe({"version": "0.1.0", "commit": "ab" * 20, "uncommitted": "1234"}).endswith(
        "at commit ababababab with uncommitted changes 1234")
    assert describe(None).startswith("code not recorded")
