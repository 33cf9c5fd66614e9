"""The engine of a process: its robots, each an actor on its own clock, and the batched
computation of the rounds of those that are due together.

A robot's actor (`run_robot`) asks its clock for each of its rounds and hands the round to the
process's `Batcher`, which runs the rounds of every robot waiting for the same round as one
computation (`do_rounds`): in the lockstep clock every robot of the process, in the real-time
clock those whose clocks line up. Each robot keeps its own state and periods and gets the
numbers a round of its own would give; a process with one robot, as on a real machine, runs the
same code with a batch of one.
"""

from __future__ import annotations

import asyncio
import importlib
import importlib.util
import multiprocessing
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np

from transport.codec import LayerMessage
from transport.link import RobotLink, publish_together, take_together

from .config import RobotParams
from .gbp.kernels import compiled, kernels_cached
from .layers import goal, information, planning
from .layers.shared import Outgoing
from .messages import RoundMessages
from .robot import TRANSPORT, Body, Clock, Robot, Stack, Tick


# Every module of compiled kernels a robot runs: the generic ones and each layer's own.
KERNEL_MODULES = ("swarm.gbp.compiled", "swarm.layers.information_kernels", "swarm.layers.goal_kernels", "swarm.layers.planning_kernels")


def load_kernels() -> None:
    """Import every kernel module a robot runs, which compiles its kernels or loads them from
    numba's cache, so that nothing compiles mid-run. Modules not in the cache yet compile side
    by side first, a process each (up to the CPUs), where the cache lives beside them: a first
    run waits for the longest module, not for all of them in turn."""
    missing = [module for module in KERNEL_MODULES if not kernels_cached(module)]
    workers = min(len(missing), os.cpu_count() or 1)
    if workers > 1 and all(os.access(Path(importlib.util.find_spec(module).origin).parent, os.W_OK) for module in missing):
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            list(pool.map(_compile, missing, chunksize=1))
    for module in KERNEL_MODULES:
        compiled(module)


def _compile(module: str) -> None:
    """Compile a kernel module into numba's cache (in a process of `load_kernels`'s)."""
    importlib.import_module(module)


def all_kernels_cached() -> bool:
    """Whether numba's cache holds every kernel module a robot runs (`kernels_cached`)."""
    return all(kernels_cached(module) for module in KERNEL_MODULES)


def robots_of_process(
    robot_ids: list[int], params: RobotParams, starts: np.ndarray, bodies: list[Body], links: list[RobotLink], seed: int,
    information_periods_s: list[float],
) -> list[Robot]:
    """The robots of one process (sorted ids, their start positions, bodies, links and
    Information periods), their layers held together in one `Stack`."""
    stack = Stack.of(params, len(robot_ids))
    return [
        Robot(robot_id, params, start, body, link, seed, stack, index, period)
        for index, (robot_id, start, body, link, period) in enumerate(zip(robot_ids, starts, bodies, links, information_periods_s))
    ]


class Batcher:
    """Runs together the rounds of the robots of a process that wait for the same round.

    `together(tick)` says how many robots a batch of that round waits for (lockstep: every robot
    of the process, so a batch never depends on the order the actors woke in); None: the robots
    that asked in the same turn of the event loop (real time: those woken at the same instant).
    `done(tick, robots)` is told after each batch."""

    def __init__(self, together: Callable[[Tick], int | None], done: Callable[[Tick, list[Robot]], None]):
        self.together = together
        self.done = done
        self._waiting: dict[tuple[int, int], list[tuple[Robot, asyncio.Future]]] = {}

    async def round(self, robot: Robot, tick: Tick) -> None:
        """Run the robot's round `tick` in a batch with the others due with it."""
        key = (tick.step, tick.round)
        waiting = self._waiting.setdefault(key, [])
        finished = asyncio.get_running_loop().create_future()
        waiting.append((robot, finished))
        expected = self.together(tick)
        if expected is None:
            if len(waiting) == 1:
                asyncio.get_running_loop().call_soon(self._run, tick)
        elif len(waiting) == expected:
            self._run(tick)
        await finished

    def _run(self, tick: Tick) -> None:
        waiting = sorted(self._waiting.pop((tick.step, tick.round)), key=lambda entry: entry[0].robot_id)
        robots = [robot for robot, _ in waiting]
        try:
            do_rounds(robots, tick.step, tick.round, tick.reach_back_rounds)
            self.done(tick, robots)
        except Exception as error:
            for _, finished in waiting:
                finished.set_exception(error)
            return
        for _, finished in waiting:
            finished.set_result(None)


async def run_robot(robot: Robot, clock: Clock, batcher: Batcher) -> None:
    """A robot's actor: each round its clock gives it, run in the batch of the robots due with it."""
    while (tick := await clock.tick(robot)) is not None:
        await batcher.round(robot, tick)


def do_rounds(robots: list[Robot], step: int, round_in_step: int, reach_back_rounds: int | None = None) -> None:
    """A round of robots of one process (Algorithm 1 of the paper, one round of it: the first
    round of a step measures and retargets, the last one moves the robots). Each robot does its
    own part of it (who it heard, its measurements, which of its messages it takes, its
    publications), at its own periods, but the layers' work runs as one batched computation over
    the robots due for it: loading the Information and Planning messages, the iterations, the
    retargets, the messages sent and the moves, each a call of the process's `Stack` with the
    places of the robots due; each robot keeps its own state and gets the numbers a round of
    its own would give.

    A layer iterates in the round after each round it published in, on the messages of that
    round, so each of the N_I exchanges of an Information or Goal update (the rounds of the
    step it is due in) is used: the first goes out right after measuring, before any
    iteration, and the last is used in the first round of the next step."""
    running = [robot for robot in robots if robot.powered]
    if not running:
        return
    stack = running[0].stack
    rounds = running[0].rounds
    round_index = step * rounds + round_in_step
    taken = _take_messages(running, round_index, reach_back_rounds)
    iterating = [robot.due((round_index - 1) // rounds) if round_index else [] for robot in running]
    for robot, messages in zip(running, taken):
        robot.start_round(round_index, messages)
    for name, layers in ((information.NAME, stack.information), (goal.NAME, stack.goal)):
        loading = [robot for robot, due in zip(running, iterating) if name in due and not robot.failing]
        if loading:
            _batched(loading, name, lambda: layers.receive(_places(loading), _round_messages(loading, name, round_index), [robot.neighbours for robot in loading]))
    for name, layers in ((information.NAME, stack.information), (goal.NAME, stack.goal)):
        members = [robot for robot, due in zip(running, iterating) if name in due]
        if members:
            _batched(members, name, lambda: layers.iterate(np.array(_places(members), dtype=np.int64)))
    if round_in_step == 0:
        for robot in running:
            robot.begin_step(step)
        retargeting = [robot for robot in running if step % robot.retarget_every == 0]
        if retargeting:
            _batched(retargeting, goal.NAME, lambda: stack.goal.retarget(
                np.array(_places(retargeting), dtype=np.int64), stack.information, np.array([robot.position for robot in retargeting]),
            ))
    due = [robot.due(step) for robot in running]
    for robot, layers in zip(running, due):
        if robot.failing:
            robot.link.counters.messages_withheld += (information.NAME in layers) + (goal.NAME in layers)
    sharing = [robot for robot, layers in zip(running, due) if information.NAME in layers and not robot.failing]
    if sharing:
        _publish_information(sharing, round_index)
    aiming = [robot for robot, layers in zip(running, due) if goal.NAME in layers and not robot.failing]
    if aiming:
        _publish_goals(aiming, round_index)
    places = _places(running)
    _batched(running, planning.NAME, lambda: stack.planning.receive(
        places, _round_messages(running, planning.NAME, round_index), [robot.neighbours for robot in running],
        [robot.neighbour_positions for robot in running],
    ))
    _batched(running, planning.NAME, lambda: stack.planning.iterate(places))
    _publish_plans(running, round_index)
    if round_in_step == rounds - 1:
        goals = np.array([robot.goal for robot in running])
        states = _batched(running, planning.NAME, lambda: stack.planning.advance(places, goals))
        for robot, state in zip(running, states):
            robot.move(state)


def _places(robots: list[Robot]) -> list[int]:
    """The robots' places in their process's `Stack`."""
    return [robot.index for robot in robots]


def _round_messages(robots: list[Robot], name: str, round_index: int) -> RoundMessages:
    """The messages of layer `name` the robots took in round `round_index`, as arrays, with
    each message's age in steps beyond the previous round's (`RoundMessages.steps_old`)."""
    return RoundMessages([robot.robot_id for robot in robots], [robot.taken[name] for robot in robots], robots[0].rounds, round_index - 1)


def _publish_batched(
    robots: list[Robot], name: str, round_index: int, recipients: list[np.ndarray], compute: Callable[[list[int]], list[Outgoing]],
    since: float,
) -> None:
    """Each robot's message of layer `name` to its `recipients`, the messages of all the robots
    with any computed at once: `compute(places)` gives those of the robots at `places`. A
    message to nobody carries no variables, and none are computed: what receivers use of it,
    who sent it from where, is its header (and hosts wait for it, as they wait for every
    message of a round). The messages go out together (`publish_together`). The time from
    `since` to the messages computed is shared among the robots, as is the time publishing."""
    talking = [index for index, to in enumerate(recipients) if len(to)]
    outgoing = [robot.to_nobody[name] for robot in robots]
    for index, message in zip(talking, compute(talking) if talking else []):
        outgoing[index] = message
    computed = time.perf_counter()
    share = (computed - since) / len(robots)
    publish_together([robot.link for robot in robots], [
        LayerMessage(robot.robot_id, name, round_index, robot.position, to, *message) for robot, to, message in zip(robots, recipients, outgoing)
    ])
    sent = (time.perf_counter() - computed) / len(robots)
    for robot in robots:
        robot.seconds[name] += share
        robot.seconds[TRANSPORT] += sent


def _publish_information(robots: list[Robot], round_index: int) -> None:
    """Each robot's Information message to its neighbours (`InformationLayers.outgoing`)."""
    started = time.perf_counter()

    def compute(places: list[int]) -> list[Outgoing]:
        talking = [robots[index] for index in places]
        return talking[0].stack.information.outgoing(
            _places(talking), [robot.neighbours for robot in talking], [robot.neighbour_positions for robot in talking],
            [[robot.link_formed[n] for n in robot.neighbours.tolist()] for robot in talking],
        )

    _publish_batched(robots, information.NAME, round_index, [robot.neighbours for robot in robots], compute, started)


def _publish_goals(robots: list[Robot], round_index: int) -> None:
    """Each robot's Goal message to its neighbours (`GoalLayers.outgoing`)."""
    started = time.perf_counter()
    _publish_batched(robots, goal.NAME, round_index, [robot.neighbours for robot in robots], lambda places: robots[0].stack.goal.outgoing(
        [robots[index].index for index in places], [robots[index].neighbours for index in places]
    ), started)


def _publish_plans(robots: list[Robot], round_index: int) -> None:
    """The round after the Planning iteration: each robot's plan to the neighbours within its
    reach (`PlanningLayers.outgoing`)."""
    started = time.perf_counter()
    layers = robots[0].stack.planning
    recipients = layers.recipients(_places(robots), np.array([robot.position for robot in robots]))
    _publish_batched(robots, planning.NAME, round_index, recipients, lambda places: layers.outgoing(
        [robots[index].index for index in places], [recipients[index] for index in places]
    ), started)


def _take_messages(robots: list[Robot], round_index: int, reach_back_rounds: int | None) -> list[list[LayerMessage]]:
    """Each robot's messages of the round before `round_index` within range (lockstep: every
    robot's at once, `take_together`), or in real time each sender's newest up to that round,
    as old as a step plus `reach_back_rounds`; the time it takes shared among the robots."""
    if round_index == 0:
        return [[] for _ in robots]
    started = time.perf_counter()
    if reach_back_rounds is not None:
        oldest = round_index - robots[0].rounds - reach_back_rounds
        taken = [robot.link.take(round_index - 1, robot.position, oldest) for robot in robots]
    else:
        taken = take_together([robot.link for robot in robots], round_index - 1, np.array([robot.position for robot in robots]))
    share = (time.perf_counter() - started) / len(robots)
    for robot in robots:
        robot.seconds[TRANSPORT] += share
    return taken


def _batched(robots: list[Robot], layer: str, compute):
    """`compute()`, a computation batched over `robots`, its wall time shared among them."""
    started = time.perf_counter()
    result = compute()
    share = (time.perf_counter() - started) / len(robots)
    for robot in robots:
        robot.seconds[layer] += share
    return result
