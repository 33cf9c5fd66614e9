"""sim.studies.report on small hand-built experiment directories: tables, real PNGs, nulls counted."""

from __future__ import annotations

import csv
import json
import time
from pathlib import Path

import numpy as np
from PIL import Image

from sim.studies.report import paths_for, read_trajectories, write_report

HEADER = (
    "experiment,run_id,method,seed,field_index,n_robots,formation,comm_radius_m,alpha,duration_s,"
    "coverage_time_s,completion_time_s,coverage_final,rms_final,rms_bound_final,rms_ratio_final,"
    "collisions,min_separation_m,mean_speed_mps,fast_fraction,wall_time_s,sim_speed,messages_sent,bytes_sent,information_bytes_per_robot_s"
).split(",")
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
WORLD_M = 100.0


def make_run(directory: Path, experiment: str, index: int, **values) -> dict:
    """One run's results row and its files: a smooth field, a random walk per robot, and a
    coverage/RMS time series that rises/falls faster for more robots."""
    row = {
        "experiment": experiment, "run_id": f"{experiment}-{index:03d}", "method": "gbp", "seed": index,
        "field_index": 0, "n_robots": 4, "formation": "random", "comm_radius_m": 50.0, "alpha": 0.0,
        "duration_s": 60.0, "coverage_time_s": 40.0, "completion_time_s": None, "coverage_final": 1.0,
        "rms_final": 0.04, "rms_bound_final": 0.03, "rms_ratio_final": 1.33, "collisions": 0,
        "min_separation_m": 3.5, "mean_speed_mps": 3.8, "fast_fraction": 0.4, "wall_time_s": 2.0, "sim_speed": 30.0, "messages_sent": 1000, "bytes_sent": 64000,
        "information_bytes_per_robot_s": 2500.0,
    }
    row.update(values)
    run = directory / "runs" / row["run_id"]
    run.mkdir(parents=True)
    rng = np.random.default_rng(index)
    summary = {k: row[k] for k in ("method", "seed", "n_robots", "formation", "comm_radius_m", "alpha")}
    summary["scenario"] = {"world": {"size_m": WORLD_M}}
    (run / "summary.json").write_text(json.dumps(summary))
    y, x = np.mgrid[0:50, 0:50] / 49.0
    np.save(run / "field.npy", np.clip(0.5 + 0.4 * np.sin(3 * x) * np.cos(2 * y) + 0.05 * rng.random((50, 50)), 0, 1))
    time_s = np.arange(0.0, row["duration_s"] + 1.0, 1.0)
    rate = 0.02 * row["n_robots"] * (1.0 - 0.5 * row["alpha"])
    coverage = 1.0 - np.exp(-rate * time_s)
    rms = 0.04 + 0.3 * np.exp(-rate * time_s)
    with open(run / "timeseries.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["time_s", "coverage", "rms", "found_fraction", "rms_bound"])
        for t, c, r in zip(time_s, coverage, rms):
            bound = "" if row["method"] == "hybrid-pso" else 0.8 * r
            writer.writerow([t, c, r, min(1.0, t / 50.0), bound])
    steps = 200
    start = rng.uniform(10, 30, size=(row["n_robots"], 2))
    walk = np.clip(start + np.cumsum(rng.normal(0.0, 1.0, size=(steps, row["n_robots"], 2)), axis=0), 0, WORLD_M)
    with open(run / "trajectories.csv", "w") as handle:
        handle.write("time_s,robot,x_m,y_m\n")
        for step in range(steps):
            for robot in range(row["n_robots"]):
                handle.write(f"{step * 0.1:.1f},{robot},{walk[step, robot, 0]:.6f},{walk[step, robot, 1]:.6f}\n")
    return row


def write_results(directory: Path, rows: list[dict], extra: tuple[str, ...] = ()) -> None:
    with open(directory / "results.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=HEADER + list(extra))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})


def assert_png(path: Path, size: tuple[int, int] | None = None) -> None:
    assert path.exists(), path
    data = path.read_bytes()
    assert data.startswith(PNG_SIGNATURE)
    assert len(data) > 5000, (path, len(data))
    with Image.open(path) as image:
        image.verify()
    with Image.open(path) as image:
        assert image.width >= 600 and image.height >= 400
        if size is not None:
            assert image.size == size


def figure_names(written: list[Path]) -> set[str]:
    return {p.name for p in written if p.suffix == ".png"}


def table_row(report: str, start: str) -> str:
    """The report's one table line that starts with `start`."""
    lines = [line for line in report.splitlines() if line.startswith(start)]
    assert len(lines) == 1, (start, lines)
    return lines[0]


def test_source_seeking_tables_and_completion_figures(tmp_path):
    rows = [
        make_run(tmp_path, "source-seeking", 0, n_robots=4, comm_radius_m=20.0, completion_time_s=90.0),
        make_run(tmp_path, "source-seeking", 1, n_robots=8, comm_radius_m=20.0, completion_time_s=60.0),
        make_run(tmp_path, "source-seeking", 2, n_robots=4, comm_radius_m=50.0, completion_time_s=70.0),
        make_run(tmp_path, "source-seeking", 3, n_robots=8, comm_radius_m=50.0, completion_time_s=50.0),
        make_run(tmp_path, "source-seeking", 4, method="hybrid-pso", n_robots=4, comm_radius_m=50.0,
                 completion_time_s=120.0, rms_bound_final=None, rms_ratio_final=None),
        make_run(tmp_path, "source-seeking", 5, method="hybrid-pso", n_robots=8, comm_radius_m=50.0,
                 completion_time_s=None, rms_bound_final=None, rms_ratio_final=None),
    ]
    write_results(tmp_path, rows)
    written = write_report(tmp_path)
    assert written[0] == tmp_path / "report.md"
    report = written[0].read_text()
    assert "## Source seeking" in report
    assert "| method | N_R | r_C (m) | n | completion time (s) | never reached completion |" in report
    assert table_row(report, "| GBP | 4 | 20 |") == "| GBP | 4 | 20 | 1 | 90.0 | 0 |"
    assert table_row(report, "| Hybrid PSO | 8 | 50 |") == "| Hybrid PSO | 8 | 50 | 1 | — | 1 |"
    assert "1 of 6 runs never reached completion." in report
    assert figure_names(written) == {
        "source-seeking_completion_vs_n_robots.png",
        "source-seeking_completion_vs_comm_radius.png",
        "source-seeking_paths.png",
    }
    for path in written[1:]:
        assert_png(path)
        assert f"](figures/{path.name})" in report


def test_exploration_never_reached_is_counted_not_averaged(tmp_path):
    rows = [
        make_run(tmp_path, "exploration", 0, n_robots=4, coverage_time_s=100.0, rms_final=0.040),
        make_run(tmp_path, "exploration", 1, n_robots=4, coverage_time_s=120.0, rms_final=0.050),
        make_run(tmp_path, "exploration", 2, n_robots=8, coverage_time_s=80.0, rms_final=0.030),
        make_run(tmp_path, "exploration", 3, n_robots=8, coverage_time_s=None, coverage_final=0.97, rms_final=0.050),
    ]
    write_results(tmp_path, rows)
    written = write_report(tmp_path)
    report = written[0].read_text()
    assert "| N_R | n | coverage time (s) | final RMS_ψ | RMS_ψ / bound | Information bytes / robot / s | never reached full coverage |" in report
    assert table_row(report, "| 4 |") == "| 4 | 2 | 110.0 ± 14.1 | 0.0450 ± 0.0071 | 1.33 ± 0.00 | 2500 ± 0 | 0 |"
    # The null time is left out of the mean (80, not 40) and counted in the last column.
    assert table_row(report, "| 8 |") == "| 8 | 2 | 80.0 | 0.0400 ± 0.0141 | 1.33 ± 0.00 | 2500 ± 0 | 1 |"
    assert "1 of 4 runs never reached full coverage." in report
    assert figure_names(written) == {"exploration_over_time.png", "exploration_paths.png"}
    assert_png(tmp_path / "figures" / "exploration_over_time.png", size=(840, 729))
    assert "completion time" not in report


def test_comms_radius_beside_the_paper(tmp_path):
    rows = [
        make_run(tmp_path, "comms-radius", i, n_robots=4, comm_radius_m=radius, formation=formation,
                 coverage_time_s=100.0 + radius, rms_final=0.035 + radius / 10000)
        for i, (radius, formation) in enumerate(
            (r, f) for r in (20.0, 50.0, 100.0) for f in ("corner", "random")
        )
    ]
    write_results(tmp_path, rows)
    written = write_report(tmp_path)
    report = written[0].read_text()
    assert "### Against the paper" in report
    for number in ("147.0", "232.0", "84.0", "56.0", "78.0", "48.0", "0.0408", "0.0425", "0.0375", "0.0381", "0.0359", "0.0343"):
        assert number in report
    assert table_row(report, "| 20 | corner | 120.0 |") == "| 20 | corner | 120.0 | 147.0 | 0.82 | 0.0370 | 0.0408 | 0.91 |"
    assert table_row(report, "| 100 | random | 200.0 |") == "| 100 | random | 200.0 | 48.0 | 4.17 | 0.0450 | 0.0343 | 1.31 |"
    assert table_row(report, "| 50 | corner | 1 |") == "| 50 | corner | 1 | 150.0 | 0.0400 | 1.33 | 2500 | 0 |"
    assert figure_names(written) == {"comms-radius_vs_paper.png", "comms-radius_paths.png"}
    assert_png(tmp_path / "figures" / "comms-radius_vs_paper.png", size=(1092, 540))


def test_comms_failure_and_drop_with_an_extra_column_in_one_directory(tmp_path):
    rows = [make_run(tmp_path, "comms-failure", i, alpha=a) for i, a in enumerate((0.0, 0.5, 1.0))]
    rows += [
        make_run(tmp_path, "drop", 10 + i, drop_rate=d, coverage_time_s=None if d == 0.8 else 50.0 + 10 * d)
        for i, d in enumerate((0.2, 0.8))
    ]
    write_results(tmp_path, rows, extra=("drop_rate",))
    written = write_report(tmp_path)
    report = written[0].read_text()
    assert "## Communication failure" in report and "## Message drop" in report
    assert table_row(report, "| 0.5 |") == "| 0.5 | 1 | 40.0 | 0.0400 | 1.33 | 2500 | 0 |"
    assert "| drop_rate | n | coverage time (s) | final RMS_ψ | RMS_ψ / bound | Information bytes / robot / s | never reached full coverage |" in report
    assert table_row(report, "| 0.8 |") == "| 0.8 | 1 | — | 0.0400 | 1.33 | 2500 | 1 |"
    assert figure_names(written) == {
        "comms-failure_over_time.png", "comms-failure_paths.png", "drop_over_time.png", "drop_paths.png",
    }
    for path in written[1:]:
        assert_png(path)


def test_tiny_sweep_draws_only_what_its_data_supports(tmp_path):
    """Two seeds of one setting: nothing varies, so no completion-against-parameter figure."""
    rows = [
        make_run(tmp_path, "source-seeking", 0, completion_time_s=None),
        make_run(tmp_path, "source-seeking", 1, completion_time_s=None),
    ]
    write_results(tmp_path, rows)
    written = write_report(tmp_path)
    assert figure_names(written) == {"source-seeking_paths.png"}
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["source-seeking_paths.png"]
    report = written[0].read_text()
    assert "| GBP | 4 | 50 | 2 | — | 2 |" in report
    assert "2 of 2 runs never reached completion." in report


def test_paths_for_any_run_directory(tmp_path):
    make_run(tmp_path, "exploration", 0, n_robots=12)
    run = tmp_path / "runs" / "exploration-000"
    out = paths_for(run, tmp_path / "paths.png")
    assert out == tmp_path / "paths.png"
    assert_png(out, size=(780, 744))
    (run / "field.npy").unlink()
    assert_png(paths_for(run, tmp_path / "paths-no-field.png"))


def test_reading_a_long_run_trajectory_is_fast(tmp_path):
    steps, robots = 10_000, 20
    time_s = np.repeat(np.arange(steps) * 0.1, robots)
    robot = np.tile(np.arange(robots), steps)
    xy = np.random.default_rng(0).uniform(0, 200, size=(steps * robots, 2))
    path = tmp_path / "trajectories.csv"
    with open(path, "w") as handle:
        handle.write("time_s,robot,x_m,y_m\n")
        np.savetxt(handle, np.column_stack([time_s, robot, xy]), delimiter=",", fmt=["%.1f", "%d", "%.6f", "%.6f"])
    started = time.perf_counter()
    paths = read_trajectories(path)
    elapsed = time.perf_counter() - started
    assert sorted(paths) == list(range(robots))
    assert paths[3].shape == (steps, 2)
    np.testing.assert_allclose(paths[3][7], xy[7 * robots + 3], atol=1e-6)
    assert elapsed < 1.0, elapsed


def test_unknown_experiment_is_grouped_by_what_varies(tmp_path):
    rows = [
        make_run(tmp_path, "latency", 0, n_robots=4, latency_s=0.1, coverage_time_s=30.0),
        make_run(tmp_path, "latency", 1, n_robots=4, latency_s=0.5, coverage_time_s=None),
    ]
    (tmp_path / "runs" / "latency-000" / "trajectories.csv").write_text("time_s,robot,x_m,y_m\n")
    assert read_trajectories(tmp_path / "runs" / "latency-000" / "trajectories.csv") == {}
    write_results(tmp_path, rows, extra=("latency_s",))
    written = write_report(tmp_path)
    assert figure_names(written) == set()
    report = written[0].read_text()
    assert "| latency_s | n | coverage time (s) | completion time (s) | final RMS_ψ |" in report
    assert table_row(report, "| 0.5 |") == "| 0.5 | 1 | — | — | 0.0400 | 1 | 1 |"


def test_wall_clock_columns_are_joined_from_timing_csv(tmp_path):
    rows = [make_run(tmp_path, "exploration", i, sim_speed=None, wall_time_s=None) for i in range(2)]
    write_results(tmp_path, rows)
    (tmp_path / "timing.csv").write_text(
        "run_id,wall_time_s,sim_speed\nexploration-000,2.0,10.0\nexploration-001,1.0,20.0\n"
    )
    report = write_report(tmp_path)[0].read_text()
    assert "robots' mean speed 3.80 m/s, 40% of their steps at 0.9 V_max or more; mean simulation speed 15.0× real time" in report


def test_results_without_wall_clock_columns(tmp_path):
    """The sweep's own results.csv leaves wall time and speed to timing.csv."""
    rows = [make_run(tmp_path, "comms-failure", i, alpha=0.25 * i) for i in range(2)]
    header = [c for c in HEADER if c not in ("wall_time_s", "sim_speed")]
    with open(tmp_path / "results.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=header, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (tmp_path / "timing.csv").write_text("run_id,wall_time_s,sim_speed\ncomms-failure-000,2.0,40.0\n")
    written = write_report(tmp_path)
    assert "mean simulation speed 40.0× real time" in written[0].read_text()
    assert figure_names(written) == {"comms-failure_over_time.png", "comms-failure_paths.png"}


def test_swarm_coverage_is_reported_where_the_results_have_it(tmp_path):
    """Newer results carry swarm_coverage_time_s (some robot visited every cell); the table
    shows it beside the paper's coverage time, and its misses are counted apart."""
    rows = [make_run(tmp_path, "comms-failure", i, alpha=a, swarm_coverage_time_s=s)
            for i, (a, s) in enumerate(((0.0, 30.0), (1.0, None)))]
    write_results(tmp_path, rows, extra=("swarm_coverage_time_s",))
    report = write_report(tmp_path)[0].read_text()
    assert ("| α | n | coverage time (s) | swarm coverage time (s) | final RMS_ψ | RMS_ψ / bound"
            " | Information bytes / robot / s | never reached full coverage | never reached full swarm coverage |") in report
    assert table_row(report, "| 0 |") == "| 0 | 1 | 40.0 | 30.0 | 0.0400 | 1.33 | 2500 | 0 | 0 |"
    assert table_row(report, "| 1 |") == "| 1 | 1 | 40.0 | — | 0.0400 | 1.33 | 2500 | 0 | 1 |"


def test_source_seeking_puts_gbp_beside_the_baseline(tmp_path):
    """With both methods, a table gives each (N_R, r_C) both mean completion times, the runs
    that never completed, and GBP's mean over the baseline's."""
    rows = [
        make_run(tmp_path, "source-seeking", i, method=method, n_robots=4, comm_radius_m=20.0, completion_time_s=t)
        for i, (method, t) in enumerate((("gbp", 30.0), ("gbp", 20.0), ("hybrid-pso", 20.0), ("hybrid-pso", None)))
    ]
    write_results(tmp_path, rows)
    report = write_report(tmp_path)[0].read_text()
    assert "### GBP against the Hybrid PSO baseline" in report
    assert table_row(report, "| 4 | 20 | 25.0") == "| 4 | 20 | 25.0 ± 7.1 | 0 | 20.0 | 1 | 1.25 |"
