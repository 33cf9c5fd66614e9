"""One robot: its stack of three factor graphs, and the actor loop of a process's robots.

The robot knows the world only through its `Body` (measure, move) and the other robots only
through its `RobotLink`. Each step has N_I rounds; a layer publishes its messages in every round
of the steps it is due in, and runs one GBP iteration in the round after each of those, on the
neighbours' messages of that round, so every iteration exchanges messages with the neighbours
and every exchange is used (docs/design.md section 3).

The robots hosted in one process share one asyncio actor (`run_robots`) rather than one each, so
that their layers' work can be batched (`do_rounds`); each robot keeps its own state, and a
process with one robot, as on a real machine, runs it alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol

import numpy as np

from transport.codec import LayerMessage, LayerShape
from transport.link import RobotLink, take_together

from .config import RobotParams
from .layers import goal, information, planning
from .layers.goal import GoalLayer, retarget_together
from .layers.information import CellGrid, InformationLayer, InformationLayers, receive_together
from .layers.planning import PlanningLayer, PlanningLayers, advance_together, iterate_together, outgoing_together, state_times
from .layers.shared import Outgoing

GOAL_STREAM = 2
TRANSPORT = "transport"


class Body(Protocol):
    """The robot's hardware, or the simulated world's stand-in for it."""

    def sense(self) -> tuple[np.ndarray, np.ndarray]:
        """(cell indices, measured psi) of the cells within sensor range."""
        ...

    def move_to(self, state: np.ndarray) -> None:
        """Go to [x, y, vx, vy]."""
        ...


@dataclass(frozen=True)
class Tick:
    """A round to run; `realtime` rounds use whatever messages have arrived (up to a step old)
    instead of exactly those of the previous round."""

    step: int
    round: int
    realtime: bool = False


class Clock(Protocol):
    async def tick(self, actor_id: int) -> Tick | None:
        """Wait for the next round; None ends the run."""
        ...

    def finished(self, actor_id: int) -> None:
        """This actor is done with the current round."""
        ...


def layer_shapes(params: RobotParams) -> dict[str, LayerShape]:
    """The shape of each layer's messages, for checking what arrives."""
    grid = CellGrid(params.world_size_m, params.cell_m)
    states = state_times(params.planning, params.radius_m, params.max_speed_mps).size
    return {
        information.NAME: LayerShape(grid.n_cells, information.DIM, diagonal=True),
        goal.NAME: LayerShape(1, goal.DIM, diagonal=False),
        planning.NAME: LayerShape(states, planning.DIM, diagonal=False),
    }


class Robot:
    def __init__(
        self,
        robot_id: int,
        params: RobotParams,
        start: np.ndarray,
        body: Body,
        link: RobotLink,
        seed: int,
        information_layers: InformationLayers,
        planning_layers: PlanningLayers,
        index: int,
    ):
        """`index`: this robot's rows of its process's Information and Planning arrays
        (`robots_of_process`)."""
        self.robot_id = robot_id
        self.params = params
        self.body = body
        self.link = link
        self.position = np.asarray(start, dtype=float)
        self.seed = seed
        self.restarts = 0
        self.powered = True
        self._non_finite_earlier = 0
        self.information = InformationLayer(information_layers, index)
        self._planning_layers = planning_layers
        self._build_stack()
        self.periods = {
            information.NAME: max(1, int(round(params.information.period_s / params.dt_s))),
            goal.NAME: max(1, int(round(params.goal.period_s / params.dt_s))),
            planning.NAME: 1,
        }
        self.rounds = params.gbp.iterations
        self._retarget_every = max(1, int(round(params.goal.retarget_period_s / params.dt_s)))
        self._to_nobody = {
            name: (
                np.zeros(0, dtype=np.int64), np.zeros((0, shape.dim)), np.zeros((0, 0), dtype=bool), np.zeros((0, shape.dim)),
                np.zeros(shape.precisions(0)),
            )
            for name, shape in layer_shapes(params).items()
        }
        self.neighbours = np.zeros(0, dtype=np.int64)
        self.neighbour_positions = np.zeros((0, 2))
        # A link with a neighbour forms when it is heard after a silence of more than an
        # Information period (or for the first time): the round it formed, by neighbour.
        self._link_gap = self.periods[information.NAME] * self.rounds
        self._heard: dict[int, int] = {}
        self._link_formed: dict[int, int] = {}
        self._failing = False
        # Wall seconds spent per layer (measuring and retargeting count to the first layer due)
        # and in the transport (taking and publishing messages), for `gbpswarm bench`.
        self.seconds: dict[str, float] = {name: 0.0 for name in (*self.layers, TRANSPORT)}

    def _build_stack(self) -> None:
        """The Goal and Planning layers, new, where the robot stands (the Information layer is
        reset by `restart`)."""
        params = self.params
        rng = np.random.default_rng([self.seed, GOAL_STREAM, self.robot_id, self.restarts])
        self.goal = GoalLayer(params.goal, params.cell_m, self.position, rng)
        self.planning = PlanningLayer(self._planning_layers, self.information.robot, self.position)
        self.layers = {information.NAME: self.information, goal.NAME: self.goal, planning.NAME: self.planning}

    def power_off(self) -> None:
        """A crash: the robot stops computing, measuring and talking, and stands still."""
        self.powered = False

    def restart(self) -> None:
        """Back from a crash with its stack reset where it stands: what it knew is gone, and it
        must catch up through consensus."""
        self.restarts += 1
        self._non_finite_earlier = self.non_finite
        self.information.reset()
        self._build_stack()
        self.powered = True

    @property
    def non_finite(self) -> int:
        return self._non_finite_earlier + sum(layer.non_finite for layer in self.layers.values())

    def due(self, step: int) -> list[str]:
        return [name for name, period in self.periods.items() if step % period == 0]

    def _start_round(self, round_index: int, messages: list[LayerMessage], iterating: list[str]) -> None:
        """The round up to the layers' iterations, given the messages taken for it
        (`_take_messages`): note who was heard from where, and load the messages of the layers
        that published in the previous round (`iterating`), unless this robot failed to
        communicate then; the Information layers of a process load theirs together
        (`do_rounds`)."""
        seconds = self.seconds
        started = time.perf_counter()
        senders = {m.sender: m.position for m in messages}
        self.neighbours = np.array(sorted(senders), dtype=np.int64)
        self.neighbour_positions = np.array([senders[n] for n in self.neighbours.tolist()]).reshape(-1, 2)
        for n in self.neighbours.tolist():
            last = self._heard.get(n)
            if last is None or round_index - last > self._link_gap:
                self._link_formed[n] = round_index
            self._heard[n] = round_index
        now = time.perf_counter()
        seconds[TRANSPORT] += now - started
        for name in iterating:
            if self._failing:
                self.link.counters.messages_dropped += 1
            elif name != information.NAME:
                self.layers[name].receive(self.robot_id, [m for m in messages if m.layer == name], self.neighbours)
            loaded = time.perf_counter()
            seconds[name] += loaded - now
            now = loaded

    def _begin_step(self, step: int) -> None:
        """The first round of a step, after the iterations on the previous round's messages:
        draw whether this robot fails to communicate in this step, and measure and begin an
        Information update when that layer is due (the Goal layers of a process retarget
        together, `do_rounds`)."""
        started = time.perf_counter()
        self._failing = self.link.radio.is_failing(step, self.robot_id)
        if information.NAME in self.due(step):
            self.information.measure(*self.body.sense())
            self.information.begin_update(self.position)
            self.seconds[information.NAME] += time.perf_counter() - started

    def _move(self, state: np.ndarray) -> None:
        self.position = state[:2].copy()
        self.body.move_to(state)

    def _publish_goal(self, round_index: int) -> None:
        """Publish the Goal layer's message to the neighbours (`_to_nobody` without any)."""
        started = time.perf_counter()
        recipients = self.neighbours
        outgoing = self.goal.outgoing(recipients) if len(recipients) else self._to_nobody[goal.NAME]
        computed = time.perf_counter()
        self.seconds[goal.NAME] += computed - started
        self._send(goal.NAME, round_index, recipients, outgoing, computed)

    def _send(self, name: str, round_index: int, recipients: np.ndarray, outgoing: Outgoing, since: float) -> float:
        """Publish a layer's message, `outgoing`, to `recipients`; returns the time after. The
        time since `since` counts to the transport."""
        self.link.publish(LayerMessage(self.robot_id, name, round_index, self.position, recipients, *outgoing))
        now = time.perf_counter()
        self.seconds[TRANSPORT] += now - since
        return now


def robots_of_process(
    robot_ids: list[int], params: RobotParams, starts: np.ndarray, bodies: list[Body], links: list[RobotLink], seed: int
) -> list[Robot]:
    """The robots of one process (sorted ids, their start positions, bodies and links), their
    Information and Planning layers held together in one `InformationLayers` and one
    `PlanningLayers`."""
    grid = CellGrid(params.world_size_m, params.cell_m)
    information_layers = InformationLayers(grid, params.information, params.comm_radius_m, len(robot_ids))
    planning_layers = PlanningLayers(params.planning, params.radius_m, params.max_speed_mps, params.dt_s, len(robot_ids))
    return [
        Robot(robot_id, params, start, body, link, seed, information_layers, planning_layers, index)
        for index, (robot_id, start, body, link) in enumerate(zip(robot_ids, starts, bodies, links))
    ]


def do_rounds(robots: list[Robot], step: int, round_in_step: int, realtime: bool = False) -> None:
    """A round of the robots of one process (Algorithm 1 of the paper, one round of it: the
    first round of a step measures and retargets, the last one moves the robots). Each robot
    does its own part of it (who it heard, its measurements, which of its messages it takes,
    its publications), but the layers' work runs as one batched computation over the robots:
    loading the Information and Planning messages, the iterations, the retargets, the
    messages sent and the moves (the layers' `*_together`); each robot keeps its own state and
    gets the numbers a round of its own would give.

    A layer iterates in the round after each round it published in, on the messages of that
    round, so each of the N_I exchanges of an Information or Goal update (the rounds of the
    step it is due in) is used: the first goes out right after measuring, before any
    iteration, and the last is used in the first round of the next step."""
    running = [robot for robot in robots if robot.powered]
    if not running:
        return
    first = running[0]
    round_index = step * first.rounds + round_in_step
    taken = _take_messages(running, round_index, realtime)
    published = first.due((round_index - 1) // first.rounds) if round_index else []
    iterating = [name for name in (information.NAME, goal.NAME) if name in published]
    for robot, messages in zip(running, taken):
        robot._start_round(round_index, messages, iterating)
    if information.NAME in iterating:
        talking = [(robot, messages) for robot, messages in zip(running, taken) if not robot._failing]
        if talking:
            _batched(running, information.NAME, lambda: receive_together(
                [robot.information for robot, _ in talking],
                [robot.robot_id for robot, _ in talking],
                [[m for m in messages if m.layer == information.NAME] for _, messages in talking],
                [robot.neighbours for robot, _ in talking],
            ))
    for name, iterate_layers in ((information.NAME, information.iterate_together), (goal.NAME, goal.iterate_together)):
        if name in iterating:
            _batched(running, name, lambda: iterate_layers([robot.layers[name] for robot in running]))
    if round_in_step == 0:
        for robot in running:
            robot._begin_step(step)
        if step % first._retarget_every == 0:
            _batched(running, goal.NAME, lambda: retarget_together(
                [robot.goal for robot in running], [robot.information for robot in running],
                np.array([robot.position for robot in running]),
            ))
    due = first.due(step)
    talking = [robot for robot in running if not robot._failing]
    if information.NAME in due and talking:
        _publish_information(talking, round_index)
    if goal.NAME in due:
        for robot in talking:
            robot._publish_goal(round_index)
    _batched(running, planning.NAME, lambda: planning.receive_together(
        [robot.planning for robot in running], [robot.robot_id for robot in running],
        [[m for m in messages if m.layer == planning.NAME] for messages in taken],
        [robot.neighbours for robot in running], [robot.neighbour_positions for robot in running],
    ))
    _batched(running, planning.NAME, lambda: iterate_together([robot.planning for robot in running]))
    _publish_plans(running, round_index)
    if round_in_step == first.rounds - 1:
        goals = np.array([robot.goal.goal for robot in running])
        states = _batched(running, planning.NAME, lambda: advance_together([robot.planning for robot in running], goals))
        for robot, state in zip(running, states):
            robot._move(state)


def _publish_batched(
    robots: list[Robot], name: str, round_index: int, recipients: list[np.ndarray], compute: Callable[[list[int]], list[Outgoing]],
    since: float,
) -> None:
    """Each robot's message of layer `name` to its `recipients`, the messages of all the robots
    with any computed at once: `compute(places)` gives those of the robots at `places`. A
    message to nobody carries no variables, and none are computed: what receivers use of it,
    who sent it from where, is its header (and hosts wait for it, as they wait for every
    message of a round). The time from `since` to the messages computed is shared among the
    robots."""
    talking = [index for index, to in enumerate(recipients) if len(to)]
    outgoing = [robot._to_nobody[name] for robot in robots]
    for index, message in zip(talking, compute(talking) if talking else []):
        outgoing[index] = message
    now = time.perf_counter()
    share = (now - since) / len(robots)
    for robot, to, message in zip(robots, recipients, outgoing):
        robot.seconds[name] += share
        now = robot._send(name, round_index, to, message, now)


def _publish_information(robots: list[Robot], round_index: int) -> None:
    """Each robot's Information message to its neighbours (`information.outgoing_together`)."""
    started = time.perf_counter()

    def compute(places: list[int]) -> list[Outgoing]:
        talking = [robots[index] for index in places]
        return information.outgoing_together(
            [robot.information for robot in talking], [robot.neighbours for robot in talking],
            [robot.neighbour_positions for robot in talking],
            [[robot._link_formed[n] for n in robot.neighbours.tolist()] for robot in talking],
        )

    _publish_batched(robots, information.NAME, round_index, [robot.neighbours for robot in robots], compute, started)


def _publish_plans(robots: list[Robot], round_index: int) -> None:
    """The round after the Planning iteration: each robot's plan to the neighbours within its
    reach (`outgoing_together`)."""
    started = time.perf_counter()
    recipients = [robot.planning.recipients(robot.position) for robot in robots]
    _publish_batched(robots, planning.NAME, round_index, recipients, lambda places: outgoing_together(
        [robots[index].planning for index in places], [recipients[index] for index in places]
    ), started)


def _take_messages(robots: list[Robot], round_index: int, realtime: bool) -> list[list[LayerMessage]]:
    """Each robot's messages of the round before `round_index` within range (lockstep: every
    robot's at once, `take_together`), or with `realtime` each sender's newest of up to a step
    back; the time it takes shared among the robots."""
    if round_index == 0:
        return [[] for _ in robots]
    started = time.perf_counter()
    if realtime:
        taken = [robot.link.take(round_index - 1, robot.position, round_index - robot.rounds) for robot in robots]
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


async def run_robots(robots: list[Robot], clock: Clock, actor_id: int = 0) -> None:
    """The actor of the robots of one process: they run every round the clock releases together."""
    while (tick := await clock.tick(actor_id)) is not None:
        do_rounds(robots, tick.step, tick.round, tick.realtime)
        clock.finished(actor_id)
