"""Turn an experiment directory into report.md and PNG figures (docs/design.md section 5).

`gbpswarm experiment NAME --out DIR` leaves DIR/results.csv (one row per run) and, per run,
DIR/runs/<run_id>/{summary.json, timeseries.csv, trajectories.csv, field.npy}. `write_report(DIR)`
reads them and writes DIR/report.md with tables of means and spreads grouped by what the
experiment varies, and DIR/figures/*.png, each drawn only when its data exists.

    from sim.studies.report import write_report, paths_for
    write_report("out/comms-radius")                # -> [out/comms-radius/report.md, ...]
    paths_for("out/run", "out/run/paths.png")        # one run's paths over its field

Times that were never reached (empty cells) are counted, never averaged: a mean time is the
mean over the runs that reached it, and the table says how many did not.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.cm import ScalarMappable
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from ..provenance import describe

__all__ = ["write_report", "paths_for", "read_results", "read_trajectories", "PAPER_COMMS_RADIUS"]

# The paper's r_C table (section V): r_C -> formation -> (time to full coverage s, RMS_psi at 1000 s).
PAPER_COMMS_RADIUS = {
    20: {"corner": (147.0, 0.0408), "random": (232.0, 0.0425)},
    50: {"corner": (84.0, 0.0375), "random": (56.0, 0.0381)},
    100: {"corner": (78.0, 0.0359), "random": (48.0, 0.0343)},
}

# results.csv columns that hold words; every other cell is a number or empty (null).
TEXT_COLUMNS = frozenset({"experiment", "run_id", "method", "formation"})
KNOWN_COLUMNS = (
    "experiment,run_id,method,seed,field_index,n_robots,formation,comm_radius_m,alpha,duration_s,"
    "coverage_time_s,swarm_coverage_time_s,completion_time_s,coverage_final,rms_final,rms_bound_final,rms_ratio_final,"
    "collisions,min_separation_m,wall_time_s,sim_speed,messages_sent,bytes_sent,information_bytes_per_robot_s"
).split(",")
# Times that a run may never reach, and what reaching them means.
TIME_METRICS = {"coverage_time_s": "full coverage", "swarm_coverage_time_s": "full swarm coverage", "completion_time_s": "completion"}

LABELS = {
    "method": "method",
    "n_robots": "N_R",
    "comm_radius_m": "r_C (m)",
    "formation": "start",
    "alpha": "α",
    "coverage_time_s": "coverage time (s)",
    "swarm_coverage_time_s": "swarm coverage time (s)",
    "completion_time_s": "completion time (s)",
    "rms_final": "final RMS_ψ",
    "rms_ratio_final": "RMS_ψ / bound",
    "information_bytes_per_robot_s": "Information bytes / robot / s",
}
METHOD_NAMES = {"gbp": "GBP", "hybrid-pso": "Hybrid PSO"}
METHOD_STYLES = {"gbp": "-", "hybrid-pso": "--"}
FORMATS = {"coverage_time_s": "{:.1f}", "swarm_coverage_time_s": "{:.1f}", "completion_time_s": "{:.1f}", "rms_final": "{:.4f}", "rms_ratio_final": "{:.2f}",
           "information_bytes_per_robot_s": "{:.0f}"}

FIGSIZE = (7.0, 4.5)
DPI = 120

Row = dict[str, "str | float | None"]


@dataclass(frozen=True)
class Spec:
    title: str
    params: tuple[str, ...]
    metrics: tuple[str, ...]


MAPPING_METRICS = ("coverage_time_s", "swarm_coverage_time_s", "rms_final", "rms_ratio_final", "information_bytes_per_robot_s")
SPECS = {
    "source-seeking": Spec("Source seeking", ("method", "n_robots", "comm_radius_m"), ("completion_time_s",)),
    "exploration": Spec("Exploration and coverage", ("n_robots",), MAPPING_METRICS),
    "comms-radius": Spec("Communication radius", ("comm_radius_m", "formation"), MAPPING_METRICS),
    "comms-failure": Spec("Communication failure", ("alpha",), MAPPING_METRICS),
    "drop": Spec("Message drop", ("faults.drop",), MAPPING_METRICS),
}
# Experiments whose one swept parameter is alpha, or a drop column the sweep adds.
SWEPT_ONE_PARAMETER = ("comms-failure", "drop")


@dataclass(frozen=True)
class Stats:
    """Mean and sample std of the non-null values, and how many values there were."""

    mean: float
    std: float
    count: int

    @classmethod
    def of(cls, values) -> "Stats":
        present = np.array([v for v in values if v is not None], dtype=float)
        if present.size == 0:
            return cls(math.nan, math.nan, 0)
        std = float(present.std(ddof=1)) if present.size > 1 else 0.0
        return cls(float(present.mean()), std, int(present.size))


def _cell(text: str) -> str | float | None:
    if text == "":
        return None
    try:
        return float(text)
    except ValueError:
        return text


def _read_csv_rows(path: Path) -> tuple[list[str], list[Row]]:
    with open(path, newline="") as handle:
        reader = csv.DictReader(handle)
        header = list(reader.fieldnames or [])
        rows = [
            {k: (v if k in TEXT_COLUMNS else _cell(v)) for k, v in row.items() if k is not None}
            for row in reader
        ]
    return header, rows


def read_results(directory: str | Path) -> tuple[list[str], list[Row]]:
    """The header and rows of DIR/results.csv; empty cells are None, numbers are floats.

    The sweep keeps wall-clock figures apart in DIR/timing.csv so that results.csv repeats
    exactly; its values fill in, by run_id, the cells results.csv lacks or leaves empty.
    """
    directory = Path(directory)
    header, rows = _read_csv_rows(directory / "results.csv")
    timing_path = directory / "timing.csv"
    if timing_path.exists():
        timing_header, timing_rows = _read_csv_rows(timing_path)
        by_run = {t.get("run_id"): t for t in timing_rows}
        for row in rows:
            timing = by_run.get(row.get("run_id"), {})
            row.update({c: v for c, v in timing.items() if row.get(c) is None})
        header += [c for c in timing_header if c not in header]
    return header, rows


def _read_csv_columns(path: Path) -> dict[str, np.ndarray]:
    """A small numeric CSV as columns; empty cells become NaN."""
    with open(path, newline="") as handle:
        reader = csv.reader(handle)
        header = next(reader)
        values = [[float(c) if c else math.nan for c in row] for row in reader if row]
    data = np.array(values, dtype=float).reshape(-1, len(header))
    return {name: data[:, i] for i, name in enumerate(header)}


def _has_rows(path: str | Path) -> bool:
    """Whether a CSV file has a line after its header."""
    with open(path) as handle:
        handle.readline()
        return bool(handle.readline().strip())


def read_trajectories(path: str | Path) -> dict[int, np.ndarray]:
    """robot id -> (steps, 2) positions; loadtxt because a long run has 10^5-10^6 rows."""
    if not _has_rows(path):
        return {}
    with open(path) as handle:
        header = handle.readline().strip().split(",")
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    robot = data[:, header.index("robot")].astype(int)
    order = np.argsort(robot, kind="stable")
    ids, counts = np.unique(robot, return_counts=True)
    xy = data[order][:, [header.index("x_m"), header.index("y_m")]]
    return dict(zip(ids.tolist(), np.split(xy, np.cumsum(counts)[:-1])))


def _canvas(figsize=FIGSIZE) -> Figure:
    """A Figure on an Agg canvas of its own, so no pyplot or global backend state is touched."""
    figure = Figure(figsize=figsize, dpi=DPI, layout="constrained")
    FigureCanvasAgg(figure)
    return figure


def _save(figure: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def _value_text(value) -> str:
    if value is None:
        return "—"
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else f"{value:g}"
    return METHOD_NAMES.get(value, value)


def _stats_text(stats: Stats, metric: str) -> str:
    fmt = FORMATS.get(metric, "{:.3g}")
    if stats.count == 0:
        return "—"
    if stats.count == 1:
        return fmt.format(stats.mean)
    return f"{fmt.format(stats.mean)} ± {fmt.format(stats.std)}"


def _sort_key(value):
    """None last, numbers before words, so a column of mixed cells still sorts."""
    return (value is None, isinstance(value, str), value if value is not None else 0)


def _group(rows: list[Row], params: tuple[str, ...]) -> dict[tuple, list[Row]]:
    groups: dict[tuple, list[Row]] = {}
    for row in rows:
        groups.setdefault(tuple(row.get(p) for p in params), []).append(row)
    return {k: groups[k] for k in sorted(groups, key=lambda key: tuple(map(_sort_key, key)))}


def _varies(rows: list[Row], column: str) -> bool:
    return len({r.get(column) for r in rows}) > 1


def _spec(experiment: str, header: list[str], rows: list[Row]) -> Spec:
    """The experiment's table layout. A drop column the sweep adds, filled for these runs,
    replaces alpha; any other unknown column that varies is grouped by too, so runs of different
    settings are never merged; an unknown experiment is grouped by whichever known parameters vary."""
    extra = [c for c in header if c not in KNOWN_COLUMNS and any(r.get(c) is not None for r in rows)]
    if experiment in SPECS:
        base = SPECS[experiment]
        drop = [c for c in extra if "drop" in c.lower()] if experiment in SWEPT_ONE_PARAMETER else []
        params = (drop[0],) if drop else base.params
        title, metrics = base.title, base.metrics
    else:
        candidates = ("method", "n_robots", "comm_radius_m", "formation", "alpha")
        params = tuple(p for p in candidates if p in header and _varies(rows, p))
        title, metrics = experiment, ("coverage_time_s", "completion_time_s", "rms_final")
    params += tuple(c for c in extra if c not in params and _varies(rows, c))
    # Results written before a metric existed (swarm coverage) have no column for it.
    return Spec(title, params, tuple(m for m in metrics if m in header))


def _table(rows: list[Row], spec: Spec) -> list[str]:
    times = [m for m in spec.metrics if m in TIME_METRICS]
    head = [LABELS.get(p, p) for p in spec.params] + ["n"] + [LABELS.get(m, m) for m in spec.metrics]
    head += [f"never reached {TIME_METRICS[m]}" for m in times]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, members in _group(rows, spec.params).items():
        cells = [_value_text(v) for v in key] + [str(len(members))]
        cells += [_stats_text(Stats.of(r.get(m) for r in members), m) for m in spec.metrics]
        cells += [str(sum(r.get(m) is None for r in members)) for m in times]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _never_reached(rows: list[Row], spec: Spec) -> list[str]:
    lines = []
    for metric in (m for m in spec.metrics if m in TIME_METRICS):
        missing = sum(r.get(metric) is None for r in rows)
        lines.append(f"{missing} of {len(rows)} runs never reached {TIME_METRICS[metric]}.")
    return lines


def _safety_line(rows: list[Row]) -> str:
    """Collisions, closest approach, the robots' speed and the simulation's, measured in every
    experiment."""
    collisions = [r["collisions"] for r in rows if r.get("collisions") is not None]
    separations = [r["min_separation_m"] for r in rows if r.get("min_separation_m") is not None]
    robot_speed, fast = Stats.of(r.get("mean_speed_mps") for r in rows), Stats.of(r.get("fast_fraction") for r in rows)
    speed = Stats.of(r.get("sim_speed") for r in rows)
    parts = [f"{len(rows)} runs"]
    if collisions:
        parts.append(f"{int(sum(collisions))} collisions in all")
    if separations:
        parts.append(f"closest approach {min(separations):.2f} m")
    if robot_speed.count and fast.count:
        parts.append(f"robots' mean speed {robot_speed.mean:.2f} m/s, {fast.mean:.0%} of their steps at 0.9 V_max or more")
    if speed.count:
        parts.append(f"mean simulation speed {speed.mean:.1f}× real time")
    return "; ".join(parts) + "."


def _robot_counts(rows: list[Row]) -> str:
    """The N_R of the runs, because the paper's r_C table is for N_R = 20 only."""
    return ", ".join(_value_text(n) for n in sorted({r["n_robots"] for r in rows if r.get("n_robots") is not None}))


def _paper_table(rows: list[Row]) -> list[str]:
    """Ours beside the paper's, per r_C and start, with the ratio of the means."""
    head = ["r_C (m)", "start"]
    for label in ("coverage time (s)", "RMS_ψ"):
        head += [f"{label}, ours", "paper", "ours / paper"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    radii = sorted({r["comm_radius_m"] for r in rows if r.get("comm_radius_m") is not None} | set(PAPER_COMMS_RADIUS))
    for radius in radii:
        for formation in ("corner", "random"):
            cells = [_value_text(float(radius)), formation]
            for index, metric in enumerate(("coverage_time_s", "rms_final")):
                ours = Stats.of(r.get(metric) for r in rows if r.get("comm_radius_m") == radius and r.get("formation") == formation)
                paper = PAPER_COMMS_RADIUS.get(int(radius), {}).get(formation)
                cells.append(_stats_text(ours, metric))
                cells.append(FORMATS[metric].format(paper[index]) if paper else "—")
                cells.append(f"{ours.mean / paper[index]:.2f}" if paper and ours.count else "—")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def _methods_table(rows: list[Row], params: tuple[str, ...]) -> list[str]:
    """GBP beside the Hybrid PSO baseline, per combination of `params`: mean completion time of
    each (runs that never completed counted apart) and the ratio of the means."""
    head = [LABELS.get(p, p) for p in params] + ["GBP (s)", "GBP never", "Hybrid PSO (s)", "Hybrid PSO never", "GBP / Hybrid PSO"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, members in _group(rows, params).items():
        cells = [_value_text(v) for v in key]
        means = []
        for method in ("gbp", "hybrid-pso"):
            times = [r.get("completion_time_s") for r in members if r.get("method") == method]
            stats = Stats.of(times)
            means.append(stats.mean if stats.count else None)
            cells += [_stats_text(stats, "completion_time_s"), str(sum(t is None for t in times))]
        cells.append(f"{means[0] / means[1]:.2f}" if None not in means else "—")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _codes(directory: Path, rows: list[Row]) -> dict[str, int]:
    """How many runs each code made, from their summary.json (runs without one are left out)."""
    counts: dict[str, int] = {}
    for row in rows:
        path = _run_dir(directory, row) / "summary.json"
        if path.exists():
            text = describe(json.loads(path.read_text()).get("code"))
            counts[text] = counts.get(text, 0) + 1
    return counts


def _run_dir(directory: Path, row: Row) -> Path:
    return directory / "runs" / str(row["run_id"])


def _series(directory: Path, rows: list[Row]) -> list[dict[str, np.ndarray]]:
    found = []
    for row in rows:
        path = _run_dir(directory, row) / "timeseries.csv"
        if path.exists():
            found.append(_read_csv_columns(path))
    return found


def _mean_series(series: list[dict[str, np.ndarray]], column: str) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs on the longest run's time grid; a run counts only where it has data."""
    grid = max((s["time_s"] for s in series), key=len)
    total = np.zeros_like(grid)
    count = np.zeros_like(grid)
    for s in series:
        if column not in s:
            continue
        valid = ~np.isnan(s[column])
        if not valid.any():
            continue
        t, v = s["time_s"][valid], s[column][valid]
        values = np.interp(grid, t, v, left=math.nan, right=math.nan)
        present = ~np.isnan(values)
        total[present] += values[present]
        count[present] += 1
    with np.errstate(invalid="ignore", divide="ignore"):
        return grid, np.where(count > 0, total / count, math.nan)


def _completion_figure(rows: list[Row], x: str, line: str, out: Path) -> Path | None:
    """Completion time against `x`, one line per (`line`, method); None if x does not vary."""
    reached = [r for r in rows if r.get("completion_time_s") is not None]
    if len({r.get(x) for r in reached}) < 2:
        return None
    figure = _canvas()
    axes = figure.add_subplot()
    line_values = sorted({r.get(line) for r in rows}, key=_sort_key)
    colours = _colours(len(line_values))
    for colour, value in zip(colours, line_values):
        for method in sorted({r.get("method") for r in rows}, key=_sort_key):
            members = [r for r in rows if r.get(line) == value and r.get("method") == method]
            xs, means, stds = [], [], []
            for x_value, group in _group(members, (x,)).items():
                stats = Stats.of(r.get("completion_time_s") for r in group)
                if stats.count and x_value[0] is not None:
                    xs.append(x_value[0])
                    means.append(stats.mean)
                    stds.append(stats.std)
            if not xs:
                continue
            axes.errorbar(
                xs, means, yerr=stds, color=colour, linestyle=METHOD_STYLES.get(method, ":"), marker="o",
                capsize=3, label=f"{_value_text(method)}, {_setting_text(line, value)}",
            )
    axes.set_xticks(sorted({r[x] for r in reached if r.get(x) is not None}))
    axes.set_xlabel({"n_robots": "number of robots N_R", "comm_radius_m": "communication radius r_C (m)"}[x])
    axes.set_ylabel("completion time (s)")
    axes.set_title(f"Source seeking: completion time against {LABELS[x].removesuffix(' (m)')} (mean ± std over seeds)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize="small")
    return _save(figure, out)


def _setting_text(column: str, value) -> str:
    unit = " m" if column.endswith("_m") else ""
    return f"{LABELS.get(column, column).removesuffix(' (m)')} = {_value_text(value)}{unit}"


def _colours(n: int) -> list:
    """Distinct colours: qualitative maps up to 20, then evenly spaced on turbo."""
    if n > 20:
        return [colormaps["turbo"](i / (n - 1)) for i in range(n)]
    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i) for i in range(n)]


def _over_time_figure(groups: dict, colours, legend_label, title: str, bound: bool) -> Figure:
    """Coverage and RMS_psi against time, one mean line per group; `bound` adds the
    central-fusion RMS bound dotted, where the runs recorded it."""
    figure = _canvas(figsize=(FIGSIZE[0], FIGSIZE[1] * 1.35))
    coverage_axes, rms_axes = figure.subplots(2, 1, sharex=True)
    for colour, (value, series) in zip(colours, groups.items()):
        time, coverage = _mean_series(series, "coverage")
        coverage_axes.plot(time, coverage, color=colour, label=legend_label(value))
        time, rms = _mean_series(series, "rms")
        rms_axes.plot(time, rms, color=colour, label=legend_label(value))
        if bound:
            time, rms_bound = _mean_series(series, "rms_bound")
            if not np.isnan(rms_bound).all():
                rms_axes.plot(time, rms_bound, color=colour, linestyle=":", linewidth=1.0)
    coverage_axes.set_ylabel("coverage ζ (fraction of cells)")
    coverage_axes.set_ylim(0.0, 1.02)
    rms_axes.set_ylabel("RMS_ψ (field units)")
    rms_axes.set_xlabel("time (s)")
    coverage_axes.set_title(title)
    for axes in (coverage_axes, rms_axes):
        axes.grid(alpha=0.3)
    handles, labels = rms_axes.get_legend_handles_labels()
    if bound and any(line.get_linestyle() == ":" for line in rms_axes.get_lines()):
        handles.append(Line2D([], [], color="black", linestyle=":", linewidth=1.0))
        labels.append("central-fusion bound")
    rms_axes.legend(handles, labels, fontsize="small", ncol=2)
    return figure


def _exploration_figure(directory: Path, rows: list[Row], out: Path) -> Path | None:
    groups = {}
    for (n_robots,), members in _group(rows, ("n_robots",)).items():
        series = _series(directory, members)
        if series:
            groups[n_robots] = series
    if not groups:
        return None
    figure = _over_time_figure(
        groups, _colours(len(groups)), lambda n: f"N_R = {_value_text(n)}",
        "Exploration: coverage and RMS_ψ over time (mean over seeds)", bound=True,
    )
    return _save(figure, out)


def _sweep_figure(directory: Path, rows: list[Row], parameter: str, title: str, out: Path) -> Path | None:
    """Coverage and RMS over time per value of the swept parameter, coloured on a 0..1 map."""
    groups = {}
    for (value,), members in _group(rows, (parameter,)).items():
        series = _series(directory, members)
        if series and isinstance(value, float):
            groups[value] = series
    if not groups:
        return None
    values = list(groups)
    fractions = all(0.0 <= v <= 1.0 for v in values)
    norm = Normalize(0.0, 1.0) if fractions else Normalize(min(values), max(values))
    cmap = colormaps["viridis"]
    name = LABELS.get(parameter, parameter)
    figure = _over_time_figure(
        groups, [cmap(norm(v)) for v in values], lambda v: f"{name} = {_value_text(v)}",
        f"{title}: coverage and RMS_ψ over time (mean over seeds)", bound=False,
    )
    figure.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=figure.axes, label=f"{name} (fraction)" if fractions else name)
    return _save(figure, out)


def _paper_figure(rows: list[Row], out: Path) -> Path:
    """The r_C table as grouped bars: ours (with std) beside the paper's, corner and random."""
    radii = sorted({r["comm_radius_m"] for r in rows if r.get("comm_radius_m") is not None} | set(PAPER_COMMS_RADIUS))
    figure = _canvas(figsize=(FIGSIZE[0] * 1.3, FIGSIZE[1]))
    time_axes, rms_axes = figure.subplots(1, 2)
    width = 0.2
    bars = [("corner", "ours"), ("corner", "paper"), ("random", "ours"), ("random", "paper")]
    colours = {"corner": "tab:blue", "random": "tab:orange"}
    positions = np.arange(len(radii))
    for index, (axes, metric) in enumerate(((time_axes, "coverage_time_s"), (rms_axes, "rms_final"))):
        for slot, (formation, source) in enumerate(bars):
            offsets = positions + (slot - 1.5) * width
            heights, errors, missing = [], [], []
            for radius, x in zip(radii, offsets):
                if source == "paper":
                    paper = PAPER_COMMS_RADIUS.get(int(radius), {}).get(formation)
                    heights.append(paper[index] if paper else math.nan)
                    continue
                group = [r for r in rows if r.get("comm_radius_m") == radius and r.get("formation") == formation]
                stats = Stats.of(r.get(metric) for r in group)
                heights.append(stats.mean)
                errors.append(stats.std if stats.count else 0.0)
                if group and not stats.count:
                    missing.append(x)
            axes.bar(
                offsets, heights, width, yerr=errors or None, capsize=3, color=colours[formation],
                alpha=1.0 if source == "ours" else 0.45, hatch=None if source == "ours" else "//",
                edgecolor="black", linewidth=0.5, label=f"{formation}, {source}",
            )
            for x in missing:
                axes.text(x, 0.0, "never", rotation=90, ha="center", va="bottom", fontsize="x-small")
        axes.set_xticks(positions, [f"{_value_text(float(r))}" for r in radii])
        axes.set_xlabel("communication radius r_C (m)")
        axes.grid(axis="y", alpha=0.3)
    time_axes.set_ylabel("time to full coverage (s)")
    rms_axes.set_ylabel("steady-state RMS_ψ (field units)")
    time_axes.set_title("Coverage time")
    rms_axes.set_title("RMS_ψ at the end of the run")
    figure.legend(*time_axes.get_legend_handles_labels(), loc="outside lower center", ncol=4, fontsize="small")
    figure.suptitle(f"Communication radius: ours (N_R = {_robot_counts(rows)}) against the paper (N_R = 20)")
    return _save(figure, out)


def paths_for(run_dir: str | Path, out_png: str | Path) -> Path:
    """Draw one run's robot paths over its true field (grey) and save them as a PNG.

    Reads run_dir/trajectories.csv and run_dir/summary.json (the world's size), and
    run_dir/field.npy if present; each robot has its own colour, a circle at its start and a
    cross at its end.
    """
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    size = float(summary["scenario"]["world"]["size_m"])
    paths = read_trajectories(run_dir / "trajectories.csv")
    figure = _canvas(figsize=(6.5, 6.2))
    axes = figure.add_subplot()
    field_path = run_dir / "field.npy"
    if field_path.exists():
        image = axes.imshow(
            np.load(field_path), cmap="gray", vmin=0.0, vmax=1.0, origin="lower",
            extent=(0.0, size, 0.0, size), interpolation="nearest",
        )
        figure.colorbar(image, ax=axes, label="true field ψ (0 = source, 1 = high)", shrink=0.85)
    for colour, (robot, xy) in zip(_colours(len(paths)), paths.items()):
        axes.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.2, label=f"robot {robot}")
        axes.plot(*xy[0], marker="o", markersize=7, markerfacecolor="none", markeredgecolor=colour, markeredgewidth=1.5)
        axes.plot(*xy[-1], marker="x", markersize=8, color=colour, markeredgewidth=2.0)
    axes.set_xlim(0.0, size)
    axes.set_ylim(0.0, size)
    axes.set_aspect("equal")
    axes.set_xlabel("x (m)")
    axes.set_ylabel("y (m)")
    details = [METHOD_NAMES.get(summary.get("method"), summary.get("method") or "")]
    if summary.get("n_robots") is not None:
        details.append(f"N_R = {summary['n_robots']}")
    if summary.get("comm_radius_m") is not None:
        details.append(f"r_C = {_value_text(float(summary['comm_radius_m']))} m")
    axes.set_title(f"Robot paths: {run_dir.name}\n({', '.join(d for d in details if d)})", fontsize="medium")
    markers = [
        Line2D([], [], color="black", marker="o", markerfacecolor="none", linestyle="none", label="start"),
        Line2D([], [], color="black", marker="x", markeredgewidth=2.0, linestyle="none", label="end"),
    ]
    if len(paths) <= 8:
        handles = axes.get_legend_handles_labels()[0] + markers
    else:
        handles = [Line2D([], [], color="grey", label="path (one colour per robot)")] + markers
    figure.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 5), fontsize="small")
    return _save(figure, Path(out_png))


def _figures(directory: Path, experiment: str, rows: list[Row], spec: Spec) -> list[tuple[str, Path]]:
    """(caption, path) of every figure the experiment's data supports."""
    out = directory / "figures"
    drawn: list[tuple[str, Path | None]] = []
    if experiment == "source-seeking":
        drawn.append(("Completion time against N_R", _completion_figure(
            rows, "n_robots", "comm_radius_m", out / f"{experiment}_completion_vs_n_robots.png")))
        drawn.append(("Completion time against r_C", _completion_figure(
            rows, "comm_radius_m", "n_robots", out / f"{experiment}_completion_vs_comm_radius.png")))
    elif experiment == "exploration":
        drawn.append(("Coverage and RMS_ψ over time", _exploration_figure(directory, rows, out / f"{experiment}_over_time.png")))
    elif experiment == "comms-radius":
        drawn.append(("Ours against the paper's r_C table", _paper_figure(rows, out / f"{experiment}_vs_paper.png")))
    elif experiment in SWEPT_ONE_PARAMETER:
        name = LABELS.get(spec.params[0], spec.params[0])
        drawn.append((f"Coverage and RMS_ψ over time per {name}", _sweep_figure(
            directory, rows, spec.params[0], spec.title, out / f"{experiment}_over_time.png")))
    first = _run_dir(directory, rows[0])
    trajectories = first / "trajectories.csv"
    if trajectories.exists() and _has_rows(trajectories) and (first / "summary.json").exists():
        drawn.append((f"Robot paths of run {rows[0]['run_id']}", paths_for(first, out / f"{experiment}_paths.png")))
    return [(caption, path) for caption, path in drawn if path is not None]


def write_report(directory: str | Path) -> list[Path]:
    """Write DIR/report.md and DIR/figures/*.png from DIR/results.csv and DIR/runs/; return the
    paths written, report.md first."""
    directory = Path(directory)
    header, rows = read_results(directory)
    by_experiment: dict[str, list[Row]] = {}
    for row in rows:
        by_experiment.setdefault(str(row.get("experiment") or "unnamed"), []).append(row)
    lines = [f"# Experiment report: {directory.resolve().name}", ""]
    lines.append(f"{len(rows)} runs from `results.csv`, experiments: {', '.join(by_experiment) or 'none'}.")
    lines.append("Values are mean ± sample std over seeds and fields; n counts the runs of a row. A time")
    lines.append("is averaged over the runs that reached it; runs that never did are counted apart.")
    lines += ["", "Code: " + "; ".join(f"{count} runs by {text}" for text, count in _codes(directory, rows).items()) + "."]
    written: list[Path] = []
    for experiment, members in by_experiment.items():
        spec = _spec(experiment, header, members)
        lines += ["", f"## {spec.title} (`{experiment}`)", "", _safety_line(members), ""]
        lines += _table(members, spec)
        lines += [""] + _never_reached(members, spec)
        if experiment == "comms-radius":
            lines += ["", f"### Against the paper (ours: N_R = {_robot_counts(members)}; the paper's: N_R = 20)", ""]
            lines += _paper_table(members)
        methods = {r.get("method") for r in members}
        if {"gbp", "hybrid-pso"} <= methods and "completion_time_s" in spec.metrics:
            lines += ["", "### GBP against the Hybrid PSO baseline (perfect sensing, no collision avoidance)", ""]
            lines += _methods_table(members, tuple(p for p in spec.params if p != "method"))
        figures = _figures(directory, experiment, members, spec)
        for caption, path in figures:
            lines += ["", f"![{caption}]({path.relative_to(directory).as_posix()})"]
        written += [path for _, path in figures]
    report = directory / "report.md"
    report.write_text("\n".join(lines) + "\n")
    return [report] + written
