"""Sweeps: `gbpswarm experiment NAME` runs every combination of a sweep file in worker
processes and gathers one row per run into results.csv.

A sweep file (scenarios/experiments/NAME.toml) names a base scenario, fixed overrides (`[set]`),
a grid of overrides (`[grid]`, every combination), the methods, the number of seeds and the
fields. Each run writes DIR/runs/<run_id>/; a sweep started again skips the runs already done.
Each run's seed is derived from the sweep's seed, the field and the run's parameters, so the
same sweep gives the same results.csv.
"""

from __future__ import annotations

import contextlib
import csv
import itertools
import json
import multiprocessing
import os
import re
import signal
import threading
import tomllib
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .cluster import remote_task, run_on_cluster
from .methods import check_method, run_method
from ..provenance import code_version, describe
from ..run.recorder import HostLost, RunInterrupted
from ..scenario import SHIPPED_DIR, ScenarioError, file_description, format_ids, load_scenario, with_overrides

EXPERIMENTS_DIR = SHIPPED_DIR / "experiments"
RESULT_COLUMNS = [
    "experiment", "run_id", "method", "seed", "field_index", "n_robots", "formation", "comm_radius_m",
    "alpha", "duration_s", "coverage_time_s", "swarm_coverage_time_s", "completion_time_s", "coverage_final", "rms_final",
    "rms_bound_final", "rms_ratio_final", "collisions", "min_separation_m", "mean_speed_mps", "fast_fraction", "messages_sent", "bytes_sent",
    "information_bytes_per_robot_s",
]
# Grid keys that a result column already shows; any other swept key gets a column of its own.
SHOWN_BY_COLUMN = {"robots.count", "robots.formation", "radio.comm_radius_m", "faults.alpha", "run.duration_s",
                   "scenario.method", "scenario.seed", "world.field_index"}
# Wall-clock figures go to timing.csv, so that the same sweep gives the same results.csv.
TIMING_COLUMNS = ["run_id", "wall_time_s", "sim_speed"]
SWEEP_KEYS = {"description", "scenario", "seeds", "fields", "methods", "seed"}


@dataclass(frozen=True)
class RunSpec:
    """One run of a sweep: what to override in the base scenario, and where it goes."""

    experiment: str
    run_id: str
    scenario_path: str
    method: str
    overrides: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    scenario_path: Path
    methods: list[str]
    seeds: int
    fields: list[int]
    seed: int
    fixed: dict[str, Any]
    grid: dict[str, list[Any]]

    @property
    def columns(self) -> list[str]:
        """results.csv's columns: the fixed ones, then every other swept key."""
        return RESULT_COLUMNS + [key for key in sorted(self.grid) if key not in SHOWN_BY_COLUMN]

    def runs(self) -> list[RunSpec]:
        keys = sorted(self.grid)
        specs = []
        for method in self.methods:
            for values in itertools.product(*(self.grid[k] for k in keys)):
                combination = dict(zip(keys, values))
                for field_index in self.fields:
                    for seed_index in range(self.seeds):
                        label = "".join(f"{k.split('.')[-1]}{_short(v)}-" for k, v in combination.items())
                        run_id = _safe(f"{method}-{label}f{field_index}-s{seed_index}")
                        seed = run_seed(self.seed, field_index, seed_index, method, combination)
                        overrides = {**self.fixed, **combination, "world.field_index": field_index, "scenario.seed": seed,
                                     "scenario.method": method}
                        specs.append(RunSpec(self.name, run_id, str(self.scenario_path), method, tuple(sorted(overrides.items()))))
        return specs


def _short(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def run_seed(sweep_seed: int, field_index: int, seed_index: int, method: str, combination: dict) -> int:
    """A run's seed from the sweep seed, the field, the seed index and the parameters."""
    parameters = json.dumps(combination, sort_keys=True)
    entropy = [sweep_seed, field_index, seed_index, zlib.crc32(parameters.encode())]
    return int(np.random.SeedSequence(entropy).generate_state(1)[0] % (2**31))


def shipped_experiments() -> dict[str, str]:
    """Name -> description of the sweeps that ship with the package (`gbpswarm experiment NAME`)."""
    return {path.stem: file_description(path, "experiment") for path in sorted(EXPERIMENTS_DIR.glob("*.toml"))}


def experiment_names() -> list[str]:
    return sorted(path.stem for path in EXPERIMENTS_DIR.glob("*.toml"))


def load_sweep(
    name: str, seeds: int | None = None, fields: list[int] | None = None, overrides: dict[str, Any] | None = None
) -> Sweep:
    """A sweep file, with `seeds`, `fields` and extra fixed `overrides` (--set, --fault) on top."""
    path = Path(name) if name.endswith(".toml") else EXPERIMENTS_DIR / f"{name}.toml"
    if not path.exists():
        raise ScenarioError(str(path), None, name, "", f"no experiment {name!r}; known: {', '.join(experiment_names())}")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(str(path), None, None, "", f"not valid TOML: {error}") from None
    unknown = set(data) - {"experiment", "set", "grid"}
    head = data.get("experiment", {})
    unknown |= {f"experiment.{k}" for k in set(head) - SWEEP_KEYS}
    if unknown:
        raise ScenarioError(str(path), sorted(unknown)[0], None, "", f"unknown keys {sorted(unknown)}; allowed tables: experiment, set, grid")
    grid = data.get("grid", {})
    for key, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ScenarioError(str(path), f"grid.{key}", values, "a non-empty list of values")
    sweep = Sweep(
        name=path.stem,
        description=head.get("description", ""),
        scenario_path=(path.parent / head.get("scenario", "../exploration.toml")).resolve(),
        methods=list(head.get("methods", ["gbp"])),
        seeds=seeds if seeds is not None else int(head.get("seeds", 1)),
        fields=fields if fields is not None else list(head.get("fields", [0])),
        seed=int(head.get("seed", 0)),
        fixed={**data.get("set", {}), **(overrides or {})},
        grid=grid,
    )
    base = with_overrides(load_scenario(sweep.scenario_path), sweep.fixed)
    # Every key and value is checked before anything runs, and every method with them.
    for scenario in [base, *(with_overrides(base, {key: value}) for key, values in grid.items() for value in values)]:
        for method in sweep.methods:
            check_method(with_overrides(scenario, {"scenario.method": method}))
    return sweep


def build_scenario(spec: RunSpec):
    return with_overrides(load_scenario(spec.scenario_path), dict(spec.overrides))


def is_done(run_directory: Path) -> bool:
    """A run counts as done once its summary says it ran to the end; an interrupted run's
    results (`"complete": false`) are redone."""
    summary_path = run_directory / "summary.json"
    return summary_path.exists() and json.loads(summary_path.read_text()).get("complete") is True


def refuse_other_settings(specs: list[RunSpec], directory: Path) -> None:
    """Refuse to resume a sweep into a directory whose finished runs were made with other
    settings (another --set or --fault, an edited sweep file, new defaults): their rows would
    stand in results.csv beside runs of the new settings, under the same names."""
    for spec in specs:
        summary_path = directory / "runs" / spec.run_id / "summary.json"
        if not is_done(summary_path.parent):
            continue
        held = json.loads(summary_path.read_text()).get("scenario", {})
        wanted = json.loads(json.dumps(build_scenario(spec).to_dict()))
        changed = [
            f"{section}.{key} = {held.get(section, {}).get(key)!r} there, {value!r} now"
            for section, values in wanted.items()
            for key, value in values.items()
            if held.get(section, {}).get(key) != value
        ]
        if changed:
            raise ScenarioError(
                str(summary_path), None, None, "",
                f"this finished run of the sweep was made with other settings ({'; '.join(changed[:3])}"
                f"{'; ...' if len(changed) > 3 else ''}); give the sweep another --out, or delete {directory} to start it afresh",
            )


def refuse_other_code(specs: list[RunSpec], directory: Path) -> None:
    """Refuse to resume a sweep into a directory whose finished runs were made by other code
    (another commit, other uncommitted changes, or code that did not record itself): their
    rows would stand beside the new code's as if one code had made them all."""
    here = code_version()
    for spec in specs:
        summary_path = directory / "runs" / spec.run_id / "summary.json"
        if not is_done(summary_path.parent):
            continue
        held = json.loads(summary_path.read_text()).get("code")
        if held != here:
            raise ScenarioError(
                str(summary_path), None, None, "",
                f"this finished run of the sweep was made by other code ({describe(held)}; this is {describe(here)}); "
                f"give the sweep another --out, delete {directory} to start it afresh, or pass --allow-mixed-code to "
                "keep the runs of both",
            )


def run_one(spec: RunSpec, directory: str, advanced=None) -> dict:
    """Worker: run one spec unless it is done; return its row of results.csv. A run stopped
    by SIGINT or SIGTERM keeps its results so far and stops the sweep (`RunInterrupted`); so
    does a run whose robots' code raised an error (`HostLost`, naming the run).
    `advanced(run_id, simulated_seconds)` is told how far the run has got, every metric sample."""
    out = Path(directory) / "runs" / spec.run_id
    if not is_done(out):
        progress = None if advanced is None else (lambda seconds, sample: advanced(spec.run_id, seconds))
        result = run_method(build_scenario(spec), progress)
        result.write(out)
        if result.summary.get("robots_lost"):
            raise HostLost(
                f"{spec.run_id}: robots {format_ids(result.summary['robots_lost'])} were lost (their code raised the"
                f" error above); its results so far are in {out}, marked incomplete: fix the error and start the sweep"
                " again to redo it"
            )
        if not result.summary["complete"]:
            if multiprocessing.parent_process() is not None:
                # A pool worker: the sweep is being stopped, and a worker that went back for
                # the next task would keep the pool from ever finishing its shutdown.
                raise SystemExit(130)
            raise RunInterrupted(f"{spec.run_id} was interrupted; start the sweep again to redo it and the runs after it")
    return result_row(spec, json.loads((out / "summary.json").read_text()))


def result_row(spec: RunSpec, summary: dict) -> dict:
    row = {column: summary.get(column) for column in RESULT_COLUMNS + TIMING_COLUMNS}
    row.update(experiment=spec.experiment, run_id=spec.run_id, method=spec.method,
               field_index=summary["scenario"]["world"]["field_index"])
    for key, value in spec.overrides:
        if key not in SHOWN_BY_COLUMN:
            row[key] = value
    return row


_worker_progress = None


def _start_worker(queue) -> None:
    global _worker_progress
    _worker_progress = queue


def _run_star(arguments) -> dict:
    advanced = None if _worker_progress is None else (lambda run_id, seconds: _worker_progress.put((run_id, seconds)))
    return run_one(*arguments, advanced)


def run_sweep(
    sweep: Sweep, directory: str | Path, jobs: int | None = None, progress=None, advanced=None, allow_mixed_code: bool = False,
    cluster: str | None = None,
) -> Path:
    """Run every missing run of the sweep, then write results.csv; returns its path.
    `progress(row)` after every run; `advanced(run_id, simulated_seconds)` as runs go;
    `allow_mixed_code` keeps finished runs that other code made (and, on a cluster, lets workers
    run other code); `cluster`, a Dask scheduler's address, runs them there (sim.studies.cluster)
    instead of in `jobs` local processes."""
    out = Path(directory)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    specs = sweep.runs()
    refuse_other_settings(specs, out)
    if not allow_mixed_code:
        refuse_other_code(specs, out)
    jobs = jobs or os.cpu_count() or 1
    rows, work = [], []
    for spec in specs:
        if is_done(out / "runs" / spec.run_id):  # counted at once, not when a worker reaches them
            rows.append(run_one(spec, str(out)))
            if progress is not None:
                progress(rows[-1])
        else:
            work.append((spec, str(out)))
    if cluster is not None and work:

        def finished(spec: RunSpec, summary: dict) -> None:
            rows.append(result_row(spec, summary))
            if progress is not None:
                progress(rows[-1])

        tasks = [(spec, remote_task(spec.run_id, build_scenario(spec))) for spec, _ in work]
        run_on_cluster(tasks, out, cluster, finished, advanced, allow_mixed_code)
    elif jobs == 1 or not work:
        for item in work:
            rows.append(run_one(*item, advanced))
            if progress is not None:
                progress(rows[-1])
    else:
        context = multiprocessing.get_context("spawn")
        queue = context.SimpleQueue() if advanced is not None else None
        relay = None
        if queue is not None:
            relay = threading.Thread(target=_relay, args=(queue, advanced), daemon=True)
            relay.start()
        try:
            with _sigterm_stops_the_sweep(), context.Pool(jobs, _start_worker, (queue,)) as pool:
                for row in pool.imap_unordered(_run_star, work):
                    rows.append(row)
                    if progress is not None:
                        progress(row)
        finally:
            if queue is not None:
                queue.put(None)
                relay.join(timeout=5)
    rows.sort(key=lambda row: row["run_id"])
    _write_csv(out / "timing.csv", TIMING_COLUMNS, rows)
    return _write_csv(out / "results.csv", sweep.columns, rows)


def _relay(queue, advanced) -> None:
    """Hand the workers' progress reports to `advanced` until told to stop (None)."""
    while (report := queue.get()) is not None:
        advanced(*report)


@contextlib.contextmanager
def _sigterm_stops_the_sweep():
    """SIGTERM stops a sweep as Ctrl-C does: leaving the pool terminates its workers, whose runs
    end as interrupted with their results kept. By default it would kill this process alone and
    leave the workers running on as orphans."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def stop(signum, frame):
        raise RunInterrupted("stopped by SIGTERM; start the sweep again to redo the interrupted runs")

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _write_csv(path: Path, columns: list[str], rows: list[dict]) -> Path:
    partial = path.with_name(path.name + ".partial")
    with partial.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns, extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if row.get(k) is None else row[k]) for k in columns})
    os.replace(partial, path)
    return path
