"""The clocks that give each robot of a host its rounds (`swarm.robot.Clock`).

Lockstep: round g of every robot of the host starts once the host holds every message of round
g - 1, so the host's robots run each round as one batch and the results depend only on the
scenario and seed. Real time: each robot's rounds follow the wall clock, shifted by its own
clock offset, and run with whatever messages have arrived.
"""

from __future__ import annotations

import asyncio
from collections import Counter
from typing import Protocol

from swarm.robot import Robot, Tick


class Host(Protocol):
    """What a clock asks of the robot host it runs for."""

    def may_start(self, round_index: int) -> bool:
        """Whether the run goes on to round `round_index`."""
        ...

    async def open_round(self, round_index: int) -> bool:
        """Lockstep: True once the host may run round `round_index`, False if the run ends."""
        ...

    def tick_of(self, robot: Robot, round_index: int, realtime: bool) -> Tick:
        """The robot's round `round_index`, ready to run."""
        ...


class LockstepClock:
    """Rounds are never late: each waits for the one before (`Lateness` stays empty)."""

    def __init__(self, host: Host):
        self.host = host
        self.lateness = Lateness()
        self._next: dict[int, int] = {}
        self._opening: dict[int, asyncio.Future] = {}

    async def tick(self, robot: Robot) -> Tick | None:
        round_index = self._next.get(robot.robot_id, 0)
        self._next[robot.robot_id] = round_index + 1
        opening = self._opening.get(round_index)
        if opening is None:
            opening = self._opening[round_index] = asyncio.ensure_future(self.host.open_round(round_index))
            self._opening.pop(round_index - 2, None)
        if not await opening:
            return None
        return self.host.tick_of(robot, round_index, realtime=False)


class Lateness:
    """How far each robot fell behind its clock: its rounds on a clock (`rounds`), those that
    started more than a round late (`late_rounds`), and the most simulated seconds any of its
    rounds was late by (`longest_s`)."""

    def __init__(self):
        self.rounds: Counter[int] = Counter()
        self.late_rounds: Counter[int] = Counter()
        self.longest_s: dict[int, float] = {}

    def note(self, robot_id: int, late_s: float, round_s: float) -> None:
        """A round of the robot that started `late_s` simulated seconds late (0: on time)."""
        self.rounds[robot_id] += 1
        if late_s > round_s:
            self.late_rounds[robot_id] += 1
        if late_s > self.longest_s.get(robot_id, 0.0):
            self.longest_s[robot_id] = late_s


class RealtimeClock:
    """Round g of a robot with clock offset o starts at (o + g round_s) / speed wall seconds
    after the first round of the host, round_s = dT / N_I; a late round starts at once, and its
    lateness is noted (`Lateness`)."""

    def __init__(self, host: Host, offsets_s: list[float], round_s: float, speed: float):
        self.host = host
        self.offsets_s = offsets_s
        self.round_s = round_s
        self.speed = speed
        self.lateness = Lateness()
        self._next: dict[int, int] = {}
        self._started: float | None = None

    async def tick(self, robot: Robot) -> Tick | None:
        host = self.host
        round_index = self._next.get(robot.robot_id, 0)
        self._next[robot.robot_id] = round_index + 1
        if not host.may_start(round_index):
            return None
        loop = asyncio.get_running_loop()
        if self._started is None:
            self._started = loop.time()
        delay = self._started + (self.offsets_s[robot.robot_id] + round_index * self.round_s) / self.speed - loop.time()
        if delay > 0:
            await asyncio.sleep(delay)
        self.lateness.note(robot.robot_id, max(0.0, -delay * self.speed), self.round_s)
        return host.tick_of(robot, round_index, realtime=True)
