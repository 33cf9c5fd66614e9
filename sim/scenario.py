"""Scenario files: one TOML file fixes an experiment, and is validated in full before anything runs.

Each TOML table is one frozen section dataclass. The robot-side sections are the parameter classes
of `swarm.config`, so a parameter is declared once; the simulation-side sections below use the same
`param(...)` helper. One generic validator reads the fields' types and metadata (help, range,
choices), so a new parameter is validated and documented in error messages by declaring it.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any, get_type_hints

from swarm.config import GBPParams, GoalParams, InformationParams, PlanningParams, param

from .field import FieldError, load_field

__all__ = [
    "FaultParams",
    "GBPParams",
    "GoalParams",
    "InformationParams",
    "PlanningParams",
    "RadioParams",
    "RobotsParams",
    "RunParams",
    "Scenario",
    "ScenarioError",
    "ScenarioInfo",
    "WorldParams",
    "load_scenario",
    "parse_ids",
    "parse_set_option",
    "scenario_from_dict",
    "with_overrides",
]

PERLIN = "perlin"
FIELD_SUFFIXES = (".npy", ".png")


@dataclasses.dataclass(frozen=True)
class ScenarioInfo:
    """[scenario]: what the run is and the seed that makes it reproducible."""

    name: str = param("", "name of the run; the scenario file's stem when left empty")
    description: str = param("", "one line on what the scenario is for")
    task: str = param(
        "exploration",
        "explore and map the field, or seek its minimum (the source)",
        choices=("exploration", "source_seeking"),
    )
    method: str = param(
        "gbp",
        "the robots' method: the paper's GBP stack, or the Hybrid PSO baseline in the same world",
        choices=("gbp", "hybrid-pso"),
    )
    seed: int = param(0, "seed of every random draw of the run (start positions, failures, drops)", 0, 2**64 - 1)


@dataclasses.dataclass(frozen=True)
class WorldParams:
    """[world]: the square world, its true field psi and what a robot can sense of it."""

    size_m: float = param(200.0, "side of the square world in metres (D)", 0.0, exclusive_minimum=True)
    cell_m: float = param(10.0, "side of a cell in metres (r_D)", 0.0, exclusive_minimum=True)
    field: str = param(
        PERLIN, 'the true field psi: "perlin" or a .npy/.png file, relative to the scenario file'
    )
    field_index: int = param(0, "Perlin base, i.e. which reference environment", 0)
    octaves: int = param(3, "Perlin octaves of the field", choices=(1, 3, 5))
    sensor_radius_m: float = param(
        10.0, "sensor radius r_S in metres: cells whose centre is this close are measured", 0.0,
        exclusive_minimum=True,
    )
    source_threshold: float = param(10 / 255, "psi*: a cell below this value is the source", 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class RobotsParams:
    """[robots]: how many robots, where they start, their size and speed."""

    count: int = param(20, "number of robots N_R", 1)
    formation: str = param(
        "random", "start all in one corner, or at uniformly random positions", choices=("corner", "random")
    )
    radius_m: float = param(1.0, "robot radius r_R in metres", 0.0, exclusive_minimum=True)
    max_speed_mps: float = param(5.0, "maximum speed V_max in m/s", 0.0, exclusive_minimum=True)
    information_periods_s: str = param(
        "",
        "a mixed swarm: each robot's Information period (T_C^I) in seconds, e.g. \"0.5,2\", taken in turn by robot ids"
        " (robot i takes entry i mod the count), each a whole number of run.dt_s; empty: every robot takes"
        " information.period_s",
    )
    clock_offsets_s: str = param(
        "",
        "each robot's clock offset in seconds, e.g. \"0,0.03\", taken in turn by robot ids likewise: under the real-time"
        " clock a robot's rounds start that much later than the swarm's (lockstep runs every robot's rounds"
        " together, so it ignores them); empty: no offsets",
    )


@dataclasses.dataclass(frozen=True)
class RadioParams:
    """[radio]: who hears whom; applied where messages cross between robots."""

    comm_radius_m: float = param(50.0, "communication radius r_C in metres; 0 means robots never talk", 0.0)


@dataclasses.dataclass(frozen=True)
class FaultParams:
    """[faults]: faults injected where messages cross between robots, the same for every transport.

    alpha is the paper's regime: a fraction of the robots, redrawn every step, exchanges no Goal or
    Information messages (they still sense, and Planning keeps talking)."""

    alpha: float = param(0.0, "the paper's communication-failure fraction", 0.0, 1.0)
    drop: float = param(0.0, "probability that any message is lost", 0.0, 1.0)
    drop_information: float = param(0.0, "further loss probability of Information messages", 0.0, 1.0)
    drop_goal: float = param(0.0, "further loss probability of Goal messages", 0.0, 1.0)
    drop_planning: float = param(0.0, "further loss probability of Planning messages", 0.0, 1.0)
    partition_split: int = param(0, "partition: robots with ids below this cannot hear the others (0: none)", 0)
    partition_start_s: float = param(0.0, "when the partition starts, simulated seconds", 0.0)
    partition_end_s: float = param(0.0, "when the partition heals, simulated seconds", 0.0)
    latency_steps: int = param(0, "lockstep clock: steps every message is delayed by", 0)
    jitter_steps: int = param(0, "lockstep clock: up to this many more steps of delay, uniform per message and receiver", 0)
    latency_ms: float = param(0.0, "real-time clock: simulated milliseconds every message is delayed by", 0.0)
    jitter_ms: float = param(0.0, "real-time clock: up to this many more milliseconds, uniform per message", 0.0)
    stall_ms: float = param(0.0, "real-time clock: wall milliseconds every batch of a host's rounds takes longer (a slower CPU)", 0.0)
    stall_robots: str = param("", 'robots whose hosts stall (faults.stall_ms), e.g. "0-9" (empty: every host)')
    crash_robots: str = param("", 'robots that crash, e.g. "3,5" or "0-4" (empty: none)')
    crash_at_s: float = param(0.0, "when they crash, simulated seconds", 0.0)
    restart_after_s: float = param(0.0, "how long they stay down before restarting with their stack reset (0: never)", 0.0)
    biased_robots: str = param("", 'robots whose psi readings are offset by faults.bias, e.g. "0-1" (empty: none)')
    bias: float = param(0.0, "what the biased robots' psi readings are offset by", -1.0, 1.0)
    stuck_robots: str = param("", 'robots whose psi sensor is stuck: it reads the true psi of the cell they start in, everywhere (empty: none)')
    lying_robots: str = param(
        "", 'robots that publish Information messages claiming psi = faults.lie_psi, at the precision of a reading, in every cell they share (empty: none)'
    )
    lie_psi: float = param(0.0, "the psi the lying robots claim", 0.0, 1.0)


@dataclasses.dataclass(frozen=True)
class RunParams:
    """[run]: the clock, when to stop and how often to sample metrics."""

    dt_s: float = param(
        0.1, "simulation step dT in seconds (also the planning period T_C^P)", 0.0, exclusive_minimum=True
    )
    duration_s: float = param(1000.0, "simulated seconds to run at most", 0.0, exclusive_minimum=True)
    stop_when_done: bool = param(True, "source seeking stops when every robot has found the source")
    metrics_period_s: float = param(1.0, "simulated seconds between metric samples", 0.0, exclusive_minimum=True)
    record_period_s: float = param(
        0.5, "simulated seconds between the frames recorded for the replay (plans, goals)", 0.0, exclusive_minimum=True
    )
    replay_robots: int = param(
        50, "robots whose beliefs the replay keeps: every robot up to this many, else this many spread evenly over the ids"
        " (0: none); only their maps travel to the launcher, the metrics come from every robot", 0,
    )
    replay_beliefs_period_s: float = param(
        1.0, "simulated seconds between the beliefs the replay keeps", 0.0, exclusive_minimum=True
    )
    realtime_lead_s: float = param(
        0.2, "real-time clock: the most simulated seconds a process's robots run ahead of a neighbour in another process"
        " that is still talking; beyond it they wait for it, so no neighbour's plan they hold is older", 0.0,
    )


@dataclasses.dataclass(frozen=True)
class Scenario:
    """One experiment: a section per TOML table, plus where it was read from."""

    scenario: ScenarioInfo = ScenarioInfo()
    world: WorldParams = WorldParams()
    robots: RobotsParams = RobotsParams()
    radio: RadioParams = RadioParams()
    faults: FaultParams = FaultParams()
    run: RunParams = RunParams()
    information: InformationParams = InformationParams()
    goal: GoalParams = GoalParams()
    planning: PlanningParams = PlanningParams()
    gbp: GBPParams = GBPParams()
    source: str = dataclasses.field(default="<dict>", compare=False)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """Every value as plain TOML/JSON types, so a run's summary records exactly what ran."""
        return {name: dataclasses.asdict(getattr(self, name)) for name in _SECTIONS}


_SECTIONS: dict[str, type] = {
    name: hint for name, hint in get_type_hints(Scenario).items() if dataclasses.is_dataclass(hint)
}


class ScenarioError(ValueError):
    """A scenario that cannot run, saying where, which key, and what would be allowed."""

    def __init__(self, source: str, key: str | None, value: Any, allowed: str, message: str | None = None):
        self.source = source
        self.key = key
        self.value = value
        self.allowed = allowed
        if message is None:
            message = f"{key} = {_show(value)} is not allowed: {allowed}"
        self._message = message
        super().__init__(f"{source}: {message}")

    def __reduce__(self):
        """Survive pickling, so an error raised in a spawned robot process reaches the launcher intact."""
        return type(self), (self.source, self.key, self.value, self.allowed, self._message)


SHIPPED_DIR = Path(__file__).resolve().parent / "scenarios"


def shipped_scenarios() -> dict[str, str]:
    """Name -> description of the scenarios that ship with the package (`gbpswarm run NAME`)."""
    return {path.stem: file_description(path, "scenario") for path in sorted(SHIPPED_DIR.glob("*.toml"))}


def file_description(path: Path, table: str) -> str:
    """The `description` of a TOML file's `table`, or "" if it has none or cannot be read."""
    try:
        return str(tomllib.loads(path.read_text(encoding="utf-8")).get(table, {}).get("description", ""))
    except (OSError, tomllib.TOMLDecodeError):
        return ""


def find_scenario(text: str) -> Path:
    """The scenario file `text` names: a file if there is one, else the shipped scenario of that
    name (`demo`), else the path as given, for `load_scenario` to say what is wrong with it."""
    path = Path(text)
    if path.is_file() or path.suffix or len(path.parts) > 1:
        return path
    shipped = SHIPPED_DIR / f"{text}.toml"
    return shipped if shipped.is_file() else path


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file, or a shipped scenario by its name (`"exploration"`), as
    the CLI takes them (`find_scenario`); relative field paths are read from the file's folder."""
    path = find_scenario(str(path))
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(source, None, None, "an existing scenario file", _missing_file(path)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(source, None, None, "a readable UTF-8 TOML file", f"cannot be read: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(source, None, None, "valid TOML", _syntax_message(text, exc)) from None
    if not data:
        raise ScenarioError(
            source, None, None, "at least one table of settings",
            "holds no settings (every default would run): start from a shipped scenario (`gbpswarm scenarios` lists them)",
        )
    scenario = scenario_from_dict(data, source=source, base_dir=path.parent)
    if not scenario.scenario.name:
        scenario = dataclasses.replace(scenario, scenario=dataclasses.replace(scenario.scenario, name=path.stem))
    return scenario


def scenario_from_dict(data: dict, source: str = "<dict>", base_dir: str | Path | None = None) -> Scenario:
    """Validate a parsed scenario; missing tables and keys take their defaults.

    `base_dir` is where relative field paths are read from (the current folder when None).
    """
    sections = {}
    for name, table in data.items():
        cls = _section_class(source, name, table)
        sections[name] = _build_section(source, name, cls, table)
    scenario = Scenario(**sections, source=source)
    return _check_across_sections(scenario, Path.cwd() if base_dir is None else Path(base_dir))


def with_overrides(scenario: Scenario, overrides: Mapping[str, Any]) -> Scenario:
    """A new validated scenario with "section.key" values replaced.

    String values are converted to the field's type, as given on a command line; a relative
    `world.field` path given here is read from the current folder, not the scenario's.
    """
    data = scenario.to_dict()
    for dotted, value in overrides.items():
        section, dot, key = dotted.partition(".")
        if not dot or not key:
            raise ScenarioError(
                scenario.source, dotted, value, "section.key, e.g. faults.alpha",
                f"{dotted!r} is not of the form section.key (e.g. faults.alpha)",
            )
        cls = _section_class(scenario.source, section, {})
        f = _field_of(scenario.source, section, cls, key)
        type_ = get_type_hints(cls)[key]
        if isinstance(value, str) and type_ is not str:
            value = _from_text(scenario.source, dotted, value, type_, f.metadata)
        data[section][key] = value
    return scenario_from_dict(data, source=scenario.source, base_dir=Path.cwd())


def parse_set_option(text: str) -> tuple[str, str]:
    """Split a command-line "section.key=value" into its key and its value, still a string."""
    key, eq, value = text.partition("=")
    key = key.strip()
    if not eq or not key:
        raise ScenarioError("--set", text, None, "section.key=value", f"{text!r} is not of the form section.key=value")
    return key, value


def _section_class(source: str, name: str, table: Any) -> type:
    if name in _SECTIONS:
        if not isinstance(table, dict):
            raise ScenarioError(source, name, table, f"a table, written [{name}]")
        return _SECTIONS[name]
    known = ", ".join(f"[{s}]" for s in _SECTIONS)
    allowed = f"one of the tables {known}"
    owners = [s for s, cls in _SECTIONS.items() if name in {f.name for f in dataclasses.fields(cls)}]
    if not isinstance(table, dict) and owners:
        message = f"{name} = {_show(table)} is outside any table; put it under [{owners[0]}]"
        raise ScenarioError(source, name, table, allowed, message)
    close = difflib.get_close_matches(name, list(_SECTIONS), n=1)
    hint = f"did you mean [{close[0]}]? " if close else ""
    message = f"[{name}] is not a known table; {hint}the known tables are {known}"
    raise ScenarioError(source, name, table, allowed, message)


def _field_of(source: str, section: str, cls: type, key: str) -> dataclasses.Field:
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    if key in by_name:
        return by_name[key]
    known = ", ".join(by_name)
    close = difflib.get_close_matches(key, list(by_name), n=1)
    owners = [s for s, other in _SECTIONS.items() if key in {f.name for f in dataclasses.fields(other)}]
    if owners:
        hint = f"it belongs under [{owners[0]}] ({owners[0]}.{key}); "
    else:
        hint = f"did you mean {section}.{close[0]}? " if close else ""
    raise ScenarioError(
        source, f"{section}.{key}", None, f"one of the keys {known}",
        f"{section}.{key} is not a known key; {hint}the keys of [{section}] are {known}",
    )


def _build_section(source: str, section: str, cls: type, table: dict) -> Any:
    hints = get_type_hints(cls)
    values = {}
    for key, value in table.items():
        f = _field_of(source, section, cls, key)
        values[key] = _check_value(source, f"{section}.{key}", value, hints[key], f.metadata)
    return cls(**values)


def _check_value(source: str, key: str, value: Any, type_: type, meta: Mapping[str, Any]) -> Any:
    """The one validator: type (bool is not a number, int is a float), finiteness, choices, range."""
    is_number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if type_ is bool:
        ok = isinstance(value, bool)
    elif type_ is int:
        ok = is_number and isinstance(value, int)
    elif type_ is float:
        ok = is_number and math.isfinite(value)
        value = float(value) if ok else value
    elif type_ is str:
        ok = isinstance(value, str)
    else:
        raise TypeError(f"{key}: scenario fields must be bool, int, float or str, not {type_}")
    choices = meta.get("choices")
    if ok and choices is not None:
        ok = value in choices
    lo, hi = meta.get("minimum"), meta.get("maximum")
    if ok and lo is not None:
        ok = value > lo if meta.get("exclusive_minimum") else value >= lo
    if ok and hi is not None:
        ok = value <= hi
    if not ok:
        raise ScenarioError(source, key, value, _allowed(type_, meta))
    return value


def _from_text(source: str, key: str, text: str, type_: type, meta: Mapping[str, Any]) -> Any:
    """Convert a command-line string; the value is range-checked afterwards like any other."""
    word = text.strip().lower()
    try:
        if type_ is bool:
            return {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}[word]
        return type_(word)
    except (KeyError, ValueError):
        raise ScenarioError(source, key, text, _allowed(type_, meta)) from None


def parse_ids(text: str) -> list[int]:
    """'3-5', '3,4,5' or '1,4-6' as a sorted list of ids; empty text: none. ValueError otherwise."""
    ids: set[int] = set()
    for part in filter(None, (p.strip() for p in text.split(","))):
        first, _, last = part.partition("-")
        low, high = int(first), int(last or first)
        if low < 0 or high < low:
            raise ValueError(part)
        ids.update(range(low, high + 1))
    return sorted(ids)


def format_ids(ids) -> str:
    """Ids as `parse_ids` reads them, runs as ranges: [0, 1, 2, 5] is '0-2,5'."""
    ids = sorted(set(ids))
    parts, start = [], 0
    for i in range(1, len(ids) + 1):
        if i == len(ids) or ids[i] != ids[i - 1] + 1:
            parts.append(str(ids[start]) if i - 1 == start else f"{ids[start]}-{ids[i - 1]}")
            start = i
    return ",".join(parts)


# Robots start at least this many radii apart. Placed one at a time at random, robots that far
# apart jam at about 0.547 of the area covered by disks of that diameter; a swarm denser than
# RANDOM_START_DENSITY of it is refused rather than left searching for room.
START_SPACING_RADII = 4.0
RANDOM_START_DENSITY = 0.4


def _check_start_room(scenario: Scenario) -> None:
    """The swarm fits its world in the formation asked for, or the run is refused at once."""
    robots, size, source = scenario.robots, scenario.world.size_m, scenario.source
    if size <= 2.0 * robots.radius_m:
        raise ScenarioError(source, "world.size_m", size, f"more than a robot's diameter, 2 robots.radius_m = {2.0 * robots.radius_m:g} m")
    spacing = START_SPACING_RADII * robots.radius_m
    if robots.formation == "corner":
        most = int(size // spacing) ** 2
        where = f"the corner formation's square block, robots {spacing:g} m apart"
    else:
        side = size - 2.0 * robots.radius_m + spacing
        most = int(RANDOM_START_DENSITY * side**2 / (math.pi * spacing**2 / 4.0))
        where = f"random starts at least {spacing:g} m apart"
    if robots.count > most:
        raise ScenarioError(
            source, "robots.count", robots.count,
            f"at most {most} robots for {where} in a {size:g} m world (or a larger world.size_m)",
        )


def _per_robot(scenario: Scenario, text: str, default: float) -> list[float]:
    """A per-robot list of `[robots]` (`information_periods_s`, `clock_offsets_s`): one value
    per robot id, the entries taken in turn; `default` for every robot when empty."""
    entries = [float(entry) for entry in text.split(",")] if text.strip() else [default]
    return [entries[robot % len(entries)] for robot in range(scenario.robots.count)]


def information_periods_s(scenario: Scenario) -> list[float]:
    """Each robot's Information period, by robot id."""
    return _per_robot(scenario, scenario.robots.information_periods_s, scenario.information.period_s)


def clock_offsets_s(scenario: Scenario) -> list[float]:
    """Each robot's clock offset under the real-time clock, by robot id."""
    return _per_robot(scenario, scenario.robots.clock_offsets_s, 0.0)


def _check_per_robot(scenario: Scenario) -> None:
    robots, dt = scenario.robots, scenario.run.dt_s
    for key, text, what in (
        ("robots.information_periods_s", robots.information_periods_s, f"positive whole numbers of run.dt_s = {dt:g} s"),
        ("robots.clock_offsets_s", robots.clock_offsets_s, "seconds, none negative"),
    ):
        try:
            values = [float(entry) for entry in text.split(",")] if text.strip() else []
        except ValueError:
            values = [-1.0]
        periods = key == "robots.information_periods_s"
        bad = [v for v in values if not math.isfinite(v) or v < 0 or (periods and (v <= 0 or not math.isclose(v / dt, round(v / dt), rel_tol=1e-9)))]
        if bad:
            raise ScenarioError(
                scenario.source, key, text,
                f"a comma-separated list of {what}, e.g. \"{'0.5,2' if periods else '0,0.03'}\"",
            )


def _check_across_sections(scenario: Scenario, base_dir: Path) -> Scenario:
    """Rules that tie keys together, and the field file, which must exist before the run starts."""
    _check_per_robot(scenario)
    for key in ("crash_robots", "biased_robots", "stuck_robots", "lying_robots", "stall_robots"):
        text = getattr(scenario.faults, key)
        try:
            ids = parse_ids(text)
        except ValueError:
            ids = [-1]
        if ids and (ids[0] < 0 or ids[-1] >= scenario.robots.count):
            raise ScenarioError(
                scenario.source, f"faults.{key}", text, f"robot ids from 0 to {scenario.robots.count - 1}, e.g. \"3,5\" or \"0-4\"",
            )
    _check_start_room(scenario)
    run = scenario.run
    if run.duration_s < run.dt_s:
        raise ScenarioError(scenario.source, "run.duration_s", run.duration_s, f"at least one step, run.dt_s = {run.dt_s:g} s")
    world = scenario.world
    cells = world.size_m / world.cell_m
    if round(cells) < 1 or not math.isclose(cells, round(cells), rel_tol=1e-9):
        raise ScenarioError(
            scenario.source, "world.size_m", world.size_m,
            f"a whole multiple of world.cell_m = {world.cell_m:g} (the world is split into square cells of side r_D)",
        )
    if world.field == PERLIN:
        return scenario
    path = Path(world.field).expanduser()
    path = (path if path.is_absolute() else base_dir / path).resolve()
    if path.suffix.lower() not in FIELD_SUFFIXES or not path.is_file():
        raise ScenarioError(
            scenario.source, "world.field", world.field,
            f'"{PERLIN}" or an existing .npy or .png file (relative paths are read from {base_dir}); {path} is not one',
        )
    try:
        load_field(path)
    except FieldError as error:
        raise ScenarioError(
            scenario.source, "world.field", world.field, "a field file gbpswarm can read",
            f"world.field = {_show(world.field)} cannot be used: {error}",
        ) from None
    return dataclasses.replace(scenario, world=dataclasses.replace(world, field=str(path)))


def _allowed(type_: type, meta: Mapping[str, Any]) -> str:
    """Words for what a field accepts, built from its metadata so they never drift from the check."""
    choices = meta.get("choices")
    if choices is not None:
        what = "one of " + ", ".join(_show(c) for c in choices)
    else:
        what = {bool: "true or false", int: "a whole number", float: "a number", str: "a string"}[type_]
        lo, hi = (_bound(meta.get(end)) for end in ("minimum", "maximum"))
        if lo is not None and hi is not None:
            low = f"greater than {lo} and at most" if meta.get("exclusive_minimum") else f"from {lo} to"
            what += f" {low} {hi}"
        elif lo is not None:
            what += f" greater than {lo}" if meta.get("exclusive_minimum") else f" of at least {lo}"
        elif hi is not None:
            what += f" of at most {hi}"
    help_text = meta.get("help")
    return f"{what} ({help_text})" if help_text else what


def _bound(value: float | int | None) -> str | None:
    """A range's end as a message shows it: whole numbers in full, others shortest."""
    return None if value is None else str(value) if isinstance(value, int) else f"{value:g}"


def _show(value: Any) -> str:
    """A value as it would be written in TOML, so messages quote what the user typed."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return repr(value)


def _syntax_message(text: str, exc: tomllib.TOMLDecodeError) -> str:
    match = re.search(r"at line (\d+)", str(exc))
    if not match:
        return f"is not valid TOML: {exc}"
    number = int(match.group(1))
    lines = text.splitlines()
    line = lines[number - 1].strip() if number <= len(lines) else ""
    return f"line {number} is not valid TOML: {exc}: {line}"


def _missing_file(path: Path) -> str:
    """Point at the nearest existing scenario, since a missing file is most often a typo."""
    message = "no such scenario file"
    if path.parent.is_dir():
        close = difflib.get_close_matches(path.name, [p.name for p in path.parent.glob("*.toml")], n=1)
        if close:
            return message + f"; did you mean {path.parent / close[0]}?"
    return message + f" or shipped scenario (shipped: {', '.join(shipped_scenarios())}; `gbpswarm scenarios` lists them)"
