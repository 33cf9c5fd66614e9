"""Sweeps on a real Dask cluster on 127.0.0.1: the same results.csv as a local sweep, and every
run despite a worker killed in the middle of one."""

from __future__ import annotations

import os
import signal
import threading
from pathlib import Path

import pytest
from distributed import Client, LocalCluster

from sim.studies.experiment import load_sweep, run_sweep

DEMO = Path("scenarios/demo.toml").resolve()


def _sweep(tmp_path, duration_s: float):
    path = tmp_path / "sweep.toml"
    path.write_text(
        f'[experiment]\nscenario = "{DEMO}"\nseeds = 2\nfields = [0]\nmethods = ["gbp"]\n'
        f'[set]\n"robots.count" = 3\n"run.duration_s" = {duration_s}\n"world.size_m" = 60.0\n'
    )
    return load_sweep(str(path))


@pytest.fixture
def cluster():
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None) as local:
        yield local


def _same_runs(a: Path, b: Path) -> None:
    assert (a / "results.csv").read_bytes() == (b / "results.csv").read_bytes()
    for run in (a / "runs").iterdir():
        for name in ("trajectories.csv", "timeseries.csv"):
            assert (run / name).read_bytes() == (b / "runs" / run.name / name).read_bytes(), f"{run.name}/{name}"
    assert not [p for p in (a / "runs").iterdir() if p.name.startswith(".")], "a partial run folder was left"


def test_a_sweep_on_a_cluster_gives_the_local_results(tmp_path, cluster):
    sweep = _sweep(tmp_path, 3.0)
    reported = []
    run_sweep(sweep, tmp_path / "cluster", cluster=cluster.scheduler_address, advanced=lambda run, seconds: reported.append(run))
    run_sweep(sweep, tmp_path / "local", jobs=1)
    _same_runs(tmp_path / "cluster", tmp_path / "local")
    assert set(reported) == {spec.run_id for spec in sweep.runs()}
    again = []
    run_sweep(sweep, tmp_path / "cluster", cluster=cluster.scheduler_address, progress=lambda row: again.append(row))
    assert len(again) == 2, "a resumed sweep redid finished runs"


def test_a_worker_killed_mid_run_costs_that_run_a_new_start_not_the_sweep(tmp_path, cluster):
    sweep = _sweep(tmp_path, 30.0)
    started = threading.Event()
    failure = []

    def sweep_on_cluster():
        try:
            run_sweep(sweep, tmp_path / "cluster", cluster=cluster.scheduler_address, advanced=lambda run, seconds: started.set())
        except BaseException as error:  # reported by the assertion below
            failure.append(error)

    runner = threading.Thread(target=sweep_on_cluster)
    runner.start()
    with Client(cluster.scheduler_address) as client:
        assert started.wait(120), "no run reported progress"
        busy = [worker for worker, keys in client.processing().items() if keys]
        pids = client.run(os.getpid)
        os.kill(pids[busy[0]], signal.SIGKILL)
        runner.join(300)
        assert not runner.is_alive() and not failure, failure
        assert busy[0] not in client.scheduler_info()["workers"], "the worker was not killed"
    run_sweep(sweep, tmp_path / "local", jobs=1)
    _same_runs(tmp_path / "cluster", tmp_path / "local")
