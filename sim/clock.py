"""The lockstep clock: a round starts when every actor has finished the previous one."""

from __future__ import annotations

import asyncio

from swarm.robot import Tick


class LockstepClock:
    """Releases rounds to the actors of robots and waits for all of them to finish each one.

    Rounds are numbered; an actor that asks late for a round already released gets it at once.
    """

    def __init__(self, actor_ids):
        self.actor_ids = set(actor_ids)
        loop = asyncio.get_running_loop()
        self._released: asyncio.Future = loop.create_future()
        self._done: asyncio.Future = loop.create_future()
        self._generation = 0
        self._seen: dict[int, int] = {}
        self._tick: Tick | None = None
        self._remaining = 0

    async def tick(self, actor_id: int) -> Tick | None:
        while self._seen.get(actor_id, 0) == self._generation:
            await self._released
        self._seen[actor_id] = self._generation
        return self._tick

    def finished(self, actor_id: int) -> None:
        self._remaining -= 1
        if self._remaining == 0 and not self._done.done():
            self._done.set_result(None)

    def fail(self, error: BaseException) -> None:
        """An actor died: stop waiting for the round and raise its error in the driver."""
        if not self._done.done():
            self._done.set_exception(error)

    def _release(self, tick: Tick | None) -> None:
        self._tick = tick
        self._generation += 1
        released, self._released = self._released, asyncio.get_running_loop().create_future()
        released.set_result(None)

    async def run_round(self, tick: Tick) -> None:
        self._remaining = len(self.actor_ids)
        self._done = asyncio.get_running_loop().create_future()
        self._release(tick)
        await self._done

    def stop(self) -> None:
        self._release(None)
