"""Key expressions of a run, namespaced so that two runs on one network never hear each other.

    gbpswarm/<run>/robot/<id>/<layer>   a robot's layer messages (LayerMessage)
    gbpswarm/<run>/clock                the launcher's word to its hosts: stop after a step, done
    gbpswarm/<run>/alive/<id>           a robot's presence (liveliness token)
    gbpswarm/<run>/launcher             the launcher's presence (liveliness token)
    gbpswarm/<run>/telemetry/<host>     what a robot host reports to the launcher
    gbpswarm/<run>/spec                 the run's name and scenario, announced for joiners
"""

from __future__ import annotations

import functools
import re

PREFIX = "gbpswarm"
_RUN_NAME = re.compile(r"^[A-Za-z0-9_.-]+$")


def check_run_name(run: str) -> str:
    """A run name is one key chunk: letters, digits, '_', '.', '-'."""
    if not _RUN_NAME.match(run):
        raise ValueError(f"run name {run!r} must be letters, digits, '_', '.' or '-'")
    return run


def robot_key(run: str, robot_id: int, layer: str) -> str:
    return f"{PREFIX}/{run}/robot/{robot_id}/{layer}"


def robot_messages(run: str) -> str:
    """Every layer message of every robot of the run."""
    return f"{PREFIX}/{run}/robot/*/*"


def parse_robot_key(key: str) -> tuple[str, int, str] | None:
    """(run, robot id, layer) of a robot message key, or None if it is not one."""
    parts = key.split("/")
    if len(parts) != 5 or parts[0] != PREFIX or parts[2] != "robot" or not parts[3].isdigit():
        return None
    return parts[1], int(parts[3]), parts[4]


def clock_key(run: str) -> str:
    return f"{PREFIX}/{run}/clock"


def alive_key(run: str, robot_id: int) -> str:
    return f"{PREFIX}/{run}/alive/{robot_id}"


def launcher_key(run: str) -> str:
    """The launcher's liveliness token: hosts leave when it goes, whatever stopped it."""
    return f"{PREFIX}/{run}/launcher"


def telemetry_key(run: str, host) -> str:
    """A host's telemetry; host "*" subscribes to every host's."""
    return f"{PREFIX}/{run}/telemetry/{host}"


@functools.lru_cache(maxsize=65536)
def matches(key_expr: str, key: str) -> bool:
    """Zenoh-style matching of a concrete key: '*' is one chunk, '**' any number of chunks.
    A run publishes on few distinct keys over and over, hence the cache."""
    return _match(key_expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    if head == "*" or head == chunks[0]:
        return _match(pattern[1:], chunks[1:])
    return False


def host_keys(run: str, robots, host) -> list[str]:
    """What a host of `robots` publishes: their layer messages and presence, and its telemetry."""
    return [f"{PREFIX}/{run}/robot/{robot}/*" for robot in robots] + [alive_key(run, robot) for robot in robots] + [
        telemetry_key(run, host)
    ]
