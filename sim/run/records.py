"""The control records that hosts, launcher and viewers exchange besides robot messages: a
host's step and final reports (telemetry), the launcher's clock and its run announcement (spec).

Anything may arrive on a key from the network, so each record is checked for the fields, types
and shapes its reader uses before it is used; a record that fails is a `RecordError`, which
readers drop; the launcher and the hosts count them by kind (TELEMETRY, CLOCK), as robot
messages are.
"""

from __future__ import annotations

import numpy as np

from transport.keys import check_run_name

from ..world.metrics import BeliefFigures

TELEMETRY, CLOCK = "telemetry", "clock"
FINAL_COUNTERS = (
    "messages_sent", "bytes_sent", "deliveries", "deliveries_dropped", "messages_withheld", "non_finite_messages", "clock_rounds",
    "late_rounds", "waited_rounds",
)


class RecordError(ValueError):
    """A record that is not what its key carries."""


def _whole(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise RecordError(f"{name} must be a whole number of at least {minimum}")
    return value


def _number(value, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value < 0:
        raise RecordError(f"{name} must be a finite number of at least 0")
    return float(value)


def _array(record: dict, name: str, shape: tuple, kind: str) -> np.ndarray:
    """record[name] as an array of `shape` (None: any length) whose dtype is of `kind` ("i" or
    "f"); a float array must be finite."""
    value = record.get(name)
    if not isinstance(value, np.ndarray) or value.dtype.kind not in (kind if kind == "f" else "iu"):
        raise RecordError(f"{name} must be an array of {'numbers' if kind == 'f' else 'whole numbers'}")
    if value.ndim != len(shape) or any(want is not None and got != want for got, want in zip(value.shape, shape)):
        raise RecordError(f"{name} has shape {value.shape}, not {shape}")
    if kind == "f" and not np.isfinite(value).all():
        raise RecordError(f"{name} holds a non-finite number")
    return value


def _together(record: dict, names: tuple[str, ...]) -> bool:
    """Whether the fields are there; some without the others is an error."""
    present = [name in record for name in names]
    if any(present) and not all(present):
        raise RecordError(f"{', '.join(names[:-1])} and {names[-1]} come together")
    return all(present)


def step_record(record: dict, n_robots: int, n_cells: int) -> dict:
    """A host's report of a step: its robots' ids, positions, and at times their plans and goals,
    the metric figures of their beliefs, and the beliefs the replay keeps of some of them."""
    _whole(record.get("host"), "host", 0)
    _whole(record.get("step"), "step", -1)
    robots = _array(record, "robots", (None,), "i")
    if robots.size and (robots.min() < 0 or robots.max() >= n_robots or np.unique(robots).size != robots.size):
        raise RecordError(f"robots must be distinct ids from 0 to {n_robots - 1}")
    r = robots.size
    _array(record, "positions", (r, 2), "f")
    if _together(record, ("plans", "goals")):
        _array(record, "plans", (r, None, 2), "f")
        _array(record, "goals", (r, 2), "f")
    packed = -(-n_cells // 8)
    if _together(record, FIGURES):
        _array(record, "visited_cells", (r,), "i")
        _array(record, "squared_error", (r,), "f")
        _array(record, "knows_source", (r,), "i")
        if _array(record, "visited_by_any", (packed,), "i").dtype != np.uint8:
            raise RecordError("visited_by_any must be bytes (uint8)")
        if record["visited_cells"].size and not (0 <= record["visited_cells"].min() and record["visited_cells"].max() <= n_cells):
            raise RecordError(f"visited_cells must be counts from 0 to {n_cells}")
    if _together(record, BELIEFS):
        kept = _array(record, "belief_robots", (None,), "i")
        if not np.isin(kept, robots).all() or np.unique(kept).size != kept.size:
            raise RecordError("belief_robots must be distinct robots of the report")
        for name, shape in (("psi_levels", (kept.size, n_cells)), ("visited_bits", (kept.size, packed))):
            if _array(record, name, shape, "i").dtype != np.uint8:
                raise RecordError(f"{name} must be bytes (uint8)")
    return record


# A step report's metric figures, and the beliefs the replay keeps.
FIGURES = ("visited_cells", "squared_error", "knows_source", "visited_by_any")
BELIEFS = ("belief_robots", "psi_levels", "visited_bits")
STEP_ROWS = ("robots", "positions", "plans", "goals", "visited_cells", "squared_error", "knows_source")


def figure_fields(figures: BeliefFigures) -> dict:
    """A step report's fields for the metric figures of its robots' beliefs."""
    return {
        "visited_cells": figures.visited_cells,
        "squared_error": figures.squared_error,
        "knows_source": figures.knows_source.astype(np.uint8),
        "visited_by_any": np.packbits(figures.visited_by_any),
    }


def step_figures(record: dict, n_cells: int) -> BeliefFigures | None:
    """The metric figures a (checked) step report carries, if it carries them."""
    if "visited_cells" not in record:
        return None
    return BeliefFigures(
        record["robots"], record["visited_cells"], record["squared_error"], record["knows_source"].astype(bool),
        np.unpackbits(record["visited_by_any"].astype(np.uint8), count=n_cells).astype(bool),
    )


def step_rows(record: dict, keep: np.ndarray) -> dict:
    """The step report with only the robots (rows) that `keep` marks. What belongs to all its
    robots at once, the cells any of them visited and the beliefs the replay keeps, goes with
    the rest: it cannot be told apart by robot, and the first report of a robot stands."""
    rows = {key: value[keep] if key in STEP_ROWS else value for key, value in record.items() if key not in BELIEFS}
    if "visited_by_any" in rows:
        rows["visited_by_any"] = np.zeros_like(rows["visited_by_any"])
    return rows


def final_record(record: dict, n_robots: int) -> dict:
    """A host's last report: each of its robots' traffic counters, and the host's own."""
    _whole(record.get("host"), "host", 0)
    final = record.get("final")
    if not isinstance(final, dict) or not final:
        raise RecordError("final must map robot ids to their counters")
    for robot, counters in final.items():
        if not (isinstance(robot, str) and robot.isdigit() and int(robot) < n_robots) or not isinstance(counters, dict):
            raise RecordError(f"final must map robot ids from 0 to {n_robots - 1} to their counters")
        for name in FINAL_COUNTERS:
            _whole(counters.get(name), f"final.{robot}.{name}", 0)
        for name in ("longest_late_s", "longest_lead_s"):
            _number(counters.get(name), f"final.{robot}.{name}")
        by_layer = counters.get("bytes_sent_by_layer")
        if not isinstance(by_layer, dict):
            raise RecordError(f"final.{robot}.bytes_sent_by_layer must map layers to bytes")
        for layer, count in by_layer.items():
            _whole(count, f"final.{robot}.bytes_sent_by_layer.{layer}", 0)
    _whole(record.get("messages_rejected"), "messages_rejected", 0)
    seconds = record.get("time_by_layer_s")
    if not isinstance(seconds, dict):
        raise RecordError("time_by_layer_s must map layers to seconds")
    for layer, spent in seconds.items():
        _number(spent, f"time_by_layer_s.{layer}")
    if not isinstance(record.get("process"), str):
        raise RecordError("process must be a string")
    _number(record.get("peak_rss_kib"), "peak_rss_kib")
    _number(record.get("compile_s"), "compile_s")
    rejected = record.get("records_rejected")
    if not isinstance(rejected, dict):
        raise RecordError("records_rejected must map kinds to counts")
    for kind, count in rejected.items():
        _whole(count, f"records_rejected.{kind}", 0)
    return record


def telemetry_record(record: dict, n_robots: int, n_cells: int) -> dict:
    """A step or a final report."""
    return final_record(record, n_robots) if "final" in record else step_record(record, n_robots, n_cells)


def clock_record(record: dict) -> dict:
    """The launcher's word to its hosts: {"stop_after": step} (stop after that step) or
    {"done": True} (the launcher has what it needs; leave)."""
    if set(record) == {"stop_after"}:
        _whole(record["stop_after"], "stop_after", -1)
        return record
    if record == {"done": True}:
        return record
    raise RecordError('a clock record is {"stop_after": step} or {"done": true}')


def spec_record(record: dict) -> dict:
    """The launcher's announcement: the run's name, its scenario (checked where it is read) and
    the real-time speed (0: lockstep)."""
    for name in ("run", "source"):
        if not isinstance(record.get(name), str) or not record[name]:
            raise RecordError(f"{name} must be a string")
    try:
        check_run_name(record["run"])
    except ValueError as error:
        raise RecordError(str(error)) from None
    if not isinstance(record.get("scenario"), dict):
        raise RecordError("scenario must be a table of sections")
    _number(record.get("realtime_speed"), "realtime_speed")
    return record
