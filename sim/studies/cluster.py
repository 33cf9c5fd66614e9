"""Sweeps on a Dask cluster (`gbpswarm experiment NAME --cluster ADDRESS`).

Each run of the sweep is one task. The client sends the run's scenario itself (not the path of
a file), the worker runs it in a temporary folder and sends back the run's files, and the client
writes them into the sweep's folder, whole, under a temporary name that is then renamed: workers
need no shared file system, and a run folder is never half written. A worker lost mid-run costs
that run a new start on another worker (the scheduler reschedules it), not the sweep. Workers
report how far their runs have got as Dask events, which drive the client's progress bar.

Dask is an optional dependency (`pip install 'gbpswarm[cluster]'`).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from dataclasses import dataclass
from pathlib import Path

from .methods import run_method
from ..provenance import code_version, describe
from ..scenario import PERLIN, Scenario, ScenarioError, scenario_from_dict

PROGRESS_TOPIC = "gbpswarm-run-progress"
CONNECT_TIMEOUT_S = 10.0


class ClusterError(RuntimeError):
    """The cluster cannot be used: not installed, not reachable, or running other code."""


@dataclass(frozen=True)
class RemoteRun:
    """What a worker needs for one run: picklable, self-contained."""

    run_id: str
    scenario: dict
    source: str


def remote_run(task: RemoteRun) -> dict[str, bytes]:
    """On a worker: run the scenario and return its files, name -> bytes."""
    from distributed import get_worker

    worker = get_worker()

    def progress(seconds: float, sample) -> None:
        worker.log_event(PROGRESS_TOPIC, (task.run_id, seconds))

    result = run_method(scenario_from_dict(task.scenario, source=task.source), progress)
    if not result.summary["complete"]:
        raise RuntimeError(f"{task.run_id} stopped before its end on worker {worker.address}")
    with tempfile.TemporaryDirectory(prefix="gbpswarm-run-") as folder:
        result.write(folder)
        return {path.name: path.read_bytes() for path in sorted(Path(folder).iterdir()) if path.is_file()}


def write_run(directory: Path, files: dict[str, bytes]) -> None:
    """The run's files into `directory`, which appears whole or not at all."""
    partial = directory.with_name(f".{directory.name}.{uuid.uuid4().hex[:8]}.partial")
    partial.mkdir(parents=True)
    for name, content in files.items():
        (partial / name).write_bytes(content)
    if directory.exists():
        shutil.rmtree(directory)  # an interrupted local run's leftovers, redone here
    os.replace(partial, directory)


def _connect(address: str):
    try:
        from distributed import Client
    except ImportError:
        raise ClusterError("--cluster needs Dask: pip install 'gbpswarm[cluster]'") from None
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S)
    except (OSError, TimeoutError) as error:
        raise ClusterError(f"no Dask scheduler reachable at {address} within {CONNECT_TIMEOUT_S:g} s ({error})") from None


def _refuse_other_code(client, allow_mixed_code: bool) -> None:
    here = code_version()
    other = {worker: code for worker, code in client.run(code_version).items() if code != here}
    if other and not allow_mixed_code:
        worker, code = next(iter(other.items()))
        raise ClusterError(
            f"{len(other)} worker(s) run other code than this client ({worker}: {describe(code)}; here: {describe(here)}):"
            " install the same code on every worker, or pass --allow-mixed-code"
        )


def remote_task(run_id: str, scenario: Scenario) -> RemoteRun:
    """The task of one run; a scenario that reads a field file is refused (workers do not have it)."""
    if scenario.world.field != PERLIN:
        raise ScenarioError(
            scenario.source, "world.field", scenario.world.field, f'"{PERLIN}" for a sweep on a cluster',
            "a field file is not sent to cluster workers: run this sweep locally (without --cluster)",
        )
    return RemoteRun(run_id, scenario.to_dict(), scenario.source)


def run_on_cluster(tasks: list, directory: Path, address: str, finished, advanced=None, allow_mixed_code: bool = False) -> None:
    """Run each (handle, RemoteRun) of `tasks` on the Dask cluster at `address`, writing its
    files under directory/runs/<run_id>; `finished(handle, summary)` after each,
    `advanced(run_id, seconds)` as runs go."""
    from distributed import as_completed

    client = _connect(address)
    futures = {}
    try:
        _refuse_other_code(client, allow_mixed_code)
        if advanced is not None:
            client.subscribe_topic(PROGRESS_TOPIC, lambda event: advanced(*event[1]))
        sweep = uuid.uuid4().hex[:8]
        futures = {client.submit(remote_run, task, key=f"gbpswarm-{sweep}-{task.run_id}", pure=False): (handle, task)
                   for handle, task in tasks}
        for future in as_completed(futures):
            handle, task = futures[future]
            files = future.result()
            write_run(directory / "runs" / task.run_id, files)
            finished(handle, json.loads(files["summary.json"]))
    finally:
        if futures:
            client.cancel(list(futures))
        if advanced is not None:
            client.unsubscribe_topic(PROGRESS_TOPIC)
        client.close()
