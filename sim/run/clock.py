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
from transport.link import SendersReached


class Host(Protocol):
    """What a clock asks of the robot host it runs for."""

    def may_start(self, round_index: int) -> bool:
        """Whether the run goes on to round `round_index`."""
        ...

    async def open_round(self, round_index: int) -> bool:
        """Lockstep: True once the host may run round `round_index`, False if the run ends."""
        ...

    def tick_of(self, robot: Robot, round_index: int, reach_back_rounds: int | None) -> Tick:
        """The robot's round `round_index`, ready to run (`Tick`)."""
        ...

    async def neighbours_reach(self, round_index: int) -> SendersReached:
        """Real time: once every robot of another process that this host's robots heard in
        their last round has sent round `round_index`, or has fallen silent, or the run ends,
        the newest round of the furthest behind of them still talking, and whether it waited."""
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
        return self.host.tick_of(robot, round_index, None)


class Lateness:
    """How far each robot fell behind its clock: its rounds on a clock (`rounds`), those that
    started more than a round late (`late_rounds`), those of them that had waited for a
    neighbour in another process (`waited_rounds`), and the most simulated seconds any of its rounds was
    late by (`longest_s`); and the most simulated seconds it ran ahead of a neighbour in another
    process (`longest_lead_s`: how old that neighbour's word was)."""

    def __init__(self):
        self.rounds: Counter[int] = Counter()
        self.late_rounds: Counter[int] = Counter()
        self.waited_rounds: Counter[int] = Counter()
        self.longest_s: dict[int, float] = {}
        self.longest_lead_s: dict[int, float] = {}

    def note(self, robot_id: int, late_s: float, round_s: float, lead_s: float = 0.0, waited: bool = False) -> None:
        """A round of the robot that started `late_s` simulated seconds late (0: on time),
        `lead_s` ahead of its furthest behind neighbour in another process, after waiting for
        such neighbours if `waited`."""
        self.rounds[robot_id] += 1
        if late_s > round_s:
            self.late_rounds[robot_id] += 1
            if waited:
                self.waited_rounds[robot_id] += 1
        if late_s > self.longest_s.get(robot_id, 0.0):
            self.longest_s[robot_id] = late_s
        if lead_s > self.longest_lead_s.get(robot_id, 0.0):
            self.longest_lead_s[robot_id] = lead_s


class RealtimeClock:
    """Round g of a robot with clock offset o starts at (o + g round_s) / speed wall seconds
    after the first round of the host, round_s = dT / N_I; a late round starts at once, and its
    lateness is noted (`Lateness`).

    A host runs at most `lead_rounds` ahead of the neighbours its robots hear from other
    processes: before a round it waits for each that is further behind and still talking
    (`Host.neighbours_reach`). Without that bound a host on a busier CPU drifts seconds behind
    the others, and their plans reach each other too old to keep them apart; with it a plan
    that comes from another process is at most that much older than one of the round before,
    and is moved on in time. Waiting costs the host its timeliness (the wait counts as
    lateness), never its neighbours' safety."""

    def __init__(self, host: Host, offsets_s: list[float], round_s: float, speed: float, lead_rounds: int):
        self.host = host
        self.offsets_s = offsets_s
        self.round_s = round_s
        self.speed = speed
        self.lead_rounds = lead_rounds
        self.lateness = Lateness()
        self._next: dict[int, int] = {}
        self._started: float | None = None
        self._reached: dict[int, asyncio.Future] = {}

    async def tick(self, robot: Robot) -> Tick | None:
        host = self.host
        round_index = self._next.get(robot.robot_id, 0)
        self._next[robot.robot_id] = round_index + 1
        if not host.may_start(round_index):
            return None
        loop = asyncio.get_running_loop()
        if self._started is None:
            self._started = loop.time()
        due = self._started + (self.offsets_s[robot.robot_id] + round_index * self.round_s) / self.speed
        if due > loop.time():
            await asyncio.sleep(due - loop.time())
        reached = await self._neighbours_reach(round_index - 1 - self.lead_rounds)
        if not host.may_start(round_index):
            return None
        lead_s = 0.0 if reached.slowest is None else max(0, round_index - 1 - reached.slowest) * self.round_s
        self.lateness.note(robot.robot_id, max(0.0, (loop.time() - due) * self.speed), self.round_s, lead_s, reached.waited)
        return host.tick_of(robot, round_index, self.lead_rounds)

    async def _neighbours_reach(self, round_index: int) -> SendersReached:
        """`Host.neighbours_reach`, once for the host's robots that start the same round."""
        reached = self._reached.get(round_index)
        if reached is None:
            reached = self._reached[round_index] = asyncio.ensure_future(self.host.neighbours_reach(round_index))
            self._reached.pop(round_index - 2, None)
        return await reached
