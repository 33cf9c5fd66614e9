"""One robot: its stack of three factor graphs and its part of every round.

The robot knows the world only through its `Body` (measure, move) and the other robots only
through its `RobotLink`. Each step has N_I rounds; a layer publishes its messages in every round
of the steps it is due in, and runs one GBP iteration in the round after each of those, on the
neighbours' messages of that round, so every iteration exchanges messages with the neighbours
and every exchange is used (docs/design.md section 3). Each robot is an actor of its own, on its
own clock and periods; the layers' work of the robots of a process that are due together runs
as one computation (`swarm.engine`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from transport.codec import LayerMessage, LayerShape
from transport.link import RobotLink

from .config import RobotParams
from .layers import goal, information, planning
from .layers.goal import NO_CELL, GoalLayers
from .layers.information import PSI, ZETA, CellGrid, InformationLayers
from .layers.planning import PlanningLayers, state_times

GOAL_STREAM = 2
TRANSPORT = "transport"
LAYERS = (information.NAME, goal.NAME, planning.NAME)


@dataclass(frozen=True)
class Stack:
    """The stack of the robots of one process: each layer's process-wide arrays, which every
    robot of the process indexes by its place (`Robot.index`)."""

    information: InformationLayers
    goal: GoalLayers
    planning: PlanningLayers

    @classmethod
    def of(cls, params: RobotParams, n_robots: int) -> "Stack":
        grid = CellGrid(params.world_size_m, params.cell_m)
        return cls(
            InformationLayers(grid, params.information, params.comm_radius_m, n_robots),
            GoalLayers(params.goal, params.cell_m, n_robots),
            PlanningLayers(params.planning, params.radius_m, params.max_speed_mps, params.dt_s, n_robots),
        )


class Body(Protocol):
    """The robot's hardware, or the simulated world's stand-in for it."""

    def sense(self, step: int) -> tuple[np.ndarray, np.ndarray]:
        """(cell indices, measured psi) of the cells within sensor range, at `step`."""
        ...

    def move_to(self, state: np.ndarray) -> None:
        """Go to [x, y, vx, vy]."""
        ...


@dataclass(frozen=True)
class Tick:
    """A round to run. Lockstep (`reach_back_rounds` None): it uses exactly the messages of
    the previous round. Real time: whatever has arrived, each sender's newest up to the previous
    round, as old as a step plus `reach_back_rounds` rounds (how far behind the clock lets a
    neighbour fall)."""

    step: int
    round: int
    reach_back_rounds: int | None = None

    @property
    def realtime(self) -> bool:
        return self.reach_back_rounds is not None


class Clock(Protocol):
    async def tick(self, robot: "Robot") -> Tick | None:
        """Wait for the robot's next round; None ends its run."""
        ...


def layer_periods(params: RobotParams, information_period_s: float) -> dict[str, int]:
    """Steps between a robot's updates of each layer (its Information period its own: robots of a
    mixed swarm differ in it)."""
    return {
        information.NAME: max(1, int(round(information_period_s / params.dt_s))),
        goal.NAME: max(1, int(round(params.goal.period_s / params.dt_s))),
        planning.NAME: 1,
    }


def due_layers(periods: dict[str, int], step: int) -> list[str]:
    """The layers that a robot with these `layer_periods` updates at `step`."""
    return [name for name, period in periods.items() if step % period == 0]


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
        stack: Stack,
        index: int,
        information_period_s: float,
    ):
        """`index`: this robot's place in its process's `stack` (`swarm.engine.robots_of_process`)."""
        self.robot_id = robot_id
        self.params = params
        self.body = body
        self.link = link
        self.position = np.asarray(start, dtype=float)
        self.seed = seed
        self.restarts = 0
        self.powered = True
        self._non_finite_earlier = 0
        self.stack = stack
        self.index = index
        self._build_stack()
        self.periods = layer_periods(params, information_period_s)
        self._due: tuple[int, list[str]] = (-1, [])
        self.rounds = params.gbp.iterations
        self.retarget_every = max(1, int(round(params.goal.retarget_period_s / params.dt_s)))
        self.to_nobody = {
            name: (
                np.zeros(0, dtype=np.int64), np.zeros((0, shape.dim)), np.zeros((0, 0), dtype=bool), np.zeros((0, shape.dim)),
                np.zeros(shape.precisions(0)),
            )
            for name, shape in layer_shapes(params).items()
        }
        self.neighbours = np.zeros(0, dtype=np.int64)
        self.neighbour_positions = np.zeros((0, 2))
        # The messages of the round, by layer (`start_round`).
        self.taken: dict[str, list[LayerMessage]] = {name: [] for name in LAYERS}
        # A link with a neighbour forms when it is heard after a silence of more than an
        # Information period (or for the first time): the round it formed, by neighbour.
        self._link_gap = self.periods[information.NAME] * self.rounds
        self._heard: dict[int, int] = {}
        self.link_formed: dict[int, int] = {}
        self._forgotten_at = 0
        self.failing = False
        # Wall seconds spent per layer (measuring and retargeting count to the first layer due)
        # and in the transport (taking and publishing messages), for `gbpswarm bench`.
        self.seconds: dict[str, float] = {name: 0.0 for name in (*LAYERS, TRANSPORT)}

    def _build_stack(self) -> None:
        """The Goal and Planning layers, new, where the robot stands (the Information layer is
        reset by `restart`)."""
        rng = np.random.default_rng([self.seed, GOAL_STREAM, self.robot_id, self.restarts])
        self.stack.goal.reset(self.index, self.position, rng)
        self.stack.planning.reset(self.index, self.position)

    def power_off(self) -> None:
        """A crash: the robot stops computing, measuring and talking, and stands still."""
        self.powered = False

    def restart(self) -> None:
        """Back from a crash with its stack reset where it stands: what it knew is gone, and it
        must catch up through consensus."""
        self.restarts += 1
        self._non_finite_earlier = self.non_finite
        self.stack.information.reset(self.index)
        self._build_stack()
        self.powered = True

    @property
    def non_finite(self) -> int:
        stack, index = self.stack, self.index
        return self._non_finite_earlier + int(stack.information.non_finite[index] + stack.goal.non_finite[index] + stack.planning.non_finite[index])

    @property
    def psi(self) -> np.ndarray:
        """The robot's belief of psi in every cell (a view)."""
        return self.stack.information.mean[self.index, :, PSI]

    @property
    def zeta(self) -> np.ndarray:
        """The robot's belief of zeta in every cell (a view)."""
        return self.stack.information.mean[self.index, :, ZETA]

    @property
    def goal(self) -> np.ndarray:
        """Where the robot's Goal layer believes it should go (a view)."""
        return self.stack.goal.mean[self.index, 0]

    @property
    def exploration_cell(self) -> int | None:
        """The unvisited cell the robot explores towards, None before its first pick."""
        cell = int(self.stack.goal.exploration_cell[self.index])
        return None if cell == NO_CELL else cell

    @property
    def plan(self) -> np.ndarray:
        """Belief means of every planned state, current first: a copy, which later iterations
        leave as it is."""
        return self.stack.planning.mean[self.index].copy()

    def due(self, step: int) -> list[str]:
        """`due_layers` at `step`, asked in every round of a step, so kept for the last step asked."""
        if step != self._due[0]:
            self._due = (step, due_layers(self.periods, step))
        return self._due[1]

    def start_round(self, round_index: int, messages: list[LayerMessage]) -> None:
        """The round up to the layers' iterations, given the messages taken for it
        (`swarm.engine`): sort them by layer (`taken`) and note who was heard from where (the
        layers of a process load theirs together)."""
        seconds = self.seconds
        started = time.perf_counter()
        taken: dict[str, list[LayerMessage]] = {name: [] for name in LAYERS}
        senders = {}
        for m in messages:
            senders[m.sender] = m.position
            taken[m.layer].append(m)
        self.taken = taken
        heard = sorted(senders)
        self.neighbours = np.array(heard, dtype=np.int64)
        self.neighbour_positions = np.array([senders[n] for n in heard]) if heard else np.zeros((0, 2))
        for n in heard:
            last = self._heard.get(n)
            if last is None or round_index - last > self._link_gap:
                self.link_formed[n] = round_index
            self._heard[n] = round_index
        if round_index - self._forgotten_at > self._link_gap:
            self._forget_silent(round_index)
        seconds[TRANSPORT] += time.perf_counter() - started

    def _forget_silent(self, round_index: int) -> None:
        """Forget the neighbours silent for longer than a link's gap: a link with one of them
        would form anew anyway, so what the robot keeps stays bounded by the neighbours of
        the last gap, not all it ever met."""
        silent = [n for n, last in self._heard.items() if round_index - last > self._link_gap]
        for n in silent:
            del self._heard[n]
            del self.link_formed[n]
        self.stack.information.forget_links(self.index, silent)
        self._forgotten_at = round_index

    def begin_step(self, step: int) -> None:
        """The first round of a step, after the iterations on the previous round's messages:
        draw whether this robot fails to communicate in this step, and measure and begin an
        Information update when that layer is due (the Goal layers of a process retarget
        together)."""
        started = time.perf_counter()
        self.failing = self.link.radio.is_failing(step, self.robot_id)
        if information.NAME in self.due(step):
            self.stack.information.measure(self.index, *self.body.sense(step))
            self.stack.information.begin_update(self.index, self.position)
            self.seconds[information.NAME] += time.perf_counter() - started

    def move(self, state: np.ndarray) -> None:
        self.position = state[:2].copy()
        self.body.move_to(state)
